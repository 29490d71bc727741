"""What every emulated autopilot shares (pure: no I/O), and the flavour interface.

Each autopilot's own behaviour lives in its own module, as qpsolvers keeps one module per
solver: :mod:`sim.px4` (PX4 v1.17 multicopter) and :mod:`sim.ardupilot` (ArduCopter 4.7).
Both derive from :class:`AutopilotBase`, which the MAVLink shell (:mod:`sim.emulator`)
talks to: it asks the flavour for its HEARTBEAT fields, default stream rates, which
messages it can stream, its parameter table and wire encoding, how it acknowledges
DO_SET_MODE, and it hands it commands and setpoints. Everything runs on the vehicle's
simulated clock (``vehicle.t``), so lockstep and real time behave alike.

Frames. The physics (:class:`sim.vehicle.Vehicle`) lives in the map frame ("world"): the
map's obstacles and ground truth. The autopilot knows nothing of the map. It boots at
local NED (0, 0, 0) where the vehicle stands at boot, with its north axis on true north,
and every position it sends or accepts (LOCAL_POSITION_NED, setpoints, HOME_POSITION,
GLOBAL_POSITION_INT through the geodetic origin) is in that local frame.
:class:`FrameTransform` maps between the two: the boot position in the map, and the
map's x axis relative to true north (``map_yaw``).

Estimate. The autopilot flies on its state estimate, truth plus the error of an
:class:`sim.estimator.EstimatorModel`, which it steps and hands to the vehicle's loops.

Re-exported for older imports: ``Autopilot`` (= :class:`sim.px4.PX4Autopilot`),
``Mode`` and ``params_from_vehicle`` (PX4's), ``MODE_NAMES`` (both flavours' names).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import IntEnum
from typing import TYPE_CHECKING, Any, ClassVar

from sim.errors import EmulatorConfigError
from sim.estimator import EstimatorModel
from sim.vehicle import CrashReport, Setpoint, Vehicle, VehicleParams, wrap_pi

__all__ = [
    "FORCE_MAGIC",
    "MODE_NAMES",
    "Autopilot",
    "AutopilotBase",
    "CommandResult",
    "Event",
    "FrameTransform",
    "Mode",
    "Outcome",
    "ParamSpec",
    "Params",
    "Severity",
    "VehicleMapping",
    "params_from_vehicle",
]

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that skips checks (both autopilots)

# MAV_PARAM_TYPE values
PARAM_INT8 = 2
PARAM_INT16 = 4
PARAM_INT32 = 6
PARAM_REAL32 = 9
_INT_RANGES = {PARAM_INT8: (-128, 127), PARAM_INT16: (-32768, 32767), PARAM_INT32: (-(2**31), 2**31 - 1)}


class CommandResult(IntEnum):
    """MAV_RESULT values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class Severity(IntEnum):
    """MAV_SEVERITY values."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True)
class Outcome:
    """Result of a command: MAV_RESULT and the reason (also sent as STATUSTEXT if set)."""

    result: CommandResult
    text: str = ""


@dataclass(frozen=True)
class Event:
    """A STATUSTEXT to send: simulated time s, severity, text."""

    time: float
    severity: Severity
    text: str


# ---------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, integer or not, default, inclusive range, unit, description,
    allowed values (ints, optional) and MAV_PARAM_TYPE (default INT32 / REAL32)."""

    name: str
    is_int: bool
    default: float
    minimum: float
    maximum: float
    unit: str
    description: str
    choices: tuple[int, ...] = ()
    ptype: int = 0

    @property
    def param_type(self) -> int:
        """MAV_PARAM_TYPE on the wire."""
        if self.ptype:
            return self.ptype
        return PARAM_INT32 if self.is_int else PARAM_REAL32


