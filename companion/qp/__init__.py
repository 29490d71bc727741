"""Small QP layer in the qpsolvers style: a validated :class:`Problem` in, a
:class:`Solution` out; each solver's quirks live in its own adapter module.

    minimise   1/2 x^T P x + q^T x
    subject to G x >= h          (row-wise lower bounds: the natural CBF form)
               lb <= x <= ub     (optional)

``solve_problem(problem, solver="piqp")`` runs a one-shot solve; the CBF filter keeps
persistent piqp instances (:class:`~companion.qp.piqp_adapter.PiqpDense`) that are set
up once and updated every tick. quadprog, clarabel and gurobi adapters exist for tests
and benchmarks and import their solver lazily.
"""

from __future__ import annotations

from companion.qp.problem import Problem, Solution, available_solvers, solve_problem

__all__ = ["Problem", "Solution", "available_solvers", "solve_problem"]
