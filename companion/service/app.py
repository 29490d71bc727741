"""The service: device -> servo loop -> setpoints -> autopilot, with every fail-safe.

Threads and tasks:

- the **servo thread** (:class:`~companion.service.servo.ServoLoop`, 1 kHz): stylus, CBF,
  force, the command to fly; pings systemd's watchdog itself;
- **setpoint sender** (asyncio, 50 Hz): sends the servo's latest command as a NED velocity
  setpoint; a command older than ``safety.stall_s`` (a stalled servo loop) is replaced by
  zero velocity, so MAVSDK's own 20 Hz re-sending never keeps a moving command alive;
- **link monitor** (asyncio, 20 Hz): link loss (no telemetry for ``link_timeout_s``) stops
  motion commands; after a loss offboard is not re-entered until the operator re-engages;
- **flight task** (asyncio): on engagement (config ``auto_engage``, or both stylus buttons
  held for 1 s with the stylus centred) waits for health, arms and takes off to the map's
  altitude, primes setpoints for 1.2 s, starts offboard.

Stopping (SIGTERM/SIGINT, or ``stop``): zero force, zero velocity, offboard -> hold, flush
telemetry, exit code 0. An unexpected exception anywhere fails safe the same way and
returns 1, so systemd restarts the service.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import gc
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.controller import TeleopController
from companion.errors import HapticCbfError, LinkError
from companion.maps import Map, load_map
from companion.service.config import ServiceConfig
from companion.service.link import MavsdkLink, VehicleLink
from companion.service.sdnotify import Notifier, watchdog_interval_s
from companion.service.servo import ServoLoop, TickRecord
from companion.service.state import CommandBox, LinkStatus, VehicleBox

__all__ = ["FlightPhase", "Service", "ServiceReport"]

log = logging.getLogger("haptic_cbf.service")

_PRIME_S = 1.2  # setpoints streamed before offboard (PX4 wants > 2 Hz for a while)
_ENGAGE_HOLD_S = 1.0  # both buttons held this long engages


class FlightPhase(enum.Enum):
    IDLE = "idle"  #: connected, waiting for the operator to engage
    TAKING_OFF = "taking_off"
    PRIMING = "priming"  #: streaming setpoints before offboard
    OFFBOARD = "offboard"  #: the operator flies
    HOLD = "hold"  #: after link loss or a stop: waits for re-engagement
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
    events: list[tuple[float, str, str]] = field(default_factory=list)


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
    ) -> None:
        self.config = config
        self.map = map or load_map(config.map)
        self.controller = controller or TeleopController(
            self.map, config.params, config.control.condition, config.control.mode
        )
        self.link: VehicleLink = link or MavsdkLink(
            config.vehicle.url,
            connect_timeout_s=config.vehicle.connect_timeout_s,
            telemetry_rate_hz=config.vehicle.telemetry_rate_hz,
        )
        self._device = device
        self._owns_device = device is None
        self.vehicle_box = VehicleBox()
        self.command_box = CommandBox()
        self.link_status = LinkStatus()
        self.notifier = Notifier()
        self.telemetry = telemetry
        self._on_tick = on_tick
        self.phase = FlightPhase.IDLE
        self.servo: ServoLoop | None = None
        self.report = ServiceReport()
        self._engage_requested = asyncio.Event()
        self._link_up = asyncio.Event()
        self._land_requested = asyncio.Event()
        self._stop: asyncio.Event | None = None
        self._latencies = np.zeros(1 << 16)
        self._latency_count = 0
        self._yaw_setpoint = math.nan
        self._engage_needed_after_loss = False
        self._buttons_since = math.inf
        self._loop: asyncio.AbstractEventLoop | None = None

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

    def _tick_hook(self, record: TickRecord) -> None:
        sample = self.servo._last_sample if self.servo is not None else None
        now = record.t
        centred = record.output is not None and record.output.in_dead_zone
        if sample is not None and (sample.buttons & 3) == 3 and centred:
            if not math.isfinite(self._buttons_since):
                self._buttons_since = now
            elif now - self._buttons_since >= _ENGAGE_HOLD_S and self._loop is not None:
                self._buttons_since = math.inf
                self._loop.call_soon_threadsafe(self._engage_requested.set)
        elif sample is not None and (sample.buttons & 3) != 3:
            self._buttons_since = math.inf
        if self.telemetry is not None:
            self.telemetry.publish_tick(record, self)
        if self._on_tick is not None:
            self._on_tick(record)

    # ----------------------------------------------------------------- run
    async def run(self, *, stop: asyncio.Event | None = None, duration_s: float | None = None) -> ServiceReport:
        """Run until ``stop`` is set, ``duration_s`` passes or a fault ends the run."""
        self._loop = asyncio.get_running_loop()
        self._stop = stop or asyncio.Event()
        tasks: list[asyncio.Task[None]] = []
        failure: BaseException | None = None
        try:
            if self._device is None:
                from drivers import open_device

                self._device = open_device(self.config.device)
            self.notifier.status("connecting to the autopilot")
            await self.link.connect(self.vehicle_box)
            self.link_status.autopilot = self.link.autopilot
            self._event("info", f"connected to {self.link.autopilot} at {self.config.vehicle.url}")
            self.controller.warm_up()  # JIT compile before the 1 kHz thread needs it
            self.servo = ServoLoop(
                self._device, self.controller, self.vehicle_box, self.command_box, self.link_status,
                self.config.control, self.config.safety, notifier=self.notifier,
                watchdog_interval_s=watchdog_interval_s(), on_tick=self._tick_hook,
            )  # fmt: skip
            # Everything allocated so far (MAVSDK, numba, the map) is long-lived: move it out
            # of the collector's sight so full collections stay short during flight.
            gc.collect()
            gc.freeze()
            self.servo.start()
            tasks = [
                asyncio.create_task(self._sender(), name="setpoint sender"),
                asyncio.create_task(self._link_monitor(), name="link monitor"),
                asyncio.create_task(self._flight(), name="flight"),
                asyncio.create_task(self._servo_monitor(), name="servo monitor"),
                asyncio.create_task(self._lander(), name="lander"),
            ]
            if self.config.control.auto_engage:
                self.request_engage()
            self.notifier.ready("flying by hand" if self.config.control.auto_engage else "waiting for the operator")
            waiter = asyncio.create_task(self._stop.wait(), name="stop")
            done, _ = await asyncio.wait(
                [waiter, *tasks], timeout=duration_s, return_when=asyncio.FIRST_COMPLETED
            )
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
        if failure is not None:
            self.report.exit_code = 1
            self.report.reason = f"{type(failure).__name__}: {failure}"
            self._event("critical", f"service stopping after a failure: {self.report.reason}")
        else:
            self.report.reason = self.report.reason or "stopped"
        return self.report

    async def _shutdown(self, tasks: list[asyncio.Task[None]]) -> None:
        """Zero force, zero velocity, hold; then release everything."""
        self.phase = FlightPhase.STOPPING
        self.notifier.stopping()
        if self.servo is not None:
            self.servo.stop()
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._device is not None:
            with contextlib.suppress(Exception):
                self._device.zero_force()
        if self.link_status.connected and self.link_status.offboard:
            with contextlib.suppress(LinkError, Exception):
                for _ in range(5):
                    await self.link.send_velocity(0.0, 0.0, 0.0, self._yaw_deg())
                    await asyncio.sleep(0.02)
                await self.link.stop_offboard()
                self._event("info", "offboard stopped: vehicle holding")
            self.link_status.offboard = False
        with contextlib.suppress(Exception):
            await self.link.close()
        if self.telemetry is not None:
            with contextlib.suppress(Exception):
                self.telemetry.close()
        if self._owns_device and self._device is not None:
            with contextlib.suppress(Exception):
                self._device.close()
        if self.servo is not None:
            self.report.servo = self.servo.stats.summary()
            self.report.faults = dict(self.servo.stats.faults)
            self.report.min_barrier = self.servo.stats.min_barrier
            self.report.events.extend(self.servo.events)
        self.report.setpoints_sent = self.link_status.setpoints_sent
        self.report.zero_setpoints_sent = self.link_status.zero_setpoints_sent
        n = min(self._latency_count, len(self._latencies))
        if n:
            self.report.latency_p50_ms = float(np.percentile(self._latencies[:n], 50) * 1e3)
            self.report.latency_p99_ms = float(np.percentile(self._latencies[:n], 99) * 1e3)
        self.report.events.sort(key=lambda e: e[0])
        self.notifier.close()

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

    # --------------------------------------------------------------- tasks
    async def _sender(self) -> None:
        """Velocity setpoints at the setpoint rate; zero when stalled, disengaged or faulted."""
        period = 1.0 / self.config.control.setpoint_rate_hz
        stall = self.config.safety.stall_s
        gain = self.config.vehicle.altitude_hold_gain
        target_down = -self.map.altitude_m
        stalled = False
        next_time = time.monotonic()
        while True:
            now = time.monotonic()
            self.link_status.sender_alive = now
            command = self.command_box.get()
            age = now - command.decided
            servo_ok = self.servo is not None and self.servo.alive
            if age > stall or not servo_ok:
                if not stalled:
                    self.report.stall_events += 1
                    self._event("error", f"servo command {age * 1e3:.0f} ms old: sending zero velocity")
                stalled = True
                north = east = yaw_rate = 0.0
            else:
                if stalled:
                    self._event("info", "servo commands fresh again")
                stalled = False
                north, east, yaw_rate = command.north, command.east, command.yaw_rate
            sending = self.phase in (FlightPhase.PRIMING, FlightPhase.OFFBOARD) and self.link_status.connected
            if sending:
                telemetry = self.vehicle_box.snapshot()
                if not math.isfinite(self._yaw_setpoint):
                    self._yaw_setpoint = telemetry.yaw
                if self.phase is FlightPhase.PRIMING:
                    north = east = yaw_rate = 0.0
                self._yaw_setpoint += yaw_rate * period
                down = 0.0
                if math.isfinite(telemetry.position[2]):
                    down = float(np.clip(gain * (target_down - telemetry.position[2]), -0.5, 0.5))
                try:
                    await self.link.send_velocity(north, east, down, math.degrees(self._yaw_setpoint))
                    self.link_status.setpoints_sent += 1
                    if north == 0.0 and east == 0.0:
                        self.link_status.zero_setpoints_sent += 1
                    if command.engaged and not stalled and math.isfinite(command.sample_time):
                        slot = self._latency_count % len(self._latencies)
                        self._latencies[slot] = time.monotonic() - command.sample_time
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
        ever = False
        while True:
            now = time.monotonic()
            fresh = now - self.vehicle_box.last_message <= timeout
            if fresh != self.link_status.connected:
                self.link_status.connected = fresh
                if fresh and not ever:
                    ever = True
                    self.link_status.ever_connected = True
                    self._link_up.set()
                    self._event("info", "telemetry flowing")
                elif not fresh:
                    self._link_up.clear()
                    self._event("error", "link lost: motion commands stopped")
                    if self.phase in (FlightPhase.PRIMING, FlightPhase.OFFBOARD):
                        self.phase = FlightPhase.HOLD
                        self.link_status.offboard = False
                        self._engage_needed_after_loss = True
                        self._engage_requested.clear()
                else:
                    self._link_up.set()
                    self._event("info", "link back; re-engage to fly (offboard is not re-entered on its own)")
            await asyncio.sleep(0.05)

    async def _servo_monitor(self) -> None:
        """Forward servo events to the log; end the run if the servo thread died."""
        seen = 0
        while True:
            servo = self.servo
            if servo is None:
                await asyncio.sleep(0.05)
                continue
            events = list(servo.events)
            for t, level, text in events[seen:]:
                log.log(logging.ERROR if level == "error" else logging.INFO, text)
                if self.telemetry is not None:
                    with contextlib.suppress(Exception):
                        self.telemetry.event(t, level, text)
            seen = len(events)
            if not servo.alive:
                raise servo.error or RuntimeError("servo loop stopped")
            await asyncio.sleep(0.05)

    async def _lander(self) -> None:
        """On request: zero velocity, offboard -> hold, land (the autopilot disarms on touchdown)."""
        while True:
            await self._land_requested.wait()
            self._land_requested.clear()
            self._event("info", "landing on request")
            if self.link_status.offboard:
                self.phase = FlightPhase.HOLD
                for _ in range(5):
                    await self.link.send_velocity(0.0, 0.0, 0.0, self._yaw_deg())
                    await asyncio.sleep(0.02)
                await self.link.stop_offboard()
                self.link_status.offboard = False
            await self.link.land()
            self.phase = FlightPhase.IDLE
            self._event("info", "landing: engage again to take off")

    async def _wait_for_centred_stylus(self) -> None:
        """Offboard starts only with the stylus in the dead-zone (the engagement interlock);
        waits as long as it takes, reminding the operator every 5 s."""
        last_warning = -math.inf
        while True:
            out = self.servo.last_output if self.servo is not None else None
            if out is not None and out.in_dead_zone:
                return
            now = time.monotonic()
            if now - last_warning > 5.0:
                self._event("warning", "centre the stylus to start offboard")
                last_warning = now
            await asyncio.sleep(0.02)

    @property
    def flying(self) -> bool:
        """True while offboard is active and the operator's commands flow."""
        return self.phase is FlightPhase.OFFBOARD and self.servo is not None and self.servo.engagement.engaged

    async def _flight(self) -> None:
        """Engage -> health -> arm/take-off -> prime -> offboard; again after a hold."""
        timeout = self.config.vehicle.connect_timeout_s
        while True:
            await self._engage_requested.wait()
            self._engage_requested.clear()
            if not self.link_status.connected:
                try:
                    await asyncio.wait_for(self._link_up.wait(), timeout)
                except TimeoutError:
                    self._event("warning", "engage ignored: no link")
                    continue
            telemetry = self.vehicle_box.snapshot()
            if not telemetry.in_air:
                self.phase = FlightPhase.TAKING_OFF
                self.notifier.status("taking off")
                await self.link.wait_ready(timeout)
                await self.link.arm_and_takeoff(self.map.altitude_m, timeout)
                self._event("info", f"took off to {self.map.altitude_m:g} m")
            self._yaw_setpoint = self.vehicle_box.snapshot().yaw
            self.phase = FlightPhase.PRIMING
            await asyncio.sleep(_PRIME_S)
            if not self.link_status.connected:
                self.phase = FlightPhase.HOLD
                continue
            await self._wait_for_centred_stylus()
            if self.servo is not None:
                self.servo.engagement.require_centre("entering offboard")
            await self.link.start_offboard()
            self.link_status.offboard = True
            self.phase = FlightPhase.OFFBOARD
            self._engage_needed_after_loss = False
            self._event("info", "offboard: the operator flies (centre the stylus to engage)")
            self.notifier.status("offboard: flying by hand")
