"""The ``can`` backend: a haptic joystick on CAN through python-can.

Works with any python-can interface (``socketcan`` on Linux, ``virtual`` in-process, PCAN,
Kvaser, ...). Protocol: :mod:`drivers.can.protocol` (the DBC file shipped in this package).
Every received frame is checked end to end; rejected frames are counted in
:attr:`CanDevice.e2e_counts` and ``stats.protocol_errors`` and never become samples. Error
frames are counted in ``stats.error_frames``; a bus-off error frame, an error-frame storm
(``error_storm_threshold`` frames within ``error_storm_window`` s), ENETDOWN/ENODEV, or a lost
heartbeat are connection faults: the base zeroes the force and reconnects with backoff.
Velocity is the filtered finite difference of positions at the device's nominal period.
"""

from __future__ import annotations

import contextlib
import errno
import math
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import can

from drivers.base import ZERO, Capabilities, HapticDevice, Sample, Vec3
from drivers.can.protocol import (
    FORCE_ID,
    MODE_FAULT,
    STATE_ID,
    STATUS_ID,
    E2EReceiver,
    E2ESender,
    E2EStatus,
    JoystickCodec,
    StatusInfo,
)
from drivers.errors import (
    BackendUnavailableError,
    BusOffError,
    DeviceConfigError,
    DeviceConnectionError,
    DeviceFaultError,
    MotorTemperatureError,
    NetworkDownError,
)
from drivers.sim import TOUCH_WORKSPACE

__all__ = ["CanDevice"]

CAN_ERR_BUSOFF = 0x40
_NETDOWN = {errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.ENETUNREACH}
_MAX_FRAMES_PER_READ = 4096


def _map_can_error(exc: BaseException, what: str) -> DeviceConnectionError:
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    if code in _NETDOWN:
        return NetworkDownError(f"can: {what}: network down ({exc})", code=code)
    return DeviceConnectionError(f"can: {what}: {exc}", code=code)


