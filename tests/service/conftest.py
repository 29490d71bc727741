"""Helpers for the service tests: an emulator + simulated Touch + service flight on loopback,
a UDP proxy that can drop the link, and fault-injecting device wrappers."""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest

from companion.maps import Map, load_map
from companion.service.app import Service, ServiceReport
from companion.service.config import ControlConfig, ServiceConfig, VehicleConfig
from companion.service.demo import free_udp_port
from sim.waypoint_pilot import PilotView


@pytest.fixture(scope="session")
def hallway() -> Map:
    return load_map("paper_hallway")


class UdpProxy:
    """Forwards UDP between a client (the service) and a server (the emulator) on 127.0.0.1;
    ``drop = True`` silently discards everything in both directions."""

    def __init__(self, server_port: int) -> None:
        self.server = ("127.0.0.1", server_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.upstream.bind(("127.0.0.1", 0))
        self.upstream.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.client: tuple[str, int] | None = None
        self.drop = False
        self.dropped = 0
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._down, daemon=True),
            threading.Thread(target=self._up, daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _down(self) -> None:  # client -> server
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            self.client = addr
            if self.drop:
                self.dropped += 1
                continue
            self.upstream.sendto(data, self.server)

    def _up(self) -> None:  # server -> client
        while not self._stop.is_set():
            try:
                data, _ = self.upstream.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if self.drop or self.client is None:
                self.dropped += 1
                continue
            self.sock.sendto(data, self.client)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(1.0)
        self.sock.close()
        self.upstream.close()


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
    proxy: UdpProxy | None
    report: ServiceReport | None = None

    def truth(self) -> np.ndarray:
        with self.emulator.lock:
            return self.emulator.vehicle.ground_truth.as_array()

    def column(self, name: str) -> np.ndarray:
        from sim import GROUND_TRUTH_FIELDS

        return self.truth()[:, GROUND_TRUTH_FIELDS.index(name)]

    def mode(self) -> str:
        from sim.autopilot import MODE_NAMES

        with self.emulator.lock:
            return MODE_NAMES.get(self.emulator.autopilot.mode, str(self.emulator.autopilot.mode))

    def velocity(self) -> np.ndarray:
        with self.emulator.lock:
            s = self.emulator.vehicle.state()
        return np.array(s.velocity[:2])


async def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.02)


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
) -> Flight:
    """Fly ``scenario`` once the service is flying; returns the finished flight."""
    from drivers import create_device
    from sim import Emulator, EmulatorConfig

    async def main() -> Flight:
        port = free_udp_port()
        emulator = Emulator(
            EmulatorConfig(map=m, fixed_altitude=fixed_altitude, airborne=airborne), listen=[f"udp://127.0.0.1:{port}"]
        )
        emulator.start()
        proxy = UdpProxy(port) if use_proxy else None
        url = f"udpout://127.0.0.1:{proxy.port if proxy else port}"
        cfg = ServiceConfig(
            control=replace(control or ControlConfig(), auto_engage=True),
            vehicle=VehicleConfig(url=url, connect_timeout_s=20.0),
        )
        box: list[Service] = []

        def perceive() -> PilotView | None:
            if not box:
                return None
            snap = box[0].vehicle_box.snapshot()
            if not math.isfinite(snap.position[0]):
                return None
            return PilotView(snap.position, snap.yaw, box[0].flying)

        device = create_device("sim", operator=operator_factory(perceive), realtime=True)
        device.open()
        used = wrap_device(device) if wrap_device else device
        service = Service(cfg, device=used, map=m, controller=controller)
        box.append(service)
        flight = Flight(service, emulator, used, proxy)
        stop = asyncio.Event()
        task = asyncio.create_task(service.run(stop=stop))
        try:
            await asyncio.wait_for(_wait_flying(service, task), 40.0)
            await asyncio.wait_for(scenario(flight), timeout_s)
        finally:
            stop.set()
            flight.report = await asyncio.wait_for(task, 20.0)
            device.close()
            if proxy:
                proxy.close()
            emulator.stop()
            emulator.close()
        return flight

    return asyncio.run(main())


async def _wait_flying(service: Service, task: asyncio.Task[Any]) -> None:
    while not service.flying:
        if task.done():
            raise AssertionError(f"service ended before flying: {task.result()}")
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
