"""``haptic-cbf demo``: a simulated pilot flies the map's targets through the real service.

By default the vehicle is the built-in MAVLink emulator (PX4-flavoured, in this process,
sending to the service on a free UDP port of 127.0.0.1, as PX4 SITL sends to 14540).
With ``vehicle_url`` the service flies an external autopilot instead (a PX4 or ArduCopter
SITL): contact is then judged from the vehicle's reported position in the map the service
placed, and, with a ``truth`` source (:mod:`sim.sitl`), from the simulator's ground truth
in the map placed at the vehicle's true boot pose.

The pilot (:class:`sim.waypoint_pilot.WaypointPilot`) holds a simulated Touch and sees the
vehicle where the service's map placement puts it, as a pilot sees a camera view.
"""

from __future__ import annotations

import asyncio
import math
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.maps import Map, load_map
from companion.placement import MapPlacement
from companion.service.app import Service, ServiceReport
from companion.service.config import PlacementConfig, ServiceConfig

__all__ = ["DemoResult", "free_udp_port", "run_demo"]

_DEFAULT_STATE_FILE = PlacementConfig().state_file


def _ephemeral_floor() -> int:
    """The lowest port Linux hands out as an ephemeral one (32768 if it cannot be read)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range", encoding="ascii") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now, below the ephemeral range: a port the
    system gave out as ephemeral could be handed to another socket (the emulator's, say)
    before the caller binds it (a BIND_ERROR seen once in CI)."""
    import random

    top = min(_ephemeral_floor(), 65536) - 1
    low = max(10000, top - 12000)
    for _ in range(200):
        port = random.randint(low, top)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # all taken: an ephemeral one
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class DemoResult:
    """What a demo flight did, from the service's, the vehicle's and (where known) the
    simulator's side. Clearances are from the vehicle disc to the nearest wall (m,
    negative: overlap)."""

    report: ServiceReport
    targets_reached: list[int] = field(default_factory=list)
    targets_total: int = 0
    crashed: bool = False
    contact_time_s: float = 0.0  #: emulator: its own collision model; external: from the truth
    flight_time_s: float = 0.0
    min_clearance_estimate: float = math.inf  #: the vehicle's reported position, in the service's map
    min_clearance_truth: float = math.nan  #: the simulator's truth, in the map at the true boot pose
    contact_time_estimate_s: float = 0.0
    truth: str = ""  #: where the truth came from
    ground_truth: np.ndarray | None = None
    estimate: np.ndarray | None = None  #: (N, 3) monotonic s, map north, map east (reported)
    emulator: Any = None
    reengagements: list[str] = field(default_factory=list)  #: why hand control had ended, each time

    @property
    def touched(self) -> bool:
        """Did the disc touch a wall, in truth if known, else in the estimate?"""
        if math.isfinite(self.min_clearance_truth):
            return self.min_clearance_truth < 0.0 or self.crashed
        return self.min_clearance_estimate < 0.0 or self.crashed or self.contact_time_s > 0.0

    def summary(self) -> str:
        servo = self.report.servo
        nan = math.nan
        truth = f"{self.min_clearance_truth:.3f} m ({self.truth})" if math.isfinite(self.min_clearance_truth) else "-"
        lines = [
            f"targets reached     {len(self.targets_reached)}/{self.targets_total}",
            f"crash               {'yes' if self.crashed else 'no'}",
            f"contact time        {self.contact_time_s:.2f} s (truth), {self.contact_time_estimate_s:.2f} s (estimate)",
            f"min clearance       {self.min_clearance_estimate:.3f} m (vehicle's estimate), truth {truth}",
            f"min barrier         {self.report.min_barrier:.3f}",
            f"flight time         {self.flight_time_s:.1f} s",
            f"servo loop          {servo.get('rate_hz', 0):.0f} Hz, period p50 {servo.get('period_p50_ms', nan):.3f}"
            f" ms, p99 {servo.get('period_p99_ms', nan):.3f} ms, max {servo.get('period_max_ms', nan):.1f} ms",
            f"filter step         p50 {servo.get('filter_p50_us', nan):.0f} us,"
            f" p99 {servo.get('filter_p99_us', nan):.0f} us",
            f"sample -> setpoint  p50 {self.report.latency_p50_ms:.1f} ms, p99 {self.report.latency_p99_ms:.1f} ms",
            f"setpoints sent      {self.report.setpoints_sent}",
            f"faults              {self.report.faults or 'none'}",
            f"refusals            {'; '.join(self.report.refusals) or 'none'}",
            f"re-engaged          {len(self.reengagements)} time(s)"
            + (f" ({'; '.join(self.reengagements)})" if self.reengagements else ""),
            f"vehicle at the end  {self.report.final_mode or 'unknown'}",
            f"exit                {self.report.exit_code} ({self.report.reason})",
        ]
        sensors = self.report.sensors
        if sensors:
            malformed = sum(sensors.get("malformed", {}).values())
            used, blind, memory = sensors.get("scans", 0), sensors.get("blind", 0), sensors.get("memory", 0)
            lines.insert(5, f"range scans         {used} used, {blind} blind, {malformed} malformed;"
                            f" {memory} returns remembered at the end")  # fmt: skip
        return "\n".join(lines)


