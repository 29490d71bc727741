"""End to end on loopback: emulator + simulated Touch and pilot + the real service (MAVSDK)."""

from __future__ import annotations

import asyncio
import os
import time

import numpy as np
from conftest import Flight, run_flight

from companion.controller import CommandMode
from companion.feedback import Condition
from companion.service.app import Service
from companion.service.config import ControlConfig, ServiceConfig
from companion.service.demo import DemoResult, run_demo
from sim import GROUND_TRUTH_FIELDS
from sim.waypoint_pilot import WallPusher


def test_demo_flies_the_paper_hallway_through_all_five_targets(hallway) -> None:
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    result = asyncio.run(run_demo(ServiceConfig(), map=hallway, timeout_s=200.0))
    assert os.getpriority(os.PRIO_PROCESS, 0) == nice  # the run reniced its threads, and put them back
    print(result.summary())
    assert result.report.exit_code == 0, result.report.reason
    assert result.targets_reached == [0, 1, 2, 3, 4]
    assert not result.crashed
    assert result.report.min_barrier >= 0.0
    truth = result.ground_truth
    assert truth is not None and len(truth) > 100
    # the emulator's own ground truth: the disk never touched a wall
    assert truth[:, GROUND_TRUTH_FIELDS.index("clearance")].min() > 0.0
    assert truth[:, GROUND_TRUTH_FIELDS.index("in_contact")].max() == 0.0
    # (the servo rate is a benchmark's business, not a test's: benchmarks/bench_service.py)
    assert result.report.servo["rate_hz"] > 0.0
    # the default: the servo loop ran in its own process, and its statistics came back from it
    assert any(t.startswith("servo loop:") and "in its own process" in t for _, _, t in result.report.events)
    assert result.report.servo["ticks"] > 10_000


def push_north(seconds: float):
    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(seconds)

    return scenario


def test_filter_mode_never_touches_the_wall_it_is_pushed_at(hallway) -> None:
    """Stylus pushed forward (north, up lane 1 into the north wall) at 1.5 m/s for 14 s."""
    flight = run_flight(
        hallway,
        push_north(14.0),
        operator_factory=lambda perceive: WallPusher(perceive, speed=1.5, delay_s=1.0),
        control=ControlConfig(mode=CommandMode.FILTER),
    )
    assert flight.report is not None and flight.report.exit_code == 0
    north = flight.column("north")
    clearance = flight.column("clearance")
    assert north.max() > 8.5  # it really flew up to the wall (north wall at 10 m, radius 0.25)
    assert clearance.min() > 0.0
    assert flight.column("in_contact").max() == 0.0
    assert not flight.column("crashed").any()


def test_the_same_push_without_the_filter_hits_the_wall(hallway) -> None:
    """Control for the test above: condition N, feedback mode, same hand."""
    flight = run_flight(
        hallway,
        push_north(14.0),
        operator_factory=lambda perceive: WallPusher(perceive, speed=1.5, delay_s=1.0),
        control=ControlConfig(mode=CommandMode.FEEDBACK, condition=Condition.N),
    )
    contact = flight.column("in_contact").max() > 0 or flight.column("crashed").max() > 0
    assert contact
    assert np.min(flight.column("clearance")) <= 0.0 + 1e-6


def _push_at_the_box_end(tmp_path, rectangle_barrier: str) -> Flight:  # type: ignore[no-untyped-def]
    from companion.maps import load_map
    from companion.params import CBFParams

    m = load_map("long_box")
    return run_flight(
        m,
        push_north(9.0),
        operator_factory=lambda perceive: WallPusher(perceive, speed=1.5, delay_s=1.0),
        control=ControlConfig(mode=CommandMode.FILTER),
        config={"params": {"cbf": CBFParams(rectangle_barrier=rectangle_barrier)}},
    )


def test_filter_mode_stops_head_on_at_the_end_of_a_long_box(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Pushed at 1.5 m/s along a 6 m box's axis at its end: the distance-form barrier
    (opt-in) stops the vehicle short of it. (Starting from rest the paper's super-ellipse
    stops it too, at 0.26 m: accelerating, the vehicle passes through the speeds its row
    does brake; what it misses is an approach that is already fast, see
    tests/core/test_barriers.py.)"""
    flight = _push_at_the_box_end(tmp_path, "distance")
    print(f"emulator long box, distance barrier: min clearance {flight.column('clearance').min():.3f} m, "
          f"furthest north {flight.column('north').max():.2f} m")
    assert flight.report is not None and flight.report.exit_code == 0
    assert flight.column("north").max() > 6.5  # it flew up to the box (grown face at 7.75 m)
    assert flight.column("clearance").min() > 0.0
    assert flight.column("in_contact").max() == 0.0 and not flight.column("crashed").any()


def test_the_demo_flies_the_rasterised_hallway_as_an_occupancy_grid(hallway, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Issue 13: the paper's hallway rasterised at 5 cm (map_server YAML + PGM) is all the
    service and the pilot know; the emulator flies the analytic hallway, and contact is
    judged there."""
    from companion.gridmaps import rasterise, save_grid_map
    from companion.maps import load_map

    image, origin = rasterise(hallway, 0.05)
    save_grid_map(tmp_path / "hallway.yaml", image, 0.05, origin)
    targets = "".join(
        f"[[targets]]\nposition = [{t.position[0]}, {t.position[1]}]\nradius = {t.radius}\n" for t in hallway.targets
    )
    (tmp_path / "grid.toml").write_text(
        f'name = "grid_hallway"\naltitude_m = {hallway.altitude_m}\nvehicle_radius_m = {hallway.vehicle_radius_m}\n'
        f'[grid]\nyaml = "hallway.yaml"\n[start]\nnorth = {hallway.start.north}\neast = {hallway.start.east}\n'
        + targets
    )
    grid = load_map(tmp_path / "grid.toml")
    assert grid.grid is not None and not grid.rectangles and not grid.all_walls()
    result = asyncio.run(run_demo(ServiceConfig(), map=grid, world=hallway, timeout_s=200.0))
    print(result.summary())
    assert result.report.exit_code == 0, result.report.reason
    assert result.targets_reached == [0, 1, 2, 3, 4]
    assert not result.crashed and result.contact_time_s == 0.0
    assert result.min_clearance_truth > 0.0  # in the analytic hallway


def test_the_demo_operator_re_engages_after_the_event_loop_stalls(hallway) -> None:
    """CI's failure mode, on purpose: the event loop blocked for 0.5 s while flying (a loaded
    host did it for 0.31 s). The loop watchdog stops the setpoints, the service ends hand
    control and holds; the simulated operator re-engages, as a person would, and the flight
    still reaches every target without touching a wall."""
    services: list[Service] = []

    async def main() -> DemoResult:
        demo = asyncio.create_task(run_demo(ServiceConfig(), map=hallway, timeout_s=200.0, on_service=services.append))
        for _ in range(1200):  # bounded: 60 s to take off and fly
            if services and services[0].flying:
                break
            await asyncio.sleep(0.05)
        assert services and services[0].flying, "the demo never started flying"
        await asyncio.sleep(2.0)
        time.sleep(0.5)  # block the event loop, as a starved host does
        return await demo

    result = asyncio.run(main())
    print(result.summary())
    assert result.report.hand_control_ends[:1] == ["event loop stalled"]
    assert result.reengagements[:1] == ["event loop stalled"]
    assert result.report.exit_code == 0, result.report.reason
    assert result.targets_reached == [0, 1, 2, 3, 4]
    assert not result.crashed and result.contact_time_s == 0.0
    assert result.min_clearance_truth > 0.0
