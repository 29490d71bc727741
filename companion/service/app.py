"""The service: device -> servo loop -> setpoints -> autopilot, with every fail-safe.

Threads and tasks:

- the **servo loop** (:class:`~companion.service.servo.ServoLoop`, 1 kHz): stylus, CBF,
  force, the command to fly. By default in its own process, which opens the device
  (:class:`~companion.service.servo_process.ServoProcess`: shared-memory slots, and the
  systemd watchdog pinged here while its ticks are fresh); a thread of this process when
  a device or tick hook is handed in (the tests) or ``control.servo_process = false``;
- the **loop watchdog** thread (:class:`LoopWatchdog`): if the event loop stops beating
  while the service flies, it stops MAVSDK's setpoint re-send itself (MAVSDK would keep
  re-sending the last setpoint at 20 Hz); if the loop stays stuck for
  ``safety.hang_exit_s`` the process dumps its stacks and exits, and the autopilot's
  offboard-loss failsafe (made Hold at start) takes over;
- **setpoint sender** (asyncio, 50 Hz): sends the servo's latest command as a NED velocity
  setpoint; a command older than ``safety.stall_s`` (a stalled servo loop) is replaced by
  zero velocity;
- **link monitor** (20 Hz): link loss (no telemetry for ``link_timeout_s``) stops the
  setpoint re-send (``Offboard.stop``: the autopilot's own failsafe holds if the uplink is
  dead too); once the link is back the service commands Hold explicitly (PX4 would
  otherwise return to OFFBOARD by itself the moment setpoints resume) and waits for the
  operator;
- **mode monitor** (20 Hz): the vehicle leaving offboard on its own (failsafe, pilot
  take-over) ends hand control; the service does not fight the autopilot's choice;
- **flight task**: on engagement (config ``auto_engage``, or both stylus buttons held for
  1 s with the stylus centred): link, health, every stream, the estimator settled, the
  map placed and the vehicle fitting in it, take-off (or, already airborne, resume),
  priming, offboard, and the mode checked on the vehicle. A refusal leaves the vehicle
  on the ground or holding and waits for the next engagement.

Every way out (stop, SIGTERM/SIGINT, a timeout, an exception, a lost link) ends with
zero force, the re-send stopped, and the vehicle reported holding (PX4 Hold, ArduPilot
BRAKE) or landing within ``safety.hold_timeout_s``; an unexpected exception returns exit
code 1 so systemd restarts the service, which then resumes at the interlock.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import faulthandler
import gc
import json
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.controller import CommandMode, TeleopController
from companion.errors import DeviceError, EngageRefusedError, HapticCbfError, LinkError
from companion.maps import Map, load_map
from companion.placement import MapPlacement, check_fit
from companion.service.autopilots import AutopilotQuirks
from companion.service.config import PlacementMode, ServiceConfig
from companion.service.link import MavsdkLink, VehicleLink, in_daemon_thread
from companion.service.realtime import renice_process_threads, set_gil_switch_interval, set_threads_nice
from companion.service.sdnotify import Notifier, watchdog_interval_s
from companion.service.sensors import SCAN_MESSAGES, SensorBox, SensorFeed
from companion.service.servo import EngageGesture, ServoLoop, TickRecord, margin_for
from companion.service.servo_process import ServoProcess, ServoSpec, vehicle_in_map
from companion.service.state import CommandBox, LinkStatus, PlacementBox, VehicleBox
from companion.vehicle_model import VelocityResponse

__all__ = ["FlightPhase", "LoopWatchdog", "Service", "ServiceReport"]

log = logging.getLogger("haptic_cbf.service")

_PRIME_S = 1.2  # setpoints streamed before offboard (PX4 wants a live stream)
_ENGAGE_HOLD_S = 1.0  # both buttons held this long engages
_STREAM_GRACE_S = 3.0  # a requested stream must show up within this
_TAKEOFF_TIMEOUT_S = 40.0
_ARM_ATTEMPTS = 5
_TARGET_TOLERANCE = 0.25  # m/s: the vehicle's velocity target against the setpoints sent
_TARGET_MISMATCH_S = 0.5  # that long off: the setpoints are not arriving
_RESUME_MAX_AGE_S = 1800.0  # a saved placement older than this is not resumed
_BRAKE_S = 1.4  # at most this long of stopping under the CBF before leaving offboard (holding < 2 s)
_BRAKE_SPEED = 0.15  # m/s: slow enough to hand over to the autopilot's hold
_TASKS_STOP_S = 0.5  # s: how long a way out waits for the service's tasks before braking


class FlightPhase(enum.Enum):
    IDLE = "idle"  #: connected, waiting for the operator to engage
    PREPARING = "preparing"  #: health, streams, estimator, map placement
    TAKING_OFF = "taking_off"
    PRIMING = "priming"  #: streaming setpoints before offboard
    OFFBOARD = "offboard"  #: the operator flies
    HOLD = "hold"  #: after link loss, a failsafe, a refusal or a stop: waits for re-engagement
    LANDING = "landing"
    STOPPING = "stopping"


@dataclass
class ServiceReport:
    """What a run did (for the demo's summary and the tests)."""

    exit_code: int = 0
    reason: str = ""
    servo: dict[str, float] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)
    min_barrier: float = math.inf
    setpoints_sent: int = 0
    zero_setpoints_sent: int = 0
    stall_events: int = 0
    latency_p99_ms: float = math.nan
    latency_p50_ms: float = math.nan
    refusals: list[str] = field(default_factory=list)
    final_mode: str = ""
    events: list[tuple[float, str, str]] = field(default_factory=list)
    #: the range-sensor feed's counts (sensors modes): scans, blind, malformed by field, ...
    sensors: dict[str, Any] = field(default_factory=dict)
    #: why hand control ended while flying, in order ("link lost", "event loop stalled", ...)
    hand_control_ends: list[str] = field(default_factory=list)


class LoopWatchdog:
    """A thread that watches the event loop's heartbeat (``LinkStatus.loop_alive``).

    While offboard is active and the loop has not beaten for ``stall_s``, it stops the
    setpoint re-send itself (``link.stop_setpoints_now``) and reports it once; the service
    then treats offboard as lost. It never touches the event loop."""

    def __init__(self, link: VehicleLink, status: LinkStatus, stall_s: float, on_trip: Callable[[float], None]) -> None:
        self.link = link
        self.status = status
        self.stall_s = stall_s
        self.on_trip = on_trip
        self.tripped_at = math.nan
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loop-watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            status = self.status
            stuck = time.monotonic() - status.loop_alive
            if status.offboard and stuck > self.stall_s and not math.isfinite(self.tripped_at):
                self.tripped_at = time.monotonic()
                self.link.stop_setpoints_now()
                self.on_trip(stuck)
            elif not status.offboard:
                self.tripped_at = math.nan


