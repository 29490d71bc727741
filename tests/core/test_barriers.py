"""Barrier kernels: analytic gradients/Hessians against finite differences, numerics far away."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.barriers import LOG_T_CAP, box_barrier, circle_barrier, rectangle_barrier, wall_barrier
from companion.cbf import CBFFilter
from companion.errors import ConfigError
from companion.maps import load_map
from companion.params import CBFParams, CoreParams

R_E = 0.25


def fd_check(fn, x: float, y: float, step: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(analytic grad, fd grad, analytic Hessian, fd Hessian from analytic gradients)."""
    _, gx, gy, hxx, hxy, hyy = fn(x, y)
    g = np.array([gx, gy])
    H = np.array([[hxx, hxy], [hxy, hyy]])
    fd_g = np.array(
        [(fn(x + step, y)[0] - fn(x - step, y)[0]) / (2 * step), (fn(x, y + step)[0] - fn(x, y - step)[0]) / (2 * step)]
    )
    col_x = (np.array(fn(x + step, y)[1:3]) - np.array(fn(x - step, y)[1:3])) / (2 * step)
    col_y = (np.array(fn(x, y + step)[1:3]) - np.array(fn(x, y - step)[1:3])) / (2 * step)
    fd_H = np.column_stack([col_x, col_y])
    return g, fd_g, H, fd_H


def assert_close(a: np.ndarray, b: np.ndarray, scale: float, rtol: float = 1e-5) -> None:
    assert np.all(np.abs(a - b) <= rtol * max(scale, 1.0)), (a, b)


def test_wall_gradient_and_value() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        angle = rng.uniform(-math.pi, math.pi)
        n = (math.cos(angle), math.sin(angle))
        offset = rng.uniform(-5, 5)
        x, y = rng.uniform(-10, 10, 2)
        b = wall_barrier(x, y, n[0], n[1], offset, R_E)
        assert b[0] == pytest.approx(n[0] * x + n[1] * y - offset - R_E)
        fn = lambda px, py: wall_barrier(px, py, n[0], n[1], offset, R_E)  # noqa: E731
        g, fd_g, H, _ = fd_check(fn, x, y)
        assert_close(g, fd_g, 1.0)
        assert np.all(H == 0.0)


def test_circle_gradient_and_hessian_match_finite_differences() -> None:
    rng = np.random.default_rng(2)
    for _ in range(300):
        cx, cy = rng.uniform(-5, 5, 2)
        radius = rng.uniform(0.1, 2.0)
        # points outside the pillar and off its centre
        angle = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(0.05, 20.0)
        x, y = cx + dist * math.cos(angle), cy + dist * math.sin(angle)
        fn = lambda px, py: circle_barrier(px, py, cx, cy, radius, R_E)  # noqa: E731
        assert fn(x, y)[0] == pytest.approx(dist - radius - R_E)
        g, fd_g, H, fd_H = fd_check(fn, x, y)
        assert_close(g, fd_g, 1.0)
        assert_close(H, fd_H, float(np.abs(H).max()), rtol=1e-4)


def random_rectangle(rng: np.random.Generator) -> tuple[float, ...]:
    yaw = rng.uniform(-math.pi, math.pi)
    return (
        rng.uniform(-5, 5),
        rng.uniform(-5, 5),
        math.cos(yaw),
        math.sin(yaw),
        rng.uniform(0.1, 3.0),
        rng.uniform(0.1, 3.0),
    )


def test_rectangle_gradient_and_hessian_match_finite_differences_rotated() -> None:
    rng = np.random.default_rng(3)
    checked = 0
    while checked < 400:
        cx, cy, c, s, hl, hw = random_rectangle(rng)
        fn = lambda px, py: rectangle_barrier(px, py, cx, cy, c, s, hl, hw, R_E)  # noqa: E731
        # sample near the zero set up to a few metres out, in the box frame then rotated
        q = rng.uniform(-1.0, 1.0, 2) * np.array([hl + R_E, hw + R_E]) * rng.uniform(0.5, 2.0)
        if np.min(np.abs(q)) < 1e-3:
            continue  # |q_i| -> 0 has its own test; keep the fd step away from the kink-free axis
        x = cx + c * q[0] - s * q[1]
        y = cy + s * q[0] + c * q[1]
        b, *_ = fn(x, y)
        if abs(b) > 1e6:
            continue
        step = 1e-6 * max(1.0, math.hypot(q[0], q[1]))
        g, fd_g, H, fd_H = fd_check(fn, x, y, step)
        assert_close(g, fd_g, float(np.abs(g).max()), rtol=1e-4)
        assert_close(H, fd_H, float(np.abs(H).max()), rtol=1e-3)
        checked += 1