class CanDevice(HapticDevice):
    """A haptic joystick on a CAN bus (backend ``can``).

    Options: ``interface`` (python-can interface name, default ``socketcan``), ``channel``
    (``can0``), ``bitrate`` (bit/s, passed to python-can if given), ``bus_kwargs`` (more
    python-can options), ``connect_timeout`` s (wait for the first heartbeat),
    ``heartbeat_timeout`` s, ``error_storm_threshold`` (frames), ``error_storm_window`` s,
    ``velocity_cutoff_hz`` (low-pass on the velocity estimate), ``workspace`` ((min), (max)) m,
    plus the base options.
    """

    backend = "can"

    def __init__(
        self,
        *,
        interface: str = "socketcan",
        channel: str = "can0",
        bitrate: int | None = None,
        bus_kwargs: dict[str, Any] | None = None,
        connect_timeout: float = 1.0,
        heartbeat_timeout: float = 0.25,
        error_storm_threshold: int = 50,
        error_storm_window: float = 1.0,
        velocity_cutoff_hz: float = 50.0,
        workspace: Sequence[Sequence[float]] = TOUCH_WORKSPACE,
        **base_options: Any,
    ) -> None:
        super().__init__(**base_options)
        if not (connect_timeout > 0 and heartbeat_timeout > 0 and error_storm_window > 0):
            raise DeviceConfigError("can: timeouts and error_storm_window must be > 0 s")
        if error_storm_threshold < 1 or velocity_cutoff_hz <= 0:
            raise DeviceConfigError("can: error_storm_threshold >= 1, velocity_cutoff_hz > 0")
        self.interface = interface
        self.channel = channel
        self.bus_kwargs = dict(bus_kwargs or {})
        if bitrate is not None:
            self.bus_kwargs["bitrate"] = int(bitrate)
        self.connect_timeout = float(connect_timeout)
        self.heartbeat_timeout = float(heartbeat_timeout)
        self.error_storm_threshold = int(error_storm_threshold)
        self.error_storm_window = float(error_storm_window)
        self.velocity_cutoff_hz = float(velocity_cutoff_hz)
        lo, hi = workspace
        self.workspace: tuple[Vec3, Vec3] = (
            (float(lo[0]), float(lo[1]), float(lo[2])), (float(hi[0]), float(hi[1]), float(hi[2]))
        )
        self.codec = JoystickCodec()
        self.e2e = E2EReceiver()
        self._tx = E2ESender()
        self._bus: can.BusABC | None = None
        self.status: StatusInfo | None = None
        self._last_status_mono = -math.inf
        self._error_times: deque[float] = deque(maxlen=self.error_storm_threshold)
        self._prev_pos: Vec3 | None = None
        self._vel: Vec3 = ZERO
        self._pending_fault: DeviceFaultError | None = None

    @property
    def e2e_counts(self) -> dict[str, int]:
        """Received frames by end-to-end outcome (``ok``, ``bad_crc``, ``repeated_counter``,
        ``skipped_counter``, ``wrong_length``)."""
        return {status.value: self.e2e.counts[status] for status in E2EStatus}

    # ------------------------------------------------------------------ hooks
    def _open_internal(self) -> Capabilities:
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, **self.bus_kwargs)
        except can.CanInterfaceNotImplementedError as exc:
            raise BackendUnavailableError(
                f"can: python-can interface {self.interface!r} is not available: {exc}"
            ) from exc
        except (can.CanError, OSError) as exc:
            raise _map_can_error(exc, f"cannot open {self.interface}:{self.channel}") from exc
        self.e2e.reset()
        self._tx.reset()
        self.status = None
        self._prev_pos = None
        self._vel = ZERO
        self._error_times.clear()
        self._pending_fault = None
        deadline = time.monotonic() + self.connect_timeout
        try:
            for _ in range(_MAX_FRAMES_PER_READ * 4):
                remaining = deadline - time.monotonic()
                if self.status is not None or remaining <= 0:
                    break
                msg = self._recv(remaining)
                if msg is not None:
                    self._handle(msg)
        except Exception:
            self._close_internal()
            raise
        status = self.status
        if status is None:
            self._close_internal()
            raise DeviceConnectionError(
                f"can: no valid heartbeat from the joystick on {self.interface}:{self.channel} "
                f"within {self.connect_timeout:.2f} s"
            )
        self._pending_fault = None
        if status.mode == MODE_FAULT or status.motor_fault:
            self._close_internal()
            raise DeviceFaultError("can: the joystick reports a fault at connect")
        if not math.isfinite(status.rate_hz):
            self._close_internal()
            raise DeviceConfigError("can: the joystick reports an unknown sample rate")
        return Capabilities(
            model=f"CAN joystick on {self.interface}:{self.channel}", axes=3,
            max_force=status.max_force, max_continuous_force=status.max_continuous_force,
            workspace=self.workspace, rate_hz=status.rate_hz, device_watchdog=True,
        )

    def _close_internal(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(can.CanError, OSError):
                bus.shutdown()

    def _read_internal(self, timeout: float) -> Sample | None:
        deadline = time.monotonic() + timeout
        latest: Sample | None = None
        for _ in range(_MAX_FRAMES_PER_READ):
            remaining = 0.0 if latest is not None else deadline - time.monotonic()
            if remaining < 0.0:
                break
            msg = self._recv(remaining)
            if msg is None:
                break
            sample = self._handle(msg)
            if sample is not None:
                latest = sample
        if self._pending_fault is not None:
            fault, self._pending_fault = self._pending_fault, None
            raise fault
        if time.monotonic() - self._last_status_mono > self.heartbeat_timeout:
            raise DeviceConnectionError(
                f"can: heartbeat lost (none for more than {self.heartbeat_timeout:.3f} s)"
            )
        return latest

    def _write_force_internal(self, force: Vec3) -> None:
        if self._bus is None:
            raise DeviceConnectionError("can: bus is not open")
        enable = force != ZERO
        data = self.codec.encode_force(force, enable, self._tx.next(FORCE_ID))
        msg = can.Message(arbitration_id=FORCE_ID, data=data, is_extended_id=False)
        try:
            self._bus.send(msg, timeout=0.01)
        except (can.CanError, OSError) as exc:
            raise _map_can_error(exc, "send failed") from exc

    def _force_limit_internal(self) -> float | None:
        s = self.status
        if s is None:
            return None
        return s.max_force * s.derate_pct / 100.0

    # -------------------------------------------------------------- internals
    def _recv(self, timeout: float) -> can.Message | None:
        if self._bus is None:
            raise DeviceConnectionError("can: bus is not open")
        try:
            return self._bus.recv(max(timeout, 0.0))
        except (can.CanError, OSError) as exc:
            raise _map_can_error(exc, "receive failed") from exc

    def _handle(self, msg: can.Message) -> Sample | None:
        if msg.is_error_frame:
            self._stats.error_frames += 1
            now = time.monotonic()
            self._error_times.append(now)
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                raise BusOffError("can: controller is bus-off")
            if (
                len(self._error_times) >= self.error_storm_threshold
                and now - self._error_times[0] <= self.error_storm_window
            ):
                self._error_times.clear()
                raise BusOffError(
                    f"can: error-frame storm ({self.error_storm_threshold} error frames "
                    f"within {self.error_storm_window:.2f} s)"
                )
            return None
        if msg.is_remote_frame or msg.arbitration_id not in (STATE_ID, STATUS_ID):
            return None
        data = bytes(msg.data[: msg.dlc])
        status = self.e2e.check(msg.arbitration_id, data)
        if status is not E2EStatus.OK:
            self._stats.protocol_errors += 1
            if msg.arbitration_id == STATE_ID:
                self._prev_pos = None  # never differentiate across a rejected frame
            return None
        if msg.arbitration_id == STATUS_ID:
            self._on_status(self.codec.decode_status(data))
            return None
        position, buttons = self.codec.decode_state(data)
        if self._prev_pos is not None and self.status is not None:
            dt = 1.0 / self.status.rate_hz
            alpha = dt / (dt + 1.0 / (2.0 * math.pi * self.velocity_cutoff_hz))
            raw = tuple((position[i] - self._prev_pos[i]) / dt for i in range(3))
            v = self._vel
            self._vel = (
                v[0] + alpha * (raw[0] - v[0]),
                v[1] + alpha * (raw[1] - v[1]),
                v[2] + alpha * (raw[2] - v[2]),
            )
        self._prev_pos = position
        return Sample(position, self._vel, buttons, self._clock())

    def _on_status(self, s: StatusInfo) -> None:
        previous = self.status
        self.status = s
        self._last_status_mono = time.monotonic()
        was_hot = previous is not None and previous.over_temp
        was_faulty = previous is not None and (previous.mode == MODE_FAULT or previous.motor_fault)
        if s.over_temp and not was_hot:
            self._pending_fault = MotorTemperatureError(
                f"can: joystick motors over temperature ({s.motor_temp:.1f} °C)"
            )
        elif (s.mode == MODE_FAULT or s.motor_fault) and not was_faulty:
            self._pending_fault = DeviceFaultError("can: the joystick reports a motor fault")
