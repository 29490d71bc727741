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

    [vehicle]
    url = "udpout://127.0.0.1:14540" # MAVSDK connection URL (udp/tcp/serial)
    connect_timeout_s = 30.0
    telemetry_rate_hz = 100.0        # position/velocity/attitude rate asked for (>= 50)
    altitude_hold_gain = 1.0         # 1/s, vertical speed per metre of altitude error

    [safety]
    device_stale_s = 0.02            # no fresh stylus sample for this long: fault
    state_stale_s = 0.25             # vehicle state older than this: fault
    link_timeout_s = 0.5             # no telemetry for this long: link lost
    stall_s = 0.1                    # servo command older than this: zero-velocity setpoint
    workspace_margin_m = 0.005       # stylus beyond the device workspace by this: fault

    [device]                         # passed to drivers.open_device (backend + its options)
    backend = "sim"

    [params]                         # companion.params.CoreParams (cbf, force, teleop tables)

    [telemetry]                      # companion.telemetry.TelemetryConfig
"""

from __future__ import annotations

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
    "SafetyConfig",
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

    def __post_init__(self) -> None:
        _number("control.servo_rate_hz", self.servo_rate_hz, minimum=100.0)
        _number("control.setpoint_rate_hz", self.setpoint_rate_hz, minimum=20.0)


@dataclass(frozen=True)
class VehicleConfig:
    """The link to the flight controller."""

    url: str = "udpout://127.0.0.1:14540"
    connect_timeout_s: float = 30.0
    telemetry_rate_hz: float = 100.0
    altitude_hold_gain: float = 1.0

    def __post_init__(self) -> None:
        scheme = self.url.split("://", 1)[0] if "://" in self.url else ""
        if scheme not in ("udp", "udpin", "udpout", "tcp", "tcpin", "tcpout", "serial", "serialin"):
            raise ConfigError(f"vehicle.url: unsupported connection URL {self.url!r} (udp/tcp/serial)")
        _number("vehicle.connect_timeout_s", self.connect_timeout_s)
        _number("vehicle.telemetry_rate_hz", self.telemetry_rate_hz, minimum=50.0)
        _number("vehicle.altitude_hold_gain", self.altitude_hold_gain)


@dataclass(frozen=True)
class SafetyConfig:
    """Fault thresholds (seconds, metres)."""

    device_stale_s: float = 0.02
    state_stale_s: float = 0.25
    link_timeout_s: float = 0.5
    stall_s: float = 0.1
    workspace_margin_m: float = 0.005

    def __post_init__(self) -> None:
        for f in fields(self):
            _number(f"safety.{f.name}", getattr(self, f.name))
        if self.stall_s > 0.25:
            raise ConfigError(
                f"safety.stall_s: must be <= 0.25 s (a stalled loop must stop the vehicle), got {self.stall_s}"
            )


@dataclass(frozen=True)
class ServiceConfig:
    """The whole service configuration; ``source`` says where it came from."""

    map: str = "paper_hallway"
    control: ControlConfig = field(default_factory=ControlConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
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
        allowed = {"map", "control", "vehicle", "safety", "device", "params", "telemetry"}
        for key in data:
            if key not in allowed:
                raise ConfigError(f"{key}: unknown key (allowed: {', '.join(sorted(allowed))})")
        kwargs: dict[str, Any] = {"source": source}
        if "map" in data:
            if not isinstance(data["map"], str):
                raise ConfigError(f"map: must be a map name or path, got {data['map']!r}")
            kwargs["map"] = data["map"]
        sections: dict[str, type[Any]] = {"control": ControlConfig, "vehicle": VehicleConfig, "safety": SafetyConfig}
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
            if name == "vehicle" and "url" in values and not isinstance(values["url"], str):
                raise ConfigError(f"vehicle.url: must be a string, got {values['url']!r}")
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
