"""Force laws: CBF force zero when safe, growing, saturated; PRF at hand-computed points."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.cbf import CBFFilter, FilterStatus
from companion.feedback import PRFField, cbf_force, no_force, prf_force, prf_risk
from companion.geometry import MapGeometry
from companion.maps import parse_map
from companion.params import CBFParams, ForceParams

PARAMS = ForceParams()


def room(**extra):
    data = {
        "altitude_m": 1.5,
        "vehicle_radius_m": 0.25,
        "boundary": {"north_min": 0.0, "north_max": 10.0, "east_min": 0.0, "east_max": 10.0},
        "start": {"north": 8.0, "east": 8.0},
        "targets": [{"position": [9.0, 9.0], "radius": 0.3}],
    }
    data.update(extra)
    return parse_map(data, source="<room>")


def test_cbf_force_is_zero_for_a_safe_command(hallway) -> None:
    f = CBFFilter(hallway, CBFParams(margin_m=0.0))  # the paper's barriers: hand-computed rows
    result = f.solve(np.array([5.0, 1.0]), np.array([0.5, 0.0]), np.array([1.0, 0.0]))
    assert result.status is FilterStatus.UNCONSTRAINED
    force = cbf_force(result.u, result.u_ref, PARAMS)
    assert np.all(force.vector == 0.0) and not force.saturated


def test_cbf_force_grows_with_the_violation_and_saturates(hallway) -> None:
    f = CBFFilter(hallway, CBFParams(margin_m=0.0))  # the paper's barriers: hand-computed rows
    pos, vel = np.array([5.0, 0.5]), np.array([0.0, -0.3])  # near the west wall, drifting at it
    norms = []
    for push in (0.2, 0.5, 1.0, 1.5, 3.0, 10.0, 100.0):
        result = f.solve(pos, vel, np.array([0.0, -push]))
        force = cbf_force(result.u, result.u_ref, PARAMS)
        norms.append(float(np.linalg.norm(force.vector)))
        assert force.vector[1] >= 0.0  # pushes the hand east, away from the wall
        if not force.saturated:
            assert force.vector == pytest.approx(PARAMS.k_f * (result.u - result.u_ref))
    assert all(b >= a for a, b in itertools.pairwise(norms))
    assert norms[3] > norms[2] > norms[1] > norms[0] > 0.0
    # hand-computed: the row is u_y >= 2p*0.3 - p^2*0.25 = 0.2, so F = K_f (push + 0.2)
    assert norms[0] == pytest.approx(PARAMS.k_f * 0.4)
    assert norms[-1] == pytest.approx(PARAMS.max_force_n)
    big = cbf_force(np.array([0.0, 0.0]), np.array([300.0, 400.0]), PARAMS)
    assert big.saturated and big.raw_norm == pytest.approx(PARAMS.k_f * 500.0)
    assert big.vector == pytest.approx(-3.3 * np.array([0.6, 0.8]))  # direction kept


def test_no_force_is_zero() -> None:
    assert np.all(no_force().vector == 0.0)


def prf(m):
    return PRFField(MapGeometry.from_map(m), m.vehicle_radius_m, PARAMS)


def risk(d: float) -> float:
    return math.cos(d / 0.5 * math.pi / 2 + math.pi / 2) + 1.0


def test_prf_risk_function_endpoints() -> None:
    assert prf_risk(np.array([0.0, 0.5, 1.0, -1.0, 2.0])) == pytest.approx([1.0, 1 - math.sqrt(0.5), 0.0, 1.0, 0.0])


def test_prf_hovering_near_a_wall() -> None:
    field = prf(room())
    force = prf_force(np.array([5.0, 0.6]), np.zeros(2), field)
    expected = 3.3 * risk(0.6 - 0.25)  # 0.35 m between the wall and the vehicle disk
    assert force.risk == pytest.approx(risk(0.35))
    assert force.vector == pytest.approx([0.0, expected])


def test_prf_moving_at_a_wall_extends_the_critical_region() -> None:
    field = prf(room())
    # 1 m/s west at 3 m/s^2: stopping distance 1/6 m, so d = 0.6 - 1/6 - 0.25
    force = prf_force(np.array([5.0, 0.6]), np.array([0.0, -1.0]), field)
    assert force.vector == pytest.approx([0.0, 3.3 * risk(0.6 - 1.0 / 6.0 - 0.25)])
    # moving away leaves the risk as when hovering (the region trails ahead, not behind)
    away = prf_force(np.array([5.0, 0.6]), np.array([0.0, 1.0]), field)
    assert away.vector == pytest.approx([0.0, 3.3 * risk(0.35)])


def test_prf_pillar_and_box_point_away_from_the_obstacle() -> None:
    pillar = prf(room(circles=[{"center": [5.0, 5.0], "radius": 0.5}]))
    force = prf_force(np.array([5.0, 6.0]), np.zeros(2), pillar)
    assert force.vector == pytest.approx([0.0, 3.3 * risk(0.25)])
    diag = prf_force(np.array([5.0 + 0.6, 5.0 + 0.8]), np.zeros(2), pillar)  # 1 m away on a diagonal
    assert diag.vector == pytest.approx(3.3 * risk(0.25) * np.array([0.6, 0.8]))
    box = prf(room(rectangles=[{"center": [5.0, 5.0], "size": [2.0, 1.0], "yaw_deg": 90.0}]))
    # yaw 90: the 2 m side lies along east; 1.6 m east of the centre is 0.6 m from the face
    force = prf_force(np.array([5.0, 6.6]), np.zeros(2), box)
    assert force.vector == pytest.approx([0.0, 3.3 * risk(0.35)], abs=1e-9)


def test_prf_is_zero_far_from_everything_and_full_in_the_critical_region() -> None:
    field = prf(room())
    assert np.all(prf_force(np.array([5.0, 5.0]), np.zeros(2), field).vector == 0.0)
    # 3 m/s at the wall from 1.5 m: stopping distance 1.5 m reaches the wall -> risk 1
    full = prf_force(np.array([5.0, 1.5]), np.array([0.0, -3.0]), field)
    assert full.risk == 1.0
    assert full.vector == pytest.approx([0.0, 3.3])
    nan = prf_force(np.array([np.nan, 1.0]), np.zeros(2), field)
    assert np.all(nan.vector == 0.0)


def _prf_reference(field: PRFField, pos: np.ndarray, vel: np.ndarray) -> tuple[float, str, int]:
    """The PRF choice from the vectorised ``distances`` (risk, kind, index)."""
    d0 = field.params.prf_d0_m
    best = (0.0, math.inf, "", -1)
    for kind, dist in field.distances(pos, vel).items():
        i = int(np.argmin(dist))
        risk = float(prf_risk(np.array([dist[i] / d0]))[0]) if dist[i] < d0 else 0.0
        if risk > best[0] or (risk == best[0] and risk > 0.0 and dist[i] < best[1]):
            best = (risk, float(dist[i]), kind, i)
    return best[0], best[2], best[3]


@pytest.mark.parametrize("name", ["paper_hallway", "pillar_room", "scatter"])
def test_compiled_prf_agrees_with_the_vectorised_geometry(name: str) -> None:
    from companion.geometry import MapGeometry
    from companion.maps import load_map, scatter_map

    m = scatter_map(400, seed=9) if name == "scatter" else load_map(name)
    field = prf(m)
    geometry = MapGeometry.from_map(m)
    rng = np.random.default_rng(4)
    assert m.boundary is not None
    lo = np.array([m.boundary.north_min, m.boundary.east_min])
    hi = np.array([m.boundary.north_max, m.boundary.east_max])
    pushed = 0
    for _ in range(1500):
        pos = rng.uniform(lo, hi)
        vel = rng.normal(size=2) * rng.uniform(0.0, 2.0)
        risk, kind, index = _prf_reference(field, pos, vel)
        force = prf_force(pos, vel, field)
        assert force.risk == pytest.approx(risk, abs=1e-12)
        if risk > 0.0:
            pushed += 1
            assert force.source == f"prf: {geometry._label(kind, index)}"
            assert np.linalg.norm(force.vector) == pytest.approx(min(3.3 * risk, 3.3), rel=1e-9)
        else:
            assert np.all(force.vector == 0.0)
    assert pushed > 100


def test_rectangle_normal_matches_the_vectorised_normals() -> None:
    from companion.geometry import MapGeometry
    from companion.maps import scatter_map

    g = MapGeometry.from_map(scatter_map(200, seed=3))
    rng = np.random.default_rng(2)
    for _ in range(300):
        point = rng.uniform(-5.0, 60.0, 2)
        _, normals = g.rectangle_distances(point)
        for i in rng.integers(0, len(g.rect_cos), 5):
            np.testing.assert_allclose(g.rectangle_normal(int(i), point), normals[i], atol=1e-12)
    for i in range(20):  # inside a box: the nearest face
        point = g.rect_centers[i] + rng.uniform(-0.3, 0.3, 2) * g.rect_half[i].min()
        _, normals = g.rectangle_distances(point)
        np.testing.assert_allclose(g.rectangle_normal(i, point), normals[i], atol=1e-12)
