"""The pilot model: subjects, route, Operator protocol, the hand on the simulated stylus."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.maps import load_map
from drivers.sim import Operator, SimDevice, StylusState
from sim.collision import CollisionMap
from sim.pilot import ROUTE_CLEARANCE_COST_M, Observation, Pilot, PilotParams, Population, Route, Scene, draw_subjects


@pytest.fixture(scope="module")
def hallway_route() -> tuple[Route, Scene]:
    m = load_map("paper_hallway")
    return Route.plan(m), Scene(m)


def test_subjects_are_seeded_and_stable() -> None:
    a = draw_subjects(12, 7)
    b = draw_subjects(12, 7)
    c = draw_subjects(3, 7)
    assert a == b and a[:3] == c
    assert draw_subjects(2, 8) != a[:2]
    for p in a:
        assert 0.15 <= p.reaction_s <= 0.40 and 0.5 <= p.start_delay_s <= 1.5 and p.v_pref > 0
    with pytest.raises(ValueError):
        Population().with_updates(speed=(1.0, 0.1))


def test_route_visits_every_target_and_stays_clear(hallway_route: tuple[Route, Scene]) -> None:
    route, _ = hallway_route
    m = load_map("paper_hallway")
    col = CollisionMap.from_map(m, cutoff=3.0)
    for k, t in zip(route.target_index, m.targets, strict=True):
        assert np.allclose(route.points[k], t.position)
    assert list(route.target_index) == sorted(route.target_index)
    clear = [col.query(float(p[0]), float(p[1]))[0] - m.vehicle_radius_m for p in route.points]
    assert min(clear) > 0.0
    # the hallway spiral: four 8 m legs, then the dead-end lane (about 32 m in all)
    assert 28.0 < route.length < 40.0


def _corner_and_lane_clearance(route: Route) -> tuple[float, float]:
    """The route's least clearance (m) and its median along the first leg's straight."""
    m = load_map("paper_hallway")
    col = CollisionMap.from_map(m, cutoff=3.0)
    clear = np.array([col.query(float(p[0]), float(p[1]))[0] - m.vehicle_radius_m for p in route.points])
    straight = (route.points[:, 0] > 2.0) & (route.points[:, 0] < 7.0) & (route.points[:, 1] < 2.0)
    return float(clear.min()), float(np.median(clear[straight]))


def test_the_route_cuts_corners_by_its_clearance_cost(hallway_route: tuple[Route, Scene]) -> None:
    m = load_map("paper_hallway")
    assert ROUTE_CLEARANCE_COST_M == 0.6
    corner, lane = _corner_and_lane_clearance(hallway_route[0])
    # the documented figures: 0.59 m past the inside corners; the 2 m lane's middle on the
    # straight (1 m to either wall less the 0.25 m disc: 0.75 m)
    assert corner == pytest.approx(0.59, abs=0.02)
    assert lane == pytest.approx(0.75, abs=0.01)
    shy, wider, narrower = (Route.plan(m, clearance_cost_m=c) for c in (0.2, 0.3, 0.1))
    assert _corner_and_lane_clearance(shy) == pytest.approx((0.38, 0.75), abs=0.02)
    assert _corner_and_lane_clearance(wider)[0] == pytest.approx(0.45, abs=0.02)
    assert _corner_and_lane_clearance(narrower)[0] == pytest.approx(0.31, abs=0.02)
    # cutting corners shortens the route
    assert narrower.length < shy.length < wider.length < hallway_route[0].length
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="clearance_cost_m"):
            Route.plan(m, clearance_cost_m=bad)


def test_speed_profile_respects_preference_targets_and_braking(hallway_route: tuple[Route, Scene]) -> None:
    route, _ = hallway_route
    v = route.speed_profile(1.4, 1.0, 1.5, 0.8)
    assert v.max() <= 1.4 + 1e-12
    for k in route.target_index:
        assert v[k] <= 0.8 + 1e-12
    dv2 = np.diff(v**2) / np.diff(route.s)
    assert dv2.min() >= -2 * 1.5 - 1e-9  # never brakes harder than a_dec


def test_route_projection_is_the_first_nearest_point_in_the_window(hallway_route: tuple[Route, Scene]) -> None:
    route, _ = hallway_route
    rng = np.random.default_rng(5)
    n = len(route.s)
    for _ in range(200):
        lo = int(rng.integers(-20, n))
        hi = lo + int(rng.integers(-5, 80))
        p = route.points[int(rng.integers(0, n))] + rng.normal(0.0, 0.3, 2)
        a, b = max(0, lo), min(n, max(hi, max(0, lo) + 1))
        seg = route.points[a:b]
        expected = a + int(np.argmin((seg[:, 0] - p[0]) ** 2 + (seg[:, 1] - p[1]) ** 2))
        assert route.project(p, lo, hi) == expected
    # hand-checked: a point on the path projects onto itself; a tie goes to the first
    assert route.project(route.points[40], 0, n) == 40
    doubled = Route(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]]), np.array([0.0, 1.0, 1.0]), (2,), np.zeros(3))
    assert doubled.project(np.array([1.0, 0.1]), 0, 3) == 1


def test_scene_ray_and_nearest(hallway_route: tuple[Route, Scene]) -> None:
    _, scene = hallway_route
    p = np.array([1.0, 1.0])
    d, normal = scene.nearest(p)
    assert d == pytest.approx(1.0)
    assert float(np.hypot(*normal)) == pytest.approx(1.0)  # south and west walls are 1 m away
    assert scene.ray(p, np.array([0.0, 1.0])) == pytest.approx(1.0, abs=0.03)  # divider at east 2
    assert scene.ray(p, np.array([1.0, 0.0]), 20.0) == pytest.approx(9.0, abs=0.03)  # north wall


def test_pilot_is_an_operator_and_its_hand_moves_the_stylus(hallway_route: tuple[Route, Scene]) -> None:
    route, scene = hallway_route
    # a hand that is a plain spring (no co-contraction): the force moves the stylus F / k_h
    params = PilotParams(
        start_delay_s=0.0, lapse_rate_per_min=0.0, motor_noise=0.0, cocontraction_gain=0.0, correction_gain=0.0
    )
    m = load_map("paper_hallway")
    obs = Observation(m.start.position, np.zeros(2), 0.0, 0)
    pilot = Pilot(params, route, scene, lambda: obs, np.random.default_rng(1))
    assert isinstance(pilot, Operator)
    device = SimDevice(operator=pilot, rate_hz=200.0, realtime=False, mass=Pilot.device_mass(params))
    with device:
        for _ in range(400):  # 2 s
            state = device.read()
            device.command_force((0.0, 0.0, 0.0))
        # the route leaves the start northwards = forward = stylus towards -z
        assert state.position[2] < -0.02 and abs(state.position[0]) < 0.01
        z_free = state.position[2]
        for _ in range(200):  # a 3 N force towards the operator pushes the stylus back
            state = device.read()
            device.command_force((0.0, 0.0, 3.0))
        assert state.position[2] > z_free + 0.01
    # the hand's equilibrium offset is F / k_h
    a = pilot.act(StylusState(100.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert math.isfinite(a.force[0]) and a.force[1] == pytest.approx(0.0)


def test_pilot_is_deterministic_given_the_seed(hallway_route: tuple[Route, Scene]) -> None:
    route, scene = hallway_route
    params = draw_subjects(1, 3)[0]

    def run(seed: int) -> list[tuple[float, float, float]]:
        obs = Observation(np.array([1.0, 1.2]), np.array([0.5, 0.0]), 0.0, 0)
        pilot = Pilot(params, route, scene, lambda: obs, np.random.default_rng(seed))
        return [pilot.act(StylusState(i * 0.01, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))).force
                for i in range(300)]  # fmt: skip

    assert run(5) == run(5)
    assert run(5) != run(6)
