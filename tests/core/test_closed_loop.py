"""Closed-loop safety: a double integrator driven by the filtered command never leaves
the safe set, even when the operator pushes straight into walls and corners.

The CBF condition holds at each servo sample; between samples the command is held, so a
sampled-data loop can drift past b = 0 by an amount first order in the servo period. On
the one example found (sliding along the hallway's central block, p = 4) the worst
super-ellipse value at 2, 1, 0.5 and 0.25 ms was -9.3e-4, -4.4e-4, -1.9e-4 and -7.0e-5,
i.e. 0.08 mm at 1 ms. So the property is stated in metres: the barrier's first-order
distance b / |grad b| never falls below -SAMPLED_DATA_TOLERANCE_M.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from companion.barriers import evaluate_barrier
from companion.cbf import CBFFilter, FilterStatus
from companion.maps import load_map
from companion.params import CBFParams

HALLWAY = load_map("paper_hallway")
PILLARS = load_map("pillar_room")
FILTERS = {
    (name, p, margin): CBFFilter(m, CBFParams(p=p, margin_m=margin))
    for name, m in (("hallway", HALLWAY), ("pillars", PILLARS))
    for p in (1.0, 2.0, 4.0)
    for margin in (0.0, 0.1)
}
DT = 1e-3  # s, the service's servo period
SAMPLED_DATA_TOLERANCE_M = 5e-4  # m: 6x the worst drift found at 1 ms, 1/200 of the 0.1 m margin


def attractors(m) -> list[np.ndarray]:
    """Points to push at: outer corners, wall midpoints, box corners and pillar centres."""
    b = m.boundary
    pts = [
        (b.north_min, b.east_min), (b.north_min, b.east_max), (b.north_max, b.east_min), (b.north_max, b.east_max),
        (b.north_min, (b.east_min + b.east_max) / 2), ((b.north_min + b.north_max) / 2, b.east_max),
    ]  # fmt: skip
    for r in m.rectangles:
        c, s = math.cos(r.yaw), math.sin(r.yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                lx, ly = sx * r.size[0] / 2, sy * r.size[1] / 2
                pts.append((r.center[0] + c * lx - s * ly, r.center[1] + s * lx + c * ly))
    pts.extend(c.center for c in m.circles)
    return [np.array(p, dtype=float) for p in pts]


def stoppable_velocity(f: CBFFilter, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """Scale vel down until b' + p b >= 0 for every barrier (the HOCBF's initial condition)."""
    for _ in range(60):
        result = f.solve(pos, vel, np.zeros(2))
        table = result.barrier_table
        ok = True
        for value, bid in table:
            # b' = g . v; g from the kernel via a finite difference of values (cheap and exact enough)
            eps = 1e-6
            b_plus = f.barrier_values(pos + eps * vel / max(np.linalg.norm(vel), 1e-12))[int(bid)]
            b_dot = (b_plus - value) / eps * np.linalg.norm(vel)
            if b_dot + f.params.p * value < 0.0:
                ok = False
                break
        if ok:
            return vel
        vel = vel * 0.7
    return np.zeros(2)


def barrier_distance_m(f: CBFFilter, position: np.ndarray, values: np.ndarray) -> float:
    """The lowest barrier's first-order distance b / |grad b| (m) at ``position``, given
    every barrier's value there (``f.barrier_values(position)``)."""
    i = int(np.argmin(values))
    bs = f.barriers
    r_e = f.radius_m + f.params.margin_m  # the filter's grown radius (m)
    b, gx, gy, *_ = evaluate_barrier(int(bs.kinds[i]), position[0], position[1], bs.data[i], r_e, bs.field)
    return float(b) / max(math.hypot(gx, gy), 1e-12)


