"""The ``can`` backend package: protocol (DBC + E2E), host driver and device emulator.

``haptic_joystick.dbc`` (shipped in this package) defines the frames; see
:mod:`drivers.can.protocol`. :class:`~drivers.can.device.CanDevice` is the host driver,
:class:`~drivers.can.emulator.JoystickEmulator` the device-side reference implementation.
"""

from __future__ import annotations

from drivers.can.device import CanDevice
from drivers.can.emulator import POISON_POSITION, JoystickEmulator

__all__ = ["POISON_POSITION", "CanDevice", "JoystickEmulator"]
