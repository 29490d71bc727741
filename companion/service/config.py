"""The service's one TOML config, typed and validated.

Precedence (highest first): ``--config FILE`` on the command line, the
``HAPTIC_CBF_CONFIG`` environment variable, ``/etc/haptic-cbf/config.toml``; a missing
default file means built-in defaults. Every table and key is checked; unknown keys are
errors naming the key (``service.config: control.rate: unknown key``).

Tables::

    map = "paper_hallway"            # shipped name or path

    [control]
    condition = "CBF"                # N | PRF | CBF (the paper's conditions)
    mode = "feedback"                # feedback | filter | both
    servo_rate_hz = 1000.0           # haptic loop (>= 100)
    setpoint_rate_hz = 50.0          # velocity setpoints to the autopilot (>= 20)
    auto_engage = false              # take off and start offboard without the button gesture
    render_springs = false           # add the paper's centring/plane springs in the service
                                     # (true for a real Touch; the sim backend has its own)
    realtime_priority = 50           # SCHED_FIFO for the servo thread where permitted (0: never)
    lock_memory = false              # mlockall the process (true on a companion computer)
    gil_switch_interval_s = 0.0005   # CPython's GIL hand-over interval (0: leave CPython's 5 ms)
    servo_process = true             # run the servo loop in its own process, which opens the
                                     # device (false: a thread; a device handed in uses a thread)
    service_nice = -10               # nice for the service's other threads (event loop, MAVSDK,
                                     # setpoint sending) where permitted (0: leave)
    setpoint_priority = 1            # SCHED_FIFO for the thread that hands setpoints to MAVSDK,
                                     # with the servo in its own process (0: not asked)

    [vehicle]
    url = "udpin://0.0.0.0:14540"    # MAVSDK connection URL (PX4 SITL sends its offboard link here)
    connect_timeout_s = 30.0         # waiting for the autopilot's first heartbeat
    ready_timeout_s = 120.0          # waiting for health, the estimator and every stream
                                     # (ArduCopter needs ~41 s from boot)
    estimator_settle_s = 15.0        # optional: health and accuracy steady this long before arming
                                     # (default per autopilot: PX4 15 s, ArduPilot 2 s)
    command_timeout_s = 5.0          # every command: arm, take-off, modes, parameters
    telemetry_rate_hz = 50.0         # LOCAL_POSITION_NED / ATTITUDE rate asked for (>= 20)
    altitude_hold_gain = 1.0         # 1/s, vertical speed per metre of altitude error
    set_failsafe_params = true       # make the offboard-loss failsafe hold (else refuse if it does not)
    offboard_loss_timeout_s = 0.5    # COM_OF_LOSS_T (PX4) / GUID_TIMEOUT (ArduPilot) set or required
    velocity_tau_s = 0.5             # optional: the identified velocity loop (haptic-cbf identify);
    velocity_delay_s = 0.2           #   default per autopilot (PX4 0.69 / 0.12 s, ArduPilot 0.46 / 0.32 s)

    [placement]                      # where the map lies in the autopilot's local frame
    mode = "start-pose"              # start-pose | local | geodetic
    align_heading = true             # start-pose: turn the map to the vehicle's heading at engagement
    north_m = 0.0                    # local: map origin in the local frame (m)
    east_m = 0.0
    latitude_deg = 47.397742         # geodetic: map origin (deg), placed through the vehicle's home
    longitude_deg = 8.545594
    yaw_deg = 0.0                    # local / geodetic: the map's x axis from north (deg)
    state_file = "/var/lib/haptic-cbf/placement.json"   # start-pose kept for a restart in flight

    [estimator]                      # CBF margin from the estimator's reported accuracy
    k_sigma = 2.0                    # margin = k (sigma_p + 2 sigma_v / p)
    max_margin_m = 0.5               # refuse to engage (and slow down in flight) above this
    position_sigma_m = 0.05          # optional: assumed when the autopilot reports none (ArduPilot)
    velocity_sigma_mps = 0.05
    stale_s = 3.0                    # a report older than this counts as not reported

    [safety]
    device_stale_s = 0.02            # no fresh stylus sample for this long: fault
    state_stale_s = 0.25             # vehicle state older than this: fault
    link_timeout_s = 0.5             # no telemetry for this long: link lost
    stall_s = 0.1                    # servo command older than this: zero-velocity setpoint
    workspace_margin_m = 0.005       # stylus beyond the device workspace by this: fault
    loop_stall_s = 0.3               # event loop stuck this long in flight: a watchdog thread stops
                                     # the setpoint re-send (MAVSDK would re-send the last one)
    hang_exit_s = 5.0                # event loop stuck this long: dump stacks, exit (0: off)
    hold_timeout_s = 2.0             # every way out: the vehicle reports holding within this

    [sensors]                        # barriers from the vehicle's range sensors (companion.scans)
    mode = "map"                     # map | sensors (the map's obstacles are not used) | map+sensors
    stale_s = 0.3                    # no usable scan for this long: fault (sensors modes)
    keep_s = 2.0                     # a return stays a barrier this long after it was last seen
    cell_m = 0.1                     # the memory keeps one return per cell this size
    clear_margin_m = 0.1             # a sector forgets returns nearer than its range by this
    unknown = "blocked"              # blocked | free: bearings nobody measured recently
    unknown_range_m = 1.0            # blocked: a virtual obstacle this far in each such bearing
    unknown_hold_s = 0.5             # a bearing counts as measured this long after its last reading
    radius_m = 4.0                   # returns within this of the vehicle become barriers
    fine_radius_m = 1.0              # beyond this, returns merge into one bounding disc per cell
    coarse_cell_m = 0.5              #   of this size (fewer rows for the filter; only more cautious)
    max_discs = 256                  # at most this many sensor barriers, nearest first
    capacity = 2048                  # returns the memory holds

    [device]                         # passed to drivers.open_device (backend + its options)
    backend = "sim"

    [params]                         # companion.params.CoreParams (cbf, force, teleop tables)

    [telemetry]                      # companion.telemetry.TelemetryConfig
"""

