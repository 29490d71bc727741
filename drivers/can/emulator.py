"""Device-side reference emulator of the haptic-joystick CAN protocol (for tests and demos).

It behaves like the joystick firmware should: it sends a JoystickState frame every period and a
JoystickStatus heartbeat every ``heartbeat_period``, checks every ForceCommand end to end
(length, CRC, alive counter) and applies only valid ones, saturates to its derated max force and
zeroes the force itself when no valid command arrived within its watchdog timeout. The stylus
is the same mass-spring-damper as the ``sim`` backend, so rendered force moves it.

Fault injection (for the tests): :meth:`corrupt_next_state` (bad CRC, repeated or skipped alive
counter, wrong length — the corrupted frame carries :data:`POISON_POSITION` so a test can prove
it never reached the host as a sample), :meth:`error_storm`, :meth:`bus_off`, :meth:`silence`
and :attr:`motor_temperature` (°C; derates above 60 °C, over-temperature fault from 85 °C).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from types import TracebackType
from typing import Any, Literal, Self

import can

from drivers.base import ZERO, Vec3
from drivers.can.protocol import (
    FORCE_ID,
    MODE_ACTIVE,
    MODE_FAULT,
    STATE_ID,
    STATUS_ID,
    E2EReceiver,
    E2ESender,
    E2EStatus,
    JoystickCodec,
    StatusInfo,
    e2e_crc,
)
from drivers.sim import HandAction, IdleOperator, Operator, PaperSprings, StylusModel, StylusState

__all__ = ["POISON_POSITION", "CorruptionKind", "JoystickEmulator"]

#: Position (m) carried by every deliberately corrupted state frame.
POISON_POSITION: Vec3 = (0.3, -0.3, 0.3)
CorruptionKind = Literal["crc", "repeat", "skip", "length"]
CAN_ERR_BUSOFF = 0x40
CAN_ERR_PROT = 0x08


class JoystickEmulator:
    """The joystick side of the protocol on a python-can bus (``interface``/``channel``).

    ``rate_hz`` must be a protocol rate (100, 250, 500, 1000, 2000 Hz); forces N; watchdog ms.
    Run it with :meth:`start`/:meth:`stop` or as a context manager.
    """

    def __init__(
        self,
        *,
        channel: str = "haptic-joystick",
        interface: str = "virtual",
        bus_kwargs: dict[str, Any] | None = None,
        rate_hz: float = 1000.0,
        max_force: float = 3.3,
        max_continuous_force: float = 0.9,
        watchdog_timeout_ms: int = 50,
        heartbeat_period: float = 0.01,
        operator: Operator | None = None,
        springs: PaperSprings | None = None,
        start_position: Sequence[float] = ZERO,
    ) -> None:
        self.channel = channel
        self.interface = interface
        self.bus_kwargs = dict(bus_kwargs or {})
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.max_force = float(max_force)
        self.max_continuous_force = float(max_continuous_force)
        self.watchdog_timeout_ms = int(watchdog_timeout_ms)
        self.heartbeat_period = float(heartbeat_period)
        self.operator: Operator = operator if operator is not None else IdleOperator()
        p = tuple(float(c) for c in start_position)
        self.model = StylusModel(max_force=self.max_force, springs=springs,
                                 position=(p[0], p[1], p[2]))
        self.codec = JoystickCodec()
        self.rx = E2EReceiver()
        self._tx = E2ESender()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None
        self._applied: Vec3 = ZERO
        self._last_valid = -math.inf
        self._watchdog_flag = False
        self._rx_error_until = -math.inf
        self._silent_until = -math.inf
        self._corruptions: deque[CorruptionKind] = deque()
        self._storms: deque[tuple[int, bool]] = deque()
        self._buttons = 0
        self.motor_temperature = 30.0
        self.mode = MODE_ACTIVE
        self.forces_received = 0
        self.watchdog_trips = 0
        self.states_sent = 0
        self.corrupted_sent = 0
        self.error_frames_sent = 0
        self.force_history: deque[Vec3] = deque(maxlen=4096)

    # ------------------------------------------------------------- lifecycle
    def start(self) -> Self:
        """Open the bus and run the device loop in a daemon thread."""
        if self._thread is not None:
            return self
        self._bus = can.Bus(interface=self.interface, channel=self.channel, **self.bus_kwargs)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="joystick-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop (bounded wait) and close the bus; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # ----------------------------------------------------------- observation
    @property
    def applied_force(self) -> Vec3:
        """The force (N) the device motors currently render."""
        with self._lock:
            return self._applied

    @property
    def last_force_counter(self) -> int | None:
        """Alive counter of the last accepted ForceCommand, None before the first."""
        with self._lock:
            return self.rx.last_counter(FORCE_ID)

    @property
    def derate_pct(self) -> float:
        """Thermal derating, % of max force: 100 up to 60 °C, linear to 0 at 90 °C."""
        return 100.0 * min(1.0, max(0.0, (90.0 - self.motor_temperature) / 30.0))

    # ------------------------------------------------------- fault injection
    def corrupt_next_state(self, kind: CorruptionKind) -> None:
        """Send one corrupted state frame (carrying :data:`POISON_POSITION`) next period."""
        with self._lock:
            self._corruptions.append(kind)

    def error_storm(self, count: int) -> None:
        """Send ``count`` protocol error frames next period."""
        with self._lock:
            self._storms.append((int(count), False))

    def bus_off(self) -> None:
        """Send a bus-off error frame next period."""
        with self._lock:
            self._storms.append((1, True))

    def silence(self, seconds: float) -> None:
        """Send nothing for ``seconds`` s (an unplugged device)."""
        with self._lock:
            self._silent_until = time.monotonic() + seconds

    def set_hand_buttons(self, buttons: int) -> None:
        """Buttons held when the operator does not set any."""
        with self._lock:
            self._buttons = int(buttons)

    # ------------------------------------------------------------------ loop
    def _send(self, frame_id: int, data: bytes, *, error: bool = False) -> None:
        assert self._bus is not None
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                          is_error_frame=error)
        # A real device would retry a failed send; the host sees the gap either way.
        with contextlib.suppress(can.CanError):
            self._bus.send(msg, timeout=0.01)

    def _run(self) -> None:
        next_t = time.monotonic()
        next_hb = next_t
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                self._stop.wait(next_t - now)
                continue
            next_t += self.period
            if now - next_t > 0.1:  # fell far behind: resynchronise
                next_t = now + self.period
            self._tick(now)
            if now >= next_hb:
                next_hb = max(next_hb + self.heartbeat_period, now)
                self._send_status(now)

    def _receive(self, now: float) -> None:
        assert self._bus is not None
        for _ in range(256):
            msg = self._bus.recv(0.0)
            if msg is None:
                return
            if msg.is_error_frame or msg.arbitration_id != FORCE_ID:
                continue
            data = bytes(msg.data[: msg.dlc])
            with self._lock:
                status = self.rx.check(FORCE_ID, data)
                if status is not E2EStatus.OK:
                    self._rx_error_until = now + 0.1
                    continue
                force, enable = self.codec.decode_force(data)
                lim = self.max_force * self.derate_pct / 100.0
                mag = math.sqrt(sum(c * c for c in force))
                if not enable:
                    force = ZERO
                elif mag > lim:
                    k = lim / mag
                    force = (force[0] * k, force[1] * k, force[2] * k)
                self._applied = force
                self.force_history.append(force)
                self._last_valid = now
                self._watchdog_flag = False
                self.forces_received += 1

    def _tick(self, now: float) -> None:
        self._receive(now)
        with self._lock:
            if now - self._last_valid > self.watchdog_timeout_ms / 1000.0 and self._applied != ZERO:
                self._applied = ZERO
                self.force_history.append(ZERO)
                self.watchdog_trips += 1
                self._watchdog_flag = True
            applied = self._applied
            m = self.model
            action = self.operator.act(StylusState(now, m.position, m.velocity, m.motor_force))
            if action.buttons == 0 and self._buttons:
                action = HandAction(action.force, self._buttons, action.position, action.velocity)
            m.step(self.period, action, applied)
            buttons = action.buttons
            if now < self._silent_until:
                return
            storms = list(self._storms)
            self._storms.clear()
            corruption = self._corruptions.popleft() if self._corruptions else None
        for count, busoff in storms:
            for _ in range(count):
                err_id = CAN_ERR_BUSOFF if busoff else CAN_ERR_PROT
                self._send(err_id, bytes(8), error=True)
                self.error_frames_sent += 1
        if corruption is not None:
            self._send_corrupted(corruption)
        counter = self._tx.next(STATE_ID)
        self._send(STATE_ID, self.codec.encode_state(m.position, buttons, counter))
        self.states_sent += 1

    def _send_corrupted(self, kind: CorruptionKind) -> None:
        if kind == "crc":
            good = self.codec.encode_state(POISON_POSITION, 0, self._tx.next(STATE_ID))
            data = good[:7] + bytes([good[7] ^ 0x5A])
        elif kind == "repeat":
            # the counter of the frame sent last, with fresh (poisoned) content and a valid CRC
            previous = self._tx.last(STATE_ID)
            data = self.codec.encode_state(POISON_POSITION, 0, previous or 0)
        elif kind == "skip":
            self._tx.next(STATE_ID)  # one counter value is lost
            data = self.codec.encode_state(POISON_POSITION, 0, self._tx.next(STATE_ID))
        else:  # "length": a 6-byte frame whose first bytes look like a poisoned state
            full = self.codec.encode_state(POISON_POSITION, 0, 0)
            data = full[:5] + bytes([e2e_crc(STATE_ID, full[:5])])
        self._send(STATE_ID, data)
        self.corrupted_sent += 1

    def _send_status(self, now: float) -> None:
        with self._lock:
            if now < self._silent_until:
                return
            info = StatusInfo(
                mode=self.mode, over_temp=self.motor_temperature >= 85.0,
                watchdog_tripped=self._watchdog_flag, rx_e2e_error=now < self._rx_error_until,
                motor_fault=self.mode == MODE_FAULT, motor_temp=self.motor_temperature,
                max_force=self.max_force, max_continuous_force=self.max_continuous_force,
                watchdog_timeout_ms=self.watchdog_timeout_ms, derate_pct=self.derate_pct,
                rate_hz=self.rate_hz,
            )
        self._send(STATUS_ID, self.codec.encode_status(info, self._tx.next(STATUS_ID)))