def test_rectangle_zero_set_touches_the_sides_at_their_middles() -> None:
    # A 4 m x 1 m box at the origin, yaw 30 deg: b = 0 where the vehicle disk touches a side's middle.
    yaw = math.radians(30.0)
    c, s = math.cos(yaw), math.sin(yaw)
    for local in ((2.0 + R_E, 0.0), (-(2.0 + R_E), 0.0), (0.0, 0.5 + R_E), (0.0, -(0.5 + R_E))):
        x = c * local[0] - s * local[1]
        y = s * local[0] + c * local[1]
        assert rectangle_barrier(x, y, 0.0, 0.0, c, s, 2.0, 0.5, R_E)[0] == pytest.approx(0.0, abs=1e-12)


def test_rectangle_is_finite_and_smooth_far_away_and_on_the_axes() -> None:
    # a long wall-like box: exponent 2 * 25.25 / 0.25 = 202, (1000/25.25)^202 overflows float64
    for hl, hw in ((25.0, 0.25), (4.0, 0.25), (0.1, 0.1)):
        for angle in np.linspace(-math.pi, math.pi, 37):
            x, y = 1000.0 * math.cos(angle), 1000.0 * math.sin(angle)
            out = rectangle_barrier(x, y, 0.0, 0.0, 1.0, 0.0, hl, hw, R_E)
            assert all(math.isfinite(v) for v in out), (hl, hw, angle, out)
            assert out[0] > 0.0
        # on the axes (|q1| = 0 or |q2| = 0), inside and outside
        for x, y in ((0.0, 0.3), (0.0, 5.0), (0.0, -700.0), (0.2, 0.0), (40.0, 0.0), (0.0, 0.0)):
            out = rectangle_barrier(x, y, 0.0, 0.0, 1.0, 0.0, hl, hw, R_E)
            assert all(math.isfinite(v) for v in out), (x, y, out)
    # gradient direction continuous across the seam of the far continuation
    hl, hw = 25.0, 0.25
    n1 = 2 * (hl + R_E) / R_E
    x_seam = (hl + R_E) * math.exp(LOG_T_CAP / n1)
    below = rectangle_barrier(x_seam * (1 - 1e-9), 0.0, 0.0, 0.0, 1.0, 0.0, hl, hw, R_E)
    above = rectangle_barrier(x_seam * (1 + 1e-9), 0.0, 0.0, 0.0, 1.0, 0.0, hl, hw, R_E)
    assert above[0] == pytest.approx(below[0], rel=1e-6)
    assert above[1] == pytest.approx(below[1], rel=1e-6)


def test_rectangle_barrier_is_negative_inside_and_positive_outside() -> None:
    rng = np.random.default_rng(4)
    for _ in range(500):
        hl, hw = rng.uniform(0.1, 3.0, 2)
        q = rng.uniform(-5, 5, 2)
        b = rectangle_barrier(q[0], q[1], 0.0, 0.0, 1.0, 0.0, hl, hw, R_E)[0]
        inside_box = abs(q[0]) <= hl and abs(q[1]) <= hw
        outside_grown_box = abs(q[0]) > hl + R_E or abs(q[1]) > hw + R_E
        if inside_box:
            assert b < 0.0
        if outside_grown_box:
            assert b > 0.0


