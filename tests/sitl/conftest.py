"""Opt-in tests against real autopilot SITLs (PX4 SIH, ArduCopter SITL), skipped unless found.

Build them with the recipes in ``../shared/sitl/`` (or any checkout built the same way)
and point the tests at them:

    PX4_SIH_DIR=/path/to/PX4-Autopilot          # the checkout build.sh printed (PX4_DIR)
    ARDUCOPTER_BIN=/path/to/build/sitl/bin/arducopter
    HAPTIC_CBF_SITL_RECIPES=/path/to/shared/sitl   # default: ../shared/sitl beside the repo

Each test starts a fresh autopilot, relays its MAVLink through :class:`sim.relay.UdpRelay` (so a
test can cut either direction), runs the real :class:`~companion.service.app.Service`
with a simulated hand, and judges the flight from the autopilot's own log (PX4 ulog:
``vehicle_status.nav_state``, ``vehicle_local_position_groundtruth``; ArduPilot DataFlash:
``MODE``, ``SIM2``), with the relay's clock map between the two.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim.relay import UdpRelay

os.environ.setdefault("MAVLINK20", "1")

ROOT = Path(__file__).resolve().parents[2]
RECIPES = Path(os.environ.get("HAPTIC_CBF_SITL_RECIPES", ROOT.parent / "shared" / "sitl"))
PX4_DIR = os.environ.get("PX4_SIH_DIR", "")
ARDUCOPTER_BIN = os.environ.get("ARDUCOPTER_BIN", "")


def px4_available() -> bool:
    return (
        bool(PX4_DIR)
        and (Path(PX4_DIR) / "build/px4_sitl_default/bin/px4").exists()
        and (RECIPES / "px4-sih/run.sh").exists()
    )


def ardupilot_available() -> bool:
    return bool(ARDUCOPTER_BIN) and Path(ARDUCOPTER_BIN).exists() and (RECIPES / "ardupilot-sitl/run.sh").exists()


needs_px4 = pytest.mark.skipif(not px4_available(), reason="no PX4 SIH: set PX4_SIH_DIR (../shared/sitl/px4-sih)")
needs_ardupilot = pytest.mark.skipif(
    not ardupilot_available(), reason="no ArduCopter SITL: set ARDUCOPTER_BIN (../shared/sitl/ardupilot-sitl)"
)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --------------------------------------------------------------------- autopilots
@dataclass
class Sitl:
    """A running SITL: its kind, the port it sends the service link to, its run dir."""

    kind: str  # "px4" | "ardupilot"
    vehicle_port: int
    run_dir: Path
    process: subprocess.Popen[bytes] | None = None
    truth_url: str = ""
    vision: bool = False
    #: the simulator's truth for the whole session (and PX4's vision bridge fed from it: one
    #: bridge per PX4 boot, since it sets the EKF origin), None where a test brings its own
    truth: Any = None
    bridge: Any = None

    def start_truth(self) -> None:
        from sim.sitl import TruthRecorder, TruthSource, VisionBridge

        kind = "px4-sih" if self.kind == "px4" else "ardupilot-sitl"
        self.truth = TruthRecorder(TruthSource(kind, self.truth_url))
        if self.vision:
            self.bridge = VisionBridge()
            self.bridge.open()
            self.truth.forward = self.bridge.handle
        self.truth.start()

    def log_file(self) -> Path | None:
        pattern = "log/*/*.ulg" if self.kind == "px4" else "logs/*.BIN"
        files = sorted(self.run_dir.glob(pattern))
        return files[-1] if files else None

    def stop(self) -> None:
        if self.truth is not None:
            self.truth.stop()
        if self.bridge is not None:
            self.bridge.close()
        if self.kind == "px4":
            subprocess.run(
                [str(RECIPES / "px4-sih/run.sh"), "--stop", str(self.run_dir)], capture_output=True, timeout=30
            )
        elif self.process is not None:
            self.process.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(10)
            if self.process.poll() is None:
                self.process.kill()


def start_px4(run_dir: Path, *, vision: bool, truth: bool = True) -> Sitl:
    """A fresh PX4 SIH (on external vision: ``vision``), and its truth reader (``truth``)."""
    from sim.sitl import VISION_PARAMS

    env = dict(os.environ, PX4_DIR=PX4_DIR, RUN_DIR=str(run_dir))
    if vision:
        env.update({f"PX4_PARAM_{k}": str(v) for k, v in VISION_PARAMS.items()})
    subprocess.run([str(RECIPES / "px4-sih/run.sh"), "--bg"], env=env, check=True, capture_output=True, timeout=90)
    sitl = Sitl("px4", 14540, run_dir, truth_url="udpin:127.0.0.1:19410", vision=vision)
    if truth:
        sitl.start_truth()
    return sitl


def start_ardupilot(run_dir: Path, *, truth: bool = True) -> Sitl:
    log = (run_dir / "sitl.log").open("wb")
    process = subprocess.Popen(
        [str(RECIPES / "ardupilot-sitl/run.sh"), "--bin", ARDUCOPTER_BIN, "--udp", "127.0.0.1:14750",
         "--udp2", "127.0.0.1:14740", "--workdir", str(run_dir / "sitl")],
        stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    sitl = Sitl("ardupilot", 14740, run_dir / "sitl", process, truth_url="udpin:127.0.0.1:14750")
    if truth:
        sitl.start_truth()
    return sitl


@pytest.fixture
def run_dir() -> Iterator[Path]:
    keep = os.environ.get("HAPTIC_CBF_SITL_KEEP")
    path = Path(tempfile.mkdtemp(prefix="haptic-cbf-sitl-", dir=keep or None))
    yield path
    if not keep:
        shutil.rmtree(path, ignore_errors=True)


# ------------------------------------------------------------------------ flights
class Hand:
    """A hand the test steers (as tests/service's): a spring-damper towards ``target``
    (device frame, m); :meth:`command` holds the stylus where it asks for a body velocity."""

    def __init__(self) -> None:
        self.target = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        self.target = (0.0, 0.0, 0.0)

    def act(self, state: Any) -> Any:
        from drivers.sim import HandAction

        k, c = 150.0, 4.0
        force = tuple(k * (w - p) - c * v for w, p, v in zip(self.target, state.position, state.velocity, strict=True))
        return HandAction(force=(force[0], force[1], force[2]))

    def command(self, forward_mps: float = 0.0, right_mps: float = 0.0) -> None:
        speed = math.hypot(forward_mps, right_mps)
        if speed == 0.0:
            self.target = (0.0, 0.0, 0.0)
            return
        travel = 0.01 + 0.02 * speed
        self.target = (travel * right_mps / speed, 0.0, -travel * forward_mps / speed)


@dataclass
class SitlFlight:
    """What a scenario sees and leaves: the service, the relay, the hand, the truth, and
    marks (name -> monotonic s) the scenario set."""

    service: Any
    relay: UdpRelay
    hand: Any
    sitl: Sitl
    truth: Any
    marks: dict[str, float] = field(default_factory=dict)
    report: Any = None
    lidar: Any = None  #: the MAVLink lidar bridge, when the flight has one

    def mark(self, name: str) -> float:
        self.marks[name] = time.monotonic()
        return self.marks[name]


async def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.02)


def fly(
    sitl: Sitl,
    scenario: Callable[[SitlFlight], Awaitable[None]],
    *,
    mode: str = "filter",
    stop_when_done: bool = True,
    config_changes: dict[str, Any] | None = None,
    state_file: Path | None = None,
    timeout_s: float = 240.0,
    lidar: Any = None,
    map_path: Path | None = None,
    device_factory: Any = None,
) -> SitlFlight:
    """Fly ``scenario`` through the real service against ``sitl``; returns the flight.
    ``lidar``: a :class:`sim.lidar.LidarConfig`: a MAVLink lidar on the vehicle
    (:class:`sim.sitl.LidarBridge` fed from the SITL's truth), as ``flight.lidar``.
    ``map_path``: a map TOML to fly instead of ``paper_hallway``. ``device_factory``: the
    service opens the device with it in its servo process (``flight.hand`` is then unused)."""
    from companion.controller import CommandMode
    from companion.maps import load_map
    from companion.service.app import Service
    from companion.service.config import ControlConfig, PlacementConfig, SafetyConfig, ServiceConfig, VehicleConfig
    from drivers import create_device

    async def main() -> SitlFlight:
        service_port = free_port()
        relay = UdpRelay(sitl.vehicle_port, service_port)
        truth = sitl.truth
        hand = Hand()
        m = load_map(map_path if map_path is not None else "paper_hallway")
        cfg = ServiceConfig(
            control=ControlConfig(mode=CommandMode(mode), auto_engage=True),
            vehicle=VehicleConfig(url=f"udpin://127.0.0.1:{service_port}", connect_timeout_s=60.0),
            safety=SafetyConfig(hang_exit_s=0.0),
            placement=PlacementConfig(state_file=str(state_file or (sitl.run_dir / "placement.json"))),
        )
        for section, values in (config_changes or {}).items():
            cfg = replace(cfg, **{section: replace(getattr(cfg, section), **values)})
        device = None
        if device_factory is not None:
            service = Service(cfg, device_factory=device_factory, map=m)
        else:
            device = create_device("sim", operator=hand, realtime=True)
            device.open()
            service = Service(cfg, device=device, map=m)
        flight = SitlFlight(service, relay, hand, sitl, truth)
        previous_forward = truth.forward if truth is not None else None
        if lidar is not None:
            from sim.sitl import LidarBridge

            assert truth is not None, "a lidar needs the SITL's truth"
            bridge = LidarBridge(m, f"udpout:127.0.0.1:{service_port}", lidar)
            bridge.open()
            flight.lidar = bridge
            rows = truth.rows

            def forward(msg: Any) -> None:
                if previous_forward is not None:
                    previous_forward(msg)
                if rows:
                    bridge.handle_row(rows[-1])

            truth.forward = forward
        stop = asyncio.Event()
        task = asyncio.create_task(service.run(stop=stop))
        try:
            await asyncio.wait_for(scenario(flight), timeout_s)
        finally:
            if stop_when_done:
                stop.set()
            flight.report = await asyncio.wait_for(task, 60.0)
            if device is not None:
                device.close()
            if flight.lidar is not None:
                truth.forward = previous_forward
                flight.lidar.close()
            await asyncio.sleep(1.0)  # the autopilot logs the last mode change
            relay.close()
        return flight

    return asyncio.run(main())


async def until_flying(flight: SitlFlight, timeout: float = 150.0) -> None:
    service = flight.service
    await wait_until(lambda: service.flying or bool(service.report.refusals), timeout, "the service to fly")
    assert service.flying, f"the service refused: {service.report.refusals}"


# --------------------------------------------------------------------- judging
@dataclass
class Timeline:
    """From the autopilot's log: its modes over time and the true horizontal speed, both
    on the autopilot's boot clock (s)."""

    modes: list[tuple[float, str]]
    truth_t: np.ndarray
    truth_speed: np.ndarray
    truth_xy: np.ndarray

    def mode_at(self, t: float) -> str:
        current = ""
        for ts, name in self.modes:
            if ts > t:
                break
            current = name
        return current

    def first_mode_after(self, t: float, names: set[str]) -> float:
        return next((ts for ts, name in self.modes if ts >= t and name in names), math.inf)

    def stopped_after(self, t: float, speed: float = 0.1, hold_s: float = 0.5) -> float:
        """First time >= t from which the true speed stays below ``speed`` for ``hold_s``."""
        idx = np.flatnonzero(self.truth_t >= t)
        for i in idx:
            j = np.flatnonzero((self.truth_t >= self.truth_t[i]) & (self.truth_t <= self.truth_t[i] + hold_s))
            if len(j) and np.all(self.truth_speed[j] < speed):
                return float(self.truth_t[i])
        return math.inf

    def max_speed(self, t0: float, t1: float) -> float:
        sel = (self.truth_t >= t0) & (self.truth_t <= t1)
        return float(self.truth_speed[sel].max()) if sel.any() else math.nan

    def travel(self, t0: float, t1: float) -> float:
        sel = np.flatnonzero((self.truth_t >= t0) & (self.truth_t <= t1))
        if len(sel) < 2:
            return math.nan
        return float(np.hypot(*(self.truth_xy[sel[-1]] - self.truth_xy[sel[0]])))


_PX4_NAV = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "MISSION", 4: "HOLD", 5: "RETURN", 14: "OFFBOARD",
            15: "STABILIZED", 17: "TAKEOFF", 18: "LAND", 19: "FOLLOW_TARGET", 20: "PRECLAND"}  # fmt: skip


def timeline(sitl: Sitl) -> Timeline:
    log = sitl.log_file()
    assert log is not None, f"no flight log in {sitl.run_dir}"
    if sitl.kind == "px4":
        pyulog = pytest.importorskip("pyulog")
        ul = pyulog.ULog(str(log), ["vehicle_status", "vehicle_local_position_groundtruth"])
        data = {d.name: d.data for d in ul.data_list}
        st = data["vehicle_status"]
        modes: list[tuple[float, str]] = []
        for ts, nav in zip(st["timestamp"] / 1e6, st["nav_state"], strict=True):
            name = _PX4_NAV.get(int(nav), f"NAV_{int(nav)}")
            if not modes or modes[-1][1] != name:
                modes.append((float(ts), name))
        gt = data["vehicle_local_position_groundtruth"]
        t = gt["timestamp"] / 1e6
        return Timeline(modes, t, np.hypot(gt["vx"], gt["vy"]), np.column_stack((gt["x"], gt["y"])))
    from pymavlink import mavutil

    from companion.service.autopilots.ardupilot import COPTER_MODES

    dlog = mavutil.mavlink_connection(str(log))
    modes = []
    rows = []
    while (m := dlog.recv_match(type=["MODE", "SIM2"])) is not None:
        if m.get_type() == "MODE":
            modes.append((m.TimeUS / 1e6, COPTER_MODES.get(int(m.ModeNum), str(m.ModeNum))))
        else:
            rows.append((m.TimeUS / 1e6, m.PN, m.PE, m.VN, m.VE))
    arr = np.array(rows).reshape(-1, 5)
    return Timeline(modes, arr[:, 0], np.hypot(arr[:, 3], arr[:, 4]), arr[:, 1:3])