def _clearances(m: Map, points: np.ndarray, radius: float) -> np.ndarray:
    return np.array([m.clearance(p) - radius for p in points]) if len(points) else np.zeros(0)


async def run_demo(
    config: ServiceConfig | None = None,
    *,
    map: Map | None = None,
    operator: Any = None,
    timeout_s: float = 240.0,
    telemetry: Any = None,
    until_done: bool = True,
    device_options: dict[str, Any] | None = None,
    emulator_config: Any = None,
    emulator_process: bool = False,
    vehicle_url: str | None = None,
    truth: Any = None,
    vision: Any = None,
    world: Map | None = None,
    lidar: Any = None,
    lidar_bridge: Any = None,
    reengage_after_s: float | None = 3.0,
    on_service: Callable[[Service], None] | None = None,
) -> DemoResult:
    """Fly one demo flight; returns when the pilot has reached every target (or timeout).

    ``emulator_config``: a :class:`sim.EmulatorConfig` for the built-in vehicle (its map is
    replaced by the demo's); ``emulator_process``: run it as a separate ``haptic-cbf
    emulator`` process, as a flight controller is on a real vehicle (crash and contact are
    then not reported). ``vehicle_url``: fly this external autopilot instead (MAVSDK URL);
    ``truth``: a :class:`sim.sitl.TruthSource` for its simulator's ground truth; ``vision``:
    a :class:`sim.sitl.VisionBridge` fed from that truth (PX4 SIH flown on external vision).
    ``world``: the built-in vehicle flies in this map, and contact is judged in it, while the
    service and the pilot use ``map`` (e.g. the world's rasterised occupancy grid).
    ``lidar``: a :class:`sim.lidar.LidarConfig` for the built-in vehicle; in the sensors modes
    it carries the default one unless told otherwise (the service then sees only its scans).
    ``reengage_after_s``: when hand control ends on its own (link lost, a stuck event loop,
    setpoints not followed, a failsafe) and the vehicle holds, the simulated operator
    re-engages after this long (s), as a person would with the button gesture; each time is
    counted in :attr:`DemoResult.reengagements`. None: the operator never re-engages.
    ``on_service``: called with the service once it exists, before it runs (tests watch it).
    ``lidar_bridge``: with ``truth``, a :class:`sim.sitl.LidarBridge` fed from that truth (the
    external autopilot's vehicle carries a MAVLink lidar)."""
    from drivers import create_device
    from sim.waypoint_pilot import PilotView, WaypointPilot

    cfg = config or ServiceConfig()
    m = map or load_map(cfg.map)
    truth_map = world or m
    state_dir = None
    if cfg.placement.state_file == _DEFAULT_STATE_FILE:  # a demo does not write /var/lib
        state_dir = tempfile.TemporaryDirectory(prefix="haptic-cbf-demo-")
        cfg = replace(cfg, placement=replace(cfg.placement, state_file=str(Path(state_dir.name) / "placement.json")))
    process = None
    emulator: Any = None
    recorder: Any = None
    if vehicle_url is None:
        from sim import Emulator, EmulatorConfig

        port = free_udp_port()
        vehicle_url = f"udpin://127.0.0.1:{port}"
        if emulator_process:
            lidar_args = ["--lidar"] if cfg.sensors.uses_sensors else []
            process = subprocess.Popen(
                [sys.executable, "-m", "sim.cli", "emulator", "--map", str(truth_map.source), "--fixed-altitude",
                 "--connect", f"udp://127.0.0.1:{port}", *lidar_args],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=_die_with_parent,
            )  # fmt: skip
        else:
            base = emulator_config or EmulatorConfig(fixed_altitude=True)
            if lidar is not None or (cfg.sensors.uses_sensors and base.lidar is None):
                from sim.lidar import LidarConfig

                base = replace(base, lidar=lidar or LidarConfig())
            emulator = Emulator(replace(base, map=truth_map), connect=[f"udp://127.0.0.1:{port}"])
            emulator.start()
        if cfg.vehicle.estimator_settle_s is None:
            # the built-in vehicle's estimator is steady from the start (PX4 SIH's GNSS-grade
            # one is not: there the autopilot's default of 15 s stands)
            cfg = replace(cfg, vehicle=replace(cfg.vehicle, estimator_settle_s=1.0))
    elif truth is not None:
        from sim.sitl import TruthRecorder

        recorder = TruthRecorder(truth)
        forward: list[Callable[[Any], None]] = []
        if vision is not None:  # one reader of the SIH truth port feeds both
            vision.open()
            forward.append(vision.handle)
        if lidar_bridge is not None:
            lidar_bridge.open()
            rows = recorder.rows
            forward.append(lambda _msg: lidar_bridge.handle_row(rows[-1]))
        if forward:

            def fan_out(msg: Any) -> None:
                for handler in forward:
                    handler(msg)

            recorder.forward = fan_out
        recorder.start()
    cfg = replace(
        cfg,
        vehicle=replace(cfg.vehicle, url=vehicle_url),
        control=replace(cfg.control, auto_engage=True),  # the simulated pilot engages at once
    )
    service_ref: list[Service] = []

    def perceive() -> PilotView | None:
        if not service_ref:
            return None
        service = service_ref[0]
        placed = service.vehicle_in_map()
        if placed is None:
            return None
        position, yaw = placed
        return PilotView(position, yaw, service.flying)

    device: Any = None
    pilot: Any = None
    if operator is None and cfg.control.servo_process:
        # the pilot holds the Touch in the servo process and sees what it sees (the inbox)
        touch = DemoTouch(m, cfg.params.teleop, dict(device_options or {}))
        service = Service(cfg, map=m, telemetry=telemetry, device_factory=touch)
    else:
        pilot = operator if operator is not None else WaypointPilot(m, perceive, teleop=cfg.params.teleop)
        device = create_device("sim", operator=pilot, realtime=True, **(device_options or {}))
        device.open()
        service = Service(cfg, device=device, map=m, telemetry=telemetry)
    service_ref.append(service)
    if on_service is not None:
        on_service(service)

    def progress() -> tuple[list[int], bool]:
        """The pilot's targets reached so far, and whether it is done."""
        if pilot is not None:
            return list(getattr(pilot, "reached", [])), bool(getattr(pilot, "done", False))
        remote = getattr(service.servo, "operator_progress", None)
        return (list(remote[0]), bool(remote[1])) if remote is not None else (list(final_progress[0]), False)

    final_progress: list[Any] = [[]]
    stop = asyncio.Event()
    started = time.monotonic()
    estimate: list[tuple[float, float, float]] = []
    interactive = sys.stdout.isatty()
    announced = 0

    reengagements: list[str] = []
    held_since = math.nan
    flown = False

    async def watch() -> None:
        nonlocal announced, held_since, flown
        while time.monotonic() - started < timeout_s:
            reached, done = progress()
            phase = service.phase.value
            flown = flown or phase == "offboard"
            if flown and phase == "hold" and reengage_after_s is not None and not done:
                if not math.isfinite(held_since):
                    held_since = time.monotonic()
                elif time.monotonic() - held_since >= reengage_after_s:
                    # the operator sees the vehicle holding and re-engages (the button gesture)
                    held_since = math.nan
                    ends = service.report.hand_control_ends
                    reengagements.append(ends[-1] if ends else "hold")
                    print(f"  re-engaging after a hold ({reengagements[-1]})", flush=True)
                    service.request_engage()
            else:
                held_since = math.nan
            placed = service.vehicle_in_map()
            if placed is not None and service.phase.value in ("offboard", "priming", "hold"):
                estimate.append((time.monotonic(), float(placed[0][0]), float(placed[0][1])))
            final_progress[0] = reached
            while announced < len(reached):
                print(f"  target {reached[announced] + 1} reached at {time.monotonic() - started:5.1f} s", flush=True)
                announced += 1
            if interactive:
                print(f"\r  {service.phase.value:10s} {time.monotonic() - started:6.1f} s ", end="", flush=True)
            if until_done and done:
                await asyncio.sleep(0.5)  # hover over the last target for a moment
                break
            if emulator is not None:
                with emulator.lock:
                    crashed = emulator.vehicle.crashed
                if crashed:
                    break
            await asyncio.sleep(0.05)
        stop.set()

    watcher = asyncio.create_task(watch())
    try:
        report = await service.run(stop=stop)
    finally:
        watcher.cancel()
        if device is not None:
            device.close()
        if emulator is not None:
            emulator.stop()
        if process is not None:
            process.terminate()
            process.wait(10.0)
        if recorder is not None:
            recorder.stop()
        if vision is not None:
            vision.close()
        if lidar_bridge is not None:
            lidar_bridge.close()
        if state_dir is not None:
            state_dir.cleanup()
    radius = cfg.params.vehicle_radius_m or m.vehicle_radius_m
    result = DemoResult(
        report=report,
        targets_reached=progress()[0] if pilot is not None else list(final_progress[0]),
        targets_total=len(m.targets),
        flight_time_s=time.monotonic() - started,
        reengagements=reengagements,
    )
    est = np.array(estimate, dtype=float).reshape(-1, 3)
    result.estimate = est
    if len(est):
        clear = _clearances(m, est[:, 1:], radius)
        result.min_clearance_estimate = float(clear.min())
        dt = np.diff(est[:, 0], prepend=est[0, 0])
        result.contact_time_estimate_s = float(dt[clear < 0.0].sum())
    if emulator is not None:
        with emulator.lock:
            state = emulator.vehicle.state()
            result.ground_truth = emulator.vehicle.ground_truth.as_array()
        result.crashed = bool(state.crashed)
        result.contact_time_s = float(state.contact_time)
        truth_xy = result.ground_truth[:, 1:3]
        result.min_clearance_truth = (
            float(_clearances(truth_map, truth_xy[::5], radius).min()) if len(truth_xy) else math.nan
        )
        result.truth = "emulator"
        result.emulator = emulator
        emulator.close()
    elif recorder is not None and recorder.rows:
        rows = recorder.array()
        boot = recorder.boot_pose()
        assert boot is not None
        true_map = MapPlacement.at_start_pose(m, boot[0], boot[1], boot[2], align_heading=cfg.placement.align_heading)
        flying = rows[:, 0] >= (est[0, 0] if len(est) else rows[-1, 0] + 1.0)
        pts = np.array([true_map.to_map(n, e) for n, e in rows[flying][:, 1:3]]).reshape(-1, 2)
        clear = _clearances(m, pts, radius)
        if len(clear):
            result.min_clearance_truth = float(clear.min())
            dt = np.diff(rows[flying][:, 0], prepend=rows[flying][0, 0])
            result.contact_time_s = float(dt[clear < 0.0].sum())
        result.truth = truth.kind if truth is not None else ""
        result.ground_truth = rows
    return result


@dataclass(frozen=True)
class DemoTouch:
    """Opens the demo's simulated Touch, held by a :class:`~sim.waypoint_pilot.WaypointPilot`,
    in the servo process (picklable: the service sends it there). The pilot sees the vehicle
    through the process's :class:`~companion.service.servo_process.ChildView`."""

    map: Map
    teleop: Any
    device_options: dict[str, Any]

    def __call__(self, view: Any) -> Any:
        from drivers import create_device
        from sim.waypoint_pilot import PilotView, WaypointPilot

        def perceive() -> PilotView | None:
            placed = view.vehicle_in_map()
            if placed is None:
                return None
            return PilotView(placed[0], placed[1], view.flying)

        pilot = WaypointPilot(self.map, perceive, teleop=self.teleop)
        return create_device("sim", operator=pilot, realtime=True, **self.device_options).open()


def _die_with_parent() -> None:
    """In a child before exec (Linux): SIGTERM when the parent dies, however it dies (a
    hang exit or a SIGKILL leaves no one to stop the emulator otherwise)."""
    if sys.platform == "linux":
        import ctypes
        import signal

        ctypes.CDLL(None).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
