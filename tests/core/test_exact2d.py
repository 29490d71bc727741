"""The exact 2-variable QP solver against quadprog and piqp on random QPs, with KKT checks.

Cases (seeded): random rows; duplicated, parallel and anti-parallel rows (slabs, lines);
rows with a zero normal; constructed infeasible sets; no rows; and the filter's own QPs.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.qp import Problem, solve_problem
from companion.qp.exact2d import FEAS_TOL, INFEASIBLE, solve, solve_qp2


def _random_case(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m = int(rng.integers(1, 9))
    G = rng.normal(size=(m, 2))
    if kind != "scaled":
        G /= np.linalg.norm(G, axis=1, keepdims=True)
    else:
        G *= rng.uniform(0.2, 5.0, size=(m, 1))
    h = rng.uniform(-3.0, 1.0, size=m)
    r = rng.normal(size=2) * 5.0
    if kind == "duplicate":
        i, j = rng.integers(0, m, size=2)
        G = np.vstack([G, G[i], G[j]])
        h = np.concatenate([h, [h[i], h[j]]])
    elif kind == "parallel":  # same direction, scaled, another offset
        i = int(rng.integers(0, m))
        s = rng.uniform(0.5, 2.0)
        G = np.vstack([G, s * G[i]])
        h = np.concatenate([h, [s * h[i] + rng.uniform(-0.5, 0.5)]])
    elif kind == "slab":  # anti-parallel: a slab, a line (width 0) or an empty slab
        i = int(rng.integers(0, m))
        width = float(rng.choice([0.0, 0.3, 1.0, -0.5]))
        G = np.vstack([G, -G[i]])
        h = np.concatenate([h, [-h[i] - width]])
    elif kind == "zero":  # 0.u >= h: harmless when h <= 0, infeasible when h > 0
        G = np.vstack([G, [0.0, 0.0]])
        h = np.concatenate([h, [float(rng.choice([-1.0, 0.0, 0.5]))]])
    order = rng.permutation(G.shape[0])
    return G[order], h[order], r


def _infeasible_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three rows whose normals positively span the plane, offsets pushed out: empty set."""
    angles = rng.uniform(0, 2 * np.pi) + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.3, 0.3, 3)
    G = np.column_stack([np.cos(angles), np.sin(angles)])
    h = rng.uniform(0.2, 2.0, size=3)  # g_i.u >= h_i > 0 for all three: impossible
    extra = int(rng.integers(0, 4))
    if extra:
        E = rng.normal(size=(extra, 2))
        E /= np.linalg.norm(E, axis=1, keepdims=True)
        G = np.vstack([G, E])
        h = np.concatenate([h, rng.uniform(-3.0, 0.0, size=extra)])
    order = rng.permutation(G.shape[0])
    return G[order], h[order], rng.normal(size=2) * 5.0


def _check_kkt(G: np.ndarray, h: np.ndarray, r: np.ndarray, x: np.ndarray, z: np.ndarray) -> None:
    scale = 1.0 + float(np.linalg.norm(x - r))
    assert np.all(G @ x - h >= -FEAS_TOL), "primal feasibility"
    assert np.all(z >= 0.0), "dual feasibility"
    assert np.all(np.abs(z * (G @ x - h)) <= 1e-9 * scale), "complementarity"
    np.testing.assert_allclose(x - r, G.T @ z, atol=1e-9 * scale, rtol=0, err_msg="stationarity")


def _close(x: np.ndarray, ref: np.ndarray) -> None:
    assert float(np.max(np.abs(x - ref))) <= 1e-7 * max(1.0, float(np.max(np.abs(ref))))


KINDS = ("plain", "scaled", "duplicate", "parallel", "slab", "zero")


@pytest.mark.parametrize("kind", KINDS)
def test_random_qps_agree_with_quadprog_and_piqp(kind: str) -> None:
    rng = np.random.default_rng(1000 + KINDS.index(kind))
    solved = infeasible = quadprog_lines = 0
    for _ in range(1000):
        G, h, r = _random_case(rng, kind)
        code, x, z = solve_qp2(G, h, r)
        problem = Problem(np.eye(2), -r, G, h)
        qp = solve_problem(problem, "quadprog")
        pi = solve_problem(problem, "piqp")
        if code == INFEASIBLE:
            infeasible += 1
            assert not qp.found and not pi.found, (G, h, r)
            assert pi.status == "primal_infeasible"
            continue
        solved += 1
        assert pi.found, (G, h, r)
        _check_kkt(G, h, r, x, z)
        _close(x, pi.x)
        line = kind == "slab" and np.any(
            np.all(np.isclose(G[:, None] + G[None], 0.0), axis=2) & np.isclose(h[:, None] + h[None], 0.0)
        )
        if not qp.found and line:  # quadprog calls a zero-width slab (two opposite rows) inconsistent
            quadprog_lines += 1
            continue
        assert qp.found, (G, h, r)
        _close(x, qp.x)
    assert solved > 200
    assert quadprog_lines < solved // 4
    if kind in ("slab", "zero"):
        assert infeasible > 50  # the constructed empty slabs and 0.u >= 0.5 rows


