"""Range-sensor decoding, the obstacle memory and sensor discs in the filter (issue 13)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from companion.cbf import CBFFilter
from companion.errors import LinkError, ScanError
from companion.maps import Circle, load_map, parse_map, scatter_map
from companion.qp.exact2d import solve_record, solve_working_set
from companion.qp.piqp_adapter import PiqpDense
from companion.scans import (
    FRAME_BODY_FRD,
    UINT16_MAX,
    ObstacleMemory,
    coarsen_discs,
    decode_distance_sensor,
    decode_obstacle_distance,
)


def obstacle_distance(**overrides: object) -> dict[str, object]:
    """OBSTACLE_DISTANCE fields: 72 sectors of 5 deg, 10 cm .. 12 m, all unknown but sector 0 at 2 m."""
    fields: dict[str, object] = {
        "time_usec": 1_500_000, "sensor_type": 0, "distances": [UINT16_MAX] * 72, "increment": 0,
        "min_distance": 10, "max_distance": 1200, "increment_f": 5.0, "angle_offset": 0.0, "frame": FRAME_BODY_FRD,
    }  # fmt: skip
    fields["distances"] = [200] + [UINT16_MAX] * 71
    fields.update(overrides)
    return fields


# ----------------------------------------------------------------- decoding
def test_special_values_are_read_as_common_xml_defines_them() -> None:
    d = [UINT16_MAX] * 72
    d[0] = 0  # valid: touching
    d[1] = 250  # 2.5 m
    d[2] = 1201  # max_distance + 1: no obstacle
    d[3] = 5000  # beyond max + 1, not UINT16_MAX: out of range, unused
    d[4] = 1200  # exactly the maximum: a return
    scan = decode_obstacle_distance(obstacle_distance(distances=d))
    assert scan.ranges[0] == 0.0 and scan.ranges[1] == 2.5 and scan.ranges[4] == 12.0
    assert scan.ranges[2] == math.inf
    assert math.isnan(scan.ranges[3]) and math.isnan(scan.ranges[5])
    assert scan.out_of_range == 1
    assert scan.measured == 4 and scan.returns == 3
    assert scan.time_s == pytest.approx(1.5)
    assert scan.body_frame and scan.half_width_rad == pytest.approx(math.radians(2.5))


def test_sector_bearings_follow_offset_and_increment() -> None:
    scan = decode_obstacle_distance(obstacle_distance(angle_offset=-90.0, increment_f=10.0))
    assert len(scan.bearings) == 36  # only 360 / 10 sectors are used
    assert scan.bearings[0] == pytest.approx(math.radians(-90.0))
    assert scan.bearings[1] == pytest.approx(math.radians(-80.0))  # clockwise
    ccw = decode_obstacle_distance(obstacle_distance(increment_f=-5.0))
    assert ccw.bearings[1] == pytest.approx(math.radians(-5.0))
    legacy = decode_obstacle_distance(obstacle_distance(increment_f=0.0, increment=5))  # uint8 increment
    assert legacy.bearings[1] == pytest.approx(math.radians(5.0))
    for frame in (0, 1):  # MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED: north aligned
        assert not decode_obstacle_distance(obstacle_distance(frame=frame)).body_frame


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"frame": 8}, "frame"),  # MAV_FRAME_BODY_NED: not what PX4 or we accept
        ({"increment_f": math.nan}, "increment_f"),
        ({"angle_offset": math.inf}, "angle_offset"),
        ({"increment_f": 0.0, "increment": 0}, "increment"),
        ({"distances": [100] * 71}, "distances"),
        ({"distances": [100] * 71 + [-1]}, "distances"),
        ({"distances": [100] * 71 + [math.nan]}, "distances"),
        ({"distances": "garbage"}, "distances"),
        ({"min_distance": 500, "max_distance": 100}, "min_distance"),
        ({"max_distance": 0}, "max_distance"),
        ({"time_usec": -1}, "time_usec"),
    ],
)
def test_malformed_obstacle_distance_names_its_field(overrides: dict[str, object], field: str) -> None:
    with pytest.raises(ScanError) as info:
        decode_obstacle_distance(obstacle_distance(**overrides))
    assert info.value.field == field and info.value.message == "OBSTACLE_DISTANCE"
    assert isinstance(info.value, LinkError)  # the one exception tree
    assert f"OBSTACLE_DISTANCE.{field}" in str(info.value)


def test_missing_field_is_named() -> None:
    fields = obstacle_distance()
    del fields["max_distance"]
    with pytest.raises(ScanError, match=r"OBSTACLE_DISTANCE\.max_distance: missing"):
        decode_obstacle_distance(fields)


def distance_sensor(**overrides: object) -> dict[str, object]:
    fields: dict[str, object] = {
        "time_boot_ms": 2000, "min_distance": 20, "max_distance": 800, "current_distance": 150, "type": 0, "id": 3,
        "orientation": 0, "covariance": 255, "horizontal_fov": 0.0, "vertical_fov": 0.0, "quaternion": [0, 0, 0, 0],
    }  # fmt: skip
    fields.update(overrides)
    return fields


def test_distance_sensor_is_one_body_sector() -> None:
    right = decode_distance_sensor(distance_sensor(orientation=2))  # MAV_SENSOR_ROTATION_YAW_90
    assert right is not None and right.body_frame
    assert right.bearings[0] == pytest.approx(math.pi / 2) and right.ranges[0] == 1.5
    wide = decode_distance_sensor(distance_sensor(horizontal_fov=0.5))
    assert wide is not None and wide.half_width_rad == pytest.approx(0.25)
    beyond = decode_distance_sensor(distance_sensor(current_distance=900))
    assert beyond is not None and beyond.ranges[0] == math.inf  # nothing within its range
    below = decode_distance_sensor(distance_sensor(current_distance=5))
    assert below is not None and math.isnan(below.ranges[0])  # below its minimum: unknown
    q = [math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8)]  # yaw 45 deg
    custom = decode_distance_sensor(distance_sensor(orientation=100, quaternion=q))
    assert custom is not None and custom.bearings[0] == pytest.approx(math.pi / 4)
    assert decode_distance_sensor(distance_sensor(orientation=25)) is None  # down-facing: no say in 2-D
    with pytest.raises(ScanError, match="quaternion"):
        decode_distance_sensor(distance_sensor(orientation=100, quaternion=[0, 0, 0, 0]))
    with pytest.raises(ScanError, match="horizontal_fov"):
        decode_distance_sensor(distance_sensor(horizontal_fov=math.nan))


def test_a_scan_survives_mavlink_encoding() -> None:
    """The emulator's lidar through pymavlink's MAVLink 2 encoder and parser, then decoded."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as mavlink

    from sim.lidar import LidarConfig, PlanarLidar

    hallway = load_map("paper_hallway")
    lidar = PlanarLidar(LidarConfig(), hallway)
    values = lidar.scan(1.0, 1.0, 0.0, 3.25)
    mav = mavlink.MAVLink(None, 1, 1)
    frame = mav.obstacle_distance_encode(*values).pack(mav)
    parsed = mavlink.MAVLink(None, 255, 0).decode(bytearray(frame))
    scan = decode_obstacle_distance(parsed.to_dict())
    truth = lidar.ranges(1.0, 1.0, 0.0)
    assert scan.time_s == pytest.approx(3.25)
    finite = np.isfinite(truth)
    np.testing.assert_allclose(scan.ranges[finite], np.round(truth[finite] * 100) / 100, atol=1e-9)
    assert np.all(scan.ranges[~finite] == math.inf)


