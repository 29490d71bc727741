"""The autopilot's local frame: it boots at local (0, 0) and knows nothing of the map.

The physics, collisions and ground truth stay in the map frame; LOCAL_POSITION_NED,
setpoints, HOME_POSITION and GLOBAL_POSITION_INT are in the autopilot's frame
(PX4 SITL README fact 2, ArduPilot SITL README fact 9: both boot at local (0, 0))."""

from __future__ import annotations

import math

import pytest
from conftest import M, MavClient, fly_to_hover, step_until

from companion.maps import Map
from sim.autopilot import FrameTransform
from sim.emulator import Emulator, EmulatorConfig
from sim.vehicle import GROUND_TRUTH_FIELDS, Setpoint

VEL_ONLY = 0b1001_1100_0111


def ideal(hallway: Map, **kw: object) -> EmulatorConfig:
    return EmulatorConfig(map=hallway, realistic_loop=False, estimator="ideal", **kw)  # type: ignore[arg-type]


def test_boots_at_local_origin_at_the_maps_start(lockstep: tuple[Emulator, MavClient], hallway: Map) -> None:
    emu, c = lockstep
    assert step_until(emu, [c], lambda: bool(c.of_type("LOCAL_POSITION_NED")) and bool(c.of_type("HOME_POSITION")))
    lp = c.of_type("LOCAL_POSITION_NED")[-1]
    assert (lp.x, lp.y) == pytest.approx((0.0, 0.0), abs=0.05)  # the estimate (vision, ~2 cm)
    home = c.of_type("HOME_POSITION")[-1]
    assert (home.x, home.y, home.z) == (0.0, 0.0, 0.0)
    gp = c.of_type("GLOBAL_POSITION_INT")[-1]
    lat0, lon0, _ = emu.config.origin
    assert (gp.lat / 1e7, gp.lon / 1e7) == pytest.approx((lat0, lon0), abs=1e-6)
    # the physics is where the map says
    assert (emu.vehicle.n, emu.vehicle.e) == (hallway.start.north, hallway.start.east)
    assert emu.map_to_local(hallway.start.north, hallway.start.east) == (0.0, 0.0)
    assert emu.local_to_map(0.0, 0.0) == (hallway.start.north, hallway.start.east)


def test_setpoints_are_local_and_the_ground_truth_stays_in_the_map(hallway: Map) -> None:
    emu = Emulator(ideal(hallway, airborne=True, fixed_altitude=True), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        mask = 0b1001_1111_1000  # position + yaw
        # hold local (1, 0): 1 m north of the start, in the west lane
        for i in range(round(10.0 / emu.dt)):
            if i % 10 == 0:
                c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, 1, mask, 1.0, 0.0, -1.5, 0, 0, 0, 0, 0, 0,
                                                                  0.0, 0))  # fmt: skip
            if i == 50:
                c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
            emu.step()
            c.drain()
        assert emu.autopilot.mode.name == "OFFBOARD"
        truth = emu.vehicle.ground_truth.as_array()
        north = truth[-1, GROUND_TRUTH_FIELDS.index("north")]
        east = truth[-1, GROUND_TRUTH_FIELDS.index("east")]
        assert (north, east) == pytest.approx((hallway.start.north + 1.0, hallway.start.east), abs=0.02)
        lp = c.of_type("LOCAL_POSITION_NED")[-1]
        assert (lp.x, lp.y) == pytest.approx((1.0, 0.0), abs=0.02)
        assert emu.truth_local()[:2] == pytest.approx((1.0, 0.0), abs=0.02)
    finally:
        c.close()
        emu.close()


@pytest.mark.parametrize("map_yaw_deg", [0.0, 90.0, -30.0])
def test_map_placement_with_a_rotation_and_a_boot_pose(hallway: Map, map_yaw_deg: float) -> None:
    """``map_yaw_deg``: the map's x axis from true north; ``boot_position`` / ``boot_yaw``."""
    # open space: nothing to hit
    cfg = EmulatorConfig(realistic_loop=False, estimator="ideal", map_yaw_deg=map_yaw_deg, boot_position=(2.0, 1.0),
                         boot_yaw=0.3, airborne=True)  # fmt: skip
    emu = Emulator(cfg)
    y = math.radians(map_yaw_deg)
    assert emu.frame == FrameTransform((2.0, 1.0), y)
    assert (emu.vehicle.n, emu.vehicle.e, emu.vehicle.yaw) == pytest.approx((2.0, 1.0, 0.3))
    assert emu.autopilot.yaw == pytest.approx(math.remainder(0.3 + y, 2 * math.pi))
    # a map vector along the map's north is (cos y, sin y) in the (true-north) local frame
    n, e = emu.map_to_local(3.0, 1.0)
    assert (n, e) == pytest.approx((math.cos(y), math.sin(y)))
    assert emu.local_to_map(n, e) == pytest.approx((3.0, 1.0))
    # fly local north at 0.5 m/s: in the map that is along (cos y, -sin y)
    ap = emu.autopilot
    ap.offboard_setpoint(Setpoint(position=(math.nan, math.nan, -1.5), velocity=(0.5, 0.0, math.nan), yaw=ap.yaw))
    assert ap.set_mode(type(ap.mode).OFFBOARD).result == 0  # type: ignore[attr-defined]
    for i in range(1000):
        if i % 10 == 0:
            ap.offboard_setpoint(
                Setpoint(position=(math.nan, math.nan, -1.5), velocity=(0.5, 0.0, math.nan), yaw=ap.yaw)
            )
        emu.step()
    vn, ve = emu.vehicle.vn, emu.vehicle.ve
    assert (vn, ve) == pytest.approx((0.5 * math.cos(y), -0.5 * math.sin(y)), abs=0.01)
    assert ap.estimate_local()[3:5] == pytest.approx((0.5, 0.0), abs=0.01)
    emu.close()


def test_ardupilot_boots_at_local_origin_too(hallway: Map) -> None:
    emu = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot", warmup_s=0.5, estimator="ideal"),
                   listen=["udp://127.0.0.1:0"])  # fmt: skip
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        step_until(emu, [c], lambda: bool(c.of_type("HEARTBEAT")))
        c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000)
        c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HOME_POSITION, 200_000)
        assert step_until(emu, [c], lambda: bool(c.of_type("LOCAL_POSITION_NED")) and bool(c.of_type("HOME_POSITION")))
        lp, home = c.of_type("LOCAL_POSITION_NED")[-1], c.of_type("HOME_POSITION")[-1]
        assert (lp.x, lp.y, home.x, home.y) == (0.0, 0.0, 0.0, 0.0)
    finally:
        c.close()
        emu.close()


def test_a_takeoff_climbs_at_the_boot_position(lockstep: tuple[Emulator, MavClient], hallway: Map) -> None:
    emu, c = lockstep
    fly_to_hover(emu, c)
    n, e, d, *_ = emu.truth_local()
    assert math.hypot(n, e) < 0.1 and d == pytest.approx(-hallway.altitude_m, abs=0.15)
