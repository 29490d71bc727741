"""The service against real PX4 and ArduCopter SITLs (opt-in: see conftest.py).

Every number asserted here is read from the autopilot's own log after the flight; each
test prints what it measured (``pytest -s``)."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from conftest import (
    ROOT,
    SitlFlight,
    fly,
    needs_ardupilot,
    needs_px4,
    start_ardupilot,
    start_px4,
    timeline,
    until_flying,
    wait_until,
)

HOLD = {"px4": {"HOLD"}, "ardupilot": {"BRAKE", "LOITER"}}


def start(kind: str, run_dir, vision: bool = True, truth: bool = True):  # type: ignore[no-untyped-def]
    return start_px4(run_dir, vision=vision, truth=truth) if kind == "px4" else start_ardupilot(run_dir, truth=truth)


AUTOPILOTS = [pytest.param("px4", marks=needs_px4), pytest.param("ardupilot", marks=needs_ardupilot)]


def show_events(flight: SitlFlight) -> None:
    """The service's events (shown with -s; they explain a failure)."""
    assert flight.report is not None
    for t, level, text in flight.report.events:
        print(f"  {t:8.2f} {level:7s} {text}")


async def cruise(flight: SitlFlight, seconds: float = 3.0, speed: float = 0.6) -> None:
    """Fly north up the hallway's first lane."""
    await until_flying(flight)
    flight.hand.command(forward_mps=speed)
    await asyncio.sleep(seconds)


