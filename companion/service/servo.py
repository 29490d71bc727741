"""The haptic servo loop: a dedicated thread at the servo rate (1 kHz by default).

Each tick: read the stylus, check every fault source, run the pure
:class:`~companion.controller.TeleopController`, write the force, publish the command for
the setpoint sender, and ping systemd's watchdog. The loop never waits on network I/O:
vehicle state comes from a :class:`~companion.service.state.VehicleBox`, commands go out
through a :class:`~companion.service.state.CommandBox`.

Faults (any one: force to zero on that tick, zero-velocity command, event; flying
resumes only after the stylus has been back in the dead-zone): no fresh stylus sample
within ``device_stale_s``; a non-finite sample (the driver rejects it); a stylus outside
the device workspace; the vehicle state older than ``state_stale_s`` or missing; the
link down; a tick that came ``stall_s`` late (the loop itself stalled); a filter fault
in ``filter``/``both`` mode only flags an event (the braking command is already safe).
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.controller import ControlOutput, Engagement, TeleopController, VehicleSample
from companion.service.config import ControlConfig, SafetyConfig
from companion.service.sdnotify import Notifier
from companion.service.state import CommandBox, LinkStatus, SetpointCommand, VehicleBox
from drivers.errors import DeviceConnectionError, DeviceError, DeviceTimeoutError, ProtocolError

__all__ = ["ServoLoop", "ServoStats", "TickRecord"]

log = logging.getLogger("haptic_cbf.servo")

_SPRINGS_CENTRING = 15.0  # N/m, the paper's light centring spring (render_springs)
_SPRINGS_PLANE = 300.0  # N/m, plane constraint at the workspace centre height
_SPRINGS_PLANE_DAMPING = 2.0  # N s/m


@dataclass
class ServoStats:
    """Loop statistics (s), kept in preallocated rings."""

    capacity: int = 1 << 20
    periods: np.ndarray = field(init=False)
    filter_times: np.ndarray = field(init=False)
    count: int = 0
    faults: collections.Counter[str] = field(default_factory=collections.Counter)
    min_barrier: float = math.inf
    overruns: int = 0

    def __post_init__(self) -> None:
        self.periods = np.zeros(self.capacity)
        self.filter_times = np.zeros(self.capacity)

    def add(self, period: float, filter_time: float) -> None:
        i = self.count % self.capacity
        self.periods[i] = period
        self.filter_times[i] = filter_time
        self.count += 1

    def period_values(self) -> np.ndarray:
        n = min(self.count, self.capacity)
        return self.periods[1:n] if n > 1 else self.periods[:0]

    def filter_values(self) -> np.ndarray:
        return self.filter_times[: min(self.count, self.capacity)]

    def summary(self) -> dict[str, float]:
        periods = self.period_values()
        if periods.size == 0:
            return {"ticks": float(self.count)}
        return {
            "ticks": float(self.count),
            "rate_hz": float(1.0 / periods.mean()),
            "period_p50_ms": float(np.percentile(periods, 50) * 1e3),
            "period_p99_ms": float(np.percentile(periods, 99) * 1e3),
            "period_max_ms": float(periods.max() * 1e3),
            "filter_p50_us": float(np.percentile(self.filter_values(), 50) * 1e6),
            "filter_p99_us": float(np.percentile(self.filter_values(), 99) * 1e6),
        }


@dataclass(slots=True)
class TickRecord:
    """What one tick saw and did (handed to telemetry)."""

    t: float
    period: float
    vehicle: VehicleSample | None
    output: ControlOutput | None
    engaged: bool
    fault: str | None
    force_device: tuple[float, float, float]


class ServoLoop:
    """Runs :meth:`tick` at ``control.servo_rate_hz`` in its own thread until stopped."""

    def __init__(
        self,
        device: Any,
        controller: TeleopController,
        vehicle_box: VehicleBox,
        command_box: CommandBox,
        link_status: LinkStatus,
        control: ControlConfig,
        safety: SafetyConfig,
        *,
        notifier: Notifier | None = None,
        watchdog_interval_s: float | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.device = device
        self.controller = controller
        self.vehicle_box = vehicle_box
        self.command_box = command_box
        self.link_status = link_status
        self.control = control
        self.safety = safety
        self.notifier = notifier
        self.watchdog_interval_s = watchdog_interval_s
        self.on_tick = on_tick
        self.clock = clock
        self.period = 1.0 / control.servo_rate_hz
        self.engagement = Engagement()
        self.stats = ServoStats()
        self.events: collections.deque[tuple[float, str, str]] = collections.deque(maxlen=1000)
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_sample_time = -math.inf
        self._last_sample: Any = None
        self._last_fault: str | None = None
        self._last_tick = -math.inf
        self._last_watchdog = -math.inf
        workspace = getattr(getattr(device, "capabilities", None), "workspace", None)
        self._workspace = workspace
        self.last_output: ControlOutput | None = None

    # ---------------------------------------------------------------- thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="servo", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def last_tick(self) -> float:
        """Monotonic time of the last completed tick (s)."""
        return self._last_tick

    def _run(self) -> None:
        next_deadline = self.clock()
        try:
            while not self._stop.is_set():
                self.tick()
                next_deadline += self.period
                now = self.clock()
                if now > next_deadline + self.period:
                    self.stats.overruns += 1
                    next_deadline = now  # do not try to catch up after a stall
                else:
                    delay = next_deadline - now
                    if delay > 0:
                        time.sleep(delay)
        except BaseException as exc:  # the service notices and fails safe
            self.error = exc
            log.exception("servo loop died")
        finally:
            self._zero_outputs()

    def _zero_outputs(self) -> None:
        self.command_box.put(SetpointCommand(0.0, 0.0, 0.0, False, self.clock()))
        try:
            self.device.zero_force()
        except Exception:  # the device may be gone; nothing else to do here
            log.warning("could not zero the device force on exit", exc_info=True)

    # ------------------------------------------------------------------ tick
    def _event(self, now: float, level: str, text: str) -> None:
        self.events.append((now, level, text))

    def tick(self) -> TickRecord:
        """One servo period (public for lockstep tests)."""
        now = self.clock()
        period = now - self._last_tick if math.isfinite(self._last_tick) else self.period
        fault: str | None = None
        safety = self.safety
        if period > safety.stall_s:
            fault = f"servo loop stalled for {period * 1e3:.0f} ms"
        sample = None
        try:
            sample = self.device.read(timeout=min(self.period, 0.002))
            self._last_sample = sample
            self._last_sample_time = self.clock()
        except DeviceTimeoutError:
            pass
        except ProtocolError as exc:
            fault = fault or f"invalid device sample: {exc}"
        except DeviceConnectionError as exc:
            fault = fault or f"device disconnected: {exc}"
        except DeviceError as exc:
            fault = fault or f"device fault: {exc}"
        sample_age = now - self._last_sample_time
        if fault is None and sample_age > safety.device_stale_s:
            fault = f"device stale: no fresh sample for {sample_age * 1e3:.0f} ms"
        stylus = self._last_sample
        if fault is None and stylus is not None and self._workspace is not None:
            lo, hi = self._workspace
            m = safety.workspace_margin_m
            if any(not (lo[i] - m <= stylus.position[i] <= hi[i] + m) for i in range(3)):
                fault = "stylus outside the device workspace"
        telemetry = self.vehicle_box.snapshot()
        state_age = now - telemetry.received
        if fault is None:
            if not self.link_status.ever_connected:
                fault = _WAITING_FOR_VEHICLE
            elif not self.link_status.connected or now - self.vehicle_box.last_message > safety.link_timeout_s:
                fault = "link lost"
            elif not math.isfinite(telemetry.position[0]):
                fault = "no vehicle state yet"
            elif state_age > safety.state_stale_s:
                fault = f"vehicle state stale ({state_age * 1e3:.0f} ms old)"
        output: ControlOutput | None = None
        vehicle: VehicleSample | None = None
        in_dead_zone = False
        filter_time = 0.0
        if stylus is not None and math.isfinite(telemetry.position[0]):
            position, velocity = telemetry.predicted(now)
            vehicle = VehicleSample(position, velocity, telemetry.yaw)
            output = self.controller.step(
                np.asarray(stylus.position), bool(stylus.buttons & 1), bool(stylus.buttons & 2), vehicle
            )
            in_dead_zone = output.in_dead_zone
            filter_time = output.filter.solve_time_s
            if output.filter_fault and self.controller.mode.value != "feedback":
                self._event(now, "warning", f"filter fault: {output.filter.status.value} {output.filter.detail}")
            if output.filter.barrier_table.shape[0]:
                self.stats.min_barrier = min(self.stats.min_barrier, output.filter.min_barrier)
        was_engaged = self.engagement.engaged
        engaged = self.engagement.update(fault, in_dead_zone)
        kind = _fault_kind(fault)
        if kind != self._last_fault:
            if fault == _WAITING_FOR_VEHICLE:  # start-up, not a failure: held safe, not counted
                self._event(now, "info", "waiting for vehicle telemetry (force zero, no setpoints flown)")
            elif fault is not None:
                self.stats.faults[kind or "fault"] += 1
                self._event(now, "error", f"fault: {fault}")
            elif self._last_fault is not None:
                self._event(now, "info", "fault cleared; centre the stylus to fly again")
            self._last_fault = kind
        if engaged and not was_engaged:
            self._event(now, "info", "engaged")
        force = (0.0, 0.0, 0.0)
        if engaged and output is not None:
            force = (float(output.force_device[0]), float(output.force_device[1]), float(output.force_device[2]))
        if self.control.render_springs and stylus is not None:
            force = _add(force, _paper_springs(stylus.position, stylus.velocity))
        try:
            if fault is not None and self.device.connected:
                self.device.zero_force()
            elif self.device.connected:
                self.device.command_force(force)
        except DeviceError as exc:
            self._event(now, "error", f"force write failed: {exc}")
        if engaged and output is not None:
            command = SetpointCommand(
                float(output.velocity_setpoint[0]), float(output.velocity_setpoint[1]), float(output.yaw_rate),
                True, now, self._last_sample_time,
            )  # fmt: skip
        else:
            command = SetpointCommand(0.0, 0.0, 0.0, False, now, self._last_sample_time)
        self.command_box.put(command)
        self.last_output = output
        self.stats.add(period, filter_time)
        self._last_tick = now
        self._ping_watchdog(now)
        record = TickRecord(now, period, vehicle, output, engaged, fault, force)
        if self.on_tick is not None:
            self.on_tick(record)
        return record

    def _ping_watchdog(self, now: float) -> None:
        """WATCHDOG=1 from the loop itself, and only while the setpoint sender is alive too."""
        if self.notifier is None or self.watchdog_interval_s is None:
            return
        if now - self._last_watchdog < self.watchdog_interval_s / 3.0:
            return
        if now - self.link_status.sender_alive > self.watchdog_interval_s / 2.0:
            return  # the asyncio side is hung: let systemd kill us
        self.notifier.watchdog()
        self._last_watchdog = now


#: The fault state before the vehicle link has ever delivered telemetry.
_WAITING_FOR_VEHICLE = "no telemetry yet"


def _fault_kind(fault: str | None) -> str | None:
    """The fault's kind without its measured detail ("device stale: ... 40 ms" -> "device stale")."""
    if fault is None:
        return None
    for sep in (":", " (", " for "):
        fault = fault.split(sep)[0]
    return fault


def _add(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _paper_springs(
    position: tuple[float, float, float], velocity: tuple[float, float, float]
) -> tuple[float, float, float]:
    """The paper's light centring spring (x-z plane) and plane constraint (y = 0), N."""
    x, y, z = position
    return (-_SPRINGS_CENTRING * x, -_SPRINGS_PLANE * y - _SPRINGS_PLANE_DAMPING * velocity[1], -_SPRINGS_CENTRING * z)
