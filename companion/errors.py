"""The one exception tree of haptic-cbf.

Every error the project raises on purpose derives from :class:`HapticCbfError`::

    HapticCbfError
    ├── ConfigError            a config file, key or value is wrong (names the key)
    │   └── MapError           a map file is malformed (names the file, entry and field)
    ├── DeviceError            the haptic device failed (drivers/ refines this subtree)
    ├── LinkError              the MAVLink / MAVSDK link to the vehicle failed
    │   └── ScanError          a range-sensor message is malformed (names the message and field)
    ├── EngageRefusedError          the service would not take off or enter offboard (the vehicle
    │                          is left on the ground or holding; the message says why)
    └── EmulatorError          the built-in vehicle emulator was misused or misconfigured

The control core never raises into the servo loop: a failed or infeasible QP is a
*result* (``FilterResult.status``), not an exception.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DeviceError",
    "EmulatorError",
    "EngageRefusedError",
    "HapticCbfError",
    "LinkError",
    "MapError",
    "ScanError",
]


class HapticCbfError(Exception):
    """Base class of every error haptic-cbf raises on purpose."""


class ConfigError(HapticCbfError, ValueError):
    """A configuration file, key or value is invalid; the message names the key."""


class MapError(ConfigError):
    """A map file is malformed.

    Attributes name where: ``source`` (file or map name), ``entry`` (e.g. ``rectangles[2]``)
    and ``field`` (e.g. ``size``).
    """

    def __init__(self, source: str, entry: str, field: str, message: str) -> None:
        self.source = source
        self.entry = entry
        self.field = field
        self.detail = message
        where = ".".join(part for part in (entry, field) if part)
        super().__init__(f"{source}: {where}: {message}" if where else f"{source}: {message}")


class DeviceError(HapticCbfError):
    """The haptic device failed; drivers/ defines the concrete subclasses."""


class LinkError(HapticCbfError):
    """The link to the flight controller failed or delivered something unusable."""


class EngageRefusedError(HapticCbfError):
    """The service refused to take off or to hand the vehicle to the operator: the map does
    not fit where the vehicle is, the estimator is too uncertain for the lane, the autopilot
    did not enter offboard, ... The vehicle is left on the ground or holding."""


class EmulatorError(HapticCbfError):
    """The vehicle emulator was misconfigured or misused."""


class ScanError(LinkError, ValueError):
    """A range-sensor message (OBSTACLE_DISTANCE, DISTANCE_SENSOR) is malformed; it is
    counted and reported, never fed to the filter. ``message`` and ``field`` name where."""

    def __init__(self, message: str, field: str, detail: str) -> None:
        self.message = message
        self.field = field
        self.detail = detail
        super().__init__(f"{message}.{field}: {detail}")