class Params:
    """A parameter table in a fixed order (the flavour's names and types).

    ``encoding``: how PARAM_VALUE / PARAM_SET carry integer parameters: "bytewise" (the
    int32 bits in the float, PX4; AUTOPILOT_VERSION advertises PARAM_ENCODE_BYTEWISE) or
    "cast" (the value converted to float, ArduPilot's PARAM_ENCODE_C_CAST).
    ``strict_wire``: PARAM_SET outside the range is refused (PX4); ArduPilot stores what it
    is sent (converted to the parameter's type), so it is False there. Configuration
    overrides are always range-checked.
    """

    def __init__(
        self,
        overrides: dict[str, float] | None = None,
        specs: tuple[ParamSpec, ...] | None = None,
        *,
        encoding: str = "bytewise",
        strict_wire: bool = True,
    ) -> None:
        if specs is None:
            from sim import px4

            specs = px4.PARAM_SPECS
        if encoding not in ("bytewise", "cast"):
            raise EmulatorConfigError(f"parameter encoding must be 'bytewise' or 'cast', got {encoding!r}")
        self.encoding = encoding
        self.strict_wire = strict_wire
        self.specs = {s.name: s for s in specs}
        self.names = [s.name for s in specs]
        self._index = {name: i for i, name in enumerate(self.names)}
        self.values: dict[str, float] = {s.name: float(s.default) for s in specs}
        self.listeners: list[Callable[[str, float], None]] = []
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __contains__(self, name: str) -> bool:
        return name in self.values

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of ``name`` in the table."""
        return self._index[name]

    def set(self, name: str, value: float, *, from_wire: bool = False) -> float:
        """Validate and store; returns the stored value. Raises EmulatorConfigError.
        ``from_wire``: a PARAM_SET (see ``strict_wire``)."""
        spec = self.specs.get(name)
        if spec is None:
            raise EmulatorConfigError(f"unknown parameter {name!r}")
        value = float(value)
        if not math.isfinite(value):
            raise EmulatorConfigError(f"{name} must be a finite number, got {value!r}")
        if from_wire and not self.strict_wire:
            if spec.is_int:
                lo, hi = _INT_RANGES.get(spec.param_type, _INT_RANGES[PARAM_INT32])
                value = float(min(max(round(value), lo), hi))
        else:
            if not (spec.minimum <= value <= spec.maximum):
                raise EmulatorConfigError(
                    f"{name} must be in [{spec.minimum:g}, {spec.maximum:g}] {spec.unit}, got {value:g}"
                )
            if spec.is_int and (value != int(value) or (spec.choices and int(value) not in spec.choices)):
                allowed = ", ".join(str(c) for c in spec.choices) or "integers"
                raise EmulatorConfigError(f"{name} must be one of {allowed}, got {value:g}")
        self.values[name] = value
        for listener in self.listeners:
            listener(name, value)
        return value

    # The bytewise helpers (PX4), static as before; the instance ones follow ``encoding``.
    @staticmethod
    def decode_wire(spec: ParamSpec, wire: float) -> float:
        """Value of a PARAM_SET float for ``spec`` (bytewise): int params carry the int32
        bits in the float; a plain cast of an integral float is understood too."""
        if not spec.is_int:
            return float(wire)
        raw = struct.unpack("<i", struct.pack("<f", wire))[0]
        if spec.minimum <= raw <= spec.maximum:
            return float(raw)
        return float(wire)

    @staticmethod
    def encode_wire(spec: ParamSpec, value: float) -> float:
        """Float to put in PARAM_VALUE (bytewise int32 for int params)."""
        if not spec.is_int:
            return float(value)
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])

    def from_wire(self, name: str, wire: float) -> float:
        """A PARAM_SET value in this table's encoding."""
        spec = self.specs[name]
        return Params.decode_wire(spec, wire) if self.encoding == "bytewise" else float(wire)

    def to_wire(self, name: str) -> float:
        """The PARAM_VALUE float of ``name`` in this table's encoding."""
        spec = self.specs[name]
        value = self.values[name]
        return Params.encode_wire(spec, value) if self.encoding == "bytewise" else float(value)


@dataclass(frozen=True)
class VehicleMapping:
    """A parameter that sets a :class:`VehicleParams` field: ``field``, and the conversions
    parameter -> field and field -> parameter."""

    field: str
    to_vehicle: Callable[[float], float]
    from_vehicle: Callable[[float], float]


