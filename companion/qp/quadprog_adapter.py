"""quadprog adapter (Goldfarb-Idnani dual active set; an independent check of piqp).

Quirks: quadprog minimises 1/2 x^T G x - a^T x s.t. C^T x >= b with the first ``meq``
rows equalities; it needs P strictly positive definite and has no box bounds, so bounds
become extra rows; infeasibility is reported as a ValueError.
"""

from __future__ import annotations

import numpy as np

from companion.qp.problem import Problem, Solution

__all__ = ["check_available", "solve"]


def check_available() -> None:
    import quadprog  # noqa: F401


def solve(problem: Problem) -> Solution:
    import quadprog

    n, m = problem.n, problem.m
    rows = [problem.G]
    rhs = [problem.h]
    if problem.lb is not None:
        keep = np.isfinite(problem.lb)
        rows.append(np.eye(n)[keep])
        rhs.append(problem.lb[keep])
    if problem.ub is not None:
        keep = np.isfinite(problem.ub)
        rows.append(-np.eye(n)[keep])
        rhs.append(-problem.ub[keep])
    C = np.vstack(rows) if rows else np.zeros((0, n))
    b = np.concatenate(rhs) if rhs else np.zeros(0)
    try:
        if C.shape[0]:
            x, _obj, _xu, iters, lagr, _iact = quadprog.solve_qp(problem.P, -problem.q, C.T.copy(), b, 0)
        else:
            x, _obj, _xu, iters, lagr, _iact = quadprog.solve_qp(problem.P, -problem.q)
    except ValueError as exc:
        return Solution(False, np.zeros(n), f"failed: {exc}", np.zeros(m), solver="quadprog")
    x = np.asarray(x, dtype=float)
    z = np.asarray(lagr, dtype=float)[:m] if m else np.zeros(0)
    row_res, bound_res = problem.residuals(x)
    return Solution(True, x, "solved", z, max(row_res, bound_res), iterations=int(iters[0]), solver="quadprog")
