"""The servo loop in its own process, behind shared memory (``control.servo_process``).

In one process the servo thread shares the GIL with asyncio, MAVSDK's callback threads
and telemetry: under load its sleeps wake late by up to a GIL switch interval, and it
waits behind them (stop 16, thread: loaded period p99 1.84 ms, max 11.9 ms). A spawned
child has its own interpreter. It opens the haptic device itself and runs
:class:`~companion.service.servo.ServoLoop` unchanged in its main thread (SCHED_FIFO
where permitted)::

    parent (asyncio, MAVSDK)                     child (the servo process)
    VehicleBox, LinkStatus,     --inbox slot-->  vehicle, link and placement views;
    PlacementBox, braking,        (500 Hz)       braking, centre requests, stop
    centre requests, stop
    setpoint sender, brake,    <--outbox slot--  command, last tick, engaged, centred,
    systemd watchdog             (every tick)    operator progress (the demo's pilot)
    reader thread              <--pipe--------   events, telemetry rows, the engage
                                                 gesture, final stats, exit

A :class:`SharedSlot` holds the latest value only: one writer, and readers never wait (a
seqlock plus a CRC of the payload: a torn read is retried, and if it stays torn the
previous value stands). The child writes the pipe without blocking: if the parent stops
reading, telemetry rows are dropped (counted) and events wait, so the servo never blocks
on the parent. The child ends when the inbox says stop, when the parent is gone (no
setpoint can leave then: it zeroes the force and exits), or when the loop dies; the
parent sees the last through ``alive`` and ``error`` and fails safe as with the thread.
The parent, not the child, pings systemd's watchdog (``NotifyAccess=main`` stands), and
only while the child's ticks are fresh and the setpoint sender is alive.
"""

from __future__ import annotations

import collections
import ctypes
import gc
import logging
import math
import multiprocessing
import os
import pickle
import signal
import struct
import threading
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from companion.controller import TeleopController
from companion.placement import MapPlacement
from companion.service.config import ControlConfig, EstimatorConfig, SafetyConfig
from companion.service.sdnotify import Notifier
from companion.service.servo import EngageGesture, ServoLoop, TickRecord
from companion.service.state import (
    Accuracy,
    CommandBox,
    LinkStatus,
    PlacementBox,
    SetpointCommand,
    VehicleBox,
    VehicleTelemetry,
)
from companion.vehicle_model import VelocityResponse

__all__ = ["ChildView", "Inbox", "Outbox", "ServoProcess", "ServoSpec", "SharedSlot"]

log = logging.getLogger("haptic_cbf.servo")

_SEQ = struct.Struct("<Q")
_LEN_CRC = struct.Struct("<II")
_HEADER_BYTES = _SEQ.size + _LEN_CRC.size
_READ_TRIES = 4
#: Messages on the child's pipe stay within PIPE_BUF, so a non-blocking write is all or nothing.
_PIPE_MESSAGE_MAX = 4000
_PUBLISH_PERIOD_S = 0.002  #: the parent writes the inbox this often (s)
_READY_TIMEOUT_S = 60.0  #: spawn, imports and the numba cache load (s)


