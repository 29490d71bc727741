"""The haptic servo loop: a dedicated thread at the servo rate (1 kHz by default).

Each tick: read the stylus, check every fault source, bring the vehicle state into the map
frame (:class:`~companion.placement.MapPlacement`) and predict it over the autopilot's dead
time (:class:`~companion.vehicle_model.SetpointHistory`), set the CBF margin from the
estimator's reported accuracy, run the pure :class:`~companion.controller.TeleopController`,
write the force, publish the command (back in the vehicle's local frame) for the setpoint
sender, and ping systemd's watchdog. The loop never waits on network I/O: vehicle state
comes from a :class:`~companion.service.state.VehicleBox`, commands go out through a
:class:`~companion.service.state.CommandBox`.

Faults (any one: force to zero on that tick, zero-velocity command, one event when it
starts; flying resumes only after the stylus has been back in the dead-zone): no fresh
stylus sample within ``device_stale_s``; a non-finite sample (the driver rejects it); a
stylus outside the device workspace; the vehicle state older than ``state_stale_s``; the
link down; a tick that came ``stall_s`` late (the loop itself stalled); no usable
estimator accuracy, or one that asks for more margin than ``estimator.max_margin_m``.
Waiting states (no telemetry yet, no position yet, map not placed yet) hold the same way
but are not faults. A filter that cannot certify its command (``relaxed``/``fallback``)
in ``filter``/``both`` mode is reported once when it starts and once when it ends (with
how many ticks it lasted); the braking or least-violating command it gives is flown.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from companion.controller import ControlOutput, Engagement, TeleopController, VehicleSample
from companion.placement import MapPlacement
from companion.service.config import ControlConfig, EstimatorConfig, SafetyConfig
from companion.service.realtime import lock_memory, promote_current_thread, set_gil_switch_interval
from companion.service.sdnotify import Notifier
from companion.service.sensors import discs_to_map
from companion.service.state import (
    Accuracy,
    CommandBox,
    LinkStatus,
    PlacementBox,
    SetpointCommand,
    VehicleTelemetry,
)
from companion.vehicle_model import DisturbanceObserver, SetpointHistory, VelocityResponse, estimator_margin
from drivers.errors import DeviceConnectionError, DeviceError, DeviceTimeoutError, ProtocolError

__all__ = ["EngageGesture", "ServoLoop", "ServoStats", "TickRecord", "margin_for"]

log = logging.getLogger("haptic_cbf.servo")

_SPRINGS_CENTRING = 15.0  # N/m, the paper's light centring spring (render_springs)
_SPRINGS_PLANE = 300.0  # N/m, plane constraint at the workspace centre height
_SPRINGS_PLANE_DAMPING = 2.0  # N s/m


class SensorSource(Protocol):
    """Where the range-sensor barriers come from (:class:`~companion.service.sensors.SensorBox`)."""

    def get(self) -> Any: ...


class VehicleSource(Protocol):
    """Where the loop reads the vehicle from: a :class:`VehicleBox`, or the servo process's view."""

    last_message: float  #: monotonic s of the newest telemetry of any kind

    def snapshot(self) -> VehicleTelemetry: ...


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
    max_port_energy_j: float = -math.inf  #: the passivity observer's largest E while engaged (J)
    pc_ticks: int = 0  #: engaged ticks on which the passivity controller added damping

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
            "periods_over_2ms": float(np.count_nonzero(periods > 2e-3)),
            "periods_over_3ms": float(np.count_nonzero(periods > 3e-3)),
            "period_max_tick": float(np.argmax(periods) + 1),
            "filter_p50_us": float(np.percentile(self.filter_values(), 50) * 1e6),
            "filter_p99_us": float(np.percentile(self.filter_values(), 99) * 1e6),
            "port_energy_max_mj": float(self.max_port_energy_j * 1e3) if math.isfinite(self.max_port_energy_j) else 0.0,
            "passivity_ticks": float(self.pc_ticks),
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
        vehicle_box: VehicleSource,
        command_box: CommandBox,
        link_status: LinkStatus,
        control: ControlConfig,
        safety: SafetyConfig,
        *,
        placement_box: PlacementBox | None = None,
        estimator: EstimatorConfig | None = None,
        response: VelocityResponse | None = None,
        notifier: Notifier | None = None,
        watchdog_interval_s: float | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
        before_tick: Callable[[], None] | None = None,
        sensors: SensorSource | None = None,
        scan_stale_s: float = 0.3,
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
        self.before_tick = before_tick  #: called first in every tick (the servo process reads its inbox)
        self.clock = clock
        self.placement_box = placement_box
        #: range-sensor barriers (sensors modes): their discs go to the filter, their age is checked
        self.sensors = sensors
        self.scan_stale_s = float(scan_stale_s)
        self._sensor_seq = -1
        self._sensor_placement: MapPlacement | None = None
        self.sensor_discs = 0  #: sensor barriers in force
        self.sensor_virtual = 0  #: of which placed for unknown bearings
        self.estimator = estimator or EstimatorConfig()
        self.response = response
        self.history = SetpointHistory(256)
        self.disturbance = DisturbanceObserver()
        self._dob_sample = -math.inf  #: telemetry time the observer last saw
        # compile the prediction kernel now, not on the first tick that needs it (~0.3 s)
        self.history.predict((0.0, 0.0), (0.0, 0.0), 0.0, 0.1, response or VelocityResponse())
        self.margin_m = 0.0  #: the estimator margin (m) in force
        #: set on the way out: the command is the CBF's stop (TeleopController.stop_command)
        #: and the force zero, whatever the operator does
        self.braking = False
        self._filter_trouble: str | None = None
        self._filter_trouble_ticks = 0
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
        self._last_springs: tuple[float, float, float] = (0.0, 0.0, 0.0)
        #: what the servo thread got: scheduling, memory locking, GIL interval (set by start)
        self.scheduling: list[str] = []
        safety_config = getattr(device, "safety_config", None)
        #: N/s: the driver's slew limit (the passivity controller allows for it)
        self._max_force_rate = float(getattr(safety_config, "max_force_rate", math.inf))
        self._last_watchdog = -math.inf
        workspace = getattr(getattr(device, "capabilities", None), "workspace", None)
        self._workspace = workspace
        self.last_output: ControlOutput | None = None

    # ---------------------------------------------------------------- thread
    def prepare(self) -> list[str]:
        """Lock memory and set the GIL switch interval as configured; returns what it got
        (the start of ``scheduling``)."""
        control = self.control
        self.scheduling = [lock_memory(control.lock_memory), set_gil_switch_interval(control.gil_switch_interval_s)]
        return self.scheduling

    def start(self) -> None:
        """Start the 1 kHz thread (real-time where permitted: :mod:`companion.service.realtime`);
        ``scheduling`` then says what it got."""
        self.prepare()
        started = threading.Event()
        self._thread = threading.Thread(target=self.run, args=(started,), name="servo", daemon=True)
        self._thread.start()
        started.wait(1.0)

    def request_stop(self) -> None:
        """Ask the loop to end after the current tick (thread-safe, returns at once)."""
        self._stop.set()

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

    @property
    def engaged(self) -> bool:
        """Operator commands flow (the engagement interlock)."""
        return self.engagement.engaged

    @property
    def centred(self) -> bool:
        """The stylus was in the dead-zone on the last tick that ran the controller."""
        out = self.last_output
        return out is not None and out.in_dead_zone

    @property
    def last_sample(self) -> Any:
        """The newest stylus sample (None before the first)."""
        return self._last_sample

    def require_centre(self, why: str) -> None:
        """Disengage; flying resumes only after the stylus has been back in the dead-zone."""
        self.engagement.require_centre(why)

    def run(self, started: threading.Event | None = None) -> None:
        """The loop, in the calling thread, until :meth:`request_stop` (SCHED_FIFO where
        permitted); any exception ends it with ``error`` set and the outputs zeroed."""
        self.scheduling.insert(0, "servo thread " + promote_current_thread(self.control.realtime_priority))
        if started is not None:
            started.set()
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
        if self.before_tick is not None:
            self.before_tick()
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
        placement = self.placement_box.get() if self.placement_box is not None else _IDENTITY
        if fault is None:
            if not self.link_status.ever_connected:
                fault = _WAITING_FOR_VEHICLE
            elif not self.link_status.connected or now - self.vehicle_box.last_message > safety.link_timeout_s:
                fault = "link lost"
            elif not math.isfinite(telemetry.position[0]):
                fault = _WAITING_FOR_POSITION
            elif state_age > safety.state_stale_s:
                fault = f"vehicle state stale ({state_age * 1e3:.0f} ms old)"
            elif placement is None:
                fault = _WAITING_FOR_PLACEMENT
        if self.sensors is not None:
            fault = self._update_sensors(now, placement, fault)
        margin, estimator_problem = self._estimator_margin(telemetry, now, period)
        if fault is None and estimator_problem is not None:
            fault = estimator_problem
        output: ControlOutput | None = None
        vehicle: VehicleSample | None = None
        in_dead_zone = False
        filter_time = 0.0
        if stylus is not None and math.isfinite(telemetry.position[0]) and placement is not None:
            vehicle = self._vehicle_in_map(telemetry, placement, now)
            port_period = min(max(period, 1e-4), 0.05)  # s: what the force is held for, bounded
            if math.isfinite(margin):
                self.controller.filter.set_extra_margin(min(margin, self.estimator.max_margin_m))
            output = self.controller.step(
                np.asarray(stylus.position), bool(stylus.buttons & 1), bool(stylus.buttons & 2), vehicle,
                stylus_velocity=stylus.velocity, period_s=port_period,
                applied_force=self._applied_law_force(stylus), max_force_step=self._max_force_rate * port_period,
            )  # fmt: skip
            in_dead_zone = output.in_dead_zone
            filter_time = output.filter.solve_time_s
            if output.filter.barrier_table.shape[0]:
                self.stats.min_barrier = min(self.stats.min_barrier, output.filter.min_barrier)
        was_engaged = self.engagement.engaged
        engaged = self.engagement.update(fault, in_dead_zone)
        self._report_filter(now, output, engaged)
        kind = _fault_kind(fault)
        if kind != self._last_fault:
            if fault in _WAITING:  # start-up, not a failure: held safe, not counted
                self._event(now, "info", f"{fault} (force zero, no setpoints flown)")
            elif fault is not None:
                self.stats.faults[kind or "fault"] += 1
                self._event(now, "error", f"fault: {fault}")
            elif self._last_fault is not None and self._last_fault not in _WAITING:
                self._event(now, "info", "fault cleared; centre the stylus to fly again")
            self._last_fault = kind
        if engaged and not was_engaged:
            self._event(now, "info", "engaged")
            self.controller.reset_port()  # the device port starts from rest
        force = (0.0, 0.0, 0.0)
        if engaged and output is not None and was_engaged:
            self.stats.max_port_energy_j = max(self.stats.max_port_energy_j, output.port_energy_j)
            self.stats.pc_ticks += output.pc_damping > 0.0
        if engaged and output is not None and not self.braking:
            force = (float(output.force_device[0]), float(output.force_device[1]), float(output.force_device[2]))
        springs = (0.0, 0.0, 0.0)
        if self.control.render_springs and stylus is not None:
            springs = _paper_springs(stylus.position, stylus.velocity)
            force = _add(force, springs)
        self._last_springs = springs
        try:
            if fault is not None and self.device.connected:
                self.device.zero_force()
            elif self.device.connected:
                self.device.command_force(force)
        except DeviceError as exc:
            self._event(now, "error", f"force write failed: {exc}")
        north = east = yaw_rate = 0.0
        if self.braking:
            if vehicle is not None and placement is not None and fault is None:
                stop = self.controller.stop_command(vehicle)
                north, east = placement.vector_to_local(float(stop[0]), float(stop[1]))
        elif engaged and output is not None and placement is not None:
            north, east = placement.vector_to_local(
                float(output.velocity_setpoint[0]), float(output.velocity_setpoint[1])
            )
            yaw_rate = float(output.yaw_rate)
        command = SetpointCommand(north, east, yaw_rate, engaged and output is not None, now, self._last_sample_time)
        self.command_box.put(command)
        if now - self.history.last_time >= _HISTORY_INTERVAL_S:
            self.history.record(now, north, east)
        self.last_output = output
        self.stats.add(period, filter_time)
        self._last_tick = now
        self._ping_watchdog(now)
        record = TickRecord(now, period, vehicle, output, engaged, fault, force)
        if self.on_tick is not None:
            self.on_tick(record)
        return record

    def _update_sensors(self, now: float, placement: MapPlacement | None, fault: str | None) -> str | None:
        """Hand new sensor discs to the filter (in the map frame) and check the scan's age."""
        assert self.sensors is not None
        obstacles = self.sensors.get()
        if obstacles is None or not math.isfinite(obstacles.received):
            return fault or _WAITING_FOR_SCAN
        if placement is not None and (obstacles.seq != self._sensor_seq or placement is not self._sensor_placement):
            self._sensor_seq = obstacles.seq
            self._sensor_placement = placement
            self.controller.filter.set_sensor_discs(discs_to_map(obstacles.discs, placement))
            self.sensor_discs = int(obstacles.discs.shape[0])
            self.sensor_virtual = int(obstacles.virtual)
        age = now - obstacles.received
        if fault is None and age > self.scan_stale_s:
            return f"range scan stale ({age * 1e3:.0f} ms old)"
        return fault

    def _applied_law_force(self, stylus: Any) -> tuple[float, float, float] | None:
        """What the device applied over the last period of the force law's output (N): its
        report less the paper's springs rendered with it (the passivity observer books the
        law's port, not the springs')."""
        applied = getattr(stylus, "force", None)
        if applied is None:
            return None
        s = self._last_springs
        return (applied[0] - s[0], applied[1] - s[1], applied[2] - s[2])

    def _vehicle_in_map(self, telemetry: VehicleTelemetry, placement: MapPlacement, now: float) -> VehicleSample:
        """The vehicle in the map frame, predicted to when a command decided now takes effect."""
        p, v = telemetry.position, telemetry.velocity
        b = (0.0, 0.0)
        if self.response is not None:
            if telemetry.received != self._dob_sample:
                self._dob_sample = telemetry.received
                acting = self.history.acting(telemetry.received - self.response.delay_s)
                if acting is not None:
                    self.disturbance.update(telemetry.received, (v[0], v[1]), acting, self.response)
            b = self.disturbance.value
            (pn, pe), (vn, ve) = self.history.predict(
                (p[0], p[1]), (v[0], v[1]), telemetry.received, now + self.response.delay_s, self.response, b
            )
        else:
            age = max(0.0, now - telemetry.received)
            pn, pe, vn, ve = p[0] + v[0] * age, p[1] + v[1] * age, v[0], v[1]
        mn, me = placement.to_map(pn, pe)
        mvn, mve = placement.vector_to_map(vn, ve)
        mb = placement.vector_to_map(b[0], b[1])
        return VehicleSample(np.array((mn, me)), np.array((mvn, mve)), placement.yaw_to_map(telemetry.yaw), mb)

    def _estimator_margin(self, telemetry: VehicleTelemetry, now: float, period: float) -> tuple[float, str | None]:
        """The CBF margin (m) for the estimator's accuracy, rising at most 1 m/s, and the
        problem with the estimator if there is one."""
        target, problem = margin_for(telemetry.accuracy, now, self.estimator, self.controller.params.cbf.p)
        if target > self.margin_m:
            self.margin_m = min(target, self.margin_m + _MARGIN_RISE_MPS * max(period, self.period))
        else:
            self.margin_m = target
        return (self.margin_m if problem is None else target), problem

    def _report_filter(self, now: float, output: ControlOutput | None, engaged: bool) -> None:
        """Edge-triggered filter events (filter/both mode): one when trouble starts, one when it ends."""
        trouble = None
        if output is not None and output.filter_fault and self.controller.mode.value != "feedback":
            trouble = output.filter.status.value
        if trouble == self._filter_trouble:
            if trouble is not None:
                self._filter_trouble_ticks += 1
            return
        if self._filter_trouble is not None:
            self._event(
                now, "info", f"filter: {self._filter_trouble} for {self._filter_trouble_ticks} ticks, now certified"
            )
        if trouble is not None and output is not None:
            self.stats.faults[f"filter {trouble}"] += 1
            detail = f" ({output.filter.detail})" if output.filter.detail else ""
            self._event(
                now, "warning", f"filter fault: {trouble}{detail}; flying its least-violating / braking command"
            )
        self._filter_trouble = trouble
        self._filter_trouble_ticks = 1 if trouble is not None else 0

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


