"""Benchmark of the CBF safety filter (issue: the safety core).

Prints, side by side from one run on the paper hallway over N random states:
  * the full filter step (cull + barrier evaluation + QP + CBF force),
  * piqp's bare update+solve of the same QP (the floor for this design),
  * the same QPs solved by Gurobi (the paper's solver) at its best: one persistent model
    with fixed rows updated in place (chgCoeff, RHS, linear objective), dual simplex,
    one thread; alone, against bare piqp on the same states (the fair solver ratio),
    and inside the filter's step in piqp's place; Gurobi's answers checked against piqp's,
  * Clarabel one-shot (a second open solver),
and the full step against map size (10, 100, 1k, 10k obstacles), with the ratios the
targets are stated in. "QP states" are the states the filter itself solves a QP for
(status not unconstrained). Times are per call, microseconds, perf_counter_ns.

    python benchmarks/bench_filter.py [--states 100000] [--quick]
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from companion.cbf import CBFFilter, FilterStatus
from companion.feedback import cbf_force
from companion.maps import Map, load_map, scatter_map
from companion.params import CoreParams

if TYPE_CHECKING:
    from companion.qp.gurobi_adapter import GurobiPersistent


def random_states(m: Map, count: int, seed: int, core: CoreParams) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Free positions, |v| <= 2 m/s, u_ref = (v_c - v)/horizon with |v_c| <= max_speed."""
    rng = np.random.default_rng(seed)
    assert m.boundary is not None
    lo = np.array([m.boundary.north_min, m.boundary.east_min])
    hi = np.array([m.boundary.north_max, m.boundary.east_max])
    if m.obstacle_count > 1000:  # stay near the middle of huge maps
        mid = (lo + hi) / 2
        lo, hi = mid - 60.0, mid + 60.0
    states = []
    tp = core.teleop
    while len(states) < count:
        pos = rng.uniform(lo, hi)
        if m.clearance(pos) < m.vehicle_radius_m + 0.02:
            continue
        vel = rng.uniform(-1, 1, 2)
        vel *= rng.uniform(0, 2.0) / max(np.linalg.norm(vel), 1e-9)
        v_c = rng.uniform(-1, 1, 2)
        v_c *= rng.uniform(0, tp.max_speed) / max(np.linalg.norm(v_c), 1e-9)
        states.append((pos, vel, (v_c - vel) / tp.horizon_s))
    return states


def pct(values: Sequence[float] | np.ndarray) -> tuple[float, float]:
    arr = np.asarray(values, dtype=float) / 1e3
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def time_full_step(f: CBFFilter, states: list, core: CoreParams) -> tuple[list[int], list[bool]]:
    times, needed_qp = [], []
    fp = core.force
    for pos, vel, u_ref in states:
        t0 = time.perf_counter_ns()
        result = f.solve(pos, vel, u_ref)
        cbf_force(result.u, result.u_ref, fp)
        times.append(time.perf_counter_ns() - t0)
        needed_qp.append(result.status is not FilterStatus.UNCONSTRAINED)
    return times, needed_qp


class _Replay:
    """Stands in for one bound piqp instance: hands back recorded answers in order."""

    def __init__(self, answers: list[np.ndarray]) -> None:
        self._answers = iter(answers)

    def solve_bound(self) -> np.ndarray:
        return next(self._answers).copy()


def replay_without_piqp(f: CBFFilter, states: list, core: CoreParams) -> list[int]:
    """Time full steps over ``states`` with the direct piqp solves replayed (see main)."""
    recorded: dict[int, list[np.ndarray]] = {}
    originals = list(f._direct)

    class Recorder:
        def __init__(self, qp: object, m: int) -> None:
            self.qp, self.m = qp, m

        def solve_bound(self) -> np.ndarray | None:
            x = self.qp.solve_bound()  # type: ignore[attr-defined]
            recorded.setdefault(self.m, []).append(x)
            return x

    f._direct = [None] + [Recorder(qp, m) for m, qp in enumerate(originals) if qp is not None]  # type: ignore[list-item]
    for pos, vel, u_ref in states:
        f.solve(pos, vel, u_ref)
    f._direct = [None] + [_Replay(recorded.get(m, [])) for m in range(1, len(originals))]  # type: ignore[list-item]
    times, _ = time_full_step(f, states, core)
    f._direct = originals
    return times


