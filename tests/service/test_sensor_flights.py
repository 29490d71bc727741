"""Issue 13 end to end: the service flies on its range sensors alone (the map hidden from it),
through the emulator's lidar, MAVLink and MAVSDK; and each scan fault in flight."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import pytest
from conftest import Flight, run_flight

from companion.controller import CommandMode
from companion.service.config import ControlConfig, SensorsConfig, ServiceConfig
from companion.service.demo import run_demo
from sim import GROUND_TRUTH_FIELDS
from sim.lidar import LidarConfig
from sim.waypoint_pilot import WallPusher

CLEAN = LidarConfig()
NOISY = LidarConfig(noise_m=0.03, dropout=0.05)


@pytest.mark.parametrize("lidar", [CLEAN, NOISY], ids=["clean", "noise-3cm-dropout-5pc"])
def test_the_demo_flies_the_hallway_on_sensors_alone(hallway, lidar: LidarConfig) -> None:  # type: ignore[no-untyped-def]
    config = ServiceConfig(sensors=SensorsConfig(mode="sensors"))
    result = asyncio.run(run_demo(config, map=hallway, timeout_s=200.0, lidar=lidar))
    print(result.summary())
    print("sensors:", result.report.sensors)
    assert result.report.exit_code == 0, result.report.reason
    assert result.targets_reached == [0, 1, 2, 3, 4]
    assert not result.crashed and result.contact_time_s == 0.0
    assert result.min_clearance_truth > 0.0
    assert result.report.sensors["scans"] > 500 and not result.report.sensors["malformed"]
    assert result.report.sensors["skipped"] > 100  # PX4 SIH's down-facing rangefinder, left out
    # the service really knew no obstacle of the map
    assert any("the map's obstacles are not used" in text for _, _, text in result.report.events)


def wait(seconds: float):  # type: ignore[no-untyped-def]
    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(seconds)

    return scenario


@pytest.mark.parametrize(
    ("lidar", "autopilot", "mode"),
    [(CLEAN, "px4", "sensors"), (NOISY, "px4", "sensors"), (NOISY, "ardupilot", "sensors"),
     (NOISY, "px4", "map+sensors")],
    ids=["clean", "noise-3cm-dropout-5pc", "ardupilot-noisy", "map-and-sensors-noisy"],
)  # fmt: skip
def test_a_push_at_the_wall_on_sensors_alone_never_touches_it(hallway, lidar: LidarConfig, autopilot: str,  # type: ignore[no-untyped-def]
                                                              mode: str) -> None:  # fmt: skip
    """Filter mode, stylus pushed north at 1.5 m/s into the north wall for 14 s; the service
    knows no map obstacle, only the lidar's scans (on ArduPilot too: the lidar speaks MAVLink
    beside the autopilot). In map+sensors it knows both."""
    flight = run_flight(
        hallway,
        wait(14.0),
        operator_factory=lambda perceive: WallPusher(perceive, speed=1.5, delay_s=1.0),
        control=ControlConfig(mode=CommandMode.FILTER),
        emulator={"lidar": lidar},
        config={"sensors": {"mode": mode}},
        autopilot=autopilot,
    )
    filter_ = flight.service.controller.filter
    assert (len(filter_.barriers) > 0) == (mode == "map+sensors")  # the map's barriers only when asked
    assert flight.report is not None and flight.report.exit_code == 0, flight.report.reason
    print(f"north max {flight.column('north').max():.3f} m, min clearance {flight.column('clearance').min():.3f} m,"
          f" lidar noise {flight.emulator.lidar.config.noise_m} m, dropout {flight.emulator.lidar.config.dropout}")
    assert flight.column("north").max() > 8.5  # it flew up to the wall (north wall at 10 m)
    assert flight.column("clearance").min() > 0.0
    assert flight.column("in_contact").max() == 0.0
    assert flight.report.sensors["scans"] > 100


class _BrokenLidar:
    """Stands in for the emulator's lidar once ``broken`` is set: the real scan, spoilt as told."""

    def __init__(self, lidar: Any, how: str) -> None:
        self.lidar = lidar
        self.how = how
        self.broken = False
        self.config = lidar.config

    def scan(self, north: float, east: float, yaw: float, time_s: float) -> tuple[Any, ...]:
        values = list(self.lidar.scan(north, east, yaw, time_s))
        if self.broken:
            if self.how == "nan":
                values[6] = math.nan  # increment_f
            elif self.how == "frame":
                values[8] = 8  # MAV_FRAME_BODY_NED: not a frame PX4 or the service accepts
            elif self.how == "blind":
                values[2] = [65535] * 72  # UINT16_MAX everywhere: every sector unknown
        return tuple(values)


@pytest.mark.parametrize(
    ("how", "named"),
    [
        ("stale", None),
        ("blind", "range scan blind"),
        ("nan", "OBSTACLE_DISTANCE.increment_f"),
        ("frame", "OBSTACLE_DISTANCE.frame"),
    ],
)
def test_a_scan_fault_in_flight_is_named_and_stops_the_vehicle(hallway, how: str, named: str | None) -> None:  # type: ignore[no-untyped-def]
    """Flying north at 1 m/s on sensors alone; then the scans stop coming (stale), go blind
    (UINT16_MAX everywhere), carry a NaN, or come in a frame nobody accepts. Each is
    reported by name, no spoilt scan reaches the barriers, and with no usable scan for
    stale_s the servo faults: zero force, no hand command, the vehicle stops short of the wall."""
    found: dict[str, float] = {}

    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(3.0)
        emu = flight.emulator
        with emu.lock:
            if how == "stale":
                for ls in emu._links:  # the lidar falls silent
                    ls.set_rate(330, 0.0, emu.config.rate_hz, emu.vehicle.t)
            else:
                broken = _BrokenLidar(emu.lidar, how)
                broken.broken = True
                emu.lidar = broken
        found["at"] = asyncio.get_running_loop().time()
        await asyncio.sleep(4.0)
        found["speed"] = float(math.hypot(*flight.velocity()[:2]))
        found["estimated_speed"] = float(math.hypot(*flight.emulator.estimate_local()[3:5]))

    flight = run_flight(
        hallway,
        scenario,
        operator_factory=lambda perceive: WallPusher(perceive, speed=1.0, delay_s=0.5),
        control=ControlConfig(mode=CommandMode.FILTER),
        emulator={"lidar": CLEAN},
        config={"sensors": {"mode": "sensors"}},
    )
    report = flight.report
    assert report is not None
    texts = [text for _, _, text in report.events]
    if named is not None:
        assert any(named in text for text in texts), texts
    assert any("fault: range scan stale" in text for text in texts), texts
    assert report.faults.get("range scan stale", 0) >= 1
    if how in ("nan", "frame"):
        assert report.sensors["malformed"].get(named, 0) > 5  # counted, never used
    if how == "blind":
        assert report.sensors["blind"] > 5
    # held, not flying at 1 m/s: the velocity loop holds its estimate at zero, so the truth
    # moves at the estimate's velocity error (PX4 on vision: sd 0.07 m/s per axis,
    # sim/estimator.py; 0.10 m/s seen), and the estimate itself by what the loop has not
    # yet taken out (0.12 m/s seen)
    assert found["estimated_speed"] < 0.3 and found["speed"] < 0.3, found
    assert flight.column("in_contact").max() == 0.0
    clearance = flight.column("clearance")
    assert clearance.min() > 0.0
    north = flight.column("north")
    assert north.max() < 8.0  # it stopped where the fault found it, far short of the wall
    assert GROUND_TRUTH_FIELDS  # (columns come from the emulator's ground truth)