class EngageGesture:
    """Both stylus buttons held for ``hold_s`` (s) with the stylus centred: engage. Fires
    once per hold; releasing either button re-arms it."""

    def __init__(self, hold_s: float = 1.0) -> None:
        self.hold_s = hold_s
        self._since = math.inf

    def update(self, buttons: int, centred: bool, now: float) -> bool:
        """Feed one tick (button bits, stylus in the dead-zone, monotonic s); True when it fires."""
        if (buttons & 3) != 3:
            self._since = math.inf
            return False
        if not centred:
            return False
        if not math.isfinite(self._since):
            self._since = now
            return False
        if now - self._since >= self.hold_s:
            self._since = math.inf
            return True
        return False


#: Waiting states: held safe like faults, but neither counted nor logged as errors.
_WAITING_FOR_VEHICLE = "waiting for vehicle telemetry"
_WAITING_FOR_POSITION = "waiting for the vehicle's position estimate"
_WAITING_FOR_PLACEMENT = "waiting for the map to be placed (engage)"
_WAITING_FOR_SCAN = "waiting for the first range scan"
_WAITING = frozenset({_WAITING_FOR_VEHICLE, _WAITING_FOR_POSITION, _WAITING_FOR_PLACEMENT, _WAITING_FOR_SCAN})
_IDENTITY = MapPlacement()
#: Setpoints are recorded for the prediction at most this often (s).
_HISTORY_INTERVAL_S = 0.01
#: The estimator margin rises at most this fast (m/s): a jump would be a step in the CBF.
_MARGIN_RISE_MPS = 1.0


