"""Helpers for the service tests: an emulator + simulated Touch + service flight on loopback,
a relay that can cut the link, the emulator's mode log, and fault-injecting device wrappers."""

from __future__ import annotations

import asyncio
import math
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.maps import Map, load_map
from companion.service.app import Service, ServiceReport
from companion.service.config import (
    ControlConfig,
    PlacementConfig,
    PlacementMode,
    SafetyConfig,
    ServiceConfig,
    VehicleConfig,
)
from companion.service.demo import free_udp_port
from sim.relay import UdpRelay
from sim.waypoint_pilot import PilotView


@pytest.fixture(scope="session")
def hallway() -> Map:
    return load_map("paper_hallway")


class FaultyDevice:
    """Wraps a driver; ``fault`` = "stale" (no samples), "hang" (one read blocks for
    ``hang_s``: a hung servo loop) or None."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.fault: str | None = None
        self.hang_s = 1.0
        self.hung_at = math.nan

    def read(self, timeout: float | None = None) -> Any:
        from drivers.errors import DeviceTimeoutError

        if self.fault == "stale":
            time.sleep(timeout or 0.0)
            raise DeviceTimeoutError("injected: no sample")
        if self.fault == "hang":
            self.fault = None
            self.hung_at = time.monotonic()
            time.sleep(self.hang_s)
        return self.inner.read(timeout)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


@dataclass
class Flight:
    service: Service
    emulator: Any
    device: Any
    relay: UdpRelay | None
    report: ServiceReport | None = None
    marks: dict[str, float] = field(default_factory=dict)
    wall_marks: dict[str, float] = field(default_factory=dict)  #: the same marks in time.monotonic() s
    modes: ModeLog | None = None
    task: asyncio.Task[ServiceReport] | None = None

    @property
    def proxy(self) -> UdpRelay | None:
        return self.relay

    def truth(self) -> np.ndarray:
        """The emulator's ground truth rows (map frame)."""
        with self.emulator.lock:
            return self.emulator.vehicle.ground_truth.as_array()

    def column(self, name: str) -> np.ndarray:
        from sim import GROUND_TRUTH_FIELDS

        return self.truth()[:, GROUND_TRUTH_FIELDS.index(name)]

    def mode(self) -> str:
        with self.emulator.lock:
            return str(self.emulator.autopilot.mode_name)

    def velocity(self) -> np.ndarray:
        with self.emulator.lock:
            s = self.emulator.vehicle.state()
        return np.array(s.velocity[:2])

    def sim_time(self) -> float:
        with self.emulator.lock:
            return float(self.emulator.vehicle.t)

    def mark(self, name: str) -> float:
        """Record the emulator's time now under ``name`` (s of simulated time)."""
        self.marks[name] = self.sim_time()
        self.wall_marks[name] = time.monotonic()
        return self.marks[name]

    def events_after(self, name: str) -> list[str]:
        """The service's events from the mark ``name`` on, each with its time after it (s)."""
        assert self.report is not None
        t0 = self.wall_marks[name]
        return [f"+{t - t0:.2f} {level} {text}" for t, level, text in self.report.events if t >= t0 - 0.05]


async def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.02)


class ModeLog:
    """The emulator's flight modes over simulated time, sampled every 10 ms in a thread."""

    def __init__(self, emulator: Any) -> None:
        self.emulator = emulator
        self.modes: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            with self.emulator.lock:
                t, name = float(self.emulator.vehicle.t), str(self.emulator.autopilot.mode_name)
            if not self.modes or self.modes[-1][1] != name:
                self.modes.append((t, name))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)

    def first_after(self, t: float, names: set[str]) -> float:
        return next((ts for ts, name in self.modes if ts >= t and name in names), math.inf)

    def at(self, t: float) -> str:
        current = ""
        for ts, name in self.modes:
            if ts > t:
                break
            current = name
        return current


def local_placement(m: Map) -> PlacementConfig:
    """The emulator boots at the map's start: local (0, 0) is the map's start, so the map's
    origin is at minus the start in the local frame."""
    return PlacementConfig(mode=PlacementMode.LOCAL, north_m=-m.start.north, east_m=-m.start.east, yaw_deg=0.0)


def flight_config(
    m: Map, url: str, control: ControlConfig | None, *, airborne: bool, state_file: str, **sections: dict[str, Any]
) -> ServiceConfig:
    """The service config the tests fly with: fast start-up (no settling, no process exit on a
    stalled loop: it would end pytest), the map placed for an airborne start."""
    cfg = ServiceConfig(
        control=replace(control or ControlConfig(), auto_engage=True),
        vehicle=VehicleConfig(url=url, connect_timeout_s=20.0, estimator_settle_s=0.2, ready_timeout_s=30.0),
        safety=SafetyConfig(hang_exit_s=0.0),
        placement=local_placement(m) if airborne else PlacementConfig(state_file=state_file),
    )
    for section, values in sections.items():
        cfg = replace(cfg, **{section: replace(getattr(cfg, section), **values)})
    return cfg


