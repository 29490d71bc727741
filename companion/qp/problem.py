"""Problem and Solution types and the solver dispatch table."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Problem", "Solution", "available_solvers", "solve_problem"]


@dataclass(frozen=True)
class Problem:
    """minimise 1/2 x^T P x + q^T x  s.t.  G x >= h,  lb <= x <= ub. Validated on creation."""

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    h: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None

    def __post_init__(self) -> None:
        P = np.asarray(self.P, dtype=float)
        q = np.asarray(self.q, dtype=float).reshape(-1)
        n = q.shape[0]
        if P.shape != (n, n):
            raise ValueError(f"Problem.P: shape {P.shape} does not match q of length {n}")
        if not np.allclose(P, P.T, atol=1e-12):
            raise ValueError("Problem.P: must be symmetric")
        G = np.asarray(self.G, dtype=float)
        if G.size == 0:
            G = np.zeros((0, n))
        h = np.asarray(self.h, dtype=float).reshape(-1)
        if G.ndim != 2 or G.shape[1] != n:
            raise ValueError(f"Problem.G: shape {G.shape} does not have {n} columns")
        if h.shape[0] != G.shape[0]:
            raise ValueError(f"Problem.h: length {h.shape[0]} does not match G's {G.shape[0]} rows")
        for name, arr in (("P", P), ("q", q), ("G", G), ("h", h)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Problem.{name}: contains NaN or inf")
        for name in ("lb", "ub"):
            bound = getattr(self, name)
            if bound is not None:
                bound = np.asarray(bound, dtype=float).reshape(-1)
                if bound.shape[0] != n or np.any(np.isnan(bound)):
                    raise ValueError(f"Problem.{name}: must have length {n} and no NaN")
                object.__setattr__(self, name, bound)
        if self.lb is not None and self.ub is not None and np.any(self.lb > self.ub):
            raise ValueError("Problem.lb: exceeds ub")
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "G", G)
        object.__setattr__(self, "h", h)

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    @property
    def m(self) -> int:
        return int(self.G.shape[0])

    def residuals(self, x: np.ndarray) -> tuple[float, float]:
        """(max row violation of G x >= h, max bound violation) at x; 0 when feasible."""
        rows = float(np.max(np.maximum(self.h - self.G @ x, 0.0), initial=0.0))
        bounds = 0.0
        if self.lb is not None:
            bounds = max(bounds, float(np.max(np.maximum(self.lb - x, 0.0))))
        if self.ub is not None:
            bounds = max(bounds, float(np.max(np.maximum(x - self.ub, 0.0))))
        return rows, bounds


@dataclass(frozen=True)
class Solution:
    """Result of one solve. ``found`` is True only for a solution the solver certified.

    ``z`` are the multipliers of the rows G x >= h (>= 0; > 0 on active rows);
    ``primal_residual`` the largest constraint violation at x.
    """

    found: bool
    x: np.ndarray
    status: str
    z: np.ndarray
    primal_residual: float = 0.0
    dual_residual: float = 0.0
    duality_gap: float = 0.0
    iterations: int = 0
    solver: str = ""

    def active(self, tol: float = 1e-7) -> np.ndarray:
        """Indices of rows whose multiplier exceeds ``tol``."""
        return np.nonzero(self.z > tol)[0]


_ADAPTERS: dict[str, str] = {
    "piqp": "companion.qp.piqp_adapter",
    "quadprog": "companion.qp.quadprog_adapter",
    "clarabel": "companion.qp.clarabel_adapter",
    "gurobi": "companion.qp.gurobi_adapter",
}


def _adapter(name: str) -> Callable[[Problem], Solution]:
    if name not in _ADAPTERS:
        raise ValueError(f"unknown QP solver {name!r} (known: {', '.join(_ADAPTERS)})")
    module = importlib.import_module(_ADAPTERS[name])
    fn: Callable[[Problem], Solution] = module.solve
    return fn


def available_solvers() -> list[str]:
    """Solvers whose Python package imports on this machine."""
    out = []
    for name, module in _ADAPTERS.items():
        try:
            importlib.import_module(module).check_available()
        except ImportError:
            continue
        out.append(name)
    return out


def solve_problem(problem: Problem, solver: str = "piqp") -> Solution:
    """One-shot solve of ``problem`` with the named solver."""
    return _adapter(solver)(problem)
