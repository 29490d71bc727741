"""The range-sensor feed and its faults (issue 13): each fault gets a named event and the
documented safe behaviour; malformed messages are counted, reported and never fed to the QP."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_servo_unit import feed, make

from companion.controller import TeleopController
from companion.placement import MapPlacement
from companion.scans import UINT16_MAX
from companion.service.config import SensorsConfig
from companion.service.sensors import ClockSync, SensorBox, SensorFeed, discs_to_map
from companion.service.state import VehicleBox


def fields(distances: list[int] | None = None, time_s: float = 1.0, **overrides: object) -> dict[str, object]:
    out: dict[str, object] = {
        "time_usec": int(time_s * 1e6), "sensor_type": 0, "distances": distances or [200] + [UINT16_MAX] * 71,
        "increment": 0, "min_distance": 10, "max_distance": 1200, "increment_f": 5.0, "angle_offset": 0.0,
        "frame": 12,
    }  # fmt: skip
    out.update(overrides)
    return out


def vehicle_at(north: float, east: float, yaw: float = 0.0, velocity=(0.0, 0.0), t: float = 10.0) -> VehicleBox:  # type: ignore[no-untyped-def]
    box = VehicleBox()
    box.update_position_velocity(np.array((north, east, -1.5)), np.array((*velocity, 0.0)), now=t)
    box.update_yaw(yaw, now=t)
    return box


def test_returns_are_placed_at_the_pose_of_their_measurement() -> None:
    box = vehicle_at(5.0, 0.0, velocity=(1.0, 0.0), t=11.05)
    f = SensorFeed(SensorsConfig(mode="sensors", unknown="free"), box)
    f.on_message("OBSTACLE_DISTANCE", fields(time_s=1.0), now=10.0)  # the fastest delivery: 9 s offset
    f.on_message("OBSTACLE_DISTANCE", fields(time_s=2.0), now=11.05)  # 50 ms late: measured at 11.0
    out = f.box.get()
    assert out is not None and out.seq == 2 and out.received == 11.05
    # measured at 11.0, when the vehicle was 5 cm short of where it is reported at 11.05 (to
    # within the clock sync's allowance for drift, 1 ms per s)
    assert out.origin == pytest.approx((4.95, 0.0), abs=1.1e-3)
    assert np.any(np.isclose(out.discs[:, 0], 6.95, atol=1.1e-3) & np.isclose(out.discs[:, 1], 0.0))


def test_a_body_frame_scan_turns_with_the_vehicle_and_a_north_one_does_not() -> None:
    box = vehicle_at(0.0, 0.0, yaw=math.pi / 2)
    f = SensorFeed(SensorsConfig(mode="sensors", unknown="free"), box)
    f.on_message("OBSTACLE_DISTANCE", fields(), now=10.0)
    out = f.box.get()
    assert out is not None
    np.testing.assert_allclose(out.discs[0, :2], (0.0, 2.0), atol=1e-12)  # nose east: the return is east
    f2 = SensorFeed(SensorsConfig(mode="sensors", unknown="free"), box)
    f2.on_message("OBSTACLE_DISTANCE", fields(frame=1), now=10.0)  # MAV_FRAME_LOCAL_NED
    out2 = f2.box.get()
    assert out2 is not None
    np.testing.assert_allclose(out2.discs[0, :2], (2.0, 0.0), atol=1e-12)


def test_discs_move_with_the_placement() -> None:
    discs = np.array([[3.0, 1.0, 0.1]])
    placed = discs_to_map(discs, MapPlacement(1.0, 1.0, math.pi / 2))
    np.testing.assert_allclose(placed, [[0.0, -2.0, 0.1]], atol=1e-12)


def test_clock_sync_keeps_the_fastest_delivery_and_starts_over_on_a_reboot() -> None:
    sync = ClockSync()
    assert sync.local_time(1.0, 10.0) == pytest.approx(10.0)
    assert sync.local_time(2.0, 11.2) == pytest.approx(11.0, abs=1.3e-3)  # late: measured at 11.0 (+ drift)
    assert sync.local_time(3.0, 11.95) == pytest.approx(11.95)  # faster: the offset falls
    assert sync.local_time(0.5, 12.0) == pytest.approx(12.0)  # the sender rebooted


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        ({"increment_f": math.nan}, "OBSTACLE_DISTANCE.increment_f"),  # NaN from the sensor
        ({"frame": 8}, "OBSTACLE_DISTANCE.frame"),  # a scan in the wrong frame
        ({"distances": [1] * 10}, "OBSTACLE_DISTANCE.distances"),
    ],
)
def test_a_malformed_scan_is_counted_reported_and_not_used(overrides: dict[str, object], key: str) -> None:
    f = SensorFeed(SensorsConfig(mode="sensors"), vehicle_at(0.0, 0.0))
    f.on_message("OBSTACLE_DISTANCE", fields(), now=10.0)
    before = f.box.get()
    for k in range(3):
        f.on_message("OBSTACLE_DISTANCE", fields(time_s=1.1 + k, **overrides), now=10.1 + k)
    assert f.box.get() is before  # nothing reached the barriers
    assert f.stats.malformed[key] == 3
    rejected = [text for _, level, text in f.events if "rejected" in text]
    assert len(rejected) == 1 and key in rejected[0]  # reported once, then counted
    assert f.stats.scans == 1


def test_garbage_and_unknown_messages_are_rejected_by_name() -> None:
    f = SensorFeed(SensorsConfig(mode="sensors"), vehicle_at(0.0, 0.0))
    f.on_message("OBSTACLE_DISTANCE", {"_undecodable": "{garbage"}, now=10.0)
    f.on_message("HEARTBEAT", {}, now=10.0)
    assert f.stats.malformed["OBSTACLE_DISTANCE.distances"] == 1
    assert f.stats.malformed["HEARTBEAT."] == 1
    assert f.box.get() is None


def test_out_of_range_everywhere_is_blind_too() -> None:
    """Every sector between max_distance + 1 and UINT16_MAX: out of range, unused: all unknown."""
    f = SensorFeed(SensorsConfig(mode="sensors"), vehicle_at(0.0, 0.0))
    f.on_message("OBSTACLE_DISTANCE", fields([5000] * 72), now=10.0)
    out = f.box.get()
    assert out is not None and not math.isfinite(out.received)  # never a usable scan
    assert f.stats.blind == 1 and f.stats.out_of_range == 72
    assert any("range scan blind" in text for _, _, text in f.events)


def test_all_unknown_is_blind_not_fresh_and_blocks_every_bearing() -> None:
    """UINT16_MAX everywhere: by common.xml every sector is unknown. The scan does not count as
    fresh (so it turns stale), and every bearing gets its conservative virtual disc."""
    f = SensorFeed(SensorsConfig(mode="sensors", unknown_hold_s=0.0), vehicle_at(0.0, 0.0))
    f.on_message("OBSTACLE_DISTANCE", fields(), now=10.0)
    f.on_message("OBSTACLE_DISTANCE", fields([UINT16_MAX] * 72, time_s=1.1), now=10.1)
    out = f.box.get()
    assert out is not None and out.received == 10.0  # the last usable scan
    assert f.stats.blind == 1
    assert any(level == "error" and "range scan blind" in text for _, level, text in f.events)
    assert out.virtual == 72  # with no hold, every bearing is unknown at once
    assert np.any(np.isclose(out.discs[:, 0], 2.0))  # the remembered return stays
    f.on_message("OBSTACLE_DISTANCE", fields(time_s=1.2), now=10.2)
    assert any("usable again" in text for _, _, text in f.events)


def test_no_obstacle_anywhere_is_accepted_as_free_space() -> None:
    """max_distance + 1 in every sector: a valid scan of open space (reported once)."""
    f = SensorFeed(SensorsConfig(mode="sensors"), vehicle_at(0.0, 0.0))
    f.on_message("OBSTACLE_DISTANCE", fields([1201] * 72), now=10.0)
    out = f.box.get()
    assert out is not None and out.received == 10.0 and len(out.discs) == 0 and out.virtual == 0
    assert any("no obstacle within 12 m" in text for _, _, text in f.events)


def test_distance_sensors_feed_the_same_memory() -> None:
    f = SensorFeed(SensorsConfig(mode="sensors", unknown="free"), vehicle_at(0.0, 0.0))
    for orientation, cm in ((0, 150), (2, 80), (25, 50)):  # forward, right, and a down-facing one
        f.on_message("DISTANCE_SENSOR", {
            "time_boot_ms": 1000, "min_distance": 20, "max_distance": 800, "current_distance": cm, "type": 0,
            "id": orientation, "orientation": orientation, "covariance": 255,
        }, now=10.0)  # fmt: skip
    out = f.box.get()
    assert out is not None and f.stats.skipped == 1
    np.testing.assert_allclose(np.sort(out.discs[:, 0]), [0.0, 1.5], atol=1e-9)


def test_a_stale_scan_is_a_fault_that_stops_the_command(hallway) -> None:  # type: ignore[no-untyped-def]
    """The servo with sensor barriers: a fresh scan flies; one older than stale_s is the fault
    "range scan stale" (zero force, no setpoints flown), and it clears when scans return."""
    sensors = SensorBox()
    controller = TeleopController(hallway.without_obstacles(), sensor_capacity=16)
    loop, device, _hand, box, commands, _, clock = make(hallway, controller=controller, sensors=sensors,
                                                      scan_stale_s=0.3)  # fmt: skip
    try:
        feed(box, clock)
        loop.tick()
        clock.t += 0.001
        feed(box, clock)
        assert loop.tick().fault == "waiting for the first range scan"
        feed_box = SensorFeed(SensorsConfig(mode="sensors", unknown="free"), box, sensors)
        feed_box.on_message("OBSTACLE_DISTANCE", fields([200] + [1201] * 71), now=clock.t)
        for _ in range(100):
            clock.t += 0.001
            feed(box, clock)
            record = loop.tick()
        assert record.fault is None and record.engaged
        assert loop.sensor_discs == 1 and controller.filter.sensor_count == 1
        for _ in range(300):  # no scan for 0.3 s
            clock.t += 0.001
            feed(box, clock)
            record = loop.tick()
        assert record.fault is not None and record.fault.startswith("range scan stale")
        assert not commands.get().engaged and record.force_device == (0.0, 0.0, 0.0)
        assert any("fault: range scan stale" in text for _, _, text in loop.events)
        feed_box.on_message("OBSTACLE_DISTANCE", fields([200] + [1201] * 71, time_s=1.4), now=clock.t)
        clock.t += 0.001
        feed(box, clock)
        assert loop.tick().fault is None
    finally:
        device.close()