def margin_for(accuracy: Accuracy, now: float, config: EstimatorConfig, p: float) -> tuple[float, str | None]:
    """The estimator margin (m) for ``accuracy`` as of ``now`` and the problem that makes it
    unusable (None if it is usable): not reported (and nothing configured), unhealthy, or
    needing more than ``config.max_margin_m``."""
    fresh = now - accuracy.received <= config.stale_s
    if fresh and not accuracy.healthy:
        return math.inf, f"estimator unhealthy: {accuracy.problem}"
    sigma_p = (
        accuracy.position_sigma_m if fresh and math.isfinite(accuracy.position_sigma_m) else config.position_sigma_m
    )
    sigma_v = (
        accuracy.velocity_sigma_mps
        if fresh and math.isfinite(accuracy.velocity_sigma_mps)
        else config.velocity_sigma_mps
    )
    if sigma_p is None:
        why = f"none for {now - accuracy.received:.1f} s" if math.isfinite(accuracy.received) else "none yet"
        return math.inf, f"estimator accuracy not reported ({accuracy.source or 'no accuracy message'}: {why})"
    margin = estimator_margin(sigma_p, sigma_v or 0.0, p, config.k_sigma)
    if margin > config.max_margin_m:
        source = accuracy.source if fresh and math.isfinite(accuracy.position_sigma_m) else "configured"
        return margin, (
            f"estimator accuracy too poor for the lane: {source} position {sigma_p:.2f} m, velocity "
            f"{sigma_v or 0.0:.2f} m/s (1 sigma) needs {margin:.2f} m of CBF margin, more than "
            f"estimator.max_margin_m = {config.max_margin_m:g} m"
        )
    return margin, None


def _fault_kind(fault: str | None) -> str | None:
    """The fault's kind without its measured detail ("device stale: ... 40 ms" -> "device stale")."""
    if fault is None or fault in _WAITING:
        return fault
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