# -------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class FrameTransform:
    """The autopilot's local NED frame placed in the map frame.

    ``origin``: (north, east) m of the local origin in the map (the boot position);
    ``map_yaw``: the map's x (north) axis relative to true north (rad, towards east).
    A map-frame vector (dn, de) is (cos y dn - sin y de, sin y dn + cos y de) in the local
    frame; headings add ``map_yaw``; "down" is the same in both (ground at 0).
    """

    origin: tuple[float, float] = (0.0, 0.0)
    map_yaw: float = 0.0

    @property
    def identity_rotation(self) -> bool:
        return self.map_yaw == 0.0

    def _cs(self) -> tuple[float, float]:
        return math.cos(self.map_yaw), math.sin(self.map_yaw)

    def vector_to_local(self, n: float, e: float) -> tuple[float, float]:
        """A map-frame horizontal vector in the local frame."""
        if self.map_yaw == 0.0:
            return n, e
        c, s = self._cs()
        return c * n - s * e, s * n + c * e

    def vector_to_map(self, n: float, e: float) -> tuple[float, float]:
        """A local-frame horizontal vector in the map frame."""
        if self.map_yaw == 0.0:
            return n, e
        c, s = self._cs()
        return c * n + s * e, -s * n + c * e

    def to_local(self, n: float, e: float) -> tuple[float, float]:
        """A map point (north, east) m in the local frame."""
        return self.vector_to_local(n - self.origin[0], e - self.origin[1])

    def to_map(self, n: float, e: float) -> tuple[float, float]:
        """A local point (north, east) m in the map frame."""
        dn, de = self.vector_to_map(n, e)
        return dn + self.origin[0], de + self.origin[1]

    def yaw_to_local(self, yaw: float) -> float:
        """A map-frame heading (rad) as the autopilot sees it (from true north)."""
        return yaw if self.map_yaw == 0.0 else wrap_pi(yaw + self.map_yaw)

    def yaw_to_map(self, yaw: float) -> float:
        """A local heading (rad) in the map frame."""
        return yaw if self.map_yaw == 0.0 else wrap_pi(yaw - self.map_yaw)

    def setpoint_to_map(self, sp: Setpoint) -> Setpoint:
        """A local-frame setpoint in the map frame (a horizontal pair with one component
        unset cannot be rotated: it is dropped unless the frames are aligned)."""
        nan = math.nan
        pn, pe, pd = sp.position
        if pn == pn and pe == pe:
            pn, pe = self.to_map(pn, pe)
        elif self.map_yaw == 0.0:
            pn = pn + self.origin[0] if pn == pn else nan
            pe = pe + self.origin[1] if pe == pe else nan
        else:
            pn = pe = nan

        def vec(v: tuple[float, float, float]) -> tuple[float, float, float]:
            a, b, c = v
            if self.map_yaw == 0.0:
                return a, b, c
            if a == a and b == b:
                a, b = self.vector_to_map(a, b)
                return a, b, c
            return nan, nan, c

        yaw = sp.yaw if sp.yaw != sp.yaw else self.yaw_to_map(sp.yaw)
        return Setpoint((pn, pe, pd), vec(sp.velocity), vec(sp.acceleration), yaw, sp.yaw_rate)


