"""PX4-like commander and navigator on top of :class:`sim.vehicle.Vehicle` (pure: no I/O).

Everything here runs on the vehicle's simulated clock (``vehicle.t``), so the same rules
hold in lockstep and in real time. The MAVLink shell (:mod:`sim.emulator`) turns messages
into calls of :class:`Autopilot` and drains :attr:`Autopilot.events` into STATUSTEXT.

Modes follow PX4's ``custom_mode = main << 16 | sub << 24`` encoding. Without RC, only
modes that need no manual control are available: Hold (AUTO.LOITER), Takeoff, Land,
Return (AUTO.RTL) and Offboard; Position/Altitude/Manual/Stabilized/Acro and Mission are
refused with PX4's "Switching to <mode> is currently not available".

Offboard, as PX4 v1.17:

* the offboard signal is *present* while setpoints stream faster than 2 Hz: the last two
  arrived less than 0.5 s apart and the last is younger than ``min(0.5 s, COM_OF_LOSS_T)``;
  switching into Offboard (or arming in it) without it is TEMPORARILY_REJECTED with
  "Switching to Offboard is currently not available";
* in Offboard, no setpoint for longer than ``COM_OF_LOSS_T`` (default 1.0 s) gives
  "Failsafe activated" and the ``COM_OBL_RC_ACT`` action (3 Return, 4 Land, 5 Hold;
  default Hold for indoor maps; PX4 itself, without RC, ends up in Return).

Return is indoor-flavoured: straight back to home at the current height (no climb to
``RTL_RETURN_ALT``), then land.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import IntEnum

from sim.errors import EmulatorConfigError
from sim.vehicle import CrashReport, Setpoint, Vehicle, VehicleParams

__all__ = [
    "MODE_NAMES",
    "Autopilot",
    "CommandResult",
    "Event",
    "Mode",
    "Outcome",
    "ParamSpec",
    "Params",
    "Severity",
    "params_from_vehicle",
]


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


class Mode(IntEnum):
    """PX4 flight modes as their custom_mode value (main << 16 | sub << 24)."""

    MANUAL = 1 << 16
    ALTCTL = 2 << 16
    POSCTL = 3 << 16
    AUTO_READY = 4 << 16 | 1 << 24
    AUTO_TAKEOFF = 4 << 16 | 2 << 24
    AUTO_LOITER = 4 << 16 | 3 << 24
    AUTO_MISSION = 4 << 16 | 4 << 24
    AUTO_RTL = 4 << 16 | 5 << 24
    AUTO_LAND = 4 << 16 | 6 << 24
    ACRO = 5 << 16
    OFFBOARD = 6 << 16
    STABILIZED = 7 << 16

    @property
    def main(self) -> int:
        return (self.value >> 16) & 0xFF

    @property
    def sub(self) -> int:
        return (self.value >> 24) & 0xFF

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Mode | None:
        """The mode for PX4 main/sub mode numbers (AUTO without sub mode means Hold)."""
        if main == 4 and sub == 0:
            sub = 3
        if main != 4:
            sub = 0
        try:
            return cls((main & 0xFF) << 16 | (sub & 0xFF) << 24)
        except ValueError:
            return None


#: Names PX4 uses in its messages.
MODE_NAMES = {
    Mode.MANUAL: "Manual", Mode.ALTCTL: "Altitude", Mode.POSCTL: "Position", Mode.AUTO_READY: "Ready",
    Mode.AUTO_TAKEOFF: "Takeoff", Mode.AUTO_LOITER: "Hold", Mode.AUTO_MISSION: "Mission",
    Mode.AUTO_RTL: "Return", Mode.AUTO_LAND: "Land", Mode.ACRO: "Acro", Mode.OFFBOARD: "Offboard",
    Mode.STABILIZED: "Stabilized",
}  # fmt: skip

_NO_RC_MODES = {Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.ACRO, Mode.STABILIZED, Mode.AUTO_MISSION, Mode.AUTO_READY}
_FAILSAFE_ACTIONS = {3: Mode.AUTO_RTL, 4: Mode.AUTO_LAND, 5: Mode.AUTO_LOITER}
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that skips checks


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
    """One parameter: PX4 name, MAVLink type (int or float), default, inclusive range,
    allowed values (ints, optional), unit and description."""

    name: str
    is_int: bool
    default: float
    minimum: float
    maximum: float
    unit: str
    description: str
    choices: tuple[int, ...] = ()


PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_OF_LOSS_T", False, 1.0, 0.0, 60.0, "s", "Offboard loss timeout"),
    ParamSpec("COM_OBL_RC_ACT", True, 5, 3, 5, "", "Offboard loss failsafe: 3 Return, 4 Land, 5 Hold", (3, 4, 5)),
    ParamSpec("COM_DISARM_LAND", False, 2.0, -1.0, 20.0, "s", "Auto-disarm after landing (<0 off)"),
    ParamSpec("COM_DISARM_PRFLT", False, 10.0, -1.0, 20.0, "s", "Auto-disarm if no takeoff (<0 off)"),
    ParamSpec("MIS_TAKEOFF_ALT", False, 2.5, 0.1, 100.0, "m", "Default takeoff altitude above home"),
    ParamSpec("MPC_TKO_SPEED", False, 1.5, 0.1, 5.0, "m/s", "Takeoff climb rate"),
    ParamSpec("MPC_LAND_SPEED", False, 0.7, 0.1, 3.0, "m/s", "Landing descent rate"),
    ParamSpec("MPC_XY_CRUISE", False, 5.0, 0.1, 20.0, "m/s", "Horizontal speed in Return"),
    ParamSpec("MPC_XY_VEL_MAX", False, 12.0, 0.1, 20.0, "m/s", "Horizontal velocity limit"),
    ParamSpec("MPC_Z_VEL_MAX_UP", False, 3.0, 0.1, 8.0, "m/s", "Climb rate limit"),
    ParamSpec("MPC_Z_VEL_MAX_DN", False, 1.5, 0.1, 4.0, "m/s", "Descent rate limit"),
    ParamSpec("MPC_ACC_HOR_MAX", False, 5.0, 0.1, 15.0, "m/s^2", "Horizontal acceleration limit"),
    ParamSpec("MPC_ACC_UP_MAX", False, 4.0, 0.1, 15.0, "m/s^2", "Upward acceleration limit"),
    ParamSpec("MPC_ACC_DOWN_MAX", False, 3.0, 0.1, 15.0, "m/s^2", "Downward acceleration limit"),
    ParamSpec("MPC_XY_P", False, 0.95, 0.01, 5.0, "1/s", "Horizontal position gain"),
    ParamSpec("MPC_Z_P", False, 1.0, 0.01, 5.0, "1/s", "Vertical position gain"),
    ParamSpec("MPC_XY_VEL_P_ACC", False, 1.8, 0.1, 20.0, "1/s", "Horizontal velocity gain (1 / time constant)"),
    ParamSpec("MPC_Z_VEL_P_ACC", False, 4.0, 0.1, 20.0, "1/s", "Vertical velocity gain (1 / time constant)"),
    ParamSpec("MC_YAW_P", False, 2.8, 0.1, 10.0, "1/s", "Yaw gain"),
    ParamSpec("MC_YAWRATE_MAX", False, 200.0, 1.0, 1800.0, "deg/s", "Yaw rate limit"),
    ParamSpec("SIM_CRASH_SPD", False, 1.0, 0.01, 50.0, "m/s", "Normal impact speed that is a crash"),
)

_VEHICLE_FIELDS: dict[str, Callable[[float], tuple[str, float]]] = {
    "MPC_XY_VEL_MAX": lambda v: ("max_vel_xy", v),
    "MPC_Z_VEL_MAX_UP": lambda v: ("max_vel_up", v),
    "MPC_Z_VEL_MAX_DN": lambda v: ("max_vel_down", v),
    "MPC_ACC_HOR_MAX": lambda v: ("max_acc_xy", v),
    "MPC_ACC_UP_MAX": lambda v: ("max_acc_up", v),
    "MPC_ACC_DOWN_MAX": lambda v: ("max_acc_down", v),
    "MPC_XY_P": lambda v: ("pos_gain_xy", v),
    "MPC_Z_P": lambda v: ("pos_gain_z", v),
    "MPC_XY_VEL_P_ACC": lambda v: ("vel_tau_xy", 1.0 / v),
    "MPC_Z_VEL_P_ACC": lambda v: ("vel_tau_z", 1.0 / v),
    "MC_YAW_P": lambda v: ("yaw_gain", v),
    "MC_YAWRATE_MAX": lambda v: ("max_yaw_rate", math.radians(v)),
    "SIM_CRASH_SPD": lambda v: ("crash_speed", v),
}


def params_from_vehicle(vp: VehicleParams) -> dict[str, float]:
    """The PX4 parameter values that reproduce ``vp`` (inverse of the vehicle mapping)."""
    return {
        "MPC_XY_VEL_MAX": vp.max_vel_xy,
        "MPC_Z_VEL_MAX_UP": vp.max_vel_up,
        "MPC_Z_VEL_MAX_DN": vp.max_vel_down,
        "MPC_ACC_HOR_MAX": vp.max_acc_xy,
        "MPC_ACC_UP_MAX": vp.max_acc_up,
        "MPC_ACC_DOWN_MAX": vp.max_acc_down,
        "MPC_XY_P": vp.pos_gain_xy,
        "MPC_Z_P": vp.pos_gain_z,
        "MPC_XY_VEL_P_ACC": 1.0 / vp.vel_tau_xy,
        "MPC_Z_VEL_P_ACC": 1.0 / vp.vel_tau_z,
        "MC_YAW_P": vp.yaw_gain,
        "MC_YAWRATE_MAX": math.degrees(vp.max_yaw_rate),
        "SIM_CRASH_SPD": vp.crash_speed,
    }


class Params:
    """The parameter table (PX4 names, the ones the emulator really uses), in a fixed order."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self.specs = {s.name: s for s in PARAM_SPECS}
        self.names = [s.name for s in PARAM_SPECS]
        self.values: dict[str, float] = {s.name: float(s.default) for s in PARAM_SPECS}
        self.listeners: list[Callable[[str, float], None]] = []
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __contains__(self, name: str) -> bool:
        return name in self.values

    def __len__(self) -> int:
        return len(self.names)

    def set(self, name: str, value: float) -> float:
        """Validate and store; returns the stored value. Raises EmulatorConfigError."""
        spec = self.specs.get(name)
        if spec is None:
            raise EmulatorConfigError(f"unknown parameter {name!r}")
        value = float(value)
        if not math.isfinite(value) or not (spec.minimum <= value <= spec.maximum):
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

    @staticmethod
    def decode_wire(spec: ParamSpec, wire: float) -> float:
        """Value of a PARAM_SET float for ``spec``: int params use PX4's bytewise encoding
        (int32 bits in the float), falling back to a plain cast for integral floats."""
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