# ------------------------------------------------------------------ hallway flights
@needs_px4
def test_px4_gps_grade_estimator_is_refused(run_dir) -> None:  # type: ignore[no-untyped-def]
    sitl = start_px4(run_dir, vision=False)
    try:

        async def scenario(flight: SitlFlight) -> None:
            await asyncio.sleep(1.0)
            await wait_until(lambda: bool(flight.service.report.refusals), 90.0, "a refusal")

        flight = fly(sitl, scenario, config_changes={"vehicle": {"ready_timeout_s": 45.0}})
    finally:
        sitl.stop()
    text = " ".join(flight.report.refusals)
    print("refusal:", text)
    assert "estimator accuracy too poor for the lane" in text
    assert flight.report.setpoints_sent == 0


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
@pytest.mark.parametrize("mode", ["feedback", "filter"])
def test_hallway_five_targets(autopilot: str, mode: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    from companion.controller import CommandMode
    from companion.service.config import ControlConfig, PlacementConfig, ServiceConfig
    from companion.service.demo import run_demo
    from sim.sitl import TruthSource, VisionBridge

    sitl = start(autopilot, run_dir, truth=False)  # the demo reads the truth itself
    try:
        cfg = ServiceConfig(control=ControlConfig(mode=CommandMode(mode)),
                            placement=PlacementConfig(state_file=str(run_dir / "placement.json")))  # fmt: skip
        if autopilot == "px4":
            truth = TruthSource("px4-sih", sitl.truth_url)
            url = "udpin://127.0.0.1:14540"
            result = asyncio.run(run_demo(cfg, vehicle_url=url, timeout_s=300.0, truth=truth, vision=VisionBridge()))
        else:
            truth = TruthSource("ardupilot-sitl", sitl.truth_url)
            result = asyncio.run(run_demo(cfg, vehicle_url="udpin://127.0.0.1:14740", timeout_s=300.0, truth=truth))
    finally:
        sitl.stop()
    print(result.summary())
    print(nearest_approach(result, what="the first estimate"))
    assert len(result.targets_reached) == result.targets_total == 5
    assert result.min_clearance_estimate >= 0.0
    assert result.min_clearance_truth >= 0.0
    assert result.report.final_mode in HOLD[autopilot]


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_hallway_on_sensors_alone(autopilot: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    """Issue 13 on a real autopilot: the service knows none of the map's obstacles; a MAVLink
    lidar on the simulated vehicle (ray-cast at the SITL's true pose) is all it sees. The
    pilot flies the demo in feedback mode; contact is judged on the SITL's truth."""
    from companion.maps import load_map
    from companion.service.config import PlacementConfig, SensorsConfig, ServiceConfig
    from companion.service.demo import run_demo
    from sim.lidar import LidarConfig
    from sim.sitl import LidarBridge, TruthSource, VisionBridge

    hallway = load_map("paper_hallway")
    sitl = start(autopilot, run_dir, truth=False)
    try:
        cfg = ServiceConfig(sensors=SensorsConfig(mode="sensors"),
                            placement=PlacementConfig(state_file=str(run_dir / "placement.json")))  # fmt: skip
        lidar = LidarConfig(noise_m=0.03, dropout=0.05)
        if autopilot == "px4":
            url = "udpin://127.0.0.1:14540"
            bridge = LidarBridge(hallway, "udpout:127.0.0.1:14540", lidar)
            result = asyncio.run(run_demo(cfg, vehicle_url=url, timeout_s=300.0, truth=TruthSource("px4-sih",
                                 sitl.truth_url), vision=VisionBridge(), lidar_bridge=bridge))  # fmt: skip
        else:
            url = "udpin://127.0.0.1:14740"
            bridge = LidarBridge(hallway, "udpout:127.0.0.1:14740", lidar)
            result = asyncio.run(run_demo(cfg, vehicle_url=url, timeout_s=300.0,
                                          truth=TruthSource("ardupilot-sitl", sitl.truth_url), lidar_bridge=bridge))
    finally:
        sitl.stop()
    print(result.summary())
    print("sensors:", result.report.sensors, "bridge sent", bridge.sent, bridge.error)
    assert any("the map's obstacles are not used" in text for _, _, text in result.report.events)
    assert len(result.targets_reached) == result.targets_total == 5
    assert result.min_clearance_truth >= 0.0
    assert result.report.sensors["scans"] > 300 and not result.report.sensors["malformed"]
    # every scan the service used came from the lidar: the autopilot sent none of its own
    assert result.report.sensors["scans"] <= bridge.sent
    assert result.report.final_mode in HOLD[autopilot]


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_a_silent_lidar_stops_the_vehicle(autopilot: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    """Sensors mode on a real autopilot: cruising north on the lidar's barriers alone, the
    lidar falls silent. The servo's stale-scan fault must stop the vehicle (the usual safe
    behaviour of a servo fault), and it must stay put while the hand still pushes."""
    from sim.lidar import LidarConfig

    sitl = start(autopilot, run_dir)

    async def scenario(flight: SitlFlight) -> None:
        await cruise(flight)
        flight.mark("silent")
        flight.lidar.paused = True
        await asyncio.sleep(6.0)
        flight.mark("end")

    try:
        flight = fly(sitl, scenario, config_changes={"sensors": {"mode": "sensors"}}, lidar=LidarConfig())
    finally:
        sitl.stop()
    tl = timeline(sitl)
    silent, end = (flight.relay.to_boot(flight.marks[k]) for k in ("silent", "end"))
    stopped = tl.stopped_after(silent, speed=0.2) - silent
    moved = tl.travel(silent + 2.0, end)
    show_events(flight)
    texts = [text for _, _, text in flight.report.events]
    print(f"{autopilot} lidar silent: stopped +{stopped:.2f} s, moved {moved:.2f} m from +2 s to the end; "
          f"scans {flight.report.sensors}; modes {tl.modes}")  # fmt: skip
    assert any("fault: range scan stale" in text for text in texts)
    assert stopped <= 2.0
    # a servo fault flies zero velocity in offboard (no position hold, unlike a link loss's
    # Hold): the estimate's drift at hover speeds, below 0.2 m/s; the cruise would be 2.4 m
    assert moved < 0.2 * (end - silent - 2.0)


# -------------------------------------------------------------------------- link
@pytest.mark.parametrize("autopilot", AUTOPILOTS)
@pytest.mark.parametrize("direction", ["both", "down", "up"])
def test_link_cut_ends_holding_and_stays_put(autopilot: str, direction: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    sitl = start(autopilot, run_dir)

    async def scenario(flight: SitlFlight) -> None:
        await cruise(flight)
        flight.mark("cut")
        flight.relay.drop_down = direction in ("both", "down")
        flight.relay.drop_up = direction in ("both", "up")
        await asyncio.sleep(5.0)
        flight.relay.drop_down = flight.relay.drop_up = False
        flight.mark("restore")
        await asyncio.sleep(6.0)  # the hand still pushes forward: nothing may move
        flight.mark("end")

    try:
        flight = fly(sitl, scenario)
    finally:
        sitl.stop()
    tl = timeline(sitl)
    cut, restore, end = (flight.relay.to_boot(flight.marks[k]) for k in ("cut", "restore", "end"))
    hold_mode = tl.first_mode_after(cut, HOLD[autopilot]) - cut
    stopped = tl.stopped_after(cut, speed=0.2) - cut  # a hovering SIH wanders at up to 0.2 m/s
    moved_after = tl.travel(restore + 0.5, end)
    show_events(flight)
    print(f"boot times: cut {cut:.3f}, restore {restore:.3f}, end {end:.3f}")
    print(f"{autopilot} cut {direction}: hold mode +{hold_mode:.2f} s, stopped +{stopped:.2f} s, "
          f"moved {moved_after:.2f} m after the link came back; modes {tl.modes}")  # fmt: skip
    assert min(hold_mode, stopped) <= 1.5
    assert math.isfinite(hold_mode)  # it holds in a hold mode by the end
    assert moved_after < 0.6  # a hovering SIH wanders 0.2-0.4 m; the stale 0.6 m/s would be 3.6 m
    assert tl.mode_at(end) in HOLD[autopilot]


# ------------------------------------------------------------------ stalls, exits
@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_frozen_servo_loop_stops_the_vehicle(autopilot: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    sitl = start(autopilot, run_dir)

    async def scenario(flight: SitlFlight) -> None:
        await cruise(flight)
        device = flight.service.device
        original = device.read

        def hung_read(timeout: float | None = None):  # type: ignore[no-untyped-def]
            device.read = original
            time.sleep(2.0)  # the servo thread hangs in the driver
            return original(timeout)

        flight.mark("freeze")
        device.read = hung_read
        await asyncio.sleep(4.0)

    try:
        flight = fly(sitl, scenario)
    finally:
        sitl.stop()
    tl = timeline(sitl)
    freeze = flight.relay.to_boot(flight.marks["freeze"])
    v0 = tl.max_speed(freeze - 0.5, freeze)
    half = next((t for t, v in zip(tl.truth_t, tl.truth_speed, strict=True) if t >= freeze and v < 0.5 * v0), math.inf)
    stopped = tl.stopped_after(freeze, speed=0.2) - freeze
    show_events(flight)
    print(f"{autopilot} frozen servo: {v0:.2f} m/s, half speed +{half - freeze:.2f} s, stopped +{stopped:.2f} s")
    assert flight.report.stall_events >= 1
    assert half - freeze <= 0.5 + (0.35 if autopilot == "ardupilot" else 0.2)  # + the loop's dead time
    assert stopped <= 2.0


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
@pytest.mark.parametrize("exit_by", ["stop", "exception", "link loss", "stuck loop"])
def test_every_way_out_ends_holding(autopilot: str, exit_by: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    sitl = start(autopilot, run_dir)

    async def scenario(flight: SitlFlight) -> None:
        await cruise(flight)
        flight.mark("exit")
        if exit_by == "exception":
            flight.service.controller.step = None  # type: ignore[assignment]  # the servo thread dies
            await asyncio.sleep(5.0)
        elif exit_by == "link loss":
            flight.relay.drop_down = flight.relay.drop_up = True
            await asyncio.sleep(2.0)
        elif exit_by == "stuck loop":
            time.sleep(1.5)  # the event loop itself blocks: the watchdog thread acts
            await asyncio.sleep(3.0)

    try:
        flight = fly(sitl, scenario)
    finally:
        sitl.stop()
    tl = timeline(sitl)
    t_exit = flight.relay.to_boot(flight.marks["exit"])
    hold = tl.first_mode_after(t_exit, HOLD[autopilot]) - t_exit
    stopped = tl.stopped_after(t_exit, 0.2) - t_exit
    show_events(flight)
    print(f"{autopilot} exit by {exit_by}: hold mode +{hold:.2f} s, stopped +{stopped:.2f} s, "
          f"exit code {flight.report.exit_code}; modes {tl.modes}")  # fmt: skip
    if autopilot == "ardupilot" and exit_by == "link loss":
        # nothing can reach it: its own GUID_TIMEOUT (set to 0.5 s) stops it, in GUIDED
        assert stopped <= 2.0
    else:
        assert hold <= 2.0 + (0.5 if exit_by == "stuck loop" else 0.0)
    if exit_by == "exception":
        assert flight.report.exit_code == 1


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_restart_in_flight_resumes_without_takeoff(autopilot: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    sitl = start(autopilot, run_dir)
    state = run_dir / "placement.json"

    async def first(flight: SitlFlight) -> None:
        await cruise(flight, 2.0)
        flight.hand.command()

    async def second(flight: SitlFlight) -> None:
        await until_flying(flight, 120.0)
        flight.hand.command(forward_mps=0.5)
        await asyncio.sleep(2.0)
        flight.hand.command()
        await asyncio.sleep(1.0)

    try:
        fly(sitl, first, state_file=state)
        flight = fly(sitl, second, state_file=state)
    finally:
        sitl.stop()
    texts = [text for _, _, text in flight.report.events]
    print("\n".join(texts))
    assert any("already airborne" in text for text in texts)
    assert not any("took off" in text for text in texts)
    assert flight.report.refusals == []


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_the_demo_operator_re_engages_after_the_event_loop_stalls(autopilot: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    """CI's stop-18 failure mode on a real autopilot: the event loop blocked 0.5 s while
    flying. The watchdog stops the setpoints, the service holds; the simulated operator
    re-engages after 3 s and the demo still reaches every target without contact."""
    from companion.service.app import Service
    from companion.service.config import PlacementConfig, ServiceConfig
    from companion.service.demo import run_demo
    from sim.sitl import TruthSource, VisionBridge

    sitl = start(autopilot, run_dir, truth=False)
    services: list[Service] = []
    try:
        cfg = ServiceConfig(placement=PlacementConfig(state_file=str(run_dir / "placement.json")))
        if autopilot == "px4":
            demo = run_demo(cfg, vehicle_url="udpin://127.0.0.1:14540", timeout_s=300.0, on_service=services.append,
                            truth=TruthSource("px4-sih", sitl.truth_url), vision=VisionBridge())  # fmt: skip
        else:
            demo = run_demo(cfg, vehicle_url="udpin://127.0.0.1:14740", timeout_s=300.0, on_service=services.append,
                            truth=TruthSource("ardupilot-sitl", sitl.truth_url))  # fmt: skip

        async def main():  # type: ignore[no-untyped-def]
            task = asyncio.create_task(demo)
            for _ in range(2400):  # bounded: 120 s to take off and fly
                if services and services[0].flying:
                    break
                await asyncio.sleep(0.05)
            assert services and services[0].flying, "the demo never started flying"
            await asyncio.sleep(2.0)
            stalled_at = time.monotonic()
            time.sleep(0.5)  # block the event loop, as a starved host does
            result = await task
            return result, stalled_at

        result, stalled_at = asyncio.run(main())
    finally:
        sitl.stop()
    print(result.summary())
    for t, level, text in result.report.events:
        print(f"  {t:8.2f} {level:7s} {text}")
    print(f"the loop was blocked at {stalled_at:.2f} (monotonic s)")
    print(nearest_approach(result, stalled_at))  # the demo's default map
    assert result.report.hand_control_ends[:1] == ["event loop stalled"]
    assert result.reengagements[:1] == ["event loop stalled"]
    assert len(result.targets_reached) == result.targets_total == 5
    assert result.min_clearance_truth >= 0.0


def nearest_approach(result, since: float | None = None, what: str = "the stall") -> str:  # type: ignore[no-untyped-def]
    """Where and when (s after ``since``, monotonic; by default the first estimate) the truth
    came nearest a surface, and the service's estimate then, and how far the estimate was
    off the truth over the flight: for reading a touch off a test's output."""
    from companion.maps import load_map
    from companion.placement import MapPlacement
    from companion.service.config import ServiceConfig
    from companion.service.demo import _clearances

    rows, est = result.ground_truth, result.estimate
    if rows is None or not len(rows) or est is None or not len(est):
        return "nearest approach: no truth recorded"
    m = load_map(ServiceConfig().map)
    true_map = MapPlacement.at_start_pose(m, 0.0, 0.0, float(rows[0, 3]))
    flying = rows[rows[:, 0] >= est[0, 0]]
    pts = np.array([true_map.to_map(n, e) for n, e in flying[:, 1:3]]).reshape(-1, 2)
    clear = _clearances(m, pts, m.vehicle_radius_m)
    i = int(np.argmin(clear))
    t = float(flying[i, 0])
    since = float(est[0, 0]) if since is None else since
    j = int(np.argmin(np.abs(est[:, 0] - t)))
    speed = np.hypot(*np.gradient(pts, flying[:, 0], axis=0).T)[i] if len(pts) > 2 else math.nan

    def pairs(lag: float) -> tuple[np.ndarray, np.ndarray]:  # estimate(t) and truth(t - lag), map m
        tt = est[:, 0] - lag
        ok = (tt >= flying[0, 0]) & (tt <= flying[-1, 0])
        return est[ok, 1:3], np.column_stack([np.interp(tt[ok], flying[:, 0], pts[:, k]) for k in (0, 1)])

    def rigid_fit(lag: float) -> tuple[float, np.ndarray]:
        """The rotation (rad) and shift that best map truth(t - lag) onto the estimate (the
        placement's heading and position error at engagement, and the estimate's latency),
        and what is left (m): the estimator's own error."""
        seen, true_xy = pairs(lag)
        a, b = true_xy - true_xy.mean(axis=0), seen - seen.mean(axis=0)
        turn = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
        c, s = math.cos(turn), math.sin(turn)
        return turn, np.hypot(*(b - a @ np.array([[c, s], [-s, c]])).T)

    seen, true_xy = pairs(0.0)
    raw = np.hypot(*(seen - true_xy).T)
    lags = np.arange(0.0, 0.51, 0.01)
    lag = float(lags[int(np.argmin([np.mean(rigid_fit(x)[1] ** 2) for x in lags]))])
    turn, left = rigid_fit(lag)
    return (f"nearest approach: {clear[i]:.3f} m true at {t - since:+.2f} s after {what}, "
            f"true map N {pts[i, 0]:.2f} E {pts[i, 1]:.2f} m at {speed:.2f} m/s; "
            f"the service's estimate then ({est[j, 0] - t:+.2f} s) N {est[j, 1]:.2f} E {est[j, 2]:.2f} m "
            f"(the estimates span {est[0, 0] - since:+.1f}..{est[-1, 0] - since:+.1f} s). Estimate - truth over the "
            f"flight: p50 {np.median(raw):.3f} m, p95 {np.percentile(raw, 95):.3f} m; after the best rigid fit "
            f"(a turn of {math.degrees(turn):+.2f} deg, a lag of {lag:.2f} s) p50 {np.median(left):.3f} m, "
            f"p95 {np.percentile(left, 95):.3f} m")  # fmt: skip


# ------------------------------------------------------------------ the box barrier
@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_a_head_on_push_at_a_long_box_stays_clear(autopilot: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    """The distance-form box barrier (``rectangle_barrier = "distance"``) on a real autopilot:
    the hand pushes at 1.5 m/s along ``long_box``'s axis at its end (filter mode) for 10 s;
    judged on the simulator's truth, with the map placed at the true boot pose. The filter
    brakes at the face; any sideways drift then slides the vehicle round the rounded corner
    (the safe command nearest the push), which is fine as long as it never touches."""
    from companion.maps import load_map
    from companion.params import CBFParams
    from companion.placement import MapPlacement

    sitl = start(autopilot, run_dir)
    map_path = ROOT / "hallway_maps" / "long_box.toml"

    async def scenario(flight: SitlFlight) -> None:
        await until_flying(flight)
        flight.mark("push")
        flight.hand.command(forward_mps=1.5)
        await asyncio.sleep(10.0)
        flight.hand.command()
        await asyncio.sleep(1.0)

    try:
        flight = fly(sitl, scenario, map_path=map_path,
                     config_changes={"params": {"cbf": CBFParams(rectangle_barrier="distance")}})  # fmt: skip
    finally:
        sitl.stop()
    show_events(flight)
    m = load_map(map_path)
    boot = flight.truth.boot_pose()
    assert boot is not None
    true_map = MapPlacement.at_start_pose(m, *boot)
    rows = flight.truth.array()
    pushed = rows[rows[:, 0] >= flight.marks["push"]]
    pts = np.array([true_map.to_map(n, e) for n, e in pushed[:, 1:3]])
    clearance = np.array([m.clearance(p) for p in pts]) - m.vehicle_radius_m
    box = m.rectangles[0]
    face_north = box.center[0] - box.size[0] / 2 - m.vehicle_radius_m  # the grown box's south face
    print(f"{autopilot} long box, distance barrier: min truth clearance {clearance.min():.3f} m over {len(pts)} "
          f"fixes; furthest north {pts[:, 0].max():.2f} m (grown face {face_north:.2f} m), east "
          f"{pts[:, 1].min():.2f}..{pts[:, 1].max():.2f} m")  # fmt: skip
    assert clearance.min() < 0.6  # it flew up to the box
    assert clearance.min() > 0.0


# ------------------------------------------------------------------ the servo process
@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_a_killed_servo_process_leaves_the_vehicle_holding(autopilot: str, run_dir) -> None:  # type: ignore[no-untyped-def]
    """The servo loop in its own process (the default), holding the demo's simulated Touch
    and pilot, flying the hallway; the servo process is SIGKILLed. The service's setpoint
    watchdog brakes and holds, and the run fails with the servo's reason. Judged from the
    autopilot's own log."""
    import os
    import signal

    from companion.maps import load_map
    from companion.params import CoreParams
    from companion.service.demo import DemoTouch

    sitl = start(autopilot, run_dir)
    touch = DemoTouch(load_map("paper_hallway"), CoreParams().teleop, {})

    async def scenario(flight: SitlFlight) -> None:
        await until_flying(flight)
        service = flight.service

        def moving() -> bool:
            v = service.vehicle_box.snapshot()
            return v is not None and math.hypot(v.velocity[0], v.velocity[1]) > 0.3

        await wait_until(moving, 30.0, "the pilot to fly")
        servo = service.servo
        assert servo is not None and getattr(servo, "pid", None), "the servo is not a process"
        flight.mark("kill")
        os.kill(servo.pid, signal.SIGKILL)
        await asyncio.sleep(5.0)  # the service ends by itself; the vehicle holds

    try:
        flight = fly(sitl, scenario, device_factory=touch)
    finally:
        sitl.stop()
    show_events(flight)
    tl = timeline(sitl)
    t_kill = flight.relay.to_boot(flight.marks["kill"])
    v0 = tl.max_speed(t_kill - 0.5, t_kill)
    hold = tl.first_mode_after(t_kill, HOLD[autopilot]) - t_kill
    stopped = tl.stopped_after(t_kill, 0.2) - t_kill
    print(f"{autopilot} killed servo: {v0:.2f} m/s, hold mode +{hold:.2f} s, stopped +{stopped:.2f} s, exit "
          f"{flight.report.exit_code} ({flight.report.reason}); modes {tl.modes}")  # fmt: skip
    assert flight.report.exit_code == 1 and "servo process ended on its own" in flight.report.reason
    assert hold <= 2.0
    assert stopped <= 3.0
    assert tl.mode_at(tl.truth_t[-1]) in HOLD[autopilot]
