"""``haptic-cbf demo``: emulator + simulated pilot + the service, on loopback.

Starts the built-in MAVLink emulator (a PX4-flavoured double integrator) on a free UDP
port, a simulated Touch held by :class:`sim.waypoint_pilot.WaypointPilot`, and the real
service (MAVSDK, 1 kHz servo thread, setpoint sender), flies the map's targets with the
chosen condition and mode, and prints a summary.
"""

from __future__ import annotations

import asyncio
import math
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from companion.maps import Map, load_map
from companion.service.app import Service, ServiceReport
from companion.service.config import ServiceConfig, VehicleConfig

__all__ = ["DemoResult", "free_udp_port", "run_demo"]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class DemoResult:
    """What a demo flight did, from the service's and the emulator's side."""

    report: ServiceReport
    targets_reached: list[int] = field(default_factory=list)
    targets_total: int = 0
    crashed: bool = False
    contact_time_s: float = 0.0
    flight_time_s: float = 0.0
    ground_truth: np.ndarray | None = None
    emulator: Any = None

    def summary(self) -> str:
        servo = self.report.servo
        nan = math.nan
        lines = [
            f"targets reached     {len(self.targets_reached)}/{self.targets_total}",
            f"crash               {'yes' if self.crashed else 'no'}",
            f"contact time        {self.contact_time_s:.2f} s",
            f"min barrier         {self.report.min_barrier:.3f}",
            f"flight time         {self.flight_time_s:.1f} s",
            f"servo loop          {servo.get('rate_hz', 0):.0f} Hz, period p50 {servo.get('period_p50_ms', nan):.3f}"
            f" ms, p99 {servo.get('period_p99_ms', nan):.3f} ms, max {servo.get('period_max_ms', nan):.1f} ms",
            f"filter step         p50 {servo.get('filter_p50_us', nan):.0f} us,"
            f" p99 {servo.get('filter_p99_us', nan):.0f} us",
            f"sample -> setpoint  p50 {self.report.latency_p50_ms:.1f} ms, p99 {self.report.latency_p99_ms:.1f} ms",
            f"setpoints sent      {self.report.setpoints_sent}",
            f"faults              {self.report.faults or 'none'}",
            f"exit                {self.report.exit_code} ({self.report.reason})",
        ]
        return "\n".join(lines)


async def run_demo(
    config: ServiceConfig | None = None,
    *,
    map: Map | None = None,
    operator: Any = None,
    timeout_s: float = 240.0,
    telemetry: Any = None,
    until_done: bool = True,
    device_options: dict[str, Any] | None = None,
    link_url: str | None = None,
    emulator_port: int | None = None,
    emulator_process: bool = False,
) -> DemoResult:
    """Fly one demo flight; returns when the pilot has reached every target (or timeout).

    ``emulator_process``: run the emulator as a separate ``haptic-cbf emulator`` process, as
    a flight controller is on a real vehicle (crash and contact are then not reported)."""
    from drivers import create_device
    from sim import Emulator, EmulatorConfig
    from sim.waypoint_pilot import PilotView, WaypointPilot

    cfg = config or ServiceConfig()
    m = map or load_map(cfg.map)
    port = emulator_port or free_udp_port()
    url = link_url or f"udpout://127.0.0.1:{port}"
    cfg = replace(
        cfg,
        vehicle=replace(cfg.vehicle if cfg.vehicle else VehicleConfig(), url=url),
        control=replace(cfg.control, auto_engage=True),  # the simulated pilot engages at once
    )
    process = None
    emulator: Any = None
    if emulator_process:
        process = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", "emulator", "--map", str(m.source), "--fixed-altitude",
             "--listen", f"udp://127.0.0.1:{port}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
    else:
        emulator = Emulator(EmulatorConfig(map=m, fixed_altitude=True), listen=[f"udp://127.0.0.1:{port}"])
        emulator.start()
    service_ref: list[Service] = []

    def perceive() -> PilotView | None:
        if not service_ref:
            return None
        service = service_ref[0]
        snap = service.vehicle_box.snapshot()
        if not math.isfinite(snap.position[0]):
            return None
        return PilotView(snap.position, snap.yaw, service.flying)

    pilot = operator if operator is not None else WaypointPilot(m, perceive, teleop=cfg.params.teleop)
    device = create_device("sim", operator=pilot, realtime=True, **(device_options or {}))
    device.open()
    service = Service(cfg, device=device, map=m, telemetry=telemetry)
    service_ref.append(service)
    stop = asyncio.Event()
    started = time.monotonic()

    interactive = sys.stdout.isatty()
    announced = 0

    async def watch() -> None:
        nonlocal announced
        while time.monotonic() - started < timeout_s:
            reached = getattr(pilot, "reached", [])
            while announced < len(reached):
                print(f"  target {reached[announced] + 1} reached at {time.monotonic() - started:5.1f} s", flush=True)
                announced += 1
            if interactive:
                phase = service.phase.value
                print(f"\r  {phase:10s} {time.monotonic() - started:6.1f} s ", end="", flush=True)
            if until_done and getattr(pilot, "done", False):
                await asyncio.sleep(0.5)  # hover over the last target for a moment
                break
            if emulator is not None:
                with emulator.lock:
                    crashed = emulator.vehicle.crashed
                if crashed:
                    break
            await asyncio.sleep(0.1)
        stop.set()

    watcher = asyncio.create_task(watch())
    try:
        report = await service.run(stop=stop)
    finally:
        watcher.cancel()
        device.close()
        if emulator is not None:
            emulator.stop()
        if process is not None:
            process.terminate()
            process.wait(10.0)
    result = DemoResult(
        report=report,
        targets_reached=list(getattr(pilot, "reached", [])),
        targets_total=len(m.targets),
        flight_time_s=time.monotonic() - started,
    )
    if emulator is not None:
        with emulator.lock:
            state = emulator.vehicle.state()
            result.ground_truth = emulator.vehicle.ground_truth.as_array()
        result.crashed = bool(state.crashed)
        result.contact_time_s = float(state.contact_time)
        result.emulator = emulator
        emulator.close()
    return result