def run_flight(
    m: Map,
    scenario: Callable[[Flight], Awaitable[None]],
    *,
    operator_factory: Callable[[Callable[[], PilotView | None]], Any],
    control: ControlConfig | None = None,
    airborne: bool = True,
    use_proxy: bool = False,
    wrap_device: Callable[[Any], Any] | None = None,
    controller: Any = None,
    timeout_s: float = 120.0,
    fixed_altitude: bool = True,
    autopilot: str = "px4",
    emulator: dict[str, Any] | None = None,
    config: dict[str, dict[str, Any]] | None = None,
    wait_flying: bool = True,
    modes: bool = False,
    drop_ids: set[int] | None = None,
    drop_up_ids: set[int] | None = None,
    device_factory: Any = None,
) -> Flight:
    """Fly ``scenario`` once the service is flying (or at once, ``wait_flying=False``);
    returns the finished flight. The emulator sends to the service as PX4 SITL does
    (``--connect``), optionally through a :class:`sim.relay.UdpRelay` that can cut it
    (``drop_ids`` / ``drop_up_ids``: messages the relay drops from the start).
    ``device_factory``: the servo runs in its own process and opens the device with it
    (``operator_factory`` is then unused)."""
    from drivers import create_device
    from sim import Emulator, EmulatorConfig

    async def main() -> Flight:
        service_port = free_udp_port()
        relay = UdpRelay(0, service_port) if use_proxy else None
        if relay is not None:
            relay.drop_ids = set(drop_ids or ())
            relay.drop_up_ids = set(drop_up_ids or ())
        target = relay.vehicle_port if relay is not None else service_port
        options: dict[str, Any] = {"warmup_s": 0.5} if autopilot == "ardupilot" else {}
        options.update(emulator or {})
        emu = Emulator(
            EmulatorConfig(map=m, fixed_altitude=fixed_altitude, airborne=airborne, autopilot=autopilot, **options),
            connect=[f"udp://127.0.0.1:{target}"],
        )
        emu.start()
        mode_log = ModeLog(emu) if modes else None
        with tempfile.TemporaryDirectory(prefix="haptic-cbf-test-") as tmp:
            cfg = flight_config(
                m, f"udpin://127.0.0.1:{service_port}", control, airborne=airborne,
                state_file=str(Path(tmp) / "placement.json"), **(config or {}),
            )  # fmt: skip
            box: list[Service] = []

            def perceive() -> PilotView | None:
                if not box:
                    return None
                placed = box[0].vehicle_in_map()
                if placed is None:
                    return None
                return PilotView(placed[0], placed[1], box[0].flying)

            device: Any = None
            used: Any = None
            if device_factory is not None:
                cfg = replace(cfg, control=replace(cfg.control, servo_process=True))
                service = Service(cfg, map=m, controller=controller, device_factory=device_factory)
            else:
                device = create_device("sim", operator=operator_factory(perceive), realtime=True)
                device.open()
                used = wrap_device(device) if wrap_device else device
                service = Service(cfg, device=used, map=m, controller=controller)
            box.append(service)
            flight = Flight(service, emu, used, relay, modes=mode_log)
            stop = asyncio.Event()
            task = asyncio.create_task(service.run(stop=stop))
            flight.task = task
            try:
                if wait_flying:
                    await asyncio.wait_for(_wait_flying(service, task), 60.0)
                await asyncio.wait_for(scenario(flight), timeout_s)
            finally:
                stop.set()
                flight.report = await asyncio.wait_for(task, 30.0)
                if device is not None:
                    device.close()
                if relay:
                    relay.close()
                if mode_log is not None:
                    await asyncio.sleep(0.3)
                    mode_log.stop()
                emu.stop()
                emu.close()
        return flight

    return asyncio.run(main())


async def _wait_flying(service: Service, task: asyncio.Task[Any]) -> None:
    while not service.flying:
        if task.done():
            raise AssertionError(f"service ended before flying: {task.result()}")
        if service.report.refusals:
            raise AssertionError(f"service refused to fly: {service.report.refusals}")
        await asyncio.sleep(0.05)


class TestHand:
    """A hand the test steers: a spring-damper towards ``target`` (device frame, m); with
    ``nan = True`` the stylus reading turns non-finite (a broken encoder)."""

    __test__ = False  # a helper, not a test class

    def __init__(self) -> None:
        self.target = (0.0, 0.0, 0.0)
        self.nan = False

    def reset(self) -> None:
        self.target = (0.0, 0.0, 0.0)

    def act(self, state: Any) -> Any:
        from drivers.sim import HandAction

        if self.nan:
            return HandAction(position=(math.nan, 0.0, 0.0), velocity=(0.0, 0.0, 0.0))
        k, c = 150.0, 4.0
        force = tuple(k * (w - p) - c * v for w, p, v in zip(self.target, state.position, state.velocity, strict=True))
        return HandAction(force=(force[0], force[1], force[2]))

    def command(self, forward_mps: float = 0.0, right_mps: float = 0.0) -> None:
        """Hold the stylus where it commands this body velocity (m/s)."""
        speed = math.hypot(forward_mps, right_mps)
        if speed == 0.0:
            self.target = (0.0, 0.0, 0.0)
            return
        travel = 0.01 + 0.02 * speed
        self.target = (travel * right_mps / speed, 0.0, -travel * forward_mps / speed)
