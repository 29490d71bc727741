"""Gurobi adapter (the paper's solver, via gurobipy; its size-limited licence is enough
for these tiny QPs). Quirks isolated here:

* variables are unbounded below only if lb=-inf is given explicitly (Gurobi's default
  lower bound is 0);
* the default method for a QP is barrier, which on the filter's QPs is ~4x slower than
  dual simplex, stops ~4e-5 off (crossover is not run for QPs) and reports numerical
  trouble on some near-parallel rows (a 1e-13 coefficient next to a unit one): both
  paths here use dual simplex (``Method=1``), which agrees with piqp to ~2e-8;
* gurobipy has no batch coefficient change (the C API's ``GRBchgcoeffs``): every
  coefficient is one ``Model.chgCoeff`` call (~1.5 us), 2 m of them per solve;
* a row is switched off by an infinite right-hand side (``-GRB.INFINITY`` for ``>=``);
  presolve drops it, so one model of ``m_max`` rows serves every row count.

``solve`` builds a model per call; :class:`GurobiPersistent` keeps one model with fixed
rows and updates it in place, as a service would.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.qp.problem import Problem, Solution

__all__ = ["GurobiPersistent", "check_available", "solve"]

#: Dual simplex: see the module docstring.
_METHOD = 1
_ENV: Any = None


def check_available() -> None:
    import gurobipy  # noqa: F401


def _env() -> Any:
    """One quiet, single-threaded Gurobi environment per process (starting one costs ~ms)."""
    global _ENV
    if _ENV is None:
        import gurobipy as gp

        env = gp.Env(empty=True)
        env.setParam("OutputFlag", 0)
        env.setParam("Threads", 1)
        env.start()
        _ENV = env
    return _ENV


class GurobiPersistent:
    """One Gurobi model kept across solves, updated in place (as a service would keep it).

    minimise 1/2 x^T P x + q^T x  s.t.  G x >= h, with ``m_max`` rows created once and
    the quadratic term fixed at construction. Each :meth:`solve` changes only what the
    new problem changes: the m rows' coefficients (``Model.chgCoeff``), their
    right-hand sides and the linear objective (attribute arrays ``RHS`` and ``Obj``); rows
    beyond the problem's ``m`` get ``RHS = -inf`` (free), so any ``m <= m_max`` fits.
    """

    def __init__(self, n: int, m_max: int, P: np.ndarray, *, method: int = _METHOD) -> None:
        import gurobipy as gp

        self.n, self.m_max = int(n), int(m_max)
        self._inf = gp.GRB.INFINITY
        self._optimal = gp.GRB.OPTIMAL
        self.model = model = gp.Model(env=_env())
        model.setParam("Method", method)
        self._vars: list[Any] = model.addMVar(self.n, lb=-gp.GRB.INFINITY, ub=gp.GRB.INFINITY).tolist()
        Pd = np.asarray(P, dtype=float)
        quad = gp.QuadExpr()
        rows, cols = np.nonzero(Pd)
        quad.addTerms((0.5 * Pd[rows, cols]).tolist(), [self._vars[i] for i in rows], [self._vars[j] for j in cols])
        model.setObjective(quad, gp.GRB.MINIMIZE)
        # Every row starts with all n coefficients 1 (the sparsity of a dense row) and free.
        self._constrs: list[Any] = [
            model.addLConstr(gp.LinExpr([1.0] * self.n, self._vars), gp.GRB.GREATER_EQUAL, -gp.GRB.INFINITY)
            for _ in range(self.m_max)
        ]
        model.update()
        self._m = 0  # rows in use after the last solve (the rest have RHS = -inf)
        self.status = -1

    def solve(self, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
        """Update the model with q, G (m x n, m <= m_max) and h and optimise: x, or None
        unless Gurobi reports optimal (``status`` keeps Gurobi's code)."""
        m = G.shape[0]
        if m > self.m_max:
            raise ValueError(f"GurobiPersistent: {m} rows exceed the model's {self.m_max}")
        model, xs, constrs = self.model, self._vars, self._constrs
        chg = model.chgCoeff
        # Every coefficient is sent: ~93% of them change from one filter QP to the next, and
        # comparing first costs more than the calls it saves.
        for c, row in zip(constrs, G.tolist(), strict=False):
            for v, a in zip(xs, row, strict=True):
                chg(c, v, a)
        if m >= self._m:
            model.setAttr("RHS", constrs[:m], h.tolist())
        else:  # free the rows the previous problem used and this one does not
            model.setAttr("RHS", constrs[: self._m], h.tolist() + [-self._inf] * (self._m - m))
        self._m = m
        model.setAttr("Obj", xs, q.tolist())
        model.optimize()
        self.status = model.Status
        if self.status != self._optimal:
            return None
        return np.array(model.getAttr("X", xs))

    def duals(self) -> np.ndarray:
        """Multipliers (>= 0) of the last solve's m rows (call after an optimal solve)."""
        return np.array(self.model.getAttr("Pi", self._constrs[: self._m]), dtype=float)


def solve(problem: Problem) -> Solution:
    import gurobipy as gp

    model = gp.Model(env=_env())
    model.setParam("Method", _METHOD)
    lb = problem.lb if problem.lb is not None else np.full(problem.n, -gp.GRB.INFINITY)
    ub = problem.ub if problem.ub is not None else np.full(problem.n, gp.GRB.INFINITY)
    x = model.addMVar(problem.n, lb=lb, ub=ub)
    model.setObjective(0.5 * x @ problem.P @ x + problem.q @ x, gp.GRB.MINIMIZE)
    constrs = model.addConstr(problem.G @ x >= problem.h) if problem.m else None
    model.optimize()
    status = model.Status
    found = status == gp.GRB.OPTIMAL
    xs = np.asarray(x.X, dtype=float) if found else np.zeros(problem.n)
    z = np.asarray(constrs.Pi, dtype=float) if (found and constrs is not None) else np.zeros(problem.m)
    model.dispose()
    row_res, bound_res = problem.residuals(xs)
    return Solution(found, xs, str(status), z, max(row_res, bound_res), solver="gurobi")