class SharedSlot:
    """A latest-value slot in shared memory: one writer, any number of readers, no waiting.

    Layout: u64 sequence (odd while a write is under way), u32 payload length, u32 CRC-32,
    then the pickled payload. Pass :attr:`buffer` to a spawned process and wrap it there
    with ``SharedSlot(buffer=...)``."""

    def __init__(self, capacity: int = 4096, *, buffer: Any = None) -> None:
        if buffer is None:
            buffer = multiprocessing.RawArray(ctypes.c_uint8, _HEADER_BYTES + capacity)
        self.buffer = buffer
        self._base = memoryview(self.buffer)
        self._view = self._base.cast("B")
        # the sequence as one aligned 8-byte word, stored and loaded whole (struct packs byte
        # by byte, after zeroing: a racing reader then saw sequences that were never written)
        self._seq: Any = np.frombuffer(self._view, dtype=np.uint64, count=1)
        self.capacity = len(self._view) - _HEADER_BYTES
        self._write_seq = 0
        self._read_seq = 0
        self.value: Any = None  #: the reader's latest good value (None before the first)
        self.torn_reads = 0  #: reads that stayed torn after every retry (the previous value stood)

    def close(self) -> None:
        """Let go of the buffer (a shared_memory block can then be closed)."""
        self._seq = None
        self._view.release()
        self._base.release()

    def write(self, value: Any) -> None:
        """Publish ``value`` (picklable, at most :attr:`capacity` bytes pickled)."""
        data = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        n = len(data)
        if n > self.capacity:
            raise ValueError(f"shared slot: a {n}-byte value does not fit in {self.capacity} bytes")
        view = self._view
        seq = self._write_seq + 1
        word = self._seq
        word[0] = seq  # odd: a write is under way
        view[_HEADER_BYTES : _HEADER_BYTES + n] = data
        _LEN_CRC.pack_into(view, _SEQ.size, n, zlib.crc32(data))
        word[0] = seq + 1
        self._write_seq = seq + 1

    def read(self) -> bool:
        """Refresh :attr:`value` from the slot; True if a newer value was read."""
        view = self._view
        word = self._seq
        for _ in range(_READ_TRIES):
            seq = int(word[0])
            if seq == self._read_seq:
                return False
            if seq & 1:
                continue
            n, crc = _LEN_CRC.unpack_from(view, _SEQ.size)
            if n > self.capacity:
                continue
            data = bytes(view[_HEADER_BYTES : _HEADER_BYTES + n])
            if int(word[0]) != seq or zlib.crc32(data) != crc:
                continue
            self.value = pickle.loads(data)
            self._read_seq = seq
            return True
        self.torn_reads += 1
        return False


class Inbox(NamedTuple):
    """What the parent tells the servo process (local NED m, m/s, rad; monotonic s)."""

    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    yaw: float
    received: float
    mode: str
    armed: bool
    landed_state: int
    accuracy: Accuracy
    last_message: float
    connected: bool
    ever_connected: bool
    sender_alive: float
    offboard: bool  #: the service is in its OFFBOARD phase (the demo pilot's "flying")
    placement: MapPlacement | None
    braking: bool
    centre_requests: int  #: how many times re-centring was required so far
    centre_reason: str
    stop: bool


class Outbox(NamedTuple):
    """What the servo process tells the parent, every tick."""

    command: SetpointCommand
    last_tick: float  #: monotonic s of its last completed tick
    engaged: bool
    centred: bool
    progress: tuple[tuple[int, ...], bool] | None  #: the operator's (reached targets, done), if it reports them


@dataclass(frozen=True)
class ServoSpec:
    """Everything the child needs to run the servo loop (pickled to it at spawn).

    ``device``: the device config table (``backend`` and its options, opened in the child),
    or a picklable callable that takes a :class:`ChildView` and returns an opened device
    (the demo's simulated Touch with its pilot)."""

    controller: TeleopController
    control: ControlConfig
    safety: SafetyConfig
    estimator: EstimatorConfig
    response: VelocityResponse | None
    device: Mapping[str, Any] | Callable[[ChildView], Any]
    telemetry_period_s: float | None = None  #: send a telemetry row this often (s); None: none
    sensor_slot_bytes: int = 0  #: > 0: range-sensor barriers come through a slot this large
    scan_stale_s: float = 0.3  #: a range scan older than this is a fault (s)


class _SnapshotBox:
    """The child's stand-in for :class:`VehicleBox`: the inbox's latest vehicle state."""

    def __init__(self) -> None:
        self._snapshot = VehicleBox().snapshot()
        self.last_message = -math.inf

    def set(self, inbox: Inbox) -> None:
        self._snapshot = VehicleTelemetry(
            np.array(inbox.position, dtype=float), np.array(inbox.velocity, dtype=float), inbox.yaw, inbox.received,
            inbox.mode, -math.inf, inbox.armed, inbox.landed_state, inbox.accuracy,
        )  # fmt: skip
        self.last_message = inbox.last_message

    def snapshot(self) -> VehicleTelemetry:
        return self._snapshot


