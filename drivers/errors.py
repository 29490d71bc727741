"""Errors of the haptic-device drivers: the ``DeviceError`` subtree of :mod:`companion.errors`.

::

    companion.errors.DeviceError                 the haptic device failed
    ├── DeviceConfigError (also ConfigError)      bad backend name, option or value
    ├── BackendUnavailableError                   an optional dependency or native library is missing
    │                                             (the message names the extra / library to install)
    ├── DeviceStateError                          used before open() or after close()
    ├── UnsafeForceError (also ValueError)        a force command with NaN/inf or the wrong shape
    ├── DeviceTimeoutError (also TimeoutError)    no sample arrived within the read timeout
    ├── DeviceConnectionError                     the link is lost; the base reconnects with backoff
    │   ├── BusOffError                           CAN controller bus-off / error-frame storm
    │   └── NetworkDownError                      ENETDOWN / ENODEV on the CAN interface
    ├── DeviceFaultError                          the device reports a fault; it stays open,
    │   │                                         force is zeroed and ramp-in re-armed
    │   ├── MotorTemperatureError                 motors too warm (HD_WARM_MOTORS, CAN over-temp)
    │   └── ForceLimitError                       device-side force/impulse/velocity limit tripped
    ├── ProtocolError                             a frame failed end-to-end checks (CRC, alive
    │                                             counter, length); counted, never delivered
    └── DeviceApiError                            the vendor API rejected a call (HD_INVALID_*,
                                                  HD_BAD_HANDLE, frame or scheduler errors)

The connection, fault, protocol and API branches carry the backend's error code in ``code``
(an HD API ``HDerror``, an errno; ``None`` when there is none).
"""

from __future__ import annotations

from companion.errors import ConfigError, DeviceError

__all__ = [
    "BackendUnavailableError",
    "BusOffError",
    "DeviceApiError",
    "DeviceConfigError",
    "DeviceConnectionError",
    "DeviceError",
    "DeviceFaultError",
    "DeviceStateError",
    "DeviceTimeoutError",
    "ForceLimitError",
    "MotorTemperatureError",
    "NetworkDownError",
    "ProtocolError",
    "UnsafeForceError",
]


class _CodedDeviceError(DeviceError):
    """A device error that may carry a backend error code (e.g. an HD API ``HDerror``)."""

    def __init__(self, message: str, *, code: int | None = None) -> None:
        super().__init__(message)
        self.code = code


class DeviceConfigError(DeviceError, ConfigError):
    """A backend name, option or value is invalid; the message names the key."""


class BackendUnavailableError(DeviceError):
    """A backend cannot be loaded: an optional dependency or native library is missing.

    ``extra`` names the ``pip install 'haptic-cbf[<extra>]'`` extra when there is one.
    """

    def __init__(self, message: str, *, extra: str | None = None) -> None:
        super().__init__(message)
        self.extra = extra


class DeviceStateError(DeviceError):
    """The device was used in the wrong state (not open, already closed)."""


class UnsafeForceError(DeviceError, ValueError):
    """A force command was rejected (NaN, inf, wrong shape); nothing was written."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """No device sample arrived within the read timeout."""


class DeviceConnectionError(_CodedDeviceError):
    """The link to the device is lost; the base zeroes the force and reconnects with backoff."""


class BusOffError(DeviceConnectionError):
    """The CAN controller went bus-off or an error-frame storm made the bus unusable."""


class NetworkDownError(DeviceConnectionError):
    """The CAN network interface is down or gone (ENETDOWN, ENODEV)."""


class DeviceFaultError(_CodedDeviceError):
    """The device reports a fault; the device stays open, force is zeroed, ramp-in re-armed."""


class MotorTemperatureError(DeviceFaultError):
    """The motors are too warm (HD_WARM_MOTORS or the CAN over-temperature flag)."""


class ForceLimitError(DeviceFaultError):
    """A device-side force, impulse or velocity limit tripped (HD_EXCEEDED_MAX_*)."""


class ProtocolError(_CodedDeviceError):
    """A frame failed its end-to-end checks (CRC, alive counter, length, unknown content)."""


class DeviceApiError(_CodedDeviceError):
    """The vendor API rejected a call (invalid enum/value/handle, frame or scheduler error)."""