from __future__ import annotations

import enum
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from companion.controller import CommandMode
from companion.errors import ConfigError
from companion.feedback import Condition
from companion.params import CoreParams

__all__ = [
    "DEFAULT_CONFIG_PATH",
    "ENV_VAR",
    "ControlConfig",
    "EstimatorConfig",
    "PlacementConfig",
    "PlacementMode",
    "SafetyConfig",
    "SensorsConfig",
    "ServiceConfig",
    "VehicleConfig",
    "load_config",
]

DEFAULT_CONFIG_PATH = Path("/etc/haptic-cbf/config.toml")
ENV_VAR = "HAPTIC_CBF_CONFIG"


def _number(where: str, value: Any, *, minimum: float | None = None, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}: must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{where}: must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{where}: must be >= {minimum:g}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class ControlConfig:
    """What the servo loop does (see module docstring)."""

    condition: Condition = Condition.CBF
    mode: CommandMode = CommandMode.FEEDBACK
    servo_rate_hz: float = 1000.0
    setpoint_rate_hz: float = 50.0
    auto_engage: bool = False
    render_springs: bool = False
    realtime_priority: int = 50
    lock_memory: bool = False
    gil_switch_interval_s: float = 0.0005
    servo_process: bool = True
    service_nice: int = -10
    setpoint_priority: int = 1

    def __post_init__(self) -> None:
        _number("control.servo_rate_hz", self.servo_rate_hz, minimum=100.0)
        _number("control.setpoint_rate_hz", self.setpoint_rate_hz, minimum=20.0)
        prio = self.realtime_priority
        if isinstance(prio, bool) or not isinstance(prio, int) or not 0 <= prio <= 99:
            raise ConfigError(
                f"control.realtime_priority: must be an integer in [0, 99] (0: SCHED_OTHER), got {prio!r}"
            )
        if not isinstance(self.lock_memory, bool):
            raise ConfigError(f"control.lock_memory: must be true or false, got {self.lock_memory!r}")
        nice = self.service_nice
        if isinstance(nice, bool) or not isinstance(nice, int) or not -20 <= nice <= 19:
            raise ConfigError(f"control.service_nice: must be an integer in [-20, 19], got {nice!r}")
        sp = self.setpoint_priority
        if isinstance(sp, bool) or not isinstance(sp, int) or not 0 <= sp <= 99:
            raise ConfigError(f"control.setpoint_priority: must be an integer in [0, 99] (0: not asked), got {sp!r}")
        if not isinstance(self.servo_process, bool):
            raise ConfigError(f"control.servo_process: must be true or false, got {self.servo_process!r}")
        gil = _number("control.gil_switch_interval_s", self.gil_switch_interval_s, positive=False, minimum=0.0)
        if gil > 0.005:
            raise ConfigError(f"control.gil_switch_interval_s: must be in [0, 0.005] s (0: CPython's), got {gil!r}")