# ------------------------------------------------------------------- memory
def one_sector(bearing: float, rng: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([bearing]), np.array([rng])


def test_a_return_becomes_a_disc_of_its_arc_width() -> None:
    memory = ObstacleMemory()
    half = math.radians(2.5)
    memory.insert(0.0, (1.0, 2.0), *one_sector(math.pi / 2, 3.0), half)
    discs, virtual = memory.discs(0.0, (1.0, 2.0), 10.0)
    real = discs[: len(discs) - virtual]
    np.testing.assert_allclose(real, [[1.0, 5.0, 3.0 * math.tan(half)]], atol=1e-12)
    assert virtual == 72 - 1  # every other bearing is unknown, and blocked by default
    virtual_discs = discs[len(discs) - virtual :]
    np.testing.assert_allclose(np.hypot(virtual_discs[:, 0] - 1.0, virtual_discs[:, 1] - 2.0), 1.0)


def test_unknown_space_can_be_free() -> None:
    memory = ObstacleMemory(unknown="free")
    memory.insert(0.0, (0.0, 0.0), *one_sector(0.0, 3.0), math.radians(2.5))
    discs, virtual = memory.discs(0.0, (0.0, 0.0), 10.0)
    assert virtual == 0 and len(discs) == 1


def test_a_longer_reading_clears_what_it_sees_through_and_old_returns_expire() -> None:
    memory = ObstacleMemory(keep_s=2.0)
    half = math.radians(2.5)
    memory.insert(0.0, (0.0, 0.0), *one_sector(0.0, 2.0), half)
    memory.insert(0.0, (0.0, 0.0), *one_sector(math.pi, 2.0), half)  # behind: outside the next scans
    assert len(memory) == 2
    added, cleared = memory.insert(0.5, (0.0, 0.0), *one_sector(0.0, 5.0), half)  # the beam passes 2 m
    assert (added, cleared) == (1, 1)
    ahead = memory.discs(0.5, (0.0, 0.0), 10.0)[0]
    assert not np.any(np.isclose(ahead[:, 0], 2.0))
    # no obstacle at all along a bearing clears too
    memory.insert(0.6, (0.0, 0.0), *one_sector(0.0, math.inf), half)
    # the return behind stays until keep_s, seen or not
    assert np.any(np.isclose(memory.discs(1.9, (0.0, 0.0), 10.0)[0][:, 0], -2.0))
    assert not np.any(np.isclose(memory.discs(2.1, (0.0, 0.0), 10.0)[0][:, 0], -2.0))
    # an unknown reading clears nothing
    memory.insert(0.0, (0.0, 0.0), *one_sector(math.pi, 2.0), half)
    assert memory.insert(0.1, (0.0, 0.0), *one_sector(math.pi, math.nan), half) == (0, 0)


def test_one_return_per_cell_and_the_oldest_goes_first() -> None:
    memory = ObstacleMemory(cell_m=0.5, capacity=3)
    half = math.radians(2.5)
    memory.insert(0.0, (0.0, 0.0), *one_sector(0.0, 2.1), half)
    memory.insert(0.1, (0.0, 0.0), *one_sector(0.0, 2.2), half)  # same cell: replaces
    assert len(memory) == 1 and memory.discs(0.1, (0.0, 0.0), 9.0)[0][0, 0] == pytest.approx(2.2)
    for k, bearing in enumerate((0.5, 1.0, 1.5)):
        memory.insert(0.2 + 0.1 * k, (0.0, 0.0), *one_sector(bearing, 3.0), half)
    assert len(memory) == 3 and memory.dropped == 1
    assert not np.any(np.isclose(memory.discs(0.5, (0.0, 0.0), 9.0)[0][:, 0], 2.2))  # the oldest


def test_coarse_discs_contain_their_members() -> None:
    rng = np.random.default_rng(4)
    discs = np.column_stack((rng.uniform(-4, 4, (300, 2)), rng.uniform(0.01, 0.2, 300)))
    out = coarsen_discs(discs, (0.0, 0.0), 1.0, 0.5)
    gap = np.hypot(discs[:, 0], discs[:, 1]) - discs[:, 2]
    fine = discs[gap <= 1.0]
    np.testing.assert_array_equal(out[: len(fine)], fine)
    coarse = out[len(fine) :]
    assert len(coarse) < len(discs) - len(fine)
    for member in discs[gap > 1.0]:  # every far disc lies inside some bounding disc
        reach = np.hypot(coarse[:, 0] - member[0], coarse[:, 1] - member[1]) + member[2]
        assert np.any(reach <= coarse[:, 2] + 1e-9)


# ------------------------------------------------------------------- filter
def test_a_sensor_disc_is_a_pillar() -> None:
    """One disc given to the filter at run time gives exactly the QP of the same pillar in the map."""
    base = parse_map({"name": "open", "altitude_m": 1.0, "vehicle_radius_m": 0.25,
                      "start": {"north": 0.0, "east": 0.0},
                      "targets": [{"position": [3.0, 0.0], "radius": 0.3}]})  # fmt: skip
    from dataclasses import replace

    with_pillar = replace(base, circles=(Circle((2.0, 0.3), 0.1),))
    f_map, f_sensor = CBFFilter(with_pillar), CBFFilter(base, sensor_capacity=4)
    f_sensor.set_sensor_discs(np.array([[2.0, 0.3, 0.1]]))
    rng = np.random.default_rng(0)
    for _ in range(300):
        p = rng.uniform(-1, 1.5, 2)
        v = rng.normal(0, 1, 2)
        u = rng.normal(0, 3, 2)
        a, b = f_map.solve(p, v, u), f_sensor.solve(p, v, u)
        assert a.status == b.status
        np.testing.assert_allclose(a.u, b.u, atol=1e-12)
    f_sensor.set_sensor_discs(np.zeros((0, 3)))
    assert f_sensor.sensor_count == 0
    r = f_sensor.solve(np.array((1.8, 0.3)), np.array((1.0, 0.0)), np.array((3.0, 0.0)))
    assert r.status.value == "unconstrained"  # the disc is gone
    f_sensor.set_sensor_discs(np.ones((9, 3)))
    assert f_sensor.sensor_count == 4 and f_sensor.sensor_overflow == 5


def test_sensor_discs_join_a_culled_map() -> None:
    """A large map (spatial index) plus sensor discs: the culled step equals the full QP."""
    big = scatter_map(200, seed=3)
    f = CBFFilter(big, sensor_capacity=64)
    assert not f.barriers.exhaustive
    rng = np.random.default_rng(2)
    for _ in range(100):
        while True:
            p = rng.uniform(-20, 20, 2)
            if big.clearance(p) > 0.4:
                break
        discs = np.column_stack((p + rng.uniform(-2, 2, (30, 2)), np.full(30, 0.05)))
        discs = discs[np.hypot(*(discs[:, :2] - p).T) > 0.6]
        f.set_sensor_discs(discs)
        v, u = rng.normal(0, 1, 2), rng.normal(0, 3, 2)
        result = f.solve(p, v, u)
        problem, _ids = f.problem(p, v, u, cull=False)
        x = np.empty(2)
        assert solve_record(
            np.concatenate((problem.G[:, 0], problem.G[:, 1], problem.h)), problem.m, u, x, np.empty(problem.m)
        ) >= 0 or result.status.value == "relaxed"  # fmt: skip
        if result.status.value in ("optimal", "unconstrained"):
            np.testing.assert_allclose(result.u, x, atol=1e-7)


def test_the_working_set_solver_agrees_with_piqp() -> None:
    """Many rows (a lidar's worth): the working-set solution against piqp's interior point."""
    rng = np.random.default_rng(7)
    agreed = 0
    for _ in range(300):
        m = int(rng.integers(17, 120))
        angles = rng.uniform(0, 2 * math.pi, m)
        G = np.column_stack((np.cos(angles), np.sin(angles)))
        h = rng.uniform(-6.0, 0.5 if rng.random() < 0.2 else -0.05, m)  # some infeasible
        r = rng.normal(0, 3, 2)
        record = np.concatenate((G[:, 0], G[:, 1], h))
        x = np.empty(2)
        code = solve_working_set(record, m, r, x, np.empty(m), np.empty(3 * m), np.empty(m, dtype=np.bool_))
        qp = PiqpDense(np.eye(2), m)
        found, _status, xp, _, _ = qp.solve(-r, G, h, None, None)
        if code < 0:
            assert not found
            continue
        assert found
        assert np.all(G @ x - h >= -1e-8)
        np.testing.assert_allclose(x, xp, atol=1e-5)
        agreed += 1
    assert agreed > 200


def test_paper_hallway_from_a_lidar_keeps_the_vehicle_off_the_wall() -> None:
    """Pure closed loop: the double integrator pushed north at the hallway's north wall, with
    only 10 Hz lidar scans (memory, level of detail) as barriers: it never touches it."""
    from companion.params import CoreParams
    from sim.lidar import LidarConfig, PlanarLidar

    hallway = load_map("paper_hallway")
    core = CoreParams()
    f = CBFFilter(hallway.without_obstacles(), core, sensor_capacity=256 + 72)
    lidar = PlanarLidar(LidarConfig(noise_m=0.03, dropout=0.05), hallway, seed=1)
    memory = ObstacleMemory()
    p, v = np.array([1.0, 1.0]), np.zeros(2)
    dt = 0.001
    closest = math.inf
    for k in range(12_000):
        t = k * dt
        if k % 100 == 0:
            values = lidar.scan(p[0], p[1], 0.0, t)
            names = ("time_usec", "sensor_type", "distances", "increment", "min_distance", "max_distance",
                     "increment_f", "angle_offset", "frame")  # fmt: skip
            scan = decode_obstacle_distance(dict(zip(names, values, strict=True)))
            memory.insert(t, (p[0], p[1]), scan.bearings, scan.ranges, scan.half_width_rad)
            discs, _ = memory.discs(t, (p[0], p[1]), 4.0)
            f.set_sensor_discs(coarsen_discs(discs, (p[0], p[1]), 1.0, 0.5))
        u_ref = (np.array([1.5, 0.0]) - v) / core.teleop.horizon_s
        u = f.solve(p, v, u_ref).u
        v = v + u * dt
        p = p + v * dt
        closest = min(closest, hallway.clearance(p) - hallway.vehicle_radius_m)
    assert p[0] > 8.5  # it flew up to the wall (north wall at 10 m)
    assert closest > 0.0