def test_constructed_infeasible_sets_are_reported() -> None:
    rng = np.random.default_rng(77)
    for _ in range(1000):
        G, h, r = _infeasible_case(rng)
        code, x, z = solve_qp2(G, h, r)
        assert code == INFEASIBLE
        np.testing.assert_array_equal(x, 0.0)
        np.testing.assert_array_equal(z, 0.0)
        assert not solve_problem(Problem(np.eye(2), -r, G, h), "quadprog").found


def test_no_rows_and_satisfied_rows_return_the_target() -> None:
    r = np.array([1.5, -2.0])
    code, x, z = solve_qp2(np.zeros((0, 2)), np.zeros(0), r)
    assert code == 0 and z.shape == (0,)
    np.testing.assert_array_equal(x, r)
    code, x, z = solve_qp2(np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([0.0, -1.0]), r)
    assert code == 0
    np.testing.assert_array_equal(x, r)
    np.testing.assert_array_equal(z, 0.0)


def test_corner_and_duplicate_rows_give_one_multiplier_each() -> None:
    G = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    h = np.array([1.0, 1.0, 2.0])
    code, x, z = solve_qp2(G, h, np.zeros(2))
    assert code == 2
    np.testing.assert_allclose(x, [1.0, 2.0])
    _check_kkt(G, h, np.zeros(2), x, z)
    assert z[2] == pytest.approx(2.0) and z[0] + z[1] == pytest.approx(1.0)


def test_problem_adapter_with_box_and_general_p_matches_quadprog() -> None:
    rng = np.random.default_rng(5)
    compared = 0
    for _ in range(500):
        G, h, _ = _random_case(rng, "plain")
        A = rng.normal(size=(2, 2))
        P = A @ A.T + 0.5 * np.eye(2)
        lim = float(rng.uniform(1.0, 6.0))
        problem = Problem(P, rng.normal(size=2) * 5.0, G, h, np.full(2, -lim), np.full(2, lim))
        mine = solve(problem)
        ref = solve_problem(problem, "quadprog")
        assert mine.found == ref.found
        if ref.found:
            _close(mine.x, ref.x)
            assert mine.primal_residual <= FEAS_TOL
            assert np.all(mine.z >= 0.0)
            _check_box_stationarity(mine.x, lim, P, problem.q, G, mine.z)
            compared += 1
    assert compared > 100


def _check_box_stationarity(
    x: np.ndarray, lim: float, P: np.ndarray, q: np.ndarray, G: np.ndarray, z: np.ndarray
) -> None:
    """P x + q - G^T z is the box's force: zero off the bounds, pointing inward at them."""
    rest = P @ x + q - G.T @ z
    scale = 1.0 + float(np.abs(q).max())
    at_bound = np.abs(np.abs(x) - lim) <= 1e-9
    assert np.all(np.abs(rest[~at_bound]) <= 1e-8 * scale)
    assert np.all(rest[at_bound] * np.sign(x[at_bound]) <= 1e-8 * scale)


def test_filter_qps_agree_with_piqp(hallway, states) -> None:
    from companion.cbf import CBFFilter, FilterStatus

    f = CBFFilter(hallway)
    compared = 0
    for pos, vel, u_ref in states(hallway, 1500, seed=31):
        result = f.solve(pos, vel, u_ref)
        if result.status is FilterStatus.UNCONSTRAINED:
            continue
        # every row: the filter culls and, when |u| exceeds its culling bound, re-solves wider
        # (with the distance form a fast approach to a box can need |u| > |u_ref|)
        problem, _ = f.problem(pos, vel, u_ref, cull=False)
        code, x, z = solve_qp2(problem.G, problem.h, -problem.q)
        pi = solve_problem(problem, "piqp")
        assert code >= 0 and pi.found
        _check_kkt(problem.G, problem.h, -problem.q, x, z)
        _close(x, pi.x)
        np.testing.assert_allclose(result.u, x, atol=1e-9, rtol=0)
        compared += 1
    assert compared > 300