def test_documented_super_ellipse_penetration_bound_holds_on_the_paper_hallway() -> None:
    """The zero set cuts into the true grown box by at most 0.085 r (docstring of barriers)."""
    from companion.maps import load_map

    hallway = load_map("paper_hallway")
    for rect in hallway.rectangles:
        hl, hw = rect.size[0] / 2, rect.size[1] / 2
        worst = 0.0
        for theta in np.linspace(0.0, 2 * math.pi, 2000, endpoint=False):
            d = (math.cos(theta), math.sin(theta))
            lo, hi = 0.0, 50.0
            for _ in range(50):  # bisection for the zero crossing along the ray
                mid = 0.5 * (lo + hi)
                if rectangle_barrier(mid * d[0], mid * d[1], 0.0, 0.0, 1.0, 0.0, hl, hw, R_E)[0] < 0.0:
                    lo = mid
                else:
                    hi = mid
            ex = np.maximum(np.abs(np.array(d) * hi) - (hl, hw), 0.0)
            worst = min(worst, math.hypot(ex[0], ex[1]) - R_E)
        assert -0.085 * R_E <= worst < -0.05 * R_E, (rect.name, worst)


def test_fill_rows_layout_matches_a_direct_evaluation(states) -> None:
    """The in-place kernel: rows of every candidate that can bind, violated rows first,
    compacted to stride m, the barrier table at 4n, and piqp's staging copy of G and h."""
    from companion.barriers import evaluate_barrier, fill_rows
    from companion.cbf import CBFFilter
    from companion.maps import scatter_map

    m = scatter_map(300, seed=4)
    f = CBFFilter(m)
    p, cull, r_e = f._settings
    for pos, vel, u_ref in states(m, 200, seed=31, speed=3.0, accel=20.0):
        ids = f._candidates(pos, vel, u_ref, 0.0)
        n = ids.shape[0]
        record = np.full(6 * n + 3, np.nan)  # a longer buffer: the tail must stay untouched
        stage = np.full(2 + 3 * 8, np.nan)
        code, rows_m, a_bind = fill_rows(
            pos, vel, u_ref, f._settings, f._kinds, f._data, ids, 0.0, record, stage, f._field
        )
        assert a_bind == pytest.approx(max(cull, np.hypot(*u_ref)))
        expected = []
        for i in ids:
            b, gx, gy, hxx, hxy, hyy = evaluate_barrier(f._kinds[i], pos[0], pos[1], f._data[i], r_e, f._field)
            gn = np.hypot(gx, gy)
            vhv = hxx * vel[0] ** 2 + 2 * hxy * vel[0] * vel[1] + hyy * vel[1] ** 2
            rhs = (-vhv - 2 * p * (gx * vel[0] + gy * vel[1]) - p * p * b) / gn
            if rhs > -a_bind:
                expected.append((gx / gn, gy / gn, rhs, i))
        rows = record[: 4 * rows_m].reshape(4, rows_m)
        assert rows_m == len(expected)
        assert sorted(rows[3].astype(int).tolist()) == sorted(e[3] for e in expected)
        by_id = {e[3]: e for e in expected}
        for j in range(rows_m):
            np.testing.assert_allclose(rows[:3, j], by_id[int(rows[3, j])][:3], rtol=1e-12, atol=1e-12)
        violated = rows[0] * u_ref[0] + rows[1] * u_ref[1] < rows[2]
        assert code == violated.sum() and violated[:code].all() and not violated[code:].any()
        np.testing.assert_array_equal(record[5 * n : 6 * n], ids)
        assert np.isnan(record[6 * n :]).all()
        np.testing.assert_array_equal(stage[:2], -u_ref)
        if rows_m <= 8:
            np.testing.assert_array_equal(stage[2 : 2 + 2 * rows_m].reshape(2, rows_m).T, rows[:2].T)
            np.testing.assert_array_equal(stage[2 + 2 * rows_m : 2 + 3 * rows_m], rows[2])


def test_fill_rows_reports_non_finite_input() -> None:
    from companion.barriers import KIND_WALL, NO_FIELD, fill_rows

    kinds = np.array([KIND_WALL])
    data = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    settings = np.array([2.0, 10.0, 0.3])
    ok = np.array([1.0, 0.0])
    bad = np.array([np.nan, 0.0])
    for args in ((bad, ok, ok), (ok, bad, ok), (ok, ok, bad)):
        code, m, _ = fill_rows(*args, settings, kinds, data, np.array([0]), 0.0, np.empty(6), np.empty(2), NO_FIELD)
        assert (code, m) == (-1, 0)


# ---------------------------------------------------------------- the distance form (KIND_BOX)
def _grown_box_distance(q: np.ndarray, hl: float, hw: float) -> float:
    """Signed distance (m) from q (box frame) to the box of half sides hl, hw: by hand."""
    d = np.abs(q) - np.array((hl, hw))
    outside = math.hypot(max(d[0], 0.0), max(d[1], 0.0))
    return outside if outside > 0.0 else float(max(d[0], d[1]))