# ------------------------------------------------------------------------ autopilot
class Autopilot:
    """Commander + navigator. Call :meth:`step` instead of ``vehicle.step``."""

    def __init__(self, vehicle: Vehicle, params: Params | None = None) -> None:
        """``params``: the PX4 parameters (they set the vehicle's inner-loop parameters);
        None: PX4 defaults, with the inner-loop ones taken from ``vehicle.params``."""
        self.vehicle = vehicle
        self.params = params if params is not None else Params(params_from_vehicle(vehicle.params))
        self.params.listeners.append(self._param_changed)
        for name in _VEHICLE_FIELDS:
            self._param_changed(name, self.params[name])
        self.events: list[Event] = []
        self.vehicle.on_crash = self._crashed
        self._init_state()

    def _init_state(self) -> None:
        v = self.vehicle
        self.mode = Mode.AUTO_LOITER
        self.home = (v.n, v.e, 0.0)
        self.home_yaw = v.yaw
        self.armed_at = 0.0 if v.armed else math.nan
        self.landed_at = math.nan
        self.took_off = not v.on_ground
        self.failsafe = False
        self._sp_times: list[float] = []  # last two setpoint arrival times (s)
        self._offboard_sp: Setpoint | None = None
        self._takeoff_target = 0.0
        self._hold = Setpoint.hold(v.n, v.e, v.d, v.yaw)
        self._landing = False
        if v.armed and not v.on_ground:
            self._enter_hold()

    # -------------------------------------------------------------------- helpers
    @property
    def time(self) -> float:
        return self.vehicle.t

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

    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 on ground, 2 in air, 3 taking off, 4 landing."""
        if self.vehicle.on_ground:
            return 1
        if self.mode == Mode.AUTO_TAKEOFF:
            return 3
        if self.mode == Mode.AUTO_LAND or (self.mode == Mode.AUTO_RTL and self._landing):
            return 4
        return 2

    def _param_changed(self, name: str, value: float) -> None:
        mapper = _VEHICLE_FIELDS.get(name)
        if mapper is not None:
            field_name, field_value = mapper(value)
            self.vehicle.params = replace(self.vehicle.params, **{field_name: field_value})

    def _crashed(self, crash: CrashReport) -> None:
        self.say(
            Severity.EMERGENCY,
            f"Crash detected: {crash.impact_speed:.2f} m/s into {crash.obstacle} "
            f"at N {crash.position[0]:.2f} E {crash.position[1]:.2f}, motors off",
        )

    def _enter_hold(self) -> None:
        v = self.vehicle
        self._hold = Setpoint.hold(v.n, v.e, v.d, v.yaw)
        self.mode = Mode.AUTO_LOITER
        v.setpoint = self._hold

    def offboard_signal(self) -> bool:
        """True while setpoints stream at > 2 Hz (see module docstring)."""
        if len(self._sp_times) < 2:
            return False
        last, prev = self._sp_times[-1], self._sp_times[-2]
        limit = min(0.5, self.params["COM_OF_LOSS_T"]) if self.params["COM_OF_LOSS_T"] > 0 else 0.5
        return (self.time - last) <= limit and (last - prev) < 0.5

    # ------------------------------------------------------------------- commands
    def arm(self, force: bool = False) -> Outcome:
        """MAV_CMD_COMPONENT_ARM_DISARM(1)."""
        v = self.vehicle
        if v.armed:
            return Outcome(CommandResult.ACCEPTED)
        if v.crashed:
            return self._deny_arm("vehicle crashed, reboot to reset")
        if not force:
            if v.clearance < 0.0:
                return self._deny_arm("vehicle overlaps an obstacle")
            if self.mode == Mode.OFFBOARD and not self.offboard_signal():
                return self._deny_arm("no offboard signal")
            if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL):
                return self._deny_arm(f"{MODE_NAMES[self.mode]} mode not armable")
            if not v.on_ground:
                return self._deny_arm("not landed")
        v.arm()
        self.armed_at = self.time
        self.landed_at = math.nan
        self.took_off = False
        self.failsafe = False
        if self.mode == Mode.AUTO_LOITER:
            self._enter_hold()
        self.say(Severity.INFO, "Armed by external command")
        return Outcome(CommandResult.ACCEPTED)

    def _deny_arm(self, reason: str) -> Outcome:
        text = f"Arming denied: {reason}"
        self.say(Severity.CRITICAL, text)
        return Outcome(CommandResult.TEMPORARILY_REJECTED, text)  # PX4's verdict for a denied transition

    def disarm(self, force: bool = False) -> Outcome:
        """MAV_CMD_COMPONENT_ARM_DISARM(0); refused in the air unless forced."""
        v = self.vehicle
        if not v.armed:
            return Outcome(CommandResult.ACCEPTED)
        if self.in_air and not force:
            text = "Disarming denied: not landed"
            self.say(Severity.CRITICAL, text)
            return Outcome(CommandResult.TEMPORARILY_REJECTED, text)
        self._disarm("Disarmed by external command")
        return Outcome(CommandResult.ACCEPTED)

    def _disarm(self, text: str) -> None:
        self.vehicle.disarm()
        self.armed_at = math.nan
        self.say(Severity.INFO, text)
        if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.AUTO_TAKEOFF):
            self.mode = Mode.AUTO_LOITER

    def takeoff(self, altitude: float | None = None) -> Outcome:
        """MAV_CMD_NAV_TAKEOFF to ``altitude`` m above home (None: MIS_TAKEOFF_ALT)."""
        v = self.vehicle
        if v.crashed:
            return self._deny("Takeoff denied: vehicle crashed", CommandResult.TEMPORARILY_REJECTED)
        if not v.armed:
            return self._deny("Takeoff denied: disarmed, arm first", CommandResult.TEMPORARILY_REJECTED)
        alt = self.params["MIS_TAKEOFF_ALT"] if altitude is None or not math.isfinite(altitude) else altitude
        if v.params.fixed_altitude is not None:
            alt = v.params.fixed_altitude
        if alt <= 0.0:
            return self._deny("Takeoff denied: altitude must be above home")
        self._takeoff_target = -alt
        self.mode = Mode.AUTO_TAKEOFF
        self._hold = Setpoint.hold(v.n, v.e, -alt, v.yaw)
        return Outcome(CommandResult.ACCEPTED)

    def _deny(self, text: str, result: CommandResult = CommandResult.DENIED) -> Outcome:
        self.say(Severity.CRITICAL, text)
        return Outcome(result, text)

    def land(self) -> Outcome:
        """MAV_CMD_NAV_LAND at the current position."""
        return self.set_mode(Mode.AUTO_LAND)

    def return_to_launch(self) -> Outcome:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return self.set_mode(Mode.AUTO_RTL)

    def set_mode(self, mode: Mode) -> Outcome:
        """A mode change (DO_SET_MODE's verdict)."""
        v = self.vehicle
        if mode in _NO_RC_MODES:
            return self._deny(
                f"Switching to {MODE_NAMES[mode]} is currently not available", CommandResult.TEMPORARILY_REJECTED
            )
        if mode == self.mode:
            return Outcome(CommandResult.ACCEPTED)
        if mode == Mode.OFFBOARD:
            if not self.offboard_signal():
                return self._deny(
                    "Switching to Offboard is currently not available", CommandResult.TEMPORARILY_REJECTED
                )
            self.mode = Mode.OFFBOARD
            self.failsafe = False
            if self._offboard_sp is not None:
                v.setpoint = self._offboard_sp
            return Outcome(CommandResult.ACCEPTED)
        if mode == Mode.AUTO_TAKEOFF:
            return self.takeoff(None)
        if mode == Mode.AUTO_LOITER:
            self._enter_hold()
            return Outcome(CommandResult.ACCEPTED)
        if mode in (Mode.AUTO_LAND, Mode.AUTO_RTL):
            if v.crashed:
                return self._deny(f"Switching to {MODE_NAMES[mode]} is currently not available")
            self.mode = mode
            self._landing = mode == Mode.AUTO_LAND
            self._hold = Setpoint.hold(v.n, v.e, v.d, v.yaw)
            return Outcome(CommandResult.ACCEPTED)
        return self._deny(f"Switching to {MODE_NAMES[mode]} is currently not available", CommandResult.UNSUPPORTED)

    def offboard_setpoint(self, setpoint: Setpoint) -> None:
        """A setpoint arrived (SET_POSITION_TARGET_*): feeds the signal; flown in Offboard."""
        self._sp_times.append(self.time)
        if len(self._sp_times) > 2:
            del self._sp_times[0]
        self._offboard_sp = setpoint
        if self.mode == Mode.OFFBOARD:
            self.vehicle.set_setpoint(setpoint)
        else:
            self.vehicle.setpoint_count += 1  # received (ground truth), not flown

    def reboot(self) -> None:
        """Reset the vehicle to its start (the only way out of a crash)."""
        self.vehicle.reset()
        self.events.clear()
        self._init_state()

    # ----------------------------------------------------------------------- step
    def step(self, dt: float) -> None:
        """Run the mode logic, then one physics step of ``dt`` s."""
        v = self.vehicle
        t = self.time
        p = self.params
        if v.armed:
            if self.mode == Mode.OFFBOARD:
                last = self._sp_times[-1] if self._sp_times else -math.inf
                if t - last > p["COM_OF_LOSS_T"]:
                    self.failsafe = True
                    self.say(Severity.CRITICAL, "Failsafe activated")
                    action = _FAILSAFE_ACTIONS.get(int(p["COM_OBL_RC_ACT"]), Mode.AUTO_LOITER)
                    self.say(Severity.WARNING, f"Offboard signal lost: switching to {MODE_NAMES[action]}")
                    if action == Mode.AUTO_LOITER:
                        self._enter_hold()
                    else:
                        self.set_mode(action)
            elif self.mode == Mode.AUTO_TAKEOFF:
                self._fly_takeoff()
            elif self.mode == Mode.AUTO_LAND:
                self._fly_land()
            elif self.mode == Mode.AUTO_RTL:
                self._fly_return()
        elif self.mode == Mode.OFFBOARD and not self.offboard_signal():
            self.mode = Mode.AUTO_LOITER
        was_on_ground = v.on_ground
        v.step(dt)
        if v.armed:
            if was_on_ground and not v.on_ground and not self.took_off:
                self.took_off = True
                self.say(Severity.INFO, "Takeoff detected")
            if not was_on_ground and v.on_ground:
                self.landed_at = v.t
                self.say(Severity.INFO, "Landing detected")
            if v.on_ground:
                self._auto_disarm()
            else:
                self.landed_at = math.nan

    def _auto_disarm(self) -> None:
        v, p = self.vehicle, self.params
        if self.took_off or self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL):
            if math.isnan(self.landed_at):
                self.landed_at = v.t
            if p["COM_DISARM_LAND"] >= 0 and v.t - self.landed_at >= p["COM_DISARM_LAND"]:
                self._disarm("Disarmed by landing")
        elif (
            self.mode != Mode.AUTO_TAKEOFF
            and p["COM_DISARM_PRFLT"] >= 0
            and v.t - self.armed_at >= p["COM_DISARM_PRFLT"]
        ):
            self._disarm("Disarmed by auto preflight disarming")

    def _fly_takeoff(self) -> None:
        v, p = self.vehicle, self.params
        hold = self._hold
        remaining = self._takeoff_target - v.d  # < 0: still below the target
        if abs(remaining) < 0.05:
            self.mode = Mode.AUTO_LOITER
            self._hold = Setpoint.hold(hold.position[0], hold.position[1], self._takeoff_target, hold.yaw)
            v.setpoint = self._hold
            return
        speed = min(p["MPC_TKO_SPEED"], v.params.pos_gain_z * abs(remaining) + 0.1)
        v.setpoint = Setpoint(
            position=(hold.position[0], hold.position[1], math.nan),
            velocity=(0.0, 0.0, -speed if remaining < 0 else speed),
            yaw=hold.yaw,
        )

    def _fly_land(self) -> None:
        v, p = self.vehicle, self.params
        hold = self._hold
        v.setpoint = Setpoint(
            position=(hold.position[0], hold.position[1], math.nan),
            velocity=(0.0, 0.0, p["MPC_LAND_SPEED"]),
            yaw=hold.yaw,
        )

    def _fly_return(self) -> None:
        v, p = self.vehicle, self.params
        if self._landing:
            self._fly_land()
            return
        dn, de = self.home[0] - v.n, self.home[1] - v.e
        dist = math.hypot(dn, de)
        if dist < 0.3:
            self._landing = True
            self._hold = Setpoint.hold(self.home[0], self.home[1], v.d, v.yaw)
            return
        speed = min(p["MPC_XY_CRUISE"], v.params.max_vel_xy, v.params.pos_gain_xy * dist)
        v.setpoint = Setpoint(
            position=(math.nan, math.nan, self._hold.position[2]),
            velocity=(speed * dn / dist, speed * de / dist, math.nan),
            yaw=self._hold.yaw,
        )
