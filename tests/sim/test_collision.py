"""The fast collision kernel agrees with companion.geometry (the ground truth)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.geometry import MapGeometry
from companion.maps import Map, load_map, scatter_map
from sim.collision import CollisionMap

MAPS = {
    "paper_hallway": load_map("paper_hallway"),
    "pillar_room": load_map("pillar_room"),
    "scatter_300": scatter_map(300, seed=3),
}
COLLIDERS = {name: CollisionMap.from_map(m) for name, m in MAPS.items()}
GEOMETRIES = {name: MapGeometry.from_map(m) for name, m in MAPS.items()}


def _bounds(m: Map) -> tuple[float, float, float, float]:
    b = m.boundary
    assert b is not None
    return b.north_min - 1.0, b.north_max + 1.0, b.east_min - 1.0, b.east_max + 1.0


def _check(name: str, north: float, east: float) -> None:
    col, geo = COLLIDERS[name], GEOMETRIES[name]
    truth = geo.nearest(np.array([north, east]))
    hit = col.nearest(north, east)
    if truth.distance < col.cutoff:
        assert hit.distance == pytest.approx(truth.distance, abs=1e-9)
        assert hit.kind == truth.kind
        assert hit.index == truth.index
        assert hit.label == truth.label
        assert hit.normal == pytest.approx(tuple(truth.normal), abs=1e-9)
    else:
        assert hit.distance >= col.cutoff - 1e-12


@pytest.mark.parametrize("name", sorted(MAPS))
def test_random_points_agree_with_companion_geometry(name: str) -> None:
    rng = np.random.default_rng(11)
    n0, n1, e0, e1 = _bounds(MAPS[name])
    for north, east in zip(rng.uniform(n0, n1, 1500), rng.uniform(e0, e1, 1500), strict=True):
        _check(name, float(north), float(east))


@pytest.mark.parametrize("name", sorted(MAPS))
def test_points_hugging_obstacle_surfaces_agree(name: str) -> None:
    """Points within a vehicle radius of every box and pillar, where contacts happen."""
    m = MAPS[name]
    rng = np.random.default_rng(5)
    for rect in m.rectangles[:60]:
        for _ in range(12):
            ang = rng.uniform(-math.pi, math.pi)
            reach = math.hypot(*rect.size) / 2 + rng.uniform(-0.3, 0.4)
            _check(name, rect.center[0] + reach * math.cos(ang), rect.center[1] + reach * math.sin(ang))
    for circle in m.circles[:60]:
        for _ in range(12):
            ang = rng.uniform(-math.pi, math.pi)
            reach = circle.radius + rng.uniform(-0.2, 0.4)
            _check(name, circle.center[0] + reach * math.cos(ang), circle.center[1] + reach * math.sin(ang))


@settings(max_examples=300, deadline=None)
@given(st.floats(-1.0, 11.0), st.floats(-1.0, 11.0))
def test_hallway_property(north: float, east: float) -> None:
    _check("paper_hallway", north, east)


def test_exact_values_on_the_hallway() -> None:
    col = COLLIDERS["paper_hallway"]
    # 0.25 m west of the west divider's west face (east = 2.0): normal points west
    hit = col.nearest(4.0, 1.75)
    assert hit.distance == pytest.approx(0.25)
    assert hit.normal == pytest.approx((0.0, -1.0))
    assert hit.label == "rectangle west_divider"
    # inside the central block: negative distance
    assert col.nearest(5.0, 6.25).distance == pytest.approx(-1.75)
    # far outside every grid cell: only walls (here: outside the boundary, negative)
    assert col.nearest(-50.0, 5.0).distance == pytest.approx(-50.0)


def test_open_space_has_only_walls() -> None:
    m = load_map("pillar_room")
    geo = MapGeometry.from_map(m)
    geo_walls_only = MapGeometry(
        geo.wall_normals, geo.wall_offsets, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
        np.zeros((0, 2)), np.zeros(0), geo.labels,
    )  # fmt: skip
    col = CollisionMap(geo_walls_only, cutoff=1.0)
    assert col.nearest(1.0, 6.0).distance == pytest.approx(1.0)
    assert col.nearest(1.0, 6.0).kind == "wall"


def _march_by_queries(col: CollisionMap, north: float, east: float, dn: float, de: float, max_range: float) -> float:
    """The sphere tracing of CollisionMap.march, one Python-level query per step."""
    s = 0.0
    for _ in range(32):
        d = col.query(north + s * dn, east + s * de)[0]
        if d < 0.02:
            return s
        s += min(d, col.cutoff)
        if s >= max_range:
            return max_range
    return min(s, max_range)


@pytest.mark.parametrize("name", sorted(MAPS))
def test_march_equals_a_march_of_single_queries(name: str) -> None:
    col = COLLIDERS[name]
    lo_n, hi_n, lo_e, hi_e = _bounds(MAPS[name])
    rng = np.random.default_rng(11)
    for _ in range(300):
        north, east = rng.uniform(lo_n, hi_n), rng.uniform(lo_e, hi_e)
        angle = rng.uniform(-math.pi, math.pi)
        dn, de = math.cos(angle), math.sin(angle)
        max_range = float(rng.choice([1.0, 3.0, 6.0, 20.0]))
        # bit for bit: the compiled march is the same arithmetic as the Python one
        assert col.march(north, east, dn, de, max_range, col.cutoff) == _march_by_queries(
            col, north, east, dn, de, max_range
        )


def test_march_hand_checked_on_the_hallway() -> None:
    col = COLLIDERS["paper_hallway"]
    # from (4.0, 1.0) east: the west divider's west face is at east = 2.0 (1 m)
    assert col.march(4.0, 1.0, 0.0, 1.0, 6.0, col.cutoff) == pytest.approx(1.0, abs=0.02)
    # a short range ends the march at the range
    assert col.march(4.0, 1.0, 0.0, 1.0, 0.5, col.cutoff) == 0.5
    # starting inside an obstacle: distance 0 at once
    assert col.march(5.0, 6.25, 1.0, 0.0, 6.0, col.cutoff) == 0.0
