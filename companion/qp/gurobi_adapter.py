"""Gurobi adapter (the paper's solver, via gurobipy; its size-limited licence is enough
for these tiny QPs). Quirks: variables are unbounded below only if lb=-inf is given
explicitly (Gurobi's default lower bound is 0); a model is built per call unless the
caller keeps a :class:`GurobiPersistent`."""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.qp.problem import Problem, Solution

__all__ = ["GurobiPersistent", "check_available", "solve"]


def check_available() -> None:
    import gurobipy  # noqa: F401


class GurobiPersistent:
    """One Gurobi model kept across solves of same-sized problems (as a service would)."""

    def __init__(self, n: int, m: int, P: np.ndarray) -> None:
        import gurobipy as gp

        self._gp = gp
        env = gp.Env(empty=True)
        env.setParam("OutputFlag", 0)
        env.start()
        self.model = gp.Model(env=env)
        self.x = self.model.addMVar(n, lb=-gp.GRB.INFINITY, ub=gp.GRB.INFINITY)
        self.P = P
        self.n, self.m = n, m
        self.constrs: Any = None

    def solve(self, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> tuple[bool, np.ndarray, np.ndarray]:
        gp = self._gp
        if self.constrs is not None:
            self.model.remove(self.constrs)
        self.model.setObjective(0.5 * self.x @ self.P @ self.x + q @ self.x, gp.GRB.MINIMIZE)
        self.constrs = self.model.addConstr(G @ self.x >= h) if self.m else None
        self.model.optimize()
        ok = self.model.Status == gp.GRB.OPTIMAL
        x = np.asarray(self.x.X, dtype=float) if ok else np.zeros(self.n)
        z = np.asarray(self.constrs.Pi, dtype=float) if (ok and self.m) else np.zeros(self.m)
        return ok, x, z


def solve(problem: Problem) -> Solution:
    import gurobipy as gp

    env = gp.Env(empty=True)
    env.setParam("OutputFlag", 0)
    env.start()
    model = gp.Model(env=env)
    lb = problem.lb if problem.lb is not None else np.full(problem.n, -gp.GRB.INFINITY)
    ub = problem.ub if problem.ub is not None else np.full(problem.n, gp.GRB.INFINITY)
    x = model.addMVar(problem.n, lb=lb, ub=ub)
    model.setObjective(0.5 * x @ problem.P @ x + problem.q @ x, gp.GRB.MINIMIZE)
    constrs = model.addConstr(problem.G @ x >= problem.h) if problem.m else None
    model.optimize()
    found = model.Status == gp.GRB.OPTIMAL
    xs = np.asarray(x.X, dtype=float) if found else np.zeros(problem.n)
    z = np.asarray(constrs.Pi, dtype=float) if (found and constrs is not None) else np.zeros(problem.m)
    row_res, bound_res = problem.residuals(xs)
    return Solution(found, xs, str(model.Status), z, max(row_res, bound_res), solver="gurobi")
