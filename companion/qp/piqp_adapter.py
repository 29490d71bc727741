"""piqp adapter. Quirk isolated here: piqp >= 0.6 takes two-sided rows
``h_l <= G x <= h_u`` (a positional ``h`` would land in the lower bound), wants
Fortran-ordered dense matrices, and must be given finite row bounds (rows whose both
bounds are infinite are zeroed internally and can stall the solver), so one-sided rows
get ``h_u = +inf`` only. ``result.x`` and ``result.z_l`` are views of piqp's buffers that
the next solve overwrites, so they are copied out (the hot path keeps the x view from
setup, after checking that it stays put). Its default termination looks at primal and dual residuals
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


_SOLVED = piqp.PIQP_SOLVED


def _stable_x_view(solver: piqp.DenseSolver) -> np.ndarray | None:
    """piqp's ``result.x`` view if it keeps pointing at the same buffer across solves
    (it does: the buffer is sized at setup), else None. Reading ``solver.result.x``
    builds two Python wrappers (~1 us); the kept view is read in ~0.1 us."""
    view = solver.result.x
    solver.solve()
    again = solver.result.x
    if view.__array_interface__["data"][0] != again.__array_interface__["data"][0] or view.shape != again.shape:
        return None
    return np.asarray(view)


def check_available() -> None:
    """piqp imports (it is a core dependency)."""


class PiqpDense:
    """A persistent dense piqp instance for problems of fixed size (n variables, m rows).

    ``setup`` once, then ``update``+``solve`` every tick with new q, G, h and bounds.
    """

    def __init__(self, P: np.ndarray, m: int, *, max_iter: int = 60, equilibrate: bool = False) -> None:
        """``equilibrate``: keep piqp's Ruiz scaling (for badly scaled problems, e.g. a
        large slack weight); off by default for the filter's unit-normal rows."""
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
        # Ruiz equilibration buys nothing for the filter's QPs (P = I, CBF rows with unit
        # normals) and costs ~1.5 us per solve; answers agree with quadprog to 1e-9.
        if not equilibrate:
            settings.preconditioner_iter = 0
        self._P = np.asfortranarray(P, dtype=float)
        self._G = np.zeros((self.m, self.n), order="F")
        self._h_u = np.full(self.m, np.inf)
        self._h_l = np.full(self.m, -1.0)
        self._x_l = np.full(self.n, -np.inf)
        self._x_u = np.full(self.n, np.inf)
        self._solver.setup(self._P, np.zeros(self.n), None, None, self._G, self._h_l, self._h_u, self._x_l, self._x_u)
        self._x_view = _stable_x_view(self._solver)
        self._bound = (np.zeros(self.n), self._G, np.full(self.m, -1.0))

    def solve_rows(self, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
        """Hot path: update q and G x >= h (G Fortran-ordered m x n, h contiguous) and
        solve: x (a new array), or None unless piqp reports solved. The caller checks
        that x is finite (it reads the two floats anyway)."""
        solver = self._solver
        solver.update(None, q, None, None, G, h)  # positional: pybind's keyword path costs ~1.5 us
        if solver.solve() != _SOLVED:
            return None
        return self._x_view.copy() if self._x_view is not None else solver.result.x.copy()

    def bind(self, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> None:
        """Keep views of the caller's buffers (q (n,), G Fortran-ordered (m, n), h (m,)) for
        :meth:`solve_bound`; the caller rewrites them in place before each call."""
        if q.shape != (self.n,) or G.shape != (self.m, self.n) or h.shape != (self.m,):
            raise ValueError(f"bind: shapes {q.shape}, {G.shape}, {h.shape} do not fit n={self.n}, m={self.m}")
        if not (G.flags.f_contiguous and h.flags.c_contiguous and q.flags.c_contiguous):
            raise ValueError("bind: G must be Fortran-ordered, q and h contiguous (piqp would copy them)")
        self._bound = (q, G, h)

    def solve_bound(self) -> np.ndarray | None:
        """:meth:`solve_rows` on the bound buffers (the 1 kHz path: no arguments to convert)."""
        q, G, h = self._bound
        solver = self._solver
        solver.update(None, q, None, None, G, h)
        if solver.solve() != _SOLVED:
            return None
        return self._x_view.copy() if self._x_view is not None else solver.result.x.copy()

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
    instance = PiqpDense(problem.P, problem.m, max_iter=200, equilibrate=True)
    found, status, x, z, iterations = instance.solve(problem.q, problem.G, problem.h, problem.lb, problem.ub)
    x = np.array(x, dtype=float)
    z = np.array(z, dtype=float) if problem.m else np.zeros(0)
    rows, bounds = problem.residuals(x)
    return Solution(found, x, status, z, max(rows, bounds), 0.0, 0.0, iterations, "piqp")