class ChildView:
    """The service as the servo process sees it through the inbox: what a simulated pilot
    in the child perceives (``vehicle_in_map``, ``flying``)."""

    def __init__(self) -> None:
        self.vehicle_box = _SnapshotBox()
        self.link_status = LinkStatus()
        self.placement_box = PlacementBox()
        self.offboard = False
        self.servo: ServoLoop | None = None

    def apply(self, inbox: Inbox) -> None:
        self.vehicle_box.set(inbox)
        status = self.link_status
        status.connected, status.ever_connected = inbox.connected, inbox.ever_connected
        status.sender_alive, status.offboard = inbox.sender_alive, inbox.offboard
        self.placement_box.set(inbox.placement)
        self.offboard = inbox.offboard

    def vehicle_in_map(self) -> tuple[np.ndarray, float] | None:
        """The vehicle's reported position (m) and heading (rad) in the map frame, or None
        before the map is placed or a position has arrived."""
        return vehicle_in_map(self.placement_box.get(), self.vehicle_box.snapshot())

    @property
    def flying(self) -> bool:
        return self.offboard and self.servo is not None and self.servo.engaged


def vehicle_in_map(placement: MapPlacement | None, snap: VehicleTelemetry) -> tuple[np.ndarray, float] | None:
    """``snap``'s position (m) and heading (rad) in the map frame, or None before the map is
    placed or a position has arrived."""
    if placement is None or not math.isfinite(snap.position[0]):
        return None
    n, e = placement.to_map(float(snap.position[0]), float(snap.position[1]))
    return np.array((n, e)), placement.yaw_to_map(snap.yaw)


class _OutboxCommandBox(CommandBox):
    """The child's command box: every command is published to the outbox at once."""

    def __init__(self, slot: SharedSlot, status: Callable[[], tuple[float, bool, bool, Any]]) -> None:
        super().__init__()
        self._slot = slot
        self._status = status

    def put(self, command: SetpointCommand) -> None:
        super().put(command)
        last_tick, engaged, centred, progress = self._status()
        self._slot.write(Outbox(command, last_tick, engaged, centred, progress))


class _SharedCommandBox(CommandBox):
    """The parent's command box: reads the child's latest command from the outbox."""

    def __init__(self, slot: SharedSlot) -> None:
        super().__init__()
        self._slot = slot
        self._read_lock = threading.Lock()

    def outbox(self) -> Outbox | None:
        with self._read_lock:  # the slot's reader state is not shared between threads
            self._slot.read()
            value: Outbox | None = self._slot.value
        return value

    def get(self) -> SetpointCommand:
        out = self.outbox()
        return out.command if out is not None else super().get()


