"""Shared fixtures for the core tests: maps and random free states."""

from __future__ import annotations

import numpy as np
import pytest

from companion.maps import Map, load_map


@pytest.fixture(scope="session")
def hallway() -> Map:
    return load_map("paper_hallway")


@pytest.fixture(scope="session")
def states():
    """``states(map, count, seed, speed=, accel=)``: random free states (see below)."""
    return random_states


def random_states(m: Map, count: int, seed: int, *, speed: float = 2.0, accel: float = 20.0):
    """Positions with clearance >= the vehicle radius, velocities and u_ref of given scale."""
    rng = np.random.default_rng(seed)
    assert m.boundary is not None
    lo = np.array([m.boundary.north_min, m.boundary.east_min])
    hi = np.array([m.boundary.north_max, m.boundary.east_max])
    out = []
    while len(out) < count:
        pos = rng.uniform(lo, hi)
        if m.clearance(pos) < m.vehicle_radius_m + 0.01:
            continue
        vel = rng.normal(size=2) * speed / 2
        u_ref = rng.normal(size=2) * accel / 2
        out.append((pos, vel, u_ref))
    return out
