"""Exact solver for the filter's 2-variable QP, by enumeration of KKT candidates (numba).

    minimise 1/2 |u - r|^2   s.t.   g_i . u >= h_i,  i = 1..m        (u, r in R^2)

The solution is the projection of r onto a polygon. In two dimensions it is fixed by at
most two linearly independent active rows (Caratheodory on the cone of active normals),
so it is one of: r itself, the projection of r onto one row's line, or the intersection
of two rows' lines. Each candidate is the exact optimum of the QP restricted to its rows
once its multipliers are >= 0; the first one that also satisfies every row is the optimum
of the whole QP (a relaxation's optimum that is feasible is optimal). If none is, the rows
have no common point: infeasible. Cost O(m) for the common cases, O(m^3) at worst (the
filter passes m <= 16 rows). Stationarity u - r = sum_i z_i g_i gives the multipliers.

Tolerances (explicit, absolute, in the units of h: m/s^2 for the filter's unit rows):

- :data:`FEAS_TOL` = 1e-9: a row counts as satisfied when g.u - h >= -FEAS_TOL (the
  filter's working-set check uses the same 1e-9);
- :data:`MULT_TOL` = 1e-12 (relative to |u - r| + 1): a pair candidate is kept when both
  multipliers are >= -MULT_TOL(...); negative ones are then clipped to 0 in ``z``;
- :data:`NORMAL_TOL` = 1e-12: a row with |g| below it is read as 0.u >= h (satisfied iff
  h <= FEAS_TOL, else the QP is infeasible) and otherwise ignored (z = 0);
- :data:`PARALLEL_TOL` = 1e-12: two rows with |sin(angle)| below it are parallel (or
  duplicates) and never form a pair; their single-row candidates cover them.

Return codes of :func:`solve_record`: 0, 1, 2 = number of rows the solution was built on
(0: r is feasible, u = r); :data:`INFEASIBLE` (-1): no common point (within the
tolerances). Inputs are assumed finite (the filter checks them before building rows).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.qp.problem import Problem, Solution

__all__ = [
    "FEAS_TOL",
    "INFEASIBLE",
    "MULT_TOL",
    "NORMAL_TOL",
    "PARALLEL_TOL",
    "check_available",
    "solve",
    "solve_qp2",
    "solve_record",
    "solve_working_set",
]

FEAS_TOL = 1e-9
MULT_TOL = 1e-12
NORMAL_TOL = 1e-12
PARALLEL_TOL = 1e-12
INFEASIBLE = -1


@njit(cache=True, fastmath=False)
def _feasible(record: np.ndarray, m: int, u0: float, u1: float) -> bool:
    for k in range(m):  # noqa: SIM110 - a plain loop for numba
        if record[k] * u0 + record[m + k] * u1 - record[2 * m + k] < -FEAS_TOL:
            return False
    return True


@njit(cache=True, fastmath=False)
def solve_record(record: np.ndarray, m: int, r: np.ndarray, x: np.ndarray, z: np.ndarray) -> int:
    """Solve the QP whose m rows are ``record[:3m]`` laid out as in
    :func:`companion.barriers.fill_rows` (g_x of every row, then g_y, then h; anything
    after 3m is ignored), for the target ``r`` (r[0], r[1]). Writes the solution to
    ``x[:2]`` and the row multipliers to ``z[:m]`` (>= 0); returns the number of rows the
    solution rests on (0-2), or INFEASIBLE (x and z then hold zeros). Allocates nothing."""
    r0 = r[0]
    r1 = r[1]
    for k in range(m):
        z[k] = 0.0
    # rows with a vanishing normal: 0.u >= h
    for k in range(m):
        if math.hypot(record[k], record[m + k]) < NORMAL_TOL and record[2 * m + k] > FEAS_TOL:
            x[0] = 0.0
            x[1] = 0.0
            return INFEASIBLE
    # 0 rows: r itself
    if _feasible(record, m, r0, r1):
        x[0] = r0
        x[1] = r1
        return 0
    # 1 row: projection onto the line of a row r violates
    for i in range(m):
        gx = record[i]
        gy = record[m + i]
        nn = gx * gx + gy * gy
        if nn < NORMAL_TOL * NORMAL_TOL:
            continue
        lam = (record[2 * m + i] - gx * r0 - gy * r1) / nn
        if lam <= 0.0:
            continue
        u0 = r0 + lam * gx
        u1 = r1 + lam * gy
        if _feasible(record, m, u0, u1):
            x[0] = u0
            x[1] = u1
            z[i] = lam
            return 1
    # 2 rows: the vertex of two non-parallel rows, multipliers >= 0
    for i in range(m):
        a = record[i]
        b = record[m + i]
        ni = math.hypot(a, b)
        if ni < NORMAL_TOL:
            continue
        hi = record[2 * m + i]
        for j in range(i + 1, m):
            c = record[j]
            d = record[m + j]
            nj = math.hypot(c, d)
            if nj < NORMAL_TOL:
                continue
            det = a * d - b * c
            if abs(det) < PARALLEL_TOL * ni * nj:
                continue
            hj = record[2 * m + j]
            u0 = (hi * d - b * hj) / det
            u1 = (a * hj - hi * c) / det
            e0 = u0 - r0
            e1 = u1 - r1
            # e = li g_i + lj g_j
            li = (e0 * d - c * e1) / det
            lj = (a * e1 - b * e0) / det
            floor = -MULT_TOL * (1.0 + math.hypot(e0, e1))
            if li < floor or lj < floor:
                continue
            if _feasible(record, m, u0, u1):
                x[0] = u0
                x[1] = u1
                z[i] = max(li, 0.0)
                z[j] = max(lj, 0.0)
                return 2
    x[0] = 0.0
    x[1] = 0.0
    return INFEASIBLE


@njit(cache=True, fastmath=False)
def solve_working_set(
    record: np.ndarray, m: int, r: np.ndarray, x: np.ndarray, z: np.ndarray, scratch: np.ndarray, in_set: np.ndarray
) -> int:
    """:func:`solve_record` for many rows, over a working set: start from the row ``r``
    violates most, solve over the set, add the row that answer violates most, repeat.
    Exact: the final answer is optimal for a subset of the rows and satisfies them all, so
    it is optimal for all. Usually two or three solves over two or three rows; O(m) per
    round. ``scratch`` (>= 3m floats) and ``in_set`` (>= m booleans) are work space, ``z``
    (>= m) receives the working set's multipliers (in its packed order). Returns as
    :func:`solve_record` (the rows of the last solve)."""
    r0 = r[0]
    r1 = r[1]
    worst = -1
    worst_gap = -FEAS_TOL
    for k in range(m):
        in_set[k] = False
        gap = record[k] * r0 + record[m + k] * r1 - record[2 * m + k]
        if gap < worst_gap:
            worst, worst_gap = k, gap
    if worst < 0:
        x[0] = r0
        x[1] = r1
        return 0
    in_set[worst] = True
    count = 1
    code = INFEASIBLE
    for _ in range(m):
        j = 0
        for k in range(m):
            if in_set[k]:
                scratch[j] = record[k]
                scratch[count + j] = record[m + k]
                scratch[2 * count + j] = record[2 * m + k]
                j += 1
        code = solve_record(scratch, count, r, x, z)
        if code < 0:
            return code
        u0 = x[0]
        u1 = x[1]
        worst = -1
        worst_gap = -FEAS_TOL
        for k in range(m):
            if not in_set[k]:
                gap = record[k] * u0 + record[m + k] * u1 - record[2 * m + k]
                if gap < worst_gap:
                    worst, worst_gap = k, gap
        if worst < 0:
            return code
        in_set[worst] = True
        count += 1
    return code


def solve_qp2(G: np.ndarray, h: np.ndarray, r: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """min 1/2 |u - r|^2 s.t. G u >= h for G (m, 2): (code, x, z), code as
    :func:`solve_record` (>= 0 solved, INFEASIBLE). Allocates; for tests and tools."""
    G = np.asarray(G, dtype=np.float64).reshape(-1, 2)
    m = G.shape[0]
    record = np.empty(3 * m)
    record[:m] = G[:, 0]
    record[m : 2 * m] = G[:, 1]
    record[2 * m :] = np.asarray(h, dtype=np.float64).reshape(m)
    x = np.zeros(2)
    z = np.zeros(m)
    code = int(solve_record(record, m, np.asarray(r, dtype=np.float64), x, z))
    return code, x, z


def check_available() -> None:
    """Pure numba: always available."""


def solve(problem: Problem) -> Solution:
    """One-shot solve of a 2-variable ``problem`` (any symmetric positive definite P; box
    bounds become rows), in the Problem/Solution convention of the other adapters."""
    if problem.n != 2:
        raise ValueError(f"exact2d solves 2-variable QPs, got n = {problem.n}")
    m = problem.m
    L = np.linalg.cholesky(problem.P)  # P = L L^T; y = L^T x turns the cost into 1/2|y - r|^2
    rows = [problem.G]
    rhs = [problem.h]
    eye = np.eye(2)
    for bound, sign in ((problem.lb, 1.0), (problem.ub, -1.0)):
        if bound is not None:
            keep = np.isfinite(bound)
            rows.append(sign * eye[keep])
            rhs.append(sign * bound[keep])
    G = np.vstack(rows)
    h = np.concatenate(rhs)
    L_inv_T = np.linalg.inv(L).T  # x = L^-T y
    r = -np.linalg.solve(L, problem.q)
    code, y, z_all = solve_qp2(G @ L_inv_T, h, r)
    if code < 0:
        return Solution(False, np.zeros(2), "infeasible", np.zeros(m), solver="exact2d")
    x = L_inv_T @ y
    row_res, bound_res = problem.residuals(x)
    return Solution(True, x, "solved", z_all[:m].copy(), max(row_res, bound_res), iterations=code, solver="exact2d")