def time_bare(problems: list, bare_solvers: dict) -> tuple[list[int], list[np.ndarray]]:
    """Bare piqp update+solve per problem, and its answers (copied after the clock stops)."""
    times, xs = [], []
    for G, h, q, _ in problems:
        solver, x_view = bare_solvers[G.shape[0]]
        t0 = time.perf_counter_ns()
        solver.update(None, q, None, None, G, h)
        solver.solve()
        _ = x_view[0]
        times.append(time.perf_counter_ns() - t0)
        xs.append(x_view.copy())
    return times, xs


def time_gurobi(model: GurobiPersistent, problems: list) -> tuple[list[int], list[np.ndarray | None]]:
    """Gurobi's QP alone per problem: update in place + optimize + read x."""
    times, xs = [], []
    for G, h, q, _ in problems:
        t0 = time.perf_counter_ns()
        x = model.solve(q, G, h)
        times.append(time.perf_counter_ns() - t0)
        xs.append(x)
    return times, xs


class _OnGurobi:
    """Stands in for one bound piqp instance: solves its staged rows with a Gurobi model."""

    def __init__(self, qp: object, model: GurobiPersistent) -> None:
        self.q, self.G, self.h = qp._bound  # type: ignore[attr-defined]
        self.model = model

    def solve_bound(self) -> np.ndarray | None:
        return self.model.solve(self.q, self.G, self.h)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--states", type=int, default=100_000)
    parser.add_argument("--quick", action="store_true", help="10k states, smaller scale maps (smoke run)")
    args = parser.parse_args(argv)
    n = 10_000 if args.quick else args.states
    core = CoreParams()
    hallway = load_map("paper_hallway")
    f = CBFFilter(hallway, core)
    states = random_states(hallway, n, seed=1, core=core)
    time_full_step(f, states[:2000], core)  # warm up: numba, one piqp instance per row count
    # The filter's own classification: the states it solves a QP for.
    needed = [f.solve(*s).status is not FilterStatus.UNCONSTRAINED for s in states]
    qp_states = [s for s, nd in zip(states, needed, strict=True) if nd]

    # The same QPs, prepared in advance: bare piqp update+solve, Gurobi, Clarabel.
    # Bare piqp: one raw DenseSolver per row count with the filter's settings, called the
    # cheapest way the binding allows (positional update, x read through a kept view), so
    # the ratio measures everything the filter does around piqp, and nothing else.
    import piqp

    from companion.qp.piqp_adapter import PiqpDense

    problems = []
    for pos, vel, u_ref in qp_states:
        prob, _ = f.problem(pos, vel, u_ref)
        problems.append((np.asfortranarray(prob.G), prob.h.copy(), prob.q.copy(), prob))
    bare_solvers: dict[int, tuple[piqp.DenseSolver, np.ndarray]] = {}
    for G, _h, _q, _ in problems:
        if G.shape[0] not in bare_solvers:
            configured = PiqpDense(np.eye(2), G.shape[0])  # same settings and setup as the filter's
            solver = configured._solver
            bare_solvers[G.shape[0]] = (solver, solver.result.x)

    # Gurobi at its best: one persistent model with fixed rows (enough for the largest row
    # count; unused rows free) updated in place, dual simplex, one thread. A second one
    # stands in for the filter's direct piqp instances, on the same staging buffers.
    gurobi_error = ""
    piqp_direct = list(f._direct)
    gurobi_direct: list[object] = []
    try:
        from companion.qp.gurobi_adapter import GurobiPersistent

        g_model = GurobiPersistent(2, max(G.shape[0] for G, _h, _q, _p in problems), np.eye(2))
        step_model = GurobiPersistent(2, len(piqp_direct), np.eye(2))
        gurobi_direct = [None] + [_OnGurobi(qp, step_model) for qp in piqp_direct[1:]]
        time_gurobi(g_model, problems[:500])  # warm up
        f._direct = gurobi_direct  # type: ignore[assignment]
        time_full_step(f, qp_states[:500], core)
        f._direct = piqp_direct
    except ImportError:
        gurobi_error = "not installed (pip install '.[bench]')"
    except Exception as exc:  # licence problems are reported, not fatal
        gurobi_error = f"unavailable ({type(exc).__name__}: {exc})"
    # The 100k states are long-lived objects; freeze them so the collector does not rescan
    # them during timing (the service does the same before flight).
    gc.collect()
    gc.freeze()

    # Interleaved rounds: each chunk of states is timed through the full step, then its QPs
    # through bare piqp, Gurobi alone and the full step on Gurobi, so a slow spell of this
    # shared machine weighs on every side of a ratio alike (timed one after the other, the
    # bare piqp p50 alone moved 14-22 us between runs). Each loop stays tight within a chunk.
    chunk = max(1000, n // 20)
    full: list[int] = []
    full_qp: list[int] = []
    bare: list[int] = []
    bare_x: list[np.ndarray] = []
    g_times: list[int] = []
    g_x: list[np.ndarray | None] = []
    gurobi_full: list[int] = []
    round_ratios: list[tuple[float, float]] = []
    qi = 0
    for start in range(0, n, chunk):
        block = states[start : start + chunk]
        count = sum(needed[start : start + chunk])
        t, nd = time_full_step(f, block, core)
        full += t
        block_qp = [ti for ti, ndi in zip(t, nd, strict=True) if ndi]
        full_qp += block_qp
        bt, bx = time_bare(problems[qi : qi + count], bare_solvers)
        bare += bt
        bare_x += bx
        if gurobi_direct:
            gt, gx = time_gurobi(g_model, problems[qi : qi + count])
            g_times += gt
            g_x += gx
            f._direct = gurobi_direct  # type: ignore[assignment]
            gurobi_full += time_full_step(f, qp_states[qi : qi + count], core)[0]
            f._direct = piqp_direct
            if bt:
                round_ratios.append((pct(block_qp)[0] / pct(bt)[0], pct(gt)[0] / pct(bt)[0]))
        elif bt:
            round_ratios.append((pct(block_qp)[0] / pct(bt)[0], math.nan))
        qi += count

    # Where the time goes in the full step (same states).
    from companion.barriers import fill_rows

    kernel = []
    settings = f._settings
    for pos, vel, u_ref in qp_states:
        ids = f.barriers.all_ids
        t0 = time.perf_counter_ns()
        record = np.empty(6 * ids.shape[0])
        fill_rows(pos, vel, u_ref, settings, f._kinds, f._data, ids, 0.0, record, f._stage)
        kernel.append(time.perf_counter_ns() - t0)
    force_t = []
    for _pos, vel, u_ref in qp_states[:20000]:
        t0 = time.perf_counter_ns()
        cbf_force(u_ref, vel, core.force)
        force_t.append(time.perf_counter_ns() - t0)

    # The PRF force law (condition PRF) on the same states, for comparison with the CBF step.
    from companion.feedback import PRFField
    from companion.geometry import MapGeometry

    prf = PRFField(MapGeometry.from_map(hallway), hallway.vehicle_radius_m, core.force)
    prf_t = []
    for pos, vel, _u in qp_states[:20000]:
        t0 = time.perf_counter_ns()
        prf.force(pos, vel)
        prf_t.append(time.perf_counter_ns() - t0)

    # The same full steps with piqp's update+solve replaced by a replay of its answers:
    # what the step costs without the QP (caches stay warmer without piqp, so this is a
    # lower bound of the non-QP share; full minus this is piqp's cost inside the step).
    replay_t = replay_without_piqp(f, qp_states, core)

    if gurobi_direct:
        g_fail = sum(x is None for x in g_x)
        g_dx = max(
            (float(np.max(np.abs(x - xp))) for x, xp in zip(g_x, bare_x, strict=True) if x is not None), default=0.0
        )
        g50, g99 = pct(g_times)
        gf50, gf99 = pct(gurobi_full)
        gurobi_lines = [
            f"gurobi QP alone, in place    p50 {g50:8.1f}  p99 {g99:8.1f}  ({len(g_times)} QPs; "
            f"max |x - x_piqp| {g_dx:.1e}; {g_fail} not optimal)",
            f"full step, Gurobi for piqp   p50 {gf50:8.1f}  p99 {gf99:8.1f}  (QP states)",
        ]
    else:
        gurobi_lines = [f"gurobi: {gurobi_error}"]

    from companion.qp import solve_problem

    c_times = []
    for _, _, _, prob in problems[: min(len(problems), 5000)]:
        t0 = time.perf_counter_ns()
        solve_problem(prob, "clarabel")
        c_times.append(time.perf_counter_ns() - t0)

    f50, f99 = pct(full)
    fq50, fq99 = pct(full_qp)
    b50, b99 = pct(bare)
    print(f"CBF filter benchmark: paper_hallway, {n} random states ({len(qp_states)} needed the QP), us per call")
    print(f"  full step, all states        p50 {f50:8.1f}  p99 {f99:8.1f}")
    print(f"  full step, states with a QP  p50 {fq50:8.1f}  p99 {fq99:8.1f}")
    print(f"  bare piqp update+solve       p50 {b50:8.1f}  p99 {b99:8.1f}")
    print(f"    of which: barrier kernel p50 {pct(kernel)[0]:.1f}, force law p50 {pct(force_t)[0]:.1f}")
    r50 = pct(replay_t)[0]
    print(f"  full step, piqp replayed     p50 {r50:8.1f}  (piqp in the step ~{fq50 - r50:.1f}, the rest {r50:.1f})")
    print(
        f"    full - bare piqp p50 {fq50 - b50:+.1f}: the step without its QP {r50:.1f}, "
        f"piqp inside the step vs alone {fq50 - r50 - b50:+.1f}"
    )
    p50_prf, p99_prf = pct(prf_t)
    print(f"  PRF force law (condition PRF) p50 {p50_prf:8.1f}  p99 {p99_prf:8.1f}")
    for line in gurobi_lines:
        print(f"  {line}")
    c50, c99 = pct(c_times)
    print(f"  clarabel one-shot QP         p50 {c50:8.1f}  p99 {c99:8.1f}  ({len(c_times)} QPs)")
    step_rounds = [r[0] for r in round_ratios]
    print(f"ratios (target; in brackets the range of the per-round p50 ratios over {len(round_ratios)} rounds):")
    print(
        f"  full step / bare piqp p50, QP states   {fq50 / b50:6.2f}   (<= 1.5)  "
        f"[{min(step_rounds):.2f}-{max(step_rounds):.2f}]"
    )
    print(f"  full step / bare piqp p99, QP states   {fq99 / b99:6.2f}")
    print(f"  full step / bare piqp p50, all states  {f50 / b50:6.2f}")
    if g_times:
        g50, g99 = pct(g_times)
        g_rounds = [r[1] for r in round_ratios]
        print(
            f"  gurobi QP / bare piqp p50, QP states   {g50 / b50:6.2f}   (>= 8)  "
            f"[{min(g_rounds):.2f}-{max(g_rounds):.2f}]"
        )
        print(f"  gurobi QP / bare piqp p99, QP states   {g99 / b99:6.2f}")
        print(f"  full step on Gurobi / on piqp p50      {pct(gurobi_full)[0] / fq50:6.2f}")

    sizes = (10, 100, 1000, 10000) if not args.quick else (10, 100, 1000)
    per_size = max(5000, n // 10)
    print(f"full step against map size ({per_size} states each, the paper map first for the ratio):")
    size_rows = []
    for count in (0, *sizes):
        m = hallway if count == 0 else scatter_map(count, seed=2)
        fm = CBFFilter(m, core)
        st = random_states(m, per_size, seed=3, core=core)
        time_full_step(fm, st[:500], core)
        gc.collect()
        gc.freeze()
        t, _ = time_full_step(fm, st, core)
        evaluated = np.median([len(fm.solve(*s).barriers) for s in st[:500]])
        s50, s99 = pct(t)
        size_rows.append((count, s50, s99))
        label = "paper_hallway" if count == 0 else f"{count:6d} obstacles"
        print(f"  {label:16s}  p50 {s50:8.1f}  p99 {s99:8.1f}  median barriers evaluated {evaluated:.0f}")
    paper_p99 = size_rows[0][2]
    p99_big = size_rows[-1][2]
    print(f"  p99 at {size_rows[-1][0]} obstacles / paper map p99 {p99_big / paper_p99:6.2f}   (<= 2)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