def test_box_barrier_is_the_signed_distance_to_the_minkowski_sum() -> None:
    rng = np.random.default_rng(11)
    for _ in range(400):
        cx, cy, c, s, hl, hw = random_rectangle(rng)
        q = rng.uniform(-3.0, 3.0, 2) * np.array([hl + R_E, hw + R_E])
        x, y = cx + c * q[0] - s * q[1], cy + s * q[0] + c * q[1]
        b = box_barrier(x, y, cx, cy, c, s, hl, hw, R_E)[0]
        assert b == pytest.approx(_grown_box_distance(q, hl, hw) - R_E, abs=1e-12)
    # hand-checked: a 2 m x 1 m box at the origin, r_e 0.25
    assert box_barrier(2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.5, R_E)[:3] == pytest.approx((0.75, 1.0, 0.0))
    corner = box_barrier(1.3, 0.9, 0.0, 0.0, 1.0, 0.0, 1.0, 0.5, R_E)  # 0.3, 0.4 beyond the corner: rho 0.5
    assert corner[:3] == pytest.approx((0.25, 0.6, 0.8))
    assert corner[3:] == pytest.approx((0.64 / 0.5, -0.48 / 0.5, 0.36 / 0.5))  # (I - n n^T) / rho
    assert box_barrier(0.0, 0.2, 0.0, 0.0, 1.0, 0.0, 1.0, 0.5, R_E)[0] == pytest.approx(-0.3 - R_E)  # inside


def test_box_barrier_gradient_and_hessian_match_finite_differences_rotated() -> None:
    rng = np.random.default_rng(12)
    checked = 0
    while checked < 400:
        cx, cy, c, s, hl, hw = random_rectangle(rng)
        q = rng.uniform(-2.0, 2.0, 2) * np.array([hl + 1.0, hw + 1.0])
        d = np.abs(q) - np.array((hl, hw))
        if np.min(np.abs(d)) < 1e-3 or (d[0] < 0 and d[1] < 0):
            continue  # the region seams (C^1, the Hessian jumps) and the inside (not smooth)
        x, y = cx + c * q[0] - s * q[1], cy + s * q[0] + c * q[1]
        fn = lambda px, py: box_barrier(px, py, cx, cy, c, s, hl, hw, R_E)  # noqa: E731
        g, fd_g, H, fd_H = fd_check(fn, x, y, 1e-7)
        assert math.hypot(*g) == pytest.approx(1.0)
        assert_close(g, fd_g, 1.0, rtol=1e-5)
        assert_close(H, fd_H, float(np.abs(H).max()), rtol=1e-3)
        checked += 1


def _head_on(form: str) -> float:
    """An ideal double integrator (u = u_safe, 1 ms) flying at 1.2 m/s down the central
    block's long axis at its north end; the closest it gets (m) to the true grown face."""
    m = load_map("paper_hallway")
    f = CBFFilter(m, CoreParams().with_updates(cbf={"rectangle_barrier": form}))
    p, v, v_c = np.array((9.6, 6.25)), np.array((-1.2, 0.0)), np.array((-1.2, 0.0))
    closest = math.inf
    for _ in range(3000):
        u = f.solve(p, v, (v_c - v) / 0.1).u
        v = v + u * 0.001
        p = p + v * 0.001
        closest = min(closest, p[0] - (8.0 + m.vehicle_radius_m))
    return closest


def test_the_distance_form_stops_a_head_on_approach_the_super_ellipse_does_not_see() -> None:
    # the super-ellipse (n = 19 along the block's axis) credits its curvature as braking
    assert _head_on("super_ellipse") < -0.3  # 0.39 m into the grown box
    # the distance form brakes in time: it stops within the 0.1 m margin, never inside it
    assert 0.1 - 0.005 <= _head_on("distance") <= 0.2


def test_an_unknown_rectangle_barrier_is_a_config_error_naming_it() -> None:
    with pytest.raises(ConfigError, match=r"cbf\.rectangle_barrier: 'ellipse' is not one of distance, super_ellipse"):
        CBFParams(rectangle_barrier="ellipse")
