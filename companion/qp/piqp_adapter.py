"""piqp adapter. Quirk isolated here: piqp >= 0.6 takes two-sided rows
``h_l <= G x <= h_u`` (a positional ``h`` would land in the lower bound), wants
Fortran-ordered dense matrices, and must be given finite row bounds (rows whose both
bounds are infinite are zeroed internally and can stall the solver), so one-sided rows
get ``h_u = +inf`` only. ``result.x`` and ``result.z_l`` are views of piqp's buffers that
the next solve overwrites, so they are copied out. Its default termination looks at primal and dual residuals
only; without ``check_duality_gap`` it stops with complementarity unconverged and a
solution ~1e-5 off along nearly tangent rows, so the gap check is switched on here.
"""

from __future__ import annotations

import numpy as np
import piqp

from companion.qp.problem import Problem, Solution

__all__ = ["PiqpDense", "check_available", "solve"]

_STATUS_NAMES = {
    piqp.PIQP_SOLVED: "solved",
    piqp.PIQP_MAX_ITER_REACHED: "max_iter",
    piqp.PIQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    piqp.PIQP_DUAL_INFEASIBLE: "dual_infeasible",
    piqp.PIQP_NUMERICS: "numerics",
    piqp.PIQP_UNSOLVED: "unsolved",
    piqp.PIQP_INVALID_SETTINGS: "invalid_settings",
}


def check_available() -> None:
    """piqp imports (it is a core dependency)."""


class PiqpDense:
    """A persistent dense piqp instance for problems of fixed size (n variables, m rows).

    ``setup`` once, then ``update``+``solve`` every tick with new q, G, h and bounds.
    """

    def __init__(self, P: np.ndarray, m: int, *, max_iter: int = 60) -> None:
        self.n = int(P.shape[0])
        self.m = int(m)
        self._solver = piqp.DenseSolver()
        settings = self._solver.settings
        settings.verbose = False
        settings.compute_timings = False
        settings.max_iter = max_iter
        settings.check_duality_gap = True
        settings.eps_duality_gap_abs = 1e-12
        settings.eps_duality_gap_rel = 1e-12
        self._P = np.asfortranarray(P, dtype=float)
        self._G = np.zeros((self.m, self.n), order="F")
        self._h_u = np.full(self.m, np.inf)
        self._h_l = np.full(self.m, -1.0)
        self._x_l = np.full(self.n, -np.inf)
        self._x_u = np.full(self.n, np.inf)
        self._solver.setup(
            self._P, np.zeros(self.n), None, None, self._G, self._h_l, self._h_u, self._x_l, self._x_u
        )

    def solve_rows(self, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> tuple[bool, np.ndarray]:
        """Hot path: update q and G x >= h (G Fortran-ordered, m x n) and solve: (found, x)."""
        solver = self._solver
        solver.update(c=q, G=G, h_l=h)
        status = solver.solve()
        # result.x is a view of piqp's own buffer, overwritten by the next solve: copy it
        return status == piqp.PIQP_SOLVED, solver.result.x.copy()

    def solve(
        self,
        q: np.ndarray,
        G: np.ndarray,
        h: np.ndarray,
        lb: np.ndarray | None = None,
        ub: np.ndarray | None = None,
    ) -> tuple[bool, str, np.ndarray, np.ndarray, int]:
        """Update with G x >= h (m rows) and solve: (found, status, x, z, iterations)."""
        solver = self._solver
        if self.m:
            self._G[:, :] = G
            if lb is not None or ub is not None:
                self._x_l[:] = -np.inf if lb is None else lb
                self._x_u[:] = np.inf if ub is None else ub
                solver.update(c=q, G=self._G, h_l=h, x_l=self._x_l, x_u=self._x_u)
            else:
                solver.update(c=q, G=self._G, h_l=h)
        else:
            self._x_l[:] = -np.inf if lb is None else lb
            self._x_u[:] = np.inf if ub is None else ub
            solver.update(c=q, x_l=self._x_l, x_u=self._x_u)
        status = solver.solve()
        result = solver.result
        found = status == piqp.PIQP_SOLVED
        return found, _STATUS_NAMES.get(status, str(status)), result.x.copy(), result.z_l.copy(), int(result.info.iter)


def solve(problem: Problem) -> Solution:
    """One-shot piqp solve of ``problem``."""
    instance = PiqpDense(problem.P, problem.m, max_iter=200)
    found, status, x, z, iterations = instance.solve(problem.q, problem.G, problem.h, problem.lb, problem.ub)
    x = np.array(x, dtype=float)
    z = np.array(z, dtype=float) if problem.m else np.zeros(0)
    rows, bounds = problem.residuals(x)
    return Solution(found, x, status, z, max(rows, bounds), 0.0, 0.0, iterations, "piqp")