def _optional(where: str, value: Any, **kw: Any) -> float | None:
    return None if value is None else _number(where, value, **kw)


@dataclass(frozen=True)
class VehicleConfig:
    """The link to the flight controller and what the service asks of it."""

    url: str = "udpin://0.0.0.0:14540"
    connect_timeout_s: float = 30.0
    ready_timeout_s: float = 120.0
    estimator_settle_s: float | None = None
    command_timeout_s: float = 5.0
    telemetry_rate_hz: float = 50.0
    altitude_hold_gain: float = 1.0
    set_failsafe_params: bool = True
    offboard_loss_timeout_s: float = 0.5
    velocity_tau_s: float | None = None
    velocity_delay_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.url, str):
            raise ConfigError(f"vehicle.url: must be a string, got {self.url!r}")
        scheme = self.url.split("://", 1)[0] if "://" in self.url else ""
        if scheme not in ("udp", "udpin", "udpout", "tcp", "tcpin", "tcpout", "serial", "serialin"):
            raise ConfigError(f"vehicle.url: unsupported connection URL {self.url!r} (udp/tcp/serial)")
        _number("vehicle.connect_timeout_s", self.connect_timeout_s)
        _number("vehicle.ready_timeout_s", self.ready_timeout_s)
        _optional("vehicle.estimator_settle_s", self.estimator_settle_s, positive=False, minimum=0.0)
        _number("vehicle.command_timeout_s", self.command_timeout_s, minimum=0.5)
        _number("vehicle.telemetry_rate_hz", self.telemetry_rate_hz, minimum=20.0)
        _number("vehicle.altitude_hold_gain", self.altitude_hold_gain)
        if not isinstance(self.set_failsafe_params, bool):
            raise ConfigError(f"vehicle.set_failsafe_params: must be true or false, got {self.set_failsafe_params!r}")
        loss = _number("vehicle.offboard_loss_timeout_s", self.offboard_loss_timeout_s)
        if not 0.1 <= loss <= 1.0:
            raise ConfigError(f"vehicle.offboard_loss_timeout_s: must be in [0.1, 1.0] s, got {loss!r}")
        tau = _optional("vehicle.velocity_tau_s", self.velocity_tau_s)
        if tau is not None and not 0.05 <= tau <= 5.0:
            raise ConfigError(f"vehicle.velocity_tau_s: must be in [0.05, 5] s, got {tau!r}")
        delay = _optional("vehicle.velocity_delay_s", self.velocity_delay_s, positive=False, minimum=0.0)
        if delay is not None and delay > 1.0:
            raise ConfigError(f"vehicle.velocity_delay_s: must be in [0, 1] s, got {delay!r}")


class PlacementMode(enum.Enum):
    """How the map is placed in the autopilot's local frame (see :mod:`companion.placement`)."""

    START_POSE = "start-pose"  #: the map's [start] is where the vehicle is at engagement
    LOCAL = "local"  #: a surveyed origin in the local frame
    GEODETIC = "geodetic"  #: a surveyed origin in latitude / longitude, via the vehicle's home


@dataclass(frozen=True)
class PlacementConfig:
    """Where the map lies in the vehicle's local frame (m, deg)."""

    mode: PlacementMode = PlacementMode.START_POSE
    align_heading: bool = True
    north_m: float = 0.0
    east_m: float = 0.0
    latitude_deg: float | None = None
    longitude_deg: float | None = None
    yaw_deg: float = 0.0
    state_file: str = "/var/lib/haptic-cbf/placement.json"

    def __post_init__(self) -> None:
        if not isinstance(self.mode, PlacementMode):
            try:
                object.__setattr__(self, "mode", PlacementMode(str(self.mode)))
            except ValueError:
                raise ConfigError(f"placement.mode: must be start-pose, local or geodetic, got {self.mode!r}") from None
        if not isinstance(self.align_heading, bool):
            raise ConfigError(f"placement.align_heading: must be true or false, got {self.align_heading!r}")
        for name in ("north_m", "east_m", "yaw_deg"):
            _number(f"placement.{name}", getattr(self, name), positive=False)
        lat = _optional("placement.latitude_deg", self.latitude_deg, positive=False)
        lon = _optional("placement.longitude_deg", self.longitude_deg, positive=False)
        if lat is not None and not -90.0 < lat < 90.0:
            raise ConfigError(f"placement.latitude_deg: must be in (-90, 90), got {lat!r}")
        if lon is not None and not -180.0 <= lon <= 180.0:
            raise ConfigError(f"placement.longitude_deg: must be in [-180, 180], got {lon!r}")
        if self.mode is PlacementMode.GEODETIC and (lat is None or lon is None):
            raise ConfigError("placement: mode geodetic needs latitude_deg and longitude_deg")
        if not isinstance(self.state_file, str) or not self.state_file:
            raise ConfigError(f"placement.state_file: must be a path, got {self.state_file!r}")