class Service:
    """One companion-computer service instance. Inject ``link``, ``device`` or
    ``controller`` to test without sockets or hardware."""

    def __init__(
        self,
        config: ServiceConfig,
        *,
        link: VehicleLink | None = None,
        device: Any = None,
        controller: TeleopController | None = None,
        map: Map | None = None,
        on_tick: Callable[[TickRecord], None] | None = None,
        telemetry: Any = None,
        device_factory: Callable[[Any], Any] | None = None,
    ) -> None:
        self.config = config
        sensors = config.sensors
        self.map = map or load_map(config.map)
        if not sensors.uses_map:  # sensors mode: the map gives the frame, the start and the targets
            self.map = self.map.without_obstacles()
        self._controller_injected = controller is not None
        #: filter slots for sensor discs: the real ones and one virtual disc per unknown bearing bin
        self.sensor_capacity = sensors.max_discs + 72 if sensors.uses_sensors else 0
        self.controller = controller or TeleopController(
            self.map, config.params, config.control.condition, config.control.mode,
            sensor_capacity=self.sensor_capacity,
        )  # fmt: skip
        self.link: VehicleLink = link or MavsdkLink(
            config.vehicle.url,
            connect_timeout_s=config.vehicle.connect_timeout_s,
            command_timeout_s=config.vehicle.command_timeout_s,
        )
        self._device = device
        self._owns_device = device is None
        #: a picklable callable that opens the device in the servo process (the demo's Touch)
        self._device_factory = device_factory
        self.vehicle_box = VehicleBox()
        #: range-sensor barriers (sensors modes): the link feeds them, the servo reads them
        self.sensor_box: SensorBox | None = None
        self.sensor_feed: SensorFeed | None = None
        if sensors.uses_sensors:
            self.sensor_box = SensorBox()
            self.sensor_feed = SensorFeed(sensors, self.vehicle_box, self.sensor_box)
            self.link.scan_sink = self.sensor_feed.on_message
        self._scan_logged = -1  #: the sensor feed's last scan sent to telemetry
        self.command_box = CommandBox()
        self.placement_box = PlacementBox()
        self.link_status = LinkStatus()
        self.notifier = Notifier()
        self.telemetry = telemetry
        self._on_tick = on_tick
        self.phase = FlightPhase.IDLE
        self.servo: ServoLoop | ServoProcess | None = None
        self.watchdog: LoopWatchdog | None = None
        self.report = ServiceReport()
        self.quirks: AutopilotQuirks | None = None
        self.response: VelocityResponse | None = None
        #: the estimator settings in force (the config's, with the autopilot's assumed sigma)
        self.estimator = config.estimator
        self._engage_requested = asyncio.Event()
        self._link_up = asyncio.Event()
        self._land_requested = asyncio.Event()
        self._stop: asyncio.Event | None = None
        self._latencies = np.zeros(1 << 16)
        self._latency_count = 0
        self._yaw_setpoint = math.nan
        self._target_down = -self.map.altitude_m
        self._offboard_since = math.inf
        self._commanding = False  #: setpoints may be in MAVSDK's re-send (offboard started)
        self._hold_wanted = False
        self._hold_asked = -math.inf
        self._gesture = EngageGesture(_ENGAGE_HOLD_S)
        self._nice_before: int | None = None  #: this thread's nice before the run reniced it
        self._loop: asyncio.AbstractEventLoop | None = None
        self._watchdog_trip: float = math.nan
        #: (monotonic s, north, east) of the setpoints sent in the last seconds (local m/s)
        self._sent: collections.deque[tuple[float, float, float]] = collections.deque(maxlen=200)
        self._target_mismatch_since = math.inf

    # ------------------------------------------------------------- control
    def request_engage(self) -> None:
        """Ask for take-off / offboard (what the button gesture does)."""
        self._engage_requested.set()

    def request_land(self) -> None:
        """Leave offboard, land and disarm (``haptic-cbf run`` maps SIGUSR1 here)."""
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._land_requested.set)

    def request_stop(self) -> None:
        if self._stop is not None:
            self._stop.set()

    @property
    def device(self) -> Any:
        return self._device

    def recent_setpoints(self) -> list[tuple[float, float, float]]:
        """The setpoints sent over the last few seconds: (monotonic s, north, east m/s, local)."""
        return list(self._sent)

    def vehicle_in_map(self) -> tuple[np.ndarray, float] | None:
        """The vehicle's reported position (m) and heading (rad) in the map frame, or None
        before the map is placed or a position has arrived (what a pilot's display shows)."""
        return vehicle_in_map(self.placement_box.get(), self.vehicle_box.snapshot())

    @property
    def servo_in_process(self) -> bool:
        """The servo loop runs in its own process (``control.servo_process``, with the device
        opened there); False: a thread of this process (a device or tick hook handed in)."""
        return self.config.control.servo_process and (
            self._device_factory is not None or (self._device is None and self._on_tick is None)
        )

    def _tick_hook(self, record: TickRecord) -> None:
        sample = self.servo.last_sample if isinstance(self.servo, ServoLoop) else None
        centred = record.output is not None and record.output.in_dead_zone
        if sample is not None and self._gesture.update(sample.buttons, centred, record.t):
            self._request_engage_threadsafe()
        if self.telemetry is not None:
            self.telemetry.publish_tick(record, self)
        if self._on_tick is not None:
            self._on_tick(record)

    def _request_engage_threadsafe(self) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._engage_requested.set)

    def _start_servo(self, controller: TeleopController) -> ServoLoop | None:
        """The servo loop as configured: a :class:`ServoProcess` (left unstarted in
        ``self.servo``; None is returned) or a thread (returned unstarted)."""
        if self.servo_in_process:
            device_source = self._device_factory or dict(self.config.device)
            hub = getattr(self.telemetry, "hub", None)
            slot_bytes = 0
            if self.sensor_box is not None:  # discs, the scan's returns, pickling's overhead
                slot_bytes = self.sensor_capacity * 24 + 72 * 16 + 2048
            spec = ServoSpec(
                controller, self.config.control, self.config.safety, self.estimator, self.response, device_source,
                telemetry_period_s=getattr(hub, "record_period_s", None), sensor_slot_bytes=slot_bytes,
                scan_stale_s=self.config.sensors.stale_s,
            )  # fmt: skip
            self.servo = ServoProcess(
                spec, self.vehicle_box, self.link_status, self.placement_box,
                is_offboard=lambda: self.phase is FlightPhase.OFFBOARD, notifier=self.notifier,
                watchdog_interval_s=watchdog_interval_s(), on_engage=self._request_engage_threadsafe,
                on_telemetry=self._publish_row if self.telemetry is not None else None,
                sensor_box=self.sensor_box,
            )  # fmt: skip
            self.command_box = self.servo.command_box
            return None
        if self._device is None:
            from drivers import open_device

            self._device = open_device(self.config.device)
        servo = ServoLoop(
            self._device, controller, self.vehicle_box, self.command_box, self.link_status,
            self.config.control, self.config.safety, placement_box=self.placement_box,
            estimator=self.estimator, response=self.response, notifier=self.notifier,
            watchdog_interval_s=watchdog_interval_s(), on_tick=self._tick_hook,
            sensors=self.sensor_box, scan_stale_s=self.config.sensors.stale_s,
        )  # fmt: skip
        self.servo = servo
        return servo

    def _publish_row(self, row: tuple[Any, ...]) -> None:
        """A telemetry row from the servo process, to the hub (its reader thread)."""
        if self.telemetry is not None:
            self.telemetry.publish_row(row, self)

    # ----------------------------------------------------------------- run
    async def run(self, *, stop: asyncio.Event | None = None, duration_s: float | None = None) -> ServiceReport:
        """Run until ``stop`` is set, ``duration_s`` passes or a fault ends the run."""
        self._loop = asyncio.get_running_loop()
        self._stop = stop or asyncio.Event()
        tasks: list[asyncio.Task[None]] = []
        failure: BaseException | None = None
        heartbeat = asyncio.create_task(self._loop_heartbeat(), name="loop heartbeat")
        try:
            if not self.servo_in_process and self._device is None:
                from drivers import open_device

                self._device = open_device(self.config.device)  # a bad device fails before the link
            self.notifier.status("connecting to the autopilot")
            await self.link.connect(self.vehicle_box)
            self.link_status.autopilot = self.link.autopilot
            self.quirks = self.link.quirks
            self._event("info", f"connected to {self.link.autopilot} at {self.config.vehicle.url}")
            await self._configure_vehicle()
            controller = self.controller
            if not self._controller_injected:
                controller.response = self.response  # the identified loop of this autopilot
            # JIT compile before the 1 kHz thread needs it: seconds on a fresh install, so off
            # the event loop (its heartbeat arms the hang_exit_s dump: a fresh clone's demo
            # died here when the compile took over 5 s on a busy machine)
            await asyncio.to_thread(controller.warm_up)
            thread = self._start_servo(controller)
            self.watchdog = LoopWatchdog(self.link, self.link_status, self.config.safety.loop_stall_s, self._on_trip)
            self.watchdog.start()
            # Everything allocated so far (MAVSDK, numba, the map) is long-lived: move it out
            # of the collector's sight so full collections stay short during flight.
            gc.collect()
            gc.freeze()
            if thread is not None:
                thread.start()
            else:
                assert isinstance(self.servo, ServoProcess)
                # the sender and MAVSDK's callbacks hand the GIL over as fast as in thread mode
                set_gil_switch_interval(self.config.control.gil_switch_interval_s)
                finished, error = await in_daemon_thread(self.servo.start, "servo process start", 70.0)
                if error is not None or not finished:
                    raise DeviceError(f"servo process: {error or 'not started after 70 s'}")
                self._nice_before = os.getpriority(os.PRIO_PROCESS, 0)
                self.servo.scheduling.append(renice_process_threads(self.config.control.service_nice))
                if self.config.control.setpoint_priority > 0:
                    self.servo.scheduling.append(
                        await self.link.promote_setpoint_sender(self.config.control.setpoint_priority)
                    )
            assert self.servo is not None
            self._event("info", "servo loop: " + "; ".join(self.servo.scheduling))
            tasks = [
                asyncio.create_task(self._sender(), name="setpoint sender"),
                asyncio.create_task(self._link_monitor(), name="link monitor"),
                asyncio.create_task(self._mode_monitor(), name="mode monitor"),
                asyncio.create_task(self._flight(), name="flight"),
                asyncio.create_task(self._servo_monitor(), name="servo monitor"),
                asyncio.create_task(self._lander(), name="lander"),
            ]
            if self.config.control.auto_engage:
                self.request_engage()
            self.notifier.ready("flying by hand" if self.config.control.auto_engage else "waiting for the operator")
            waiter = asyncio.create_task(self._stop.wait(), name="stop")
            done, _ = await asyncio.wait([waiter, *tasks], timeout=duration_s, return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            for task in done:
                if task is not waiter and not task.cancelled() and task.exception() is not None:
                    failure = task.exception()
            if self.servo.error is not None:
                failure = self.servo.error
        except (HapticCbfError, OSError) as exc:
            failure = exc
        except Exception as exc:  # unexpected: fail safe, exit non-zero
            log.exception("service failed")
            failure = exc
        finally:
            await self._shutdown(tasks)
            heartbeat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await heartbeat
            if self.config.safety.hang_exit_s:
                faulthandler.cancel_dump_traceback_later()
        if failure is not None:
            self.report.exit_code = 1
            self.report.reason = f"{type(failure).__name__}: {failure}"
            self._event("critical", f"service stopping after a failure: {self.report.reason}")
        else:
            self.report.reason = self.report.reason or "stopped"
        return self.report

    async def _loop_heartbeat(self) -> None:
        """Proves the event loop alive to the watchdog thread and, with ``hang_exit_s``, to
        faulthandler (which dumps every stack and exits if the beats stop)."""
        hang = self.config.safety.hang_exit_s
        while True:
            self.link_status.loop_alive = time.monotonic()
            if hang:
                faulthandler.dump_traceback_later(hang, exit=True, file=sys.stderr)
            await asyncio.sleep(0.02)

    def _on_trip(self, stuck_s: float) -> None:
        """Loop watchdog (its own thread): the re-send is stopped; the loop learns it later."""
        self._watchdog_trip = time.monotonic()
        log.error("event loop stuck for %.0f ms while flying: setpoint re-send stopped", stuck_s * 1e3)

    # ----------------------------------------------------------- configure
    async def _configure_vehicle(self) -> None:
        """Streams, failsafe parameters and the velocity model for this autopilot."""
        quirks = self.quirks
        assert quirks is not None
        cfg = self.config.vehicle
        self.response = VelocityResponse(
            cfg.velocity_tau_s if cfg.velocity_tau_s is not None else quirks.velocity.tau_s,
            cfg.velocity_delay_s if cfg.velocity_delay_s is not None else quirks.velocity.delay_s,
        )
        est = self.config.estimator
        if est.position_sigma_m is None and quirks.assumed_sigma is not None:
            sigma_p, sigma_v = quirks.assumed_sigma
            self.estimator = replace(
                est, position_sigma_m=sigma_p, velocity_sigma_mps=est.velocity_sigma_mps or sigma_v
            )
            self._event(
                "info",
                f"{quirks.display_name} reports no metric estimator accuracy: assuming {sigma_p:g} m / "
                f"{sigma_v:g} m/s (1 sigma) while it reports a healthy solution",
            )
        for stream in quirks.streams:
            if stream.msg_id == 0:
                continue  # HEARTBEAT: always sent, at the autopilot's own rate
            rate = stream.rate_hz or cfg.telemetry_rate_hz
            try:
                result = await self.link.request_message(stream.msg_id, rate)
            except LinkError as exc:
                self._event("warning", f"requesting {stream.name} at {rate:g} Hz: {exc}")
                continue
            if result != 0:
                self._event(
                    "warning", f"{quirks.display_name} answered MAV_RESULT {result} to {stream.name} at {rate:g} Hz"
                )
        if self.sensor_feed is not None:
            sc = self.config.sensors
            self._event(
                "info",
                f"sensors mode {sc.mode!r}: barriers from OBSTACLE_DISTANCE / DISTANCE_SENSOR, kept {sc.keep_s:g} s, "
                f"unknown bearings {sc.unknown}"
                + (f" at {sc.unknown_range_m:g} m" if sc.unknown == "blocked" else "")
                + f", stale after {sc.stale_s:g} s"
                + ("" if sc.uses_map else "; the map's obstacles are not used"),
            )
            if self.link.autopilot == "ardupilot":  # ArduPilot streams nothing until asked
                try:
                    await self.link.request_message(SCAN_MESSAGES["DISTANCE_SENSOR"], 10.0)  # its proximity sectors
                except LinkError as exc:
                    self._event("warning", f"requesting DISTANCE_SENSOR at 10 Hz: {exc}")
        await self._check_failsafe_params()
        self._event(
            "info",
            f"velocity loop model: tau {self.response.tau_s:.2f} s, dead time {self.response.delay_s:.2f} s"
            f" ({'config' if cfg.velocity_tau_s is not None else quirks.display_name + ' SITL identification'})",
        )

    async def _check_failsafe_params(self) -> None:
        quirks = self.quirks
        assert quirks is not None
        loss = self.config.vehicle.offboard_loss_timeout_s
        for param in quirks.failsafe_params:
            value = await self.link.get_param(param.name, param.is_float)
            if param.ok(value, loss):
                self._event("info", f"{param.name} = {value:g}: ok ({param.meaning})")
                continue
            wanted = param.wanted(loss)
            if not self.config.vehicle.set_failsafe_params:
                raise EngageRefusedError(
                    f"{quirks.display_name} parameter {param.name} = {value:g} is unsafe for this service "
                    f"({param.meaning}); set it to {wanted:g}, or set vehicle.set_failsafe_params = true"
                )
            await self.link.set_param(param.name, wanted, param.is_float)
            readback = await self.link.get_param(param.name, param.is_float)
            if not param.ok(readback, loss):
                raise EngageRefusedError(f"{param.name}: set to {wanted:g}, but the autopilot reports {readback:g}")
            self._event("info", f"{param.name}: {value:g} -> {readback:g} ({param.meaning})")

    # ---------------------------------------------------------------- exits
    async def _shutdown(self, tasks: list[asyncio.Task[None]]) -> None:
        """Zero force, stop the re-send, leave the vehicle holding; then release everything."""
        was = self.phase
        self.phase = FlightPhase.STOPPING
        self.notifier.stopping()
        for task in tasks:
            task.cancel()
        pending: set[asyncio.Task[None]] = set()
        if tasks:  # a task that has not stopped within 0.5 s does not delay the brake
            _, pending = await asyncio.wait(tasks, timeout=_TASKS_STOP_S)
            if pending:
                names = ", ".join(sorted(t.get_name() for t in pending))
                self._event("warning", f"stopping: {names} still running {_TASKS_STOP_S:g} s after cancelling")
        with contextlib.suppress(Exception):  # the servo (if alive) brakes under the CBF on the way
            async with asyncio.timeout(self.config.safety.hold_timeout_s + 8.0):
                await self._leave_holding(was, "stopping")
        if pending:
            for task in pending:
                task.cancel()
            await asyncio.wait(pending, timeout=2.0)
        if self.servo is not None:
            self.servo.stop()
        if self._device is not None:
            with contextlib.suppress(Exception):
                self._device.zero_force()
        if self.watchdog is not None:
            self.watchdog.stop()
        with contextlib.suppress(Exception):
            async with asyncio.timeout(5.0):
                await self.link.close()
        if self.telemetry is not None:
            # flushing a recording can take seconds on a loaded machine: off the event loop,
            # so that the loop's heartbeat (and the hang exit behind it) carries on
            finished, error = await in_daemon_thread(self.telemetry.close, "telemetry close", 20.0)
            if error is not None:
                log.warning("telemetry close failed", exc_info=error)
            if not finished:
                log.warning("telemetry close still running after 20 s: left behind")
        if self._owns_device and self._device is not None:
            with contextlib.suppress(Exception):
                self._device.close()
        if self.servo is not None:
            self.report.servo = self.servo.stats.summary()
            self.report.faults = dict(self.servo.stats.faults)
            self.report.min_barrier = self.servo.stats.min_barrier
            self.report.events.extend(self.servo.events)
        if self.sensor_feed is not None:
            self._drain_sensor_events()
            st = self.sensor_feed.stats
            self.report.sensors = {
                "scans": st.scans, "blind": st.blind, "skipped": st.skipped, "unplaced": st.unplaced,
                "out_of_range_sectors": st.out_of_range, "malformed": dict(st.malformed),
                "memory": len(self.sensor_feed.memory), "memory_dropped": self.sensor_feed.memory.dropped,
            }  # fmt: skip
        self.report.setpoints_sent = self.link_status.setpoints_sent
        self.report.zero_setpoints_sent = self.link_status.zero_setpoints_sent
        self.report.final_mode = self.vehicle_box.snapshot().mode
        n = min(self._latency_count, len(self._latencies))
        if n:
            self.report.latency_p50_ms = float(np.percentile(self._latencies[:n], 50) * 1e3)
            self.report.latency_p99_ms = float(np.percentile(self._latencies[:n], 99) * 1e3)
        self.report.events.sort(key=lambda e: e[0])
        self.notifier.close()
        if self._nice_before is not None:  # this process may go on (a demo, a test): as it was
            set_threads_nice(self._nice_before)

    async def _brake(self) -> None:
        """Stop under the CBF before handing over (at most ``_BRAKE_S``), while the link is up
        and offboard is active: the servo's stop command (the operator's command taken as
        zero and filtered: near a wall it backs off, where a zero setpoint would let PX4's
        velocity loop coast on for a second), or zero velocity if the servo is gone. Ends
        when the vehicle has been slow for 0.3 s."""
        if not (self._commanding and self.link_status.connected):
            return
        servo = self.servo if self.servo is not None and self.servo.alive else None
        if servo is not None:
            servo.braking = True
        start = time.monotonic()
        slow_since = math.inf
        ended = f"still moving after {_BRAKE_S:g} s"
        with contextlib.suppress(LinkError):
            while time.monotonic() - start < _BRAKE_S:
                north, east = self._stall_brake()
                if servo is not None and servo.alive:
                    command = self.command_box.get()
                    if time.monotonic() - command.decided < self.config.safety.stall_s:
                        north, east = command.north, command.east
                await self.link.send_velocity(north, east, self._down_command(), self._yaw_deg())
                now = time.monotonic()
                snap = self.vehicle_box.snapshot()
                slow = now - snap.received < 0.2 and float(np.hypot(*snap.velocity[:2])) < _BRAKE_SPEED
                if not slow:
                    slow_since = math.inf
                elif not math.isfinite(slow_since):
                    slow_since = now
                if now - slow_since >= 0.3:
                    ended = f"below {_BRAKE_SPEED:g} m/s for 0.3 s"
                    break
                await asyncio.sleep(0.02)
        speed = float(np.hypot(*self.vehicle_box.snapshot().velocity[:2]))
        self._event("info", f"braked {'under the CBF' if servo is not None else 'on v_sp = -v'} for "
                            f"{time.monotonic() - start:.2f} s: {ended} (now {speed:.2f} m/s)")  # fmt: skip

    async def _leave_holding(self, was: FlightPhase, why: str) -> None:
        """Every way out: stop MAVSDK's re-send and make the vehicle hold (PX4 Hold, ArduPilot
        BRAKE), or leave it landing / on the ground; report what it does."""
        quirks = self.quirks
        if quirks is None:
            return
        start = time.monotonic()
        hold_timeout = self.config.safety.hold_timeout_s
        snap = self.vehicle_box.snapshot()
        if self._commanding:
            if self.link_status.connected:
                await self._brake()
                asked = time.monotonic()
                try:
                    await self.link.stop_offboard()
                    self._event("info", f"{why}: {quirks.hold_mode} accepted {time.monotonic() - asked:.2f} s "
                                        "after the request")  # fmt: skip
                except LinkError as exc:
                    self._event("warning", f"{why}: leaving offboard: {exc}")
                start = asked  # the hold timeout counts from the request, not from the brake
            else:
                await asyncio.get_running_loop().run_in_executor(None, self.link.stop_setpoints_now)
            self._commanding = False
            self.link_status.offboard = False
        elif (
            self.link_status.connected and snap.in_air and not quirks.is_holding(snap.mode)
            and snap.mode not in quirks.landing_modes
        ):  # fmt: skip
            # e.g. airborne after a take-off the service did not hand over (ArduPilot hovers
            # in GUIDED with no setpoints)
            with contextlib.suppress(LinkError):
                await self.link.set_mode(quirks.hold_mode)
        # the vehicle's own word on what it does now
        while time.monotonic() - start < hold_timeout:
            snap = self.vehicle_box.snapshot()
            if snap.mode_received > start and (
                quirks.is_holding(snap.mode) or snap.mode in quirks.landing_modes or not snap.in_air
            ):
                self._event("info", f"{why}: vehicle {snap.mode.lower() or 'state unknown'} "
                                    f"{time.monotonic() - start:.1f} s after the request")  # fmt: skip
                return
            if not self.link_status.connected and not snap.in_air:
                return
            await asyncio.sleep(0.05)
        snap = self.vehicle_box.snapshot()
        if snap.in_air:
            self._event(
                "error",
                f"{why}: the vehicle did not report holding within {hold_timeout:g} s (mode {snap.mode or 'unknown'}"
                f"{', link down: its offboard-loss failsafe holds' if not self.link_status.connected else ''})",
            )

    def _event(self, level: str, text: str) -> None:
        now = time.monotonic()
        self.report.events.append((now, level, text))
        getattr(log, level if level in ("debug", "info", "warning", "error", "critical") else "info")(text)
        if self.telemetry is not None:
            with contextlib.suppress(Exception):
                self.telemetry.event(now, level, text)

    def _yaw_deg(self) -> float:
        if not math.isfinite(self._yaw_setpoint):
            self._yaw_setpoint = self.vehicle_box.snapshot().yaw
        return math.degrees(self._yaw_setpoint)

    def _stall_brake(self) -> tuple[float, float]:
        """The setpoint (m/s, local) that stops the vehicle while the servo loop cannot decide:
        v_sp = -v, the velocity fed back (it halves the loop's time constant, and its gain
        below 1 keeps it stable for any dead time; against PX4's integrator, which keeps
        pushing after cruise, a zero setpoint took twice as long on SIH), at most the
        recovery speed; zero without fresh telemetry."""
        snap = self.vehicle_box.snapshot()
        if time.monotonic() - snap.received > self.config.safety.state_stale_s or not math.isfinite(snap.velocity[0]):
            return 0.0, 0.0
        north, east = -float(snap.velocity[0]), -float(snap.velocity[1])
        speed = math.hypot(north, east)
        limit = self.config.params.cbf.recovery_speed_mps
        if speed > limit:
            north, east = north * limit / speed, east * limit / speed
        return north, east

    def _down_command(self) -> float:
        """Vertical velocity (m/s, down) that holds the flight altitude."""
        z = self.vehicle_box.snapshot().position[2]
        if not math.isfinite(z):
            return 0.0
        return float(np.clip(self.config.vehicle.altitude_hold_gain * (self._target_down - z), -0.5, 0.5))

    def _end_hand_control(self, why: str, *, need_hold_on_return: bool = False) -> None:
        """Back to HOLD: the operator must re-engage; the servo re-centres first."""
        if self.phase in (FlightPhase.PRIMING, FlightPhase.OFFBOARD):
            self.phase = FlightPhase.HOLD
            self.report.hand_control_ends.append(why)
        self.link_status.offboard = False
        self._engage_requested.clear()
        self._hold_wanted = self._hold_wanted or need_hold_on_return
        if self.servo is not None:
            self.servo.require_centre(why)

    # --------------------------------------------------------------- tasks
    async def _sender(self) -> None:
        """Velocity setpoints at the setpoint rate; zero when stalled, disengaged or faulted."""
        period = 1.0 / self.config.control.setpoint_rate_hz
        stall = self.config.safety.stall_s
        stalled = False
        next_time = time.monotonic()
        while True:
            now = time.monotonic()
            self.link_status.sender_alive = now
            sending = self.phase in (FlightPhase.PRIMING, FlightPhase.OFFBOARD) and self.link_status.connected
            command = self.command_box.get()
            age = now - command.decided
            servo_ok = self.servo is not None and self.servo.alive
            if sending and (age > stall or not servo_ok):
                if not stalled:
                    self.report.stall_events += 1
                    self._event("error", f"servo command {age * 1e3:.0f} ms old: sending zero velocity")
                stalled = True
            elif stalled and age <= stall and servo_ok:
                self._event("info", "servo commands fresh again")
                stalled = False
            if sending:
                north = east = yaw_rate = 0.0
                if stalled and self.phase is FlightPhase.OFFBOARD:
                    north, east = self._stall_brake()
                elif self.phase is FlightPhase.OFFBOARD:
                    north, east, yaw_rate = command.north, command.east, command.yaw_rate
                telemetry = self.vehicle_box.snapshot()
                if not math.isfinite(self._yaw_setpoint):
                    self._yaw_setpoint = telemetry.yaw
                self._yaw_setpoint += yaw_rate * period
                down = self._down_command()
                try:
                    left = await self.link.send_velocity(north, east, down, math.degrees(self._yaw_setpoint))
                    left = left if left is not None else time.monotonic()
                    self._sent.append((left, north, east))
                    self.link_status.setpoints_sent += 1
                    if north == 0.0 and east == 0.0:
                        self.link_status.zero_setpoints_sent += 1
                    if command.engaged and not stalled and math.isfinite(command.sample_time):
                        slot = self._latency_count % len(self._latencies)
                        self._latencies[slot] = left - command.sample_time  # sample to setpoint leaving
                        self._latency_count += 1
                except LinkError as exc:
                    self._event("warning", f"setpoint not sent: {exc}")
            next_time += period
            delay = next_time - time.monotonic()
            if delay < -period:
                next_time = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))

    async def _link_monitor(self) -> None:
        timeout = self.config.safety.link_timeout_s
        while True:
            now = time.monotonic()
            fresh = now - self.vehicle_box.last_message <= timeout
            if fresh != self.link_status.connected:
                self.link_status.connected = fresh
                if fresh and not self.link_status.ever_connected:
                    self.link_status.ever_connected = True
                    self._link_up.set()
                    self._event("info", "telemetry flowing")
                elif not fresh:
                    self._link_up.clear()
                    flying = self._commanding
                    self._event("error", "link lost: setpoint re-send stopped" if flying else "link lost")
                    if flying:
                        # MAVSDK's re-send stops at once; the Hold it then commands gets
                        # through if the uplink still works, else the autopilot's
                        # offboard-loss failsafe (set to Hold at start) takes over
                        threading.Thread(
                            target=self.link.stop_setpoints_now, name="stop-setpoints", daemon=True
                        ).start()
                        self._commanding = False
                        self._end_hand_control("link lost", need_hold_on_return=True)
                else:
                    self._link_up.set()
                    self._event("info", "link back")
            if math.isfinite(self._watchdog_trip):
                self._watchdog_trip = math.nan
                self._event("error", "event loop was stuck while flying: the watchdog stopped the setpoints")
                self._commanding = False
                self._end_hand_control("event loop stalled", need_hold_on_return=True)
            await asyncio.sleep(0.05)

    async def _keep_holding(self) -> None:
        """After hand control ended abnormally (link loss, setpoints not followed, a stuck
        loop), command the hold mode until the vehicle has both acknowledged it and reports
        it: PX4 keeps OFFBOARD as the intended mode through its offboard-loss failsafe and
        would return to it on the first setpoint; ArduCopter hovers in GUIDED after
        GUID_TIMEOUT and would fly the next one."""
        quirks = self.quirks
        if quirks is None or not self._hold_wanted or not self.link_status.connected:
            return
        if time.monotonic() - self._hold_asked < 2.0:
            return
        self._hold_asked = time.monotonic()
        snap = self.vehicle_box.snapshot()
        if not snap.in_air or snap.mode in quirks.landing_modes:
            self._hold_wanted = False
            return
        try:
            result = await self.link.set_mode(quirks.hold_mode)
        except LinkError as exc:
            self._event("warning", f"commanding {quirks.hold_mode}: {exc} (retrying)")
            return
        if result == 0:
            self._hold_wanted = False
            self._event("info", f"commanded {quirks.hold_mode} (accepted; the vehicle reported {snap.mode or 'unknown'}"
                                "): no motion until the operator re-engages")  # fmt: skip

    def _not_following(self, now: float) -> str | None:
        """Why the vehicle's reported velocity target matches none of the setpoints sent over
        the last 0.6 s before it (None if it matches one, or if it reports no target): an
        uplink that no longer arrives (ArduCopter then stops after GUID_TIMEOUT and hovers
        in GUIDED, saying nothing else)."""
        vn, ve, t = self.vehicle_box.target()
        if now - t > 0.5 or not (math.isfinite(vn) and math.isfinite(ve)):
            return None
        window = [(n, e) for ts, n, e in self._sent if t - 0.8 <= ts <= t]
        if len(window) < 5 or now - self._offboard_since < 1.5:
            return None
        error = min(math.hypot(vn - n, ve - e) for n, e in window)
        if error <= _TARGET_TOLERANCE:
            return None
        n, e = window[-1]
        return (
            f"it flies a velocity target of ({vn:.2f}, {ve:.2f}) m/s while the service sends ({n:.2f}, {e:.2f})"
            " (setpoints not arriving?)"
        )

    async def _mode_monitor(self) -> None:
        """The vehicle leaving offboard by itself, or no longer flying the setpoints sent,
        ends hand control."""
        while True:
            await asyncio.sleep(0.05)
            quirks = self.quirks
            if self.phase is FlightPhase.HOLD:
                await self._keep_holding()
            if quirks is None or self.phase is not FlightPhase.OFFBOARD or not self.link_status.connected:
                self._target_mismatch_since = math.inf
                continue
            now = time.monotonic()
            why = self._not_following(now)
            if why is None:
                self._target_mismatch_since = math.inf
            elif not math.isfinite(self._target_mismatch_since):
                self._target_mismatch_since = now
            elif now - self._target_mismatch_since > _TARGET_MISMATCH_S:
                self._event("error", f"the vehicle is not flying the service's setpoints: {why}: hand control ends")
                # stops MAVSDK's re-send (no motion when the uplink returns) and asks for BRAKE/Hold
                threading.Thread(target=self.link.stop_setpoints_now, name="stop-setpoints", daemon=True).start()
                self._commanding = False
                self._end_hand_control("setpoints not followed", need_hold_on_return=True)
                continue
            snap = self.vehicle_box.snapshot()
            if snap.mode_received <= self._offboard_since or quirks.is_offboard(snap.mode):
                continue
            mode = snap.mode or "unknown"
            holding = quirks.is_holding(mode)
            # first stop sending (the phase), then the re-send: setpoints that reach PX4 later
            # would take it back to OFFBOARD, its intended mode through the failsafe
            self._commanding = False
            self._end_hand_control(f"vehicle in {mode}", need_hold_on_return=holding)
            if holding:
                self._event(
                    "error", f"the vehicle left offboard for {mode} (offboard-loss failsafe?): hand control ends"
                )
                threading.Thread(target=self.link.stop_setpoints_now, name="stop-setpoints", daemon=True).start()
            else:
                self._event(
                    "error",
                    f"the vehicle left offboard for {mode} (autopilot failsafe or pilot take-over): hand control ends;"
                    " not overriding the autopilot",
                )

    async def _servo_monitor(self) -> None:
        """Forward servo events to the log; end the run if the servo thread died."""
        seen = 0
        while True:
            servo = self.servo
            if servo is None:
                await asyncio.sleep(0.05)
                continue
            self._drain_sensor_events()
            self._log_scan()
            events = list(servo.events)
            for t, level, text in events[seen:]:
                log.log({"error": logging.ERROR, "warning": logging.WARNING}.get(level, logging.INFO), text)
                if self.telemetry is not None:
                    with contextlib.suppress(Exception):
                        self.telemetry.event(t, level, text)
            seen = len(events)
            if not servo.alive:
                # a servo process's reader thread records why just after the process ends
                # (CI once saw the death before the reason): wait for it, at most 1 s
                for _ in range(20):
                    if servo.error is not None:
                        break
                    await asyncio.sleep(0.05)
                raise servo.error or RuntimeError("servo loop stopped")
            await asyncio.sleep(0.05)

    def _log_scan(self) -> None:
        """The newest range scan and its barriers to the telemetry's map view."""
        if self.telemetry is None or self.sensor_box is None:
            return
        obstacles = self.sensor_box.get()
        placement = self.placement_box.get()
        if obstacles is None or placement is None or obstacles.seq == self._scan_logged:
            return
        self._scan_logged = obstacles.seq
        with contextlib.suppress(Exception):  # telemetry never ends a flight
            self.telemetry.publish_scan(obstacles, placement)

    def _drain_sensor_events(self) -> None:
        """The range-sensor feed's events into the run's log (and the telemetry)."""
        feed = self.sensor_feed
        if feed is None:
            return
        while feed.events:
            t, level, text = feed.events.popleft()
            self.report.events.append((t, level, text))
            log.log({"error": logging.ERROR, "warning": logging.WARNING}.get(level, logging.INFO), text)
            if self.telemetry is not None:
                with contextlib.suppress(Exception):
                    self.telemetry.event(t, level, text)

    async def _lander(self) -> None:
        """On request: brake, leave offboard (hold), land (the autopilot disarms on touchdown)."""
        while True:
            await self._land_requested.wait()
            self._land_requested.clear()
            self._event("info", "landing on request")
            previous = self.phase
            self.phase = FlightPhase.LANDING
            if self._commanding:
                await self._brake()
                with contextlib.suppress(LinkError):
                    await self.link.stop_offboard()
                self._commanding = False
                self.link_status.offboard = False
            del previous
            try:
                await self.link.land()
            except LinkError as exc:
                self._event("error", f"land: {exc}")
            self.phase = FlightPhase.IDLE
            self._event("info", "landing: engage again to take off")

    # -------------------------------------------------------------- flight
    @property
    def flying(self) -> bool:
        """True while offboard is active and the operator's commands flow."""
        return self.phase is FlightPhase.OFFBOARD and self.servo is not None and self.servo.engaged

    async def _flight(self) -> None:
        """Engage -> prepare -> take off (or resume) -> prime -> offboard; again after a hold."""
        while True:
            await self._engage_requested.wait()
            self._engage_requested.clear()
            if self.phase in (FlightPhase.OFFBOARD, FlightPhase.PRIMING, FlightPhase.LANDING):
                continue
            try:
                await self._engage()
            except EngageRefusedError as exc:
                self.report.refusals.append(str(exc))
                self._event("error", f"refusing to fly: {exc}")
                await self._leave_holding(self.phase, "refused")
                self.phase = FlightPhase.HOLD if self.vehicle_box.snapshot().in_air else FlightPhase.IDLE
                self.notifier.status(f"refused: {exc}")

    async def _engage(self) -> None:
        quirks = self.quirks
        assert quirks is not None
        self.phase = FlightPhase.PREPARING
        vcfg = self.config.vehicle
        if not self.link_status.connected:
            try:
                async with asyncio.timeout(vcfg.connect_timeout_s):  # not wait_for: see link._within
                    await self._link_up.wait()
            except TimeoutError:
                raise EngageRefusedError(f"no telemetry from the vehicle for {vcfg.connect_timeout_s:g} s") from None
        await self._wait_ready()
        snap = self.vehicle_box.snapshot()
        airborne = snap.in_air
        placement = await self._place_map(airborne)
        self.placement_box.set(placement)
        self._event("info", placement.describe())
        self._check_fit("engaging", airborne)
        home = snap.home
        home_down = home[5] if home is not None and math.isfinite(home[5]) else 0.0
        self._target_down = home_down - self.map.altitude_m
        if airborne:
            self._event("info", f"vehicle already airborne ({-snap.position[2]:.2f} m up, {snap.mode}): "
                                "resuming at the interlock, no take-off")  # fmt: skip
        else:
            self.phase = FlightPhase.TAKING_OFF
            self.notifier.status("taking off")
            try:
                await self._takeoff()
            except LinkError as exc:
                raise EngageRefusedError(f"take-off: {exc}") from None
        self._yaw_setpoint = self.vehicle_box.snapshot().yaw
        self.phase = FlightPhase.PRIMING
        self._commanding = True  # setpoints flow from here (zero while priming)
        await asyncio.sleep(_PRIME_S)
        if not self.link_status.connected:
            raise EngageRefusedError("link lost while priming setpoints")
        self._check_fit("entering offboard", airborne)
        await self._wait_for_centred_stylus()
        if self.servo is not None:
            self.servo.require_centre("entering offboard")
        await self._start_offboard()
        self._hold_wanted = False
        self.link_status.offboard = True
        self.phase = FlightPhase.OFFBOARD
        self._event("info", "offboard: the operator flies (centre the stylus to engage)")
        self.notifier.status("offboard: flying by hand")

    async def _wait_ready(self) -> None:
        """Health (local position, home), every required stream, and the estimator settled
        (and fitting the lane) for ``estimator_settle_s``, within ``ready_timeout_s``."""
        quirks = self.quirks
        assert quirks is not None
        vcfg = self.config.vehicle
        settle = vcfg.estimator_settle_s if vcfg.estimator_settle_s is not None else quirks.settle_s
        start = time.monotonic()
        deadline = start + vcfg.ready_timeout_s
        ok_since = math.inf
        last_reason = ""
        last_said = -math.inf
        self.notifier.status("waiting for the vehicle to be ready")
        while True:
            now = time.monotonic()
            reason = self._not_ready_reason(now)
            if reason is None:
                if not math.isfinite(ok_since):
                    ok_since = now
                    if settle > 0:
                        self._event("info", f"vehicle healthy: letting the estimator settle for {settle:g} s")
                if now - ok_since >= settle:
                    self._event("info", f"vehicle ready after {now - start:.1f} s")
                    return
            else:
                ok_since = math.inf
                kind = reason.split(":", 1)[0]
                if kind != last_reason or now - last_said > 10.0:
                    self._event("info", f"waiting for the vehicle: {reason}")
                    last_reason, last_said = kind, now
            if now > deadline:
                raise EngageRefusedError(
                    f"vehicle not ready within vehicle.ready_timeout_s = {vcfg.ready_timeout_s:g} s: "
                    f"{reason or 'estimator still settling'}"
                )
            await asyncio.sleep(0.1)

    def _not_ready_reason(self, now: float) -> str | None:
        quirks = self.quirks
        assert quirks is not None
        health = self.link.health()
        if not health.local_position_ok:
            return "no local position estimate yet"
        if self.config.placement.mode is PlacementMode.GEODETIC and self.vehicle_box.snapshot().home is None:
            return "no HOME_POSITION yet (geodetic placement needs the vehicle's home)"
        missing = [
            f"{s.name} ({s.why})" for s in quirks.streams
            if s.required and now - self.vehicle_box.seen.get(s.name, -math.inf) > _STREAM_GRACE_S
        ]  # fmt: skip
        if missing:
            return "no " + ", no ".join(missing) + f" within {_STREAM_GRACE_S:g} s of asking"
        if self.sensor_box is not None:
            obstacles = self.sensor_box.get()
            if obstacles is None or now - obstacles.received > self.config.sensors.stale_s:
                mode = self.config.sensors.mode
                return f"no usable range scan (OBSTACLE_DISTANCE / DISTANCE_SENSOR) for sensors mode {mode!r}"
        _margin, problem = margin_for(
            self.vehicle_box.snapshot().accuracy, now, self.estimator, self.config.params.cbf.p
        )
        return problem

    def _estimator_margin_now(self, now: float) -> float:
        margin, _problem = margin_for(
            self.vehicle_box.snapshot().accuracy, now, self.estimator, self.config.params.cbf.p
        )
        return margin

    def _check_fit(self, when: str, airborne: bool) -> None:
        """Refuse when the vehicle does not fit where it is, naming the obstacle and the
        distance. On the ground the disc grown by the static and the estimator margins must
        fit. Airborne (a restart or a re-engagement in flight) the autopilot's hold may have
        drifted it (PX4's Hold on SIH wanders 0.2-0.6 m over 6 s) into the margin, or into an
        obstacle by less than the estimator's margin, where the truth may still be clear:
        refusing would leave it there, so it engages with a warning and the barriers back it
        out (at most ``recovery_speed_mps`` in filter mode; as a force on the hand in feedback
        mode). A deeper overlap, more than the estimate's error explains, or a vehicle
        outside the map, says the map is misplaced, and is refused."""
        placed = self.vehicle_in_map()
        if placed is None:
            raise EngageRefusedError(f"{when}: no vehicle position in the map yet")
        (mn, me), _yaw = placed
        radius = self.config.params.vehicle_radius_m or self.map.vehicle_radius_m
        static = self.config.params.cbf.margin_m
        est = self._estimator_margin_now(time.monotonic())
        est = est if math.isfinite(est) else 0.0
        where = f"(at map N {mn:.2f} E {me:.2f} m)"
        fit = check_fit(self.map, mn, me, radius)
        if not fit.ok and not (airborne and fit.inside and -fit.clearance <= est):
            beyond = (f", more than the estimator's margin ({est:.2f} m) explains: is the map placed right?"
                      if airborne and fit.inside else "")  # fmt: skip
            raise EngageRefusedError(f"{when}: {fit.message()}{beyond} (map {self.map.name})")
        grown = check_fit(self.map, mn, me, radius, static + est)
        if grown.ok:
            return
        if not fit.ok:
            why = (f"the vehicle disc overlaps {fit.obstacle} by {-fit.clearance:.2f} m {where}, within the "
                   f"estimator's margin ({est:.2f} m): the truth may be clear")  # fmt: skip
        else:
            why = (f"with the estimator's margin ({est:.2f} m) and margin_m ({static:.2f} m) the vehicle disc "
                   f"overlaps {grown.obstacle} by {-grown.clearance:.2f} m {where}")  # fmt: skip
        if not airborne:
            raise EngageRefusedError(f"{when}: {why}: no room in this lane")
        if when == "engaging":  # said once per engagement
            recovery = self.config.params.cbf.recovery_speed_mps
            out = ("the force pushes the hand out" if self.config.control.mode is CommandMode.FEEDBACK
                   else f"the filter backs it out at up to {recovery:g} m/s")  # fmt: skip
            inside = "an obstacle" if not fit.ok else "the margin"
            self._event("warning", f"{when} airborne inside {inside}: {why}; {out}")

    async def _place_map(self, airborne: bool) -> MapPlacement:
        pcfg = self.config.placement
        snap = self.vehicle_box.snapshot()
        if pcfg.mode is PlacementMode.LOCAL:
            return MapPlacement.fixed(pcfg.north_m, pcfg.east_m, pcfg.yaw_deg)
        if pcfg.mode is PlacementMode.GEODETIC:
            if snap.home is None:
                raise EngageRefusedError("geodetic placement: the vehicle has reported no home position")
            lat, lon, _alt, hn, he, _hd = snap.home
            assert pcfg.latitude_deg is not None and pcfg.longitude_deg is not None
            return MapPlacement.from_geodetic(
                pcfg.latitude_deg, pcfg.longitude_deg, pcfg.yaw_deg,
                home_latitude_deg=lat, home_longitude_deg=lon, home_north=hn, home_east=he,
            )  # fmt: skip
        if airborne:
            saved = self._load_placement(snap.home)
            if saved is None:
                raise EngageRefusedError(
                    "the vehicle is airborne, and the map placement made at engagement was not saved for this "
                    f"flight ({pcfg.state_file}): land and engage again, or configure placement.mode = local"
                )
            return saved
        placement = MapPlacement.at_start_pose(
            self.map, float(snap.position[0]), float(snap.position[1]), snap.yaw, align_heading=pcfg.align_heading
        )
        self._save_placement(placement, snap.home)
        return placement

    def _save_placement(self, placement: MapPlacement, home: tuple[float, ...] | None) -> None:
        path = Path(self.config.placement.state_file)
        record = {"origin_north": placement.origin_north, "origin_east": placement.origin_east,
                  "yaw": placement.yaw, "map": self.map.name, "saved": time.time(),
                  "home": list(home[:2]) if home is not None else None}  # fmt: skip
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(record), encoding="utf-8")
        except OSError as exc:
            self._event("warning", f"cannot save the map placement to {path} ({exc.strerror}): a restart in flight "
                                   "will not be able to resume")  # fmt: skip

    def _load_placement(self, home: tuple[float, ...] | None) -> MapPlacement | None:
        path = Path(self.config.placement.state_file)
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
            placement = MapPlacement(float(record["origin_north"]), float(record["origin_east"]),
                                     float(record["yaw"]), "start pose saved at engagement")  # fmt: skip
            age = time.time() - float(record["saved"])
            same_map = record.get("map") == self.map.name
            saved_home = record.get("home")
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if not same_map or not 0.0 <= age <= _RESUME_MAX_AGE_S:
            return None
        if home is not None and saved_home is not None:
            dn = math.radians(home[0] - saved_home[0]) * 6_371_000.0
            de = math.radians(home[1] - saved_home[1]) * 6_371_000.0 * math.cos(math.radians(home[0]))
            if math.hypot(dn, de) > 1.0:
                return None  # another flight (the vehicle rebooted somewhere else)
        return placement

    async def _takeoff(self) -> None:
        """Arm and take off; done when the *local* height (not the home-relative altitude,
        which PX4 corrects in flight) is reached and the vehicle says it is in the air."""
        altitude = self.map.altitude_m
        for attempt in range(1, _ARM_ATTEMPTS + 1):  # pre-arm checks flicker for a while after boot
            asked = time.monotonic()
            try:
                await self.link.arm()
                break
            except LinkError as exc:
                texts = "; ".join(t.strip() for _, _, t in self.vehicle_box.texts_since(asked - 1.0))
                if attempt == _ARM_ATTEMPTS:
                    raise LinkError(f"{exc} ({texts or 'the autopilot gave no reason'})") from None
                await asyncio.sleep(1.0)
        await self.link.takeoff(altitude)
        start = time.monotonic()
        while True:
            await asyncio.sleep(0.05)
            now = time.monotonic()
            snap = self.vehicle_box.snapshot()
            for name in ("LOCAL_POSITION_NED", "EXTENDED_SYS_STATE"):
                seen = self.vehicle_box.seen.get(name, -math.inf)
                if now - seen > 2.0 and now - start > 2.0:
                    raise LinkError(f"climbing to {altitude:g} m: no {name} for {now - seen:.1f} s "
                                    "(requested at start; the autopilot stopped sending it)")  # fmt: skip
            height = self._target_down + altitude - snap.position[2]  # m above home
            if height >= 0.9 * altitude and snap.landed_state in (2, 0) and snap.in_air:
                self._event("info", f"took off to {height:.2f} m above home")
                return
            if now - start > _TAKEOFF_TIMEOUT_S:
                raise LinkError(f"climbing to {altitude:g} m: at {height:.2f} m after {_TAKEOFF_TIMEOUT_S:g} s "
                                f"(mode {snap.mode}, landed state {snap.landed_state})")  # fmt: skip

    async def _wait_for_centred_stylus(self) -> None:
        """Offboard starts only with the stylus in the dead-zone (the engagement interlock);
        waits as long as it takes, reminding the operator every 5 s."""
        last_warning = -math.inf
        while True:
            if self.servo is not None and self.servo.centred:
                return
            now = time.monotonic()
            if now - last_warning > 5.0:
                self._event("warning", "centre the stylus to start offboard")
                last_warning = now
            await asyncio.sleep(0.02)

    async def _start_offboard(self) -> None:
        """Start offboard and confirm it from the vehicle: PX4's first ACK (what MAVSDK
        returns on) comes from its MAVLink module, the commander's verdict after it."""
        quirks = self.quirks
        assert quirks is not None
        start = time.monotonic()
        try:
            await self.link.start_offboard()
        except LinkError as exc:
            raise EngageRefusedError(f"starting offboard: {exc}") from None
        deadline = start + self.config.safety.hold_timeout_s
        while time.monotonic() < deadline:
            refused = [a for a in self.link.acks_since(start, 176) if a.result not in (0, 5)]
            snap = self.vehicle_box.snapshot()
            if snap.mode_received > start and quirks.is_offboard(snap.mode) and not refused:
                self._offboard_since = time.monotonic()
                return
            if refused:
                break
            await asyncio.sleep(0.02)
        snap = self.vehicle_box.snapshot()
        texts = "; ".join(t for _, _, t in self.vehicle_box.texts_since(start - 0.2)) or "no STATUSTEXT"
        acks = ", ".join(f"MAV_RESULT {a.result}" for a in self.link.acks_since(start, 176)) or "no ACK seen"
        raise EngageRefusedError(
            f"{quirks.display_name} did not enter {quirks.offboard_mode}: it reports {snap.mode or 'nothing'} "
            f"(DO_SET_MODE acks: {acks}; {texts})"
        )