class _Pipe:
    """The child's side of the message pipe: non-blocking, never waits on the parent."""

    def __init__(self, connection: Any) -> None:
        self.connection = connection
        os.set_blocking(connection.fileno(), False)
        self.backlog: collections.deque[bytes] = collections.deque()
        self.dropped_rows = 0
        self.broken = False

    def send(self, message: tuple[Any, ...], *, droppable: bool = False) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        if len(data) > _PIPE_MESSAGE_MAX:
            if droppable:
                self.dropped_rows += 1
                return
            data = pickle.dumps((*message[:2], str(message[2:])[: _PIPE_MESSAGE_MAX // 2]))
        if droppable and self.backlog:
            self.dropped_rows += 1  # the parent is behind: a stale row is not worth queueing
            return
        self.backlog.append(data)
        if len(self.backlog) > 1000:
            self.backlog.popleft()
        self.flush()

    def flush(self) -> None:
        while self.backlog and not self.broken:
            try:
                self.connection.send_bytes(self.backlog[0])
            except BlockingIOError:
                return
            except OSError:  # the parent is gone
                self.broken = True
                return
            self.backlog.popleft()

    def send_final(self, message: tuple[Any, ...], timeout_s: float = 1.0) -> None:
        """Send ``message`` after the backlog, waiting up to ``timeout_s`` for room."""
        self.backlog.append(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))
        deadline = time.monotonic() + timeout_s
        while self.backlog and not self.broken and time.monotonic() < deadline:
            self.flush()
            if self.backlog:
                time.sleep(0.002)


class _SlotSensors:
    """The child's sensor source: the slot's latest :class:`~companion.service.sensors.SensorObstacles`."""

    def __init__(self, slot: SharedSlot) -> None:
        self.slot = slot

    def get(self) -> Any:
        self.slot.read()
        return self.slot.value


def _child_main(
    spec: ServoSpec, inbox_buffer: Any, outbox_buffer: Any, connection: Any, parent_pid: int,
    sensor_buffer: Any = None,
) -> None:  # fmt: skip
    """The servo process: open the device, run the loop until told to stop, report."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it brakes, then stops us
    pipe = _Pipe(connection)
    inbox = SharedSlot(buffer=inbox_buffer)
    outbox = SharedSlot(buffer=outbox_buffer)
    view = ChildView()
    servo: ServoLoop | None = None
    device: Any = None
    try:
        if isinstance(spec.device, Mapping):
            from drivers import open_device

            device = open_device(spec.device)
        else:
            device = spec.device(view)
        operator = getattr(device, "operator", None)
        reports_progress = hasattr(operator, "reached")
        gesture = EngageGesture()
        centre_seen = 0
        telemetry_period = spec.telemetry_period_s
        next_row = -math.inf
        from companion.service.telemetry_bridge import tick_record  # now, not on the first row

        if telemetry_period is not None:
            import companion.telemetry  # noqa: F401  (tick_record's import: ~0.1-0.8 s the first time)

        def status() -> tuple[float, bool, bool, Any]:
            progress = None
            if reports_progress:
                progress = (tuple(getattr(operator, "reached", ())), bool(getattr(operator, "done", False)))
            assert servo is not None
            return servo.last_tick, servo.engaged, servo.centred, progress

        def before_tick() -> None:
            nonlocal centre_seen
            assert servo is not None
            if inbox.read():
                value: Inbox = inbox.value
                view.apply(value)
                servo.braking = value.braking
                if value.centre_requests > centre_seen:
                    centre_seen = value.centre_requests
                    servo.require_centre(value.centre_reason)
                if value.stop:
                    servo.request_stop()
            if os.getppid() != parent_pid or pipe.broken:
                servo.request_stop()  # the parent is gone: nothing we command can leave

        def on_tick(record: TickRecord) -> None:
            nonlocal next_row
            assert servo is not None
            events = servo.events
            while events:
                pipe.send(("event", *events.popleft()))
            sample = servo.last_sample
            if sample is not None and gesture.update(sample.buttons, servo.centred, record.t):
                pipe.send(("engage",))
            if telemetry_period is not None and record.t >= next_row and record.output is not None:
                next_row = max(next_row + telemetry_period, record.t - telemetry_period)
                row = tick_record(record, spec.control, view.link_status.connected)
                if row is not None:
                    pipe.send(("telemetry", row.to_tuple()), droppable=True)
            pipe.flush()

        servo = ServoLoop(
            device, spec.controller, view.vehicle_box, _OutboxCommandBox(outbox, status), view.link_status,
            spec.control, spec.safety, placement_box=view.placement_box, estimator=spec.estimator,
            response=spec.response, on_tick=on_tick, before_tick=before_tick,
            sensors=_SlotSensors(SharedSlot(buffer=sensor_buffer)) if sensor_buffer is not None else None,
            scan_stale_s=spec.scan_stale_s,
        )  # fmt: skip
        view.servo = servo
        spec.controller.warm_up()
        servo.prepare()
        # what is allocated by now (modules, numba, the map) lives as long as the process: out
        # of the collector's sight, so that a full collection never takes a servo period
        gc.collect()
        gc.freeze()
        servo.scheduling.append(f"in its own process (pid {os.getpid()})")
        before_tick()

        class _Started:  # run() calls set() once the loop has its scheduling
            def set(self) -> None:
                assert servo is not None
                pipe.send(("ready", list(servo.scheduling)))

        servo.run(_Started())  # type: ignore[arg-type]
        for event in servo.events:
            pipe.send(("event", *event))
        servo.events.clear()
        stats = servo.stats
        pipe.send_final(("stats", stats.summary(), dict(stats.faults), stats.min_barrier, servo.scheduling,
                         pipe.dropped_rows, inbox.torn_reads))  # fmt: skip
        error = servo.error
        pipe.send_final(("exit", None if error is None else f"{type(error).__name__}: {error}"))
    except BaseException as exc:
        pipe.send_final(("exit", f"{type(exc).__name__}: {exc}"))
        raise
    finally:
        if device is not None:
            try:
                device.zero_force()
                device.close()
            except Exception:
                log.warning("servo process: closing the device failed", exc_info=True)


class _RemoteStats:
    """The child's loop statistics, as its final report gave them."""

    def __init__(self) -> None:
        self._summary: dict[str, float] = {}
        self.faults: collections.Counter[str] = collections.Counter()
        self.min_barrier = math.inf
        self.dropped_rows = 0
        self.torn_reads = 0

    def summary(self) -> dict[str, float]:
        return dict(self._summary)


class ServoProcess:
    """The servo loop in a spawned process; the parent's side has the
    :class:`~companion.service.servo.ServoLoop` interface the service uses."""

    def __init__(
        self,
        spec: ServoSpec,
        vehicle_box: VehicleBox,
        link_status: LinkStatus,
        placement_box: PlacementBox,
        *,
        is_offboard: Callable[[], bool],
        notifier: Notifier | None = None,
        watchdog_interval_s: float | None = None,
        on_engage: Callable[[], None] | None = None,
        on_telemetry: Callable[[Any], None] | None = None,
        sensor_box: Any = None,
    ) -> None:
        self.spec = spec
        self.sensor_box = sensor_box
        self._sensor_slot = SharedSlot(spec.sensor_slot_bytes) if spec.sensor_slot_bytes > 0 else None
        self._sensor_seq = -1
        self.vehicle_box = vehicle_box
        self.link_status = link_status
        self.placement_box = placement_box
        self.is_offboard = is_offboard
        self.notifier = notifier
        self.watchdog_interval_s = watchdog_interval_s
        self.on_engage = on_engage
        self.on_telemetry = on_telemetry
        self._inbox = SharedSlot(2048)
        self._outbox = SharedSlot(1024)
        self.command_box = _SharedCommandBox(self._outbox)
        self.stats = _RemoteStats()
        self.events: collections.deque[tuple[float, str, str]] = collections.deque(maxlen=1000)
        self.error: BaseException | None = None
        self.scheduling: list[str] = []
        self._braking = False
        self._centre_requests = 0
        self._centre_reason = ""
        self._stopping = False
        self._exited = threading.Event()
        self._ready = threading.Event()
        self._process: Any = None
        self._connection: Any = None
        self._threads: list[threading.Thread] = []
        self._last_watchdog = -math.inf
        self._publish_lock = threading.Lock()

    # ------------------------------------------------------------ lifetime
    def start(self, timeout_s: float = _READY_TIMEOUT_S) -> None:
        """Spawn the child and wait until its loop runs (raises RuntimeError if it does not)."""
        ctx = multiprocessing.get_context("spawn")
        reader, writer = ctx.Pipe(duplex=False)
        self._publish()
        self._process = ctx.Process(
            target=_child_main, name="haptic-cbf servo",
            args=(self.spec, self._inbox.buffer, self._outbox.buffer, writer, os.getpid(),
                  None if self._sensor_slot is None else self._sensor_slot.buffer), daemon=True,
        )  # fmt: skip
        self._process.start()
        writer.close()
        self._connection = reader
        self._threads = [
            threading.Thread(target=self._read_messages, name="servo-process-reader", daemon=True),
            threading.Thread(target=self._publish_loop, name="servo-process-inbox", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(0.05):
            if self._exited.is_set() or not self._process.is_alive() or time.monotonic() > deadline:
                self.stop(1.0)
                why = self.error or f"not running its loop after {timeout_s:g} s"
                raise RuntimeError(f"the servo process did not start: {why}")

    def stop(self, timeout: float = 2.0) -> None:
        """Tell the child to stop, wait for its report (``timeout`` s), then make sure it is gone."""
        self._stopping = True
        if self._process is None:
            return
        self._publish()
        self._process.join(timeout)
        if self._process.is_alive():
            log.warning("servo process %d still running %g s after stop: terminating", self._process.pid, timeout)
            self._process.terminate()
            self._process.join(1.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(1.0)
        self._exited.wait(1.0)  # the reader has the final report once the pipe ends

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive() and not self._exited.is_set()

    @property
    def pid(self) -> int | None:
        return None if self._process is None else int(self._process.pid)

    # ----------------------------------------------------- the servo's face
    @property
    def braking(self) -> bool:
        return self._braking

    @braking.setter
    def braking(self, value: bool) -> None:
        self._braking = value
        self._publish()

    def require_centre(self, why: str) -> None:
        self._centre_reason = why
        self._centre_requests += 1
        self._publish()

    @property
    def outbox(self) -> Outbox | None:
        return self.command_box.outbox()

    @property
    def last_tick(self) -> float:
        out = self.outbox
        return out.last_tick if out is not None else -math.inf

    @property
    def engaged(self) -> bool:
        out = self.outbox
        return out is not None and out.engaged

    @property
    def centred(self) -> bool:
        out = self.outbox
        return out is not None and out.centred

    @property
    def operator_progress(self) -> tuple[tuple[int, ...], bool] | None:
        """The child's operator's (reached targets, done), if it reports them."""
        out = self.outbox
        return None if out is None else out.progress

    # ------------------------------------------------------------- threads
    def _publish(self) -> None:
        snap = self.vehicle_box.snapshot()
        status = self.link_status
        p, v = snap.position, snap.velocity
        inbox = Inbox(
            (float(p[0]), float(p[1]), float(p[2])), (float(v[0]), float(v[1]), float(v[2])), snap.yaw,
            snap.received, snap.mode, snap.armed, snap.landed_state, snap.accuracy, self.vehicle_box.last_message,
            status.connected, status.ever_connected, status.sender_alive, self.is_offboard(),
            self.placement_box.get(), self._braking, self._centre_requests, self._centre_reason, self._stopping,
        )  # fmt: skip
        with self._publish_lock:  # one writer at a time
            self._inbox.write(inbox)
            if self._sensor_slot is not None and self.sensor_box is not None:
                obstacles = self.sensor_box.get()
                if obstacles is not None and obstacles.seq != self._sensor_seq:
                    self._sensor_seq = obstacles.seq
                    self._sensor_slot.write(obstacles)

    def _publish_loop(self) -> None:
        while not self._exited.is_set():
            self._publish()
            self._ping_watchdog(time.monotonic())
            time.sleep(_PUBLISH_PERIOD_S)

    def _ping_watchdog(self, now: float) -> None:
        """WATCHDOG=1 while the child ticks and the setpoint sender is alive."""
        interval = self.watchdog_interval_s
        if self.notifier is None or interval is None or now - self._last_watchdog < interval / 3.0:
            return
        if now - self.last_tick > interval / 2.0 or now - self.link_status.sender_alive > interval / 2.0:
            return
        self.notifier.watchdog()
        self._last_watchdog = now

    def _read_messages(self) -> None:
        connection = self._connection
        try:
            while True:
                try:
                    message = pickle.loads(connection.recv_bytes())
                except (EOFError, OSError):
                    break
                self._handle(message)
        finally:
            code = self._process.exitcode if self._process is not None else None
            if self.error is None and not self._stopping:
                self._process.join(0.5)
                code = self._process.exitcode
                self.error = RuntimeError(f"servo process ended on its own (exit code {code})")
            self._exited.set()

    def _handle(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "event":
            self.events.append((message[1], message[2], message[3]))
        elif kind == "telemetry":
            if self.on_telemetry is not None:
                try:
                    self.on_telemetry(message[1])
                except Exception:
                    log.warning("servo process: publishing a telemetry row failed", exc_info=True)
        elif kind == "engage":
            if self.on_engage is not None:
                self.on_engage()
        elif kind == "ready":
            self.scheduling = list(message[1])
            self._ready.set()
        elif kind == "stats":
            stats = self.stats
            stats._summary = dict(message[1])
            stats.faults = collections.Counter(message[2])
            stats.min_barrier = float(message[3])
            self.scheduling = list(message[4])
            stats.dropped_rows, stats.torn_reads = int(message[5]), int(message[6])
        elif kind == "exit" and message[1] is not None:
            self.error = RuntimeError(f"servo process: {message[1]}")