@dataclass(frozen=True)
class EstimatorConfig:
    """CBF margin from the estimator's reported accuracy (m, m/s, s)."""

    k_sigma: float = 2.0
    max_margin_m: float = 0.5
    position_sigma_m: float | None = None
    velocity_sigma_mps: float | None = None
    stale_s: float = 3.0

    def __post_init__(self) -> None:
        _number("estimator.k_sigma", self.k_sigma)
        _number("estimator.max_margin_m", self.max_margin_m)
        _optional("estimator.position_sigma_m", self.position_sigma_m, positive=False, minimum=0.0)
        _optional("estimator.velocity_sigma_mps", self.velocity_sigma_mps, positive=False, minimum=0.0)
        _number("estimator.stale_s", self.stale_s)


@dataclass(frozen=True)
class SafetyConfig:
    """Fault thresholds (seconds, metres)."""

    device_stale_s: float = 0.02
    state_stale_s: float = 0.25
    link_timeout_s: float = 0.5
    stall_s: float = 0.1
    workspace_margin_m: float = 0.005
    loop_stall_s: float = 0.3
    hang_exit_s: float = 5.0
    hold_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "hang_exit_s":
                _number("safety.hang_exit_s", self.hang_exit_s, positive=False, minimum=0.0)
            else:
                _number(f"safety.{f.name}", getattr(self, f.name))
        if self.stall_s > 0.25:
            raise ConfigError(
                f"safety.stall_s: must be <= 0.25 s (a stalled loop must stop the vehicle), got {self.stall_s}"
            )
        if self.hang_exit_s and self.hang_exit_s < 1.0:
            raise ConfigError(f"safety.hang_exit_s: must be 0 (off) or >= 1 s, got {self.hang_exit_s}")


SENSOR_MODES = ("map", "sensors", "map+sensors")