# ------------------------------------------------------------------------ autopilot
class AutopilotBase:
    """The flavour interface and what both autopilots share. Call :meth:`step` instead
    of ``vehicle.step``.

    Subclasses set the class attributes below and implement the mode logic
    (:meth:`_init_modes`, :meth:`_step_modes`, the commands).
    """

    #: flavour name ("px4" / "ardupilot")
    name: ClassVar[str] = ""
    #: HEARTBEAT.autopilot (MAV_AUTOPILOT) and .type (MAV_TYPE, 2 = quadrotor)
    mav_autopilot: ClassVar[int] = 0
    mav_type: ClassVar[int] = 2
    #: default telemetry rates per link (message id -> Hz)
    default_rates_hz: ClassVar[dict[int, float]] = {}
    #: message ids SET_MESSAGE_INTERVAL / REQUEST_MESSAGE accept (None: every one the shell builds)
    streamable: ClassVar[frozenset[int] | None] = None
    #: AUTOPILOT_VERSION flight_sw_version and capabilities
    flight_sw_version: ClassVar[int] = 0
    capabilities: ClassVar[int] = 0
    #: parameter table, encoding and strictness (see Params)
    param_specs: ClassVar[tuple[ParamSpec, ...]] = ()
    param_encoding: ClassVar[str] = "bytewise"
    param_strict_wire: ClassVar[bool] = True
    #: parameters that set vehicle fields
    vehicle_mapping: ClassVar[dict[str, VehicleMapping]] = {}
    #: the identified closed velocity loop (VehicleParams fields) of ``realistic_loop``
    identified_loop: ClassVar[dict[str, float]] = {}
    #: the flavour's own vehicle defaults (VehicleParams fields; speeds, gains)
    flavour_vehicle: ClassVar[dict[str, float]] = {}
    #: the estimator profile this flavour uses by default
    default_estimator: ClassVar[str] = "ideal"
    #: boot-to-estimate time (s) by default
    default_warmup_s: ClassVar[float] = 0.0
    #: mode number -> name of this flavour
    mode_names: ClassVar[dict[int, str]] = {}
    #: the current mode (the flavour's IntEnum; its custom_mode number)
    mode: IntEnum

    def __init__(
        self,
        vehicle: Vehicle,
        params: Params | None = None,
        *,
        frame: FrameTransform | None = None,
        estimator: EstimatorModel | None = None,
        warmup_s: float | None = None,
        origin_alt: float = 488.0,
        seed: int = 0,
    ) -> None:
        """``vehicle``: the physics (map frame); ``params``: this flavour's parameters
        (they set the vehicle's loop parameters; None: defaults, with the loop ones taken
        from ``vehicle.params``); ``frame``: the local frame in the map (None: the
        local origin where the vehicle is now, axes along the map's); ``estimator``:
        the estimate's error (None: ideal); ``warmup_s``: simulated seconds from boot
        until the estimate is valid (None: the flavour's default; a vehicle that starts
        airborne starts warm); ``origin_alt``: altitude (m AMSL) of
        the local origin; ``seed``: for this flavour's own random processes."""
        self.vehicle = vehicle
        self.frame = frame or FrameTransform((vehicle.n, vehicle.e))
        self.estimator = estimator or EstimatorModel("ideal")
        self.origin_alt = float(origin_alt)
        self.seed = int(seed)
        self.warmup_s = self.default_warmup_s if warmup_s is None else float(warmup_s)
        if not (math.isfinite(self.warmup_s) and self.warmup_s >= 0.0):
            raise EmulatorConfigError(f"warmup_s must be >= 0 s, got {warmup_s!r}")
        self.params = params if params is not None else self.make_params(self.params_from_vehicle(vehicle.params))
        self.params.listeners.append(self._param_changed)
        for name in self.vehicle_mapping:
            if name in self.params:
                self._param_changed(name, self.params[name])
        self.events: list[Event] = []
        self.vehicle.on_crash = self._crashed
        self._init_state()

    # ----------------------------------------------------------- construction
    @classmethod
    def make_params(cls, overrides: dict[str, float] | None = None) -> Params:
        """This flavour's parameter table with ``overrides``."""
        return Params(overrides, cls.param_specs, encoding=cls.param_encoding, strict_wire=cls.param_strict_wire)

    @classmethod
    def params_from_vehicle(cls, vp: VehicleParams) -> dict[str, float]:
        """The parameter values that reproduce ``vp`` (inverse of the vehicle mapping)."""
        out = {}
        for name, m in cls.vehicle_mapping.items():
            value = getattr(vp, m.field)
            out[name] = m.from_vehicle(value)
        return out

    def _init_state(self) -> None:
        v = self.vehicle
        self.boot_time = v.t
        self.armed_at = 0.0 if v.armed else math.nan
        self.landed_at = math.nan
        self.took_off = not v.on_ground
        self.failsafe = False
        self.warm = self.warmup_s <= 0.0 or (v.armed and not v.on_ground)
        self.home: tuple[float, float, float] = (0.0, 0.0, 0.0)  # local NED
        self.home_alt = self.origin_alt  # m AMSL
        self.home_set = self.warm
        self._last_sp_time = -math.inf
        self._offboard_sp: Setpoint | None = None
        self._reported_at = math.nan
        self._reported = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._push_estimate()
        self._init_modes()

    def _init_modes(self) -> None:
        """Flavour: the boot mode and its state."""
        raise NotImplementedError

    # -------------------------------------------------------------- helpers
    @property
    def time(self) -> float:
        return self.vehicle.t

    @property
    def mode_name(self) -> str:
        """The current mode's name as this autopilot calls it."""
        mode = getattr(self, "mode", None)
        return self.mode_names.get(int(mode), str(mode)) if mode is not None else "?"

    def say(self, severity: Severity, text: str) -> None:
        """Queue a STATUSTEXT."""
        self.events.append(Event(self.time, severity, text))

    def pop_events(self) -> list[Event]:
        """Events since the last call (the shell sends them)."""
        out, self.events = self.events, []
        return out

    @property
    def in_air(self) -> bool:
        return not self.vehicle.on_ground

    def _param_changed(self, name: str, value: float) -> None:
        m = self.vehicle_mapping.get(name)
        if m is not None:
            self.vehicle.params = replace(self.vehicle.params, **{m.field: m.to_vehicle(value)})

    def _crashed(self, crash: CrashReport) -> None:
        n, e = self.frame.to_local(*crash.position)
        self.say(
            Severity.EMERGENCY,
            f"Crash detected: {crash.impact_speed:.2f} m/s into {crash.obstacle} at N {n:.2f} E {e:.2f}, motors off",
        )

    # ---------------------------------------------------------- estimate
    def _push_estimate(self) -> None:
        """Hand the estimator's (local) error to the vehicle's loops (map frame)."""
        est = self.estimator
        if not est.active:
            return
        pe, ve = est.pos_error, est.vel_error
        fr = self.frame
        pn, pe_ = fr.vector_to_map(pe[0], pe[1])
        vn, ve_ = fr.vector_to_map(ve[0], ve[1])
        self.vehicle.set_estimate_error((pn, pe_, pe[2]), (vn, ve_, ve[2]))

    def truth_local(self) -> tuple[float, float, float, float, float, float]:
        """True (north, east, down) m and velocity m/s in the local frame."""
        n, e, d, vn, ve, vd = self.vehicle.kinematics()
        fr = self.frame
        ln, le = fr.to_local(n, e)
        lvn, lve = fr.vector_to_local(vn, ve)
        return ln, le, d, lvn, lve, vd

    def _truth_velocity_local(self) -> tuple[float, float, float]:
        """True velocity (north, east, down) m/s in the local frame (the estimator's motion part)."""
        _, _, _, vn, ve, vd = self.truth_local()
        return vn, ve, vd

    def estimate_local(self) -> tuple[float, float, float, float, float, float]:
        """The autopilot's estimate: (north, east, down) m and velocity m/s, local frame."""
        n, e, d, vn, ve, vd = self.truth_local()
        est = self.estimator
        if not est.active:
            return n, e, d, vn, ve, vd
        p, v = est.pos_error, est.vel_error
        return n + p[0], e + p[1], d + p[2], vn + v[0], ve + v[1], vd + v[2]

    def reported_kinematics(self) -> tuple[float, float, float, float, float, float]:
        """What telemetry reports: the estimate plus the estimator's white noise (one
        sample per instant: messages sent in the same tick carry the same estimate)."""
        t = self.vehicle.t
        if t == self._reported_at:
            return self._reported
        n, e, d, vn, ve, vd = self.estimate_local()
        w = self.estimator.sample_noise()
        self._reported_at = t
        self._reported = (n + w[0], e + w[1], d + w[2], vn + w[3], ve + w[4], vd + w[5])
        return self._reported

    @property
    def yaw(self) -> float:
        """Heading (rad from true north)."""
        return self.frame.yaw_to_local(self.vehicle.yaw)

    # ----------------------------------------------------------- flying
    def _fly(self, sp: Setpoint) -> None:
        """Fly a local-frame setpoint (the autopilot's own; not counted as received)."""
        self.vehicle.setpoint = self.frame.setpoint_to_map(sp)

    def _fly_offboard(self, sp: Setpoint) -> None:
        """Fly a received local-frame setpoint (counted for the ground truth)."""
        self.vehicle.set_setpoint(self.frame.setpoint_to_map(sp))

    def _hold_here(self) -> Setpoint:
        """A position hold at the estimated position and heading."""
        n, e, d, *_ = self.estimate_local()
        return Setpoint.hold(n, e, d, self.yaw)

    def horizontal_distance_home(self) -> float:
        """Estimated horizontal distance to home (m)."""
        n, e, *_ = self.estimate_local()
        return math.hypot(n - self.home[0], e - self.home[1])

    # -------------------------------------------------------- flavour interface
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 on ground, 2 in air, 3 taking off, 4 landing."""
        raise NotImplementedError

    def heartbeat(self) -> tuple[int, int, int, int, int]:
        """HEARTBEAT (type, autopilot, base_mode, custom_mode, system_status)."""
        raise NotImplementedError

    def sys_status_sensors(self) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, health) bit sets."""
        raise NotImplementedError

    def set_mode_command(
        self, base_mode: float, custom_mode: float, custom_sub_mode: float
    ) -> list[tuple[float, Outcome]]:
        """MAV_CMD_DO_SET_MODE: the COMMAND_ACKs to send, as (delay s, outcome)."""
        raise NotImplementedError

    def set_mode_message(self, base_mode: int, custom_mode: int) -> Outcome:
        """The SET_MODE message (one ACK)."""
        raise NotImplementedError

    def arm(self, force: bool = False) -> Outcome:
        raise NotImplementedError

    def disarm(self, force: bool = False) -> Outcome:
        raise NotImplementedError

    def takeoff(self, altitude: float | None = None) -> Outcome:
        raise NotImplementedError

    def land(self) -> Outcome:
        raise NotImplementedError

    def return_to_launch(self) -> Outcome:
        raise NotImplementedError

    def offboard_setpoint(self, setpoint: Setpoint) -> None:
        """A setpoint arrived (local frame)."""
        raise NotImplementedError

    def unusable_setpoint(self) -> None:
        """A setpoint arrived that this autopilot answers by stopping (ArduPilot)."""
        self._last_sp_time = self.time
        self.vehicle.setpoint_count += 1

    def setpoint_from_local_ned(
        self, frame: int, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float],
        acc: tuple[float, float, float], yaw: float, yaw_rate: float,
    ) -> Setpoint | str | None:  # fmt: skip
        """Decode SET_POSITION_TARGET_LOCAL_NED as this autopilot does: a local-frame
        Setpoint, a rejection (str: STATUSTEXT, not counted as signal) or None (a target
        this autopilot answers by stopping, see :meth:`unusable_setpoint`)."""
        raise NotImplementedError

    def gcs_heartbeat(self, sysid: int) -> None:
        """A HEARTBEAT from another system arrived (for GCS-loss failsafes)."""

    def message_interval_result(self, msg_id: int) -> CommandResult | None:
        """A flavour's special answer to SET_MESSAGE_INTERVAL for ``msg_id`` (None: none)."""
        return None

    def position_valid(self) -> bool:
        """Whether the estimate is valid (LOCAL_POSITION_NED is sent)."""
        return self.warm

    def global_position(self) -> tuple[float, float, float] | None:
        """(lat, lon, alt) of the estimate for GLOBAL_POSITION_INT, or None while the
        flavour sends no global position (the shell then sends nothing or zeros)."""
        return None

    def relative_alt(self, down: float) -> float:
        """GLOBAL_POSITION_INT.relative_alt (m) for an estimated local ``down``."""
        return (self.origin_alt - down) - self.home_alt

    # ---------------------------------------------------------------- step
    def step(self, dt: float) -> None:
        """Run the estimator and the mode logic, then one physics step of ``dt`` s."""
        v = self.vehicle
        if not self.warm and v.t - self.boot_time >= self.warmup_s:
            self.warm = True
            self._became_warm()
        est = self.estimator
        if est.active and est.step(dt, self._truth_velocity_local if est.moves else None):
            self._push_estimate()
        self._step_modes(dt)
        was_on_ground = v.on_ground
        v.step(dt)
        self._after_physics(was_on_ground)

    def _became_warm(self) -> None:
        """Flavour hook: the estimate has just become valid."""
        self.home_set = True

    def _step_modes(self, dt: float) -> None:
        raise NotImplementedError

    def _after_physics(self, was_on_ground: bool) -> None:
        raise NotImplementedError

    def reboot(self) -> None:
        """Reset the vehicle to its boot pose (the only way out of a crash)."""
        self.vehicle.reset()
        self.events.clear()
        self._init_state()


def _names() -> dict[int, str]:
    from sim import ardupilot, px4

    names = {int(k): v for k, v in ardupilot.MODE_NAMES.items()}
    names.update({int(k): v for k, v in px4.MODE_NAMES.items()})
    return names


# Older imports: sim.autopilot.Autopilot / Mode / MODE_NAMES / params_from_vehicle (PX4's).
from sim.px4 import Mode, PX4Autopilot  # noqa: E402

Autopilot = PX4Autopilot

if TYPE_CHECKING:
    #: Mode names of both flavours (PX4 custom modes are >= 65536, ArduCopter's < 256).
    MODE_NAMES: dict[int, str]


def __getattr__(name: str) -> Any:
    """``MODE_NAMES`` is built on first use (the flavour modules import this one)."""
    if name == "MODE_NAMES":
        names = _names()
        globals()["MODE_NAMES"] = names
        return names
    raise AttributeError(f"module 'sim.autopilot' has no attribute {name!r}")


def params_from_vehicle(vp: VehicleParams) -> dict[str, float]:
    """PX4 parameter values that reproduce ``vp``."""
    return PX4Autopilot.params_from_vehicle(vp)
