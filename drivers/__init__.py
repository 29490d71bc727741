"""Haptic-device drivers: one abstraction, backends ``sim``, ``can`` and ``touch``.

Device frame (all backends): OpenHaptics' — x right, y up, z towards the operator; metres,
m/s, newtons. Typical use::

    from drivers import open_device
    with open_device({"backend": "sim"}) as dev:
        state = dev.read()                 # DeviceState
        dev.command_force((0.0, 0.0, 0.5)) # N, through the base's safety chain

Backends are imported lazily by name (:mod:`drivers.registry`).
"""

from __future__ import annotations

from drivers.base import (
    Capabilities,
    DeviceState,
    DriverStats,
    ForceSafetyConfig,
    HapticDevice,
    ReconnectPolicy,
    Sample,
    Vec3,
)
from drivers.devicelog import DeviceLog, DeviceLogWriter, read_device_log
from drivers.registry import available_backends, create_device, get_backend, open_device

__all__ = [
    "Capabilities",
    "DeviceLog",
    "DeviceLogWriter",
    "DeviceState",
    "DriverStats",
    "ForceSafetyConfig",
    "HapticDevice",
    "ReconnectPolicy",
    "Sample",
    "Vec3",
    "available_backends",
    "create_device",
    "get_backend",
    "open_device",
    "read_device_log",
]