def push_into_the_map(which: tuple, seed: int, push: float, dt: float = DT) -> tuple[float, float, float]:
    """Fly 2.5 s pushing at one attractor. Returns the deepest crossing of b = 0 as
    b / |grad b| (m, 0 if none), the largest |u - u_ref| (m/s^2) and the least clearance (m)."""
    f = FILTERS[which]
    m = f.map
    rng = np.random.default_rng(seed)
    b = m.boundary
    while True:
        pos = rng.uniform((b.north_min, b.east_min), (b.north_max, b.east_max))
        if m.clearance(pos) > m.vehicle_radius_m + f.params.margin_m + 0.02:
            break
    vel = stoppable_velocity(f, pos, rng.normal(size=2) * 1.5)
    targets = attractors(m)
    target = targets[rng.integers(len(targets))]
    worst = 0.0
    held_back = 0.0
    least_clearance = math.inf
    for _ in range(round(2.5 / dt)):
        direction = target - pos
        norm = float(np.linalg.norm(direction))
        u_ref = direction / norm * push if norm > 1e-9 else np.zeros(2)
        result = f.solve(pos, vel, u_ref)
        assert result.status in (FilterStatus.OPTIMAL, FilterStatus.UNCONSTRAINED, FilterStatus.RELAXED)
        u = result.u
        assert np.all(np.isfinite(u))
        held_back = max(held_back, float(np.linalg.norm(u - u_ref)))
        pos = pos + vel * dt + 0.5 * u * dt * dt
        vel = vel + u * dt
        values = f.barrier_values(pos)
        if float(values.min()) < 0.0:
            worst = min(worst, barrier_distance_m(f, pos, values))
        least_clearance = min(least_clearance, m.clearance(pos))
    return worst, held_back, least_clearance


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    which=st.sampled_from(sorted(FILTERS)),
    seed=st.integers(0, 2**31 - 1),
    push=st.floats(5.0, 60.0),
)
# found by Hypothesis: slides along the central block's long side at 0.9 m/s, b drifts to -4.4e-4
@example(which=("hallway", 4.0, 0.1), seed=646242793, push=5.0)
def test_pushing_into_walls_and_corners_never_violates_a_barrier(which, seed, push) -> None:
    f = FILTERS[which]
    worst, held_back, least_clearance = push_into_the_map(which, seed, push)
    assert worst >= -SAMPLED_DATA_TOLERANCE_M, (which, worst)
    # the push really met something: the filter held the command back
    assert held_back > 0.5 * push
    # and the physical disk never touched anything, at any sample (the super-ellipse cuts
    # the grown box's corners by up to 0.084 r_e: see companion/barriers.py)
    assert least_clearance >= f.map.vehicle_radius_m - 0.085 * f.map.vehicle_radius_m


def test_the_sampled_data_drift_shrinks_with_the_servo_period() -> None:
    """The drift past b = 0 on the example above is the held command's, not the filter's:
    a quarter of the period gives well under half of it (first order: a quarter)."""
    which, seed, push = ("hallway", 4.0, 0.1), 646242793, 5.0
    at_1ms = push_into_the_map(which, seed, push, dt=1e-3)[0]
    at_quarter_ms = push_into_the_map(which, seed, push, dt=2.5e-4)[0]
    assert -SAMPLED_DATA_TOLERANCE_M <= at_1ms < 0.0  # it does cross, by less than the tolerance
    assert at_quarter_ms > 0.4 * at_1ms, (at_1ms, at_quarter_ms)


def test_the_same_push_without_the_filter_does_hit_the_wall() -> None:
    """Control for the property above: it can fail."""
    f = FILTERS[("hallway", 2.0, 0.0)]
    pos, vel = np.array([1.0, 1.0]), np.zeros(2)
    u_ref = np.array([0.0, -20.0])  # west, into the outer wall
    for _ in range(1000):
        pos = pos + vel * DT + 0.5 * u_ref * DT * DT
        vel = vel + u_ref * DT
    assert f.barrier_values(pos).min() < -1.0


def test_filtered_push_stops_short_of_the_wall_and_hovers_close() -> None:
    f = FILTERS[("hallway", 2.0, 0.0)]
    pos, vel = np.array([1.0, 1.0]), np.zeros(2)
    u_ref = np.array([0.0, -20.0])
    for _ in range(4000):
        u = f.solve(pos, vel, u_ref).u
        pos = pos + vel * DT + 0.5 * u * DT * DT
        vel = vel + u * DT
    west_wall = f.barrier_values(pos)[2]  # boundary.east_min
    assert 0.0 <= west_wall < 0.05  # came within 5 cm of contact, never past it
    assert abs(vel[1]) < 0.05
