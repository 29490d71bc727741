"""Clarabel adapter (interior point, Rust). Quirks: constraints are A x + s = b with s in
a cone, so G x >= h becomes -G x + s = -h, s >= 0; matrices must be scipy CSC with the
upper triangle of P."""

from __future__ import annotations

import numpy as np

from companion.qp.problem import Problem, Solution

__all__ = ["check_available", "solve"]


def check_available() -> None:
    import clarabel  # noqa: F401


def solve(problem: Problem) -> Solution:
    import clarabel
    from scipy import sparse

    n, m = problem.n, problem.m
    rows = [-problem.G]
    rhs = [-problem.h]
    if problem.lb is not None:
        keep = np.isfinite(problem.lb)
        rows.append(-np.eye(n)[keep])
        rhs.append(-problem.lb[keep])
    if problem.ub is not None:
        keep = np.isfinite(problem.ub)
        rows.append(np.eye(n)[keep])
        rhs.append(problem.ub[keep])
    A = np.vstack(rows)
    b = np.concatenate(rhs)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = 1e-10
    settings.tol_gap_rel = 1e-10
    settings.tol_feas = 1e-10
    cones = [clarabel.NonnegativeConeT(A.shape[0])] if A.shape[0] else []
    solver = clarabel.DefaultSolver(
        sparse.triu(sparse.csc_matrix(problem.P)).tocsc(), problem.q, sparse.csc_matrix(A), b, cones, settings
    )
    result = solver.solve()
    status = str(result.status)
    found = status in ("Solved", "SolverStatus.Solved")
    x = np.asarray(result.x, dtype=float)
    z = np.asarray(result.z, dtype=float)[:m] if m else np.zeros(0)
    row_res, bound_res = problem.residuals(x)
    return Solution(found, x, status, z, max(row_res, bound_res), iterations=int(result.iterations), solver="clarabel")