@dataclass(frozen=True)
class SensorsConfig:
    """Barriers from range sensors (m, s); see :mod:`companion.scans`."""

    mode: str = "map"
    stale_s: float = 0.3
    keep_s: float = 2.0
    cell_m: float = 0.1
    clear_margin_m: float = 0.1
    unknown: str = "blocked"
    unknown_range_m: float = 1.0
    unknown_hold_s: float = 0.5
    radius_m: float = 4.0
    fine_radius_m: float = 1.0
    coarse_cell_m: float = 0.5
    max_discs: int = 256
    capacity: int = 2048

    def __post_init__(self) -> None:
        if self.mode not in SENSOR_MODES:
            raise ConfigError(f"sensors.mode: must be one of {' | '.join(SENSOR_MODES)}, got {self.mode!r}")
        if self.unknown not in ("blocked", "free"):
            raise ConfigError(f"sensors.unknown: must be blocked | free, got {self.unknown!r}")
        for name in ("stale_s", "keep_s", "cell_m", "unknown_range_m", "radius_m", "fine_radius_m", "coarse_cell_m"):
            _number(f"sensors.{name}", getattr(self, name))
        for name in ("clear_margin_m", "unknown_hold_s"):
            _number(f"sensors.{name}", getattr(self, name), positive=False, minimum=0.0)
        for name in ("max_discs", "capacity"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 100_000:
                raise ConfigError(f"sensors.{name}: must be an integer in 1..100000, got {value!r}")

    @property
    def uses_sensors(self) -> bool:
        """True in the sensors and map+sensors modes."""
        return self.mode != "map"

    @property
    def uses_map(self) -> bool:
        """True in the map and map+sensors modes (the map's obstacles are barriers)."""
        return self.mode != "sensors"


@dataclass(frozen=True)
class ServiceConfig:
    """The whole service configuration; ``source`` says where it came from."""

    map: str = "paper_hallway"
    control: ControlConfig = field(default_factory=ControlConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    device: dict[str, Any] = field(default_factory=lambda: {"backend": "sim"})
    params: CoreParams = field(default_factory=CoreParams)
    telemetry: dict[str, Any] = field(default_factory=dict)
    source: str = "<defaults>"

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str = "<mapping>") -> ServiceConfig:
        """Validate a parsed TOML document; errors name ``source`` and the key."""
        try:
            return cls._from_mapping(data, source)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def _from_mapping(cls, data: Mapping[str, Any], source: str) -> ServiceConfig:
        allowed = {
            "map", "control", "vehicle", "safety", "placement", "estimator", "sensors", "device", "params", "telemetry",
        }  # fmt: skip
        for key in data:
            if key not in allowed:
                raise ConfigError(f"{key}: unknown key (allowed: {', '.join(sorted(allowed))})")
        kwargs: dict[str, Any] = {"source": source}
        if "map" in data:
            if not isinstance(data["map"], str):
                raise ConfigError(f"map: must be a map name or path, got {data['map']!r}")
            kwargs["map"] = data["map"]
        sections: dict[str, type[Any]] = {
            "control": ControlConfig, "vehicle": VehicleConfig, "safety": SafetyConfig,
            "placement": PlacementConfig, "estimator": EstimatorConfig, "sensors": SensorsConfig,
        }  # fmt: skip
        for name, section_cls in sections.items():
            if name not in data:
                continue
            table = data[name]
            if not isinstance(table, Mapping):
                raise ConfigError(f"{name}: must be a table")
            names = {f.name for f in fields(section_cls)}
            values: dict[str, Any] = {}
            for key, value in table.items():
                if key not in names:
                    raise ConfigError(f"{name}.{key}: unknown key (allowed: {', '.join(sorted(names))})")
                values[key] = value
            if name == "control":
                values = _control_values(values)
            kwargs[name] = section_cls(**values)
        if "device" in data:
            device = data["device"]
            if not isinstance(device, Mapping) or not isinstance(device.get("backend"), str):
                raise ConfigError("device: must be a table with backend = 'sim' | 'can' | 'touch' | ...")
            kwargs["device"] = dict(device)
        if "params" in data:
            if not isinstance(data["params"], Mapping):
                raise ConfigError("params: must be a table")
            kwargs["params"] = CoreParams.from_mapping(data["params"], where="params")
        if "telemetry" in data:
            if not isinstance(data["telemetry"], Mapping):
                raise ConfigError("telemetry: must be a table")
            kwargs["telemetry"] = dict(data["telemetry"])
        return cls(**kwargs)


def _control_values(values: dict[str, Any]) -> dict[str, Any]:
    out = dict(values)
    if "condition" in out:
        try:
            out["condition"] = Condition(str(out["condition"]).upper())
        except ValueError:
            raise ConfigError(f"control.condition: must be N, PRF or CBF, got {values['condition']!r}") from None
    if "mode" in out:
        try:
            out["mode"] = CommandMode(str(out["mode"]).lower())
        except ValueError:
            raise ConfigError(f"control.mode: must be feedback, filter or both, got {values['mode']!r}") from None
    for key in ("auto_engage", "render_springs"):
        if key in out and not isinstance(out[key], bool):
            raise ConfigError(f"control.{key}: must be true or false, got {out[key]!r}")
    return out


def load_config(path: str | Path | None = None, *, environ: Mapping[str, str] | None = None) -> ServiceConfig:
    """Load by precedence: ``path``, then $HAPTIC_CBF_CONFIG, then /etc/haptic-cbf/config.toml,
    then defaults. An explicitly named file that does not exist is an error."""
    env = os.environ if environ is None else environ
    explicit = path if path is not None else env.get(ENV_VAR) or None
    if explicit is not None:
        candidate = Path(explicit)
        if not candidate.is_file():
            origin = "--config" if path is not None else f"${ENV_VAR}"
            raise ConfigError(f"{origin}: no such config file: {candidate}")
    elif DEFAULT_CONFIG_PATH.is_file():
        candidate = DEFAULT_CONFIG_PATH
    else:
        return ServiceConfig()
    try:
        data = tomllib.loads(candidate.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{candidate}: not valid TOML: {exc}") from None
    return ServiceConfig.from_mapping(data, source=str(candidate))
