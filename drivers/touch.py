"""The ``touch`` backend: 3D Systems Touch / Phantom through the OpenHaptics HD API (libHD).

libHD is loaded with ctypes from ``library`` (default: ``$HAPTIC_CBF_LIBHD``, then
``ctypes.util.find_library("HD")``, then ``libHD.so``). The driver initialises the device by
name (``device_name``, None = ``HD_DEFAULT_DEVICE``), enables force output and the device's
own max-force clamping and force ramping, reads the nominal max force, continuous force,
usable workspace and update rate from the device, and schedules an asynchronous servo callback
at the scheduler's rate (1 kHz). Each servo tick reads position, velocity and buttons, writes
the newest safe force inside ``hdBeginFrame``/``hdEndFrame``, and zeroes the force by itself
when the service stopped commanding for the watchdog timeout (a device-side watchdog that does
not depend on the service thread). libHD reports mm and mm/s; the driver converts to m and
m/s. The frame is OpenHaptics' own (x right, y up, z towards the operator).

HD error codes map onto the error tree: see :data:`HD_ERRORS`. Motor-temperature derating:
with the hottest motor's normalised temperature ``T`` (``HD_MOTOR_TEMPERATURE``, 0..1), the
force limit falls linearly from the nominal max force at ``derate_start`` to the nominal
continuous force at ``derate_full``, and is 0 N above it (cooling down).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
import time
from typing import Any

from drivers.base import ZERO, Capabilities, HapticDevice, Sample, Vec3
from drivers.errors import (
    BackendUnavailableError,
    DeviceApiError,
    DeviceConfigError,
    DeviceConnectionError,
    DeviceError,
    DeviceFaultError,
    ForceLimitError,
    MotorTemperatureError,
)

__all__ = ["HD_ERRORS", "HDErrorInfo", "TouchDevice", "hd_error"]

# hdDefines.h
HD_SUCCESS = 0x0000
HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_POSITION = 0x2050
HD_CURRENT_VELOCITY = 0x2051
HD_DEVICE_MODEL_TYPE = 0x2501
HD_USABLE_WORKSPACE_DIMENSIONS = 0x2551
HD_UPDATE_RATE = 0x2600
HD_NOMINAL_MAX_FORCE = 0x2603
HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2604
HD_MOTOR_TEMPERATURE = 0x2605
HD_CURRENT_FORCE = 0x2700
HD_FORCE_OUTPUT = 0x4000
HD_MAX_FORCE_CLAMPING = 0x4001
HD_FORCE_RAMPING = 0x4002
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_MAX_SCHEDULER_PRIORITY = 0xFFFF

#: HD error code -> (name, error class).
HD_ERRORS: dict[int, tuple[str, type[DeviceError]]] = {
    0x0100: ("HD_INVALID_ENUM", DeviceApiError),
    0x0101: ("HD_INVALID_VALUE", DeviceApiError),
    0x0102: ("HD_INVALID_OPERATION", DeviceApiError),
    0x0103: ("HD_INVALID_INPUT_TYPE", DeviceApiError),
    0x0104: ("HD_BAD_HANDLE", DeviceApiError),
    0x0200: ("HD_WARM_MOTORS", MotorTemperatureError),
    0x0201: ("HD_EXCEEDED_MAX_FORCE", ForceLimitError),
    0x0202: ("HD_EXCEEDED_MAX_FORCE_IMPULSE", ForceLimitError),
    0x0203: ("HD_EXCEEDED_MAX_VELOCITY", ForceLimitError),
    0x0204: ("HD_FORCE_ERROR", ForceLimitError),
    0x0300: ("HD_DEVICE_FAULT", DeviceConnectionError),
    0x0301: ("HD_DEVICE_ALREADY_INITIATED", DeviceConnectionError),
    0x0302: ("HD_COMM_ERROR", DeviceConnectionError),
    0x0303: ("HD_COMM_CONFIG_ERROR", DeviceConnectionError),
    0x0304: ("HD_TIMER_ERROR", DeviceConnectionError),
    0x0400: ("HD_ILLEGAL_BEGIN", DeviceApiError),
    0x0401: ("HD_ILLEGAL_END", DeviceApiError),
    0x0402: ("HD_FRAME_ERROR", DeviceApiError),
    0x0500: ("HD_INVALID_PRIORITY", DeviceApiError),
    0x0501: ("HD_SCHEDULER_FULL", DeviceApiError),
    0x0600: ("HD_INVALID_LICENSE", BackendUnavailableError),
}


class HDErrorInfo(ctypes.Structure):
    """``HDErrorInfo`` of hdDefines.h."""

    _fields_ = [
        ("errorCode", ctypes.c_uint),
        ("internalErrorCode", ctypes.c_int),
        ("hHD", ctypes.c_uint),
    ]


HDSchedulerCallback = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)


def hd_error(code: int, internal: int, where: str) -> DeviceError:
    """The error-tree exception for an HD error ``code`` raised ``where``."""
    name, cls = HD_ERRORS.get(code, (f"HD error 0x{code:04x}", DeviceFaultError))
    msg = f"touch: {where}: {name} (0x{code:04x}, internal {internal})"
    if cls is BackendUnavailableError:
        return BackendUnavailableError(msg + "; check the OpenHaptics license")
    if cls in (DeviceApiError, DeviceConnectionError, DeviceFaultError, ForceLimitError,
               MotorTemperatureError):
        return cls(msg, code=code)
    return cls(msg)


def _default_library() -> str:
    env = os.environ.get("HAPTIC_CBF_LIBHD")
    if env:
        return env
    return ctypes.util.find_library("HD") or "libHD.so"


def load_libhd(path: str | None = None) -> ctypes.CDLL:
    """Load libHD and declare the signatures the driver uses; BackendUnavailableError if
    the library is missing."""
    target = path or _default_library()
    try:
        lib = ctypes.CDLL(target)
    except OSError as exc:
        raise BackendUnavailableError(
            f"touch: cannot load the OpenHaptics HD library {target!r} ({exc}); install "
            "OpenHaptics for Linux (libHD.so) or pass library=<path>"
        ) from exc
    c_uint, c_int, c_double = ctypes.c_uint, ctypes.c_int, ctypes.c_double
    sigs: dict[str, tuple[Any, list[Any]]] = {
        "hdInitDevice": (c_uint, [ctypes.c_char_p]),
        "hdGetError": (HDErrorInfo, []),
        "hdMakeCurrentDevice": (None, [c_uint]),
        "hdDisableDevice": (None, [c_uint]),
        "hdEnable": (None, [c_uint]),
        "hdGetDoublev": (None, [c_uint, ctypes.POINTER(c_double)]),
        "hdGetIntegerv": (None, [c_uint, ctypes.POINTER(c_int)]),
        "hdSetDoublev": (None, [c_uint, ctypes.POINTER(c_double)]),
        "hdGetString": (ctypes.c_char_p, [c_uint]),
        "hdBeginFrame": (None, [c_uint]),
        "hdEndFrame": (None, [c_uint]),
        "hdStartScheduler": (None, []),
        "hdStopScheduler": (None, []),
        "hdSetSchedulerRate": (None, [ctypes.c_ulong]),
        "hdScheduleAsynchronous": (ctypes.c_ulong,
                                   [HDSchedulerCallback, ctypes.c_void_p, ctypes.c_ushort]),
        "hdUnschedule": (None, [ctypes.c_ulong]),
    }
    for name, (restype, argtypes) in sigs.items():
        try:
            fn = getattr(lib, name)
        except AttributeError as exc:
            raise BackendUnavailableError(f"touch: {target} has no {name}; not libHD?") from exc
        fn.restype = restype
        fn.argtypes = argtypes
    return lib


class TouchDevice(HapticDevice):
    """A 3D Systems Touch / Phantom through OpenHaptics (backend ``touch``).

    Options: ``device_name`` (the OpenHaptics configuration name, e.g. ``"Default Device"``;
    None = HD_DEFAULT_DEVICE), ``library`` (path to libHD), ``scheduler_rate_hz`` (None: the
    device default, 1000), ``max_force_clamping`` / ``force_ramping`` (device features, on),
    ``derate_start`` / ``derate_full`` (normalised motor temperature 0..1),
    ``stall_timeout`` s (no servo tick for this long = link lost), plus the base options.
    """

    backend = "touch"

    def __init__(
        self,
        *,
        device_name: str | None = None,
        library: str | None = None,
        scheduler_rate_hz: int | None = None,
        max_force_clamping: bool = True,
        force_ramping: bool = True,
        derate_start: float = 0.7,
        derate_full: float = 0.95,
        stall_timeout: float = 0.5,
        **base_options: Any,
    ) -> None:
        super().__init__(**base_options)
        if not 0.0 <= derate_start < derate_full <= 1.0:
            raise DeviceConfigError("touch: need 0 <= derate_start < derate_full <= 1")
        if stall_timeout <= 0.0:
            raise DeviceConfigError("touch: stall_timeout must be > 0 s")
        self.device_name = device_name
        self.library = library
        self.scheduler_rate_hz = scheduler_rate_hz
        self.max_force_clamping = max_force_clamping
        self.force_ramping = force_ramping
        self.derate_start = float(derate_start)
        self.derate_full = float(derate_full)
        self.stall_timeout = float(stall_timeout)
        self._lib: ctypes.CDLL | None = None
        self._hhd: int | None = None
        self._sched: int | None = None
        self._callback: Any = None
        self._cond = threading.Condition()
        self._latest: Sample | None = None
        self._ticks = 0
        self._consumed = 0
        self._last_tick_time = 0.0
        self._servo_error: DeviceError | None = None
        self._servo_force: Vec3 = ZERO
        self._servo_cmd_time = 0.0
        self._motor_temp = 0.0
        self._nominal: tuple[float, float] = (0.0, 0.0)
        self.servo_watchdog_trips = 0

    @property
    def motor_temperature(self) -> float:
        """The hottest motor's normalised temperature (0 cool .. 1 overheated)."""
        return self._motor_temp

    # ---------------------------------------------------------------- helpers
    def _check(self, where: str) -> None:
        """Raise the first pending HD error (drains the stack)."""
        assert self._lib is not None
        first: DeviceError | None = None
        for _ in range(32):
            info = self._lib.hdGetError()
            if info.errorCode == HD_SUCCESS:
                break
            if first is None:
                first = hd_error(int(info.errorCode), int(info.internalErrorCode), where)
        if first is not None:
            raise first

    def _get_double(self, param: int, n: int, where: str) -> list[float]:
        assert self._lib is not None
        buf = (ctypes.c_double * n)()
        self._lib.hdGetDoublev(param, buf)
        self._check(where)
        return list(buf)

    # ------------------------------------------------------------------ hooks
    def _open_internal(self) -> Capabilities:
        if self._lib is None:
            self._lib = load_libhd(self.library)
        lib = self._lib
        self._drain_errors()  # stale errors of an earlier session say nothing about this one
        name = self.device_name.encode() if self.device_name is not None else None
        hhd = int(lib.hdInitDevice(name))
        try:
            self._check(f"hdInitDevice({self.device_name!r})")
        except DeviceError:
            if hhd != HD_INVALID_HANDLE:
                lib.hdDisableDevice(hhd)
            raise
        if hhd == HD_INVALID_HANDLE:
            raise DeviceConnectionError(f"touch: hdInitDevice({self.device_name!r}) failed")
        self._hhd = hhd
        try:
            return self._setup(lib, hhd)
        except DeviceError:
            self._close_internal()
            raise

    def _setup(self, lib: ctypes.CDLL, hhd: int) -> Capabilities:
        lib.hdMakeCurrentDevice(hhd)
        lib.hdEnable(HD_FORCE_OUTPUT)
        if self.max_force_clamping:
            lib.hdEnable(HD_MAX_FORCE_CLAMPING)
        if self.force_ramping:
            lib.hdEnable(HD_FORCE_RAMPING)
        self._check("hdEnable")
        max_force = self._get_double(HD_NOMINAL_MAX_FORCE, 1, "HD_NOMINAL_MAX_FORCE")[0]
        max_cont = self._get_double(
            HD_NOMINAL_MAX_CONTINUOUS_FORCE, 1, "HD_NOMINAL_MAX_CONTINUOUS_FORCE"
        )[0]
        ws = self._get_double(HD_USABLE_WORKSPACE_DIMENSIONS, 6, "HD_USABLE_WORKSPACE")
        temps = self._get_double(HD_MOTOR_TEMPERATURE, 6, "HD_MOTOR_TEMPERATURE")
        self._motor_temp = max(temps)
        if self.scheduler_rate_hz is not None:
            lib.hdSetSchedulerRate(int(self.scheduler_rate_hz))
            self._check("hdSetSchedulerRate")
        rate = ctypes.c_int(0)
        lib.hdGetIntegerv(HD_UPDATE_RATE, ctypes.byref(rate))
        self._check("HD_UPDATE_RATE")
        model_raw = lib.hdGetString(HD_DEVICE_MODEL_TYPE)
        model = model_raw.decode(errors="replace") if model_raw else "OpenHaptics device"
        self._nominal = (max_force, max_cont)
        with self._cond:
            self._latest = None
            self._servo_error = None
            self._servo_force = ZERO
            self._servo_cmd_time = time.monotonic()
            self._last_tick_time = time.monotonic()
            self._consumed = self._ticks
        self._callback = HDSchedulerCallback(self._servo)
        sched = int(lib.hdScheduleAsynchronous(self._callback, None, HD_MAX_SCHEDULER_PRIORITY))
        self._check("hdScheduleAsynchronous")
        self._sched = sched
        lib.hdStartScheduler()
        self._check("hdStartScheduler")
        lo = (ws[0] / 1000.0, ws[1] / 1000.0, ws[2] / 1000.0)
        hi = (ws[3] / 1000.0, ws[4] / 1000.0, ws[5] / 1000.0)
        return Capabilities(
            model=model, axes=3, max_force=max_force, max_continuous_force=max_cont,
            workspace=(lo, hi), rate_hz=float(rate.value or 1000), device_watchdog=True,
        )

    def _close_internal(self) -> None:
        lib = self._lib
        if lib is None:
            return
        lib.hdStopScheduler()
        if self._sched is not None:
            lib.hdUnschedule(self._sched)
            self._sched = None
        if self._hhd is not None:
            lib.hdDisableDevice(self._hhd)
            self._hhd = None
        self._drain_errors()

    def _drain_errors(self) -> None:
        """Drop pending HD errors (bounded)."""
        assert self._lib is not None
        for _ in range(32):
            if self._lib.hdGetError().errorCode == HD_SUCCESS:
                break

    def _servo(self, _user_data: int | None) -> int:
        """The 1 kHz servo callback (scheduler thread): read, write force, check errors."""
        lib, hhd = self._lib, self._hhd
        if lib is None or hhd is None:
            return HD_CALLBACK_DONE
        try:
            pos = (ctypes.c_double * 3)()
            vel = (ctypes.c_double * 3)()
            buttons = ctypes.c_int(0)
            lib.hdBeginFrame(hhd)
            lib.hdGetDoublev(HD_CURRENT_POSITION, pos)
            lib.hdGetDoublev(HD_CURRENT_VELOCITY, vel)
            lib.hdGetIntegerv(HD_CURRENT_BUTTONS, ctypes.byref(buttons))
            if self._ticks % 100 == 0:
                temps = (ctypes.c_double * 6)()
                lib.hdGetDoublev(HD_MOTOR_TEMPERATURE, temps)
                self._motor_temp = max(temps)
            now = time.monotonic()
            with self._cond:
                force = self._servo_force
                if force != ZERO and now - self._servo_cmd_time > self.safety_config.watchdog_timeout:
                    force = self._servo_force = ZERO
                    self.servo_watchdog_trips += 1
            lib.hdSetDoublev(HD_CURRENT_FORCE, (ctypes.c_double * 3)(*force))
            lib.hdEndFrame(hhd)
            info = lib.hdGetError()
            error = None
            if info.errorCode != HD_SUCCESS:
                error = hd_error(int(info.errorCode), int(info.internalErrorCode), "servo loop")
            sample = Sample(
                (pos[0] / 1000.0, pos[1] / 1000.0, pos[2] / 1000.0),
                (vel[0] / 1000.0, vel[1] / 1000.0, vel[2] / 1000.0),
                int(buttons.value), now,
            )
            with self._cond:
                if error is not None and self._servo_error is None:
                    self._servo_error = error
                    self._servo_force = ZERO
                self._latest = sample
                self._ticks += 1
                self._last_tick_time = now
                self._cond.notify_all()
        except Exception as exc:
            with self._cond:
                self._servo_error = DeviceApiError(f"touch: servo callback failed: {exc!r}")
                self._servo_force = ZERO
                self._cond.notify_all()
            return HD_CALLBACK_DONE
        return HD_CALLBACK_CONTINUE

    def _read_internal(self, timeout: float) -> Sample | None:
        with self._cond:
            self._cond.wait_for(
                lambda: self._ticks != self._consumed or self._servo_error is not None, timeout
            )
            if self._servo_error is not None:
                error, self._servo_error = self._servo_error, None
                raise error
            if self._ticks == self._consumed:
                if time.monotonic() - self._last_tick_time > self.stall_timeout:
                    raise DeviceConnectionError(
                        f"touch: servo loop stalled (no tick for > {self.stall_timeout:.2f} s)"
                    )
                return None
            self._consumed = self._ticks
            return self._latest

    def _write_force_internal(self, force: Vec3) -> None:
        if self._hhd is None:
            raise DeviceConnectionError("touch: device is not initialised")
        with self._cond:
            self._servo_force = force
            self._servo_cmd_time = time.monotonic()

    def _force_limit_internal(self) -> float | None:
        t = self._motor_temp
        if t <= self.derate_start:
            return None
        max_force, max_cont = self._nominal
        if t >= self.derate_full:
            return 0.0
        k = (t - self.derate_start) / (self.derate_full - self.derate_start)
        return max_force + (max_cont - max_force) * k
