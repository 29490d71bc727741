"""Benchmark of the CBF safety filter (issue: the safety core).

Prints, side by side from one run on the paper hallway over N random states:
  * the full filter step (cull + barrier evaluation + QP + CBF force),
  * the filter's exact 2-variable QP solver (companion.qp.exact2d) alone on the same QPs,
    and piqp's bare update+solve of them (the solver the filter used before, still its
    solver for the box-bounded and slack QPs); answers checked against piqp's,
  * the same QPs solved by Gurobi (the paper's solver) at its best: one persistent model
    with fixed rows updated in place (chgCoeff, RHS, linear objective), dual simplex,
    one thread; alone, against the exact solver and bare piqp on the same states (the
    fair solver ratios), and inside the filter's step in the exact solver's place;
    Gurobi's answers checked against piqp's,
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


def replay_without_qp(f: CBFFilter, states: list, core: CoreParams) -> list[int]:
    """Time full steps over ``states`` with the filter's exact QP solves replayed (see main)."""
    import companion.cbf as cbf

    original = cbf._solve_record
    recorded: list[tuple[int, float, float]] = []

    def recorder(record: np.ndarray, m: int, r: np.ndarray, x: np.ndarray, z: np.ndarray) -> int:
        code = int(original(record, m, r, x, z))
        recorded.append((code, float(x[0]), float(x[1])))
        return code

    cbf._solve_record = recorder
    try:
        for pos, vel, u_ref in states:
            f.solve(pos, vel, u_ref)
        answers = iter(recorded)

        def replay(record: np.ndarray, m: int, r: np.ndarray, x: np.ndarray, z: np.ndarray) -> int:
            code, x[0], x[1] = next(answers)
            return code

        cbf._solve_record = replay
        times, _ = time_full_step(f, states, core)
    finally:
        cbf._solve_record = original
    return times


def time_exact(problems: list) -> tuple[list[int], list[np.ndarray]]:
    """The exact solver alone per problem (rows in the filter's record layout, prepared in
    advance; x and z preallocated, as piqp's are), and its answers."""
    from companion.qp.exact2d import solve_record

    times, xs = [], []
    x = np.empty(2)
    z = np.empty(64)
    for _G, _h, _q, _p, record, m, r in problems:
        t0 = time.perf_counter_ns()
        solve_record(record, m, r, x, z)
        _ = x[0]
        times.append(time.perf_counter_ns() - t0)
        xs.append(x.copy())
    return times, xs


def time_bare(problems: list, bare_solvers: dict) -> tuple[list[int], list[np.ndarray]]:
    """Bare piqp update+solve per problem, and its answers (copied after the clock stops)."""
    times, xs = [], []
    for G, h, q, *_ in problems:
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
    for G, h, q, *_ in problems:
        t0 = time.perf_counter_ns()
        x = model.solve(q, G, h)
        times.append(time.perf_counter_ns() - t0)
        xs.append(x)
    return times, xs


class _OnGurobi:
    """Stands in for the filter's exact solver (``companion.cbf._solve_record``): solves the
    rows the kernel staged (q = -u_ref, Fortran G, h, as piqp read them) with a Gurobi model."""

    def __init__(self, f: CBFFilter, model: GurobiPersistent) -> None:
        stage = f._stage
        rows = (stage.shape[0] - 2) // 3
        self.q = stage[:2]
        self.views = [(stage[2 : 2 + 2 * m].reshape(2, m).T, stage[2 + 2 * m : 2 + 3 * m]) for m in range(rows + 1)]
        self.model = model

    def __call__(self, record: np.ndarray, m: int, r: np.ndarray, x: np.ndarray, z: np.ndarray) -> int:
        G, h = self.views[m]
        sol = self.model.solve(self.q, G, h)
        if sol is None:
            return -1
        x[0], x[1] = sol[0], sol[1]
        return 2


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

    import companion.cbf as cbf
    from companion.qp.piqp_adapter import PiqpDense

    problems = []
    for pos, vel, u_ref in qp_states:
        prob, _ = f.problem(pos, vel, u_ref)
        record = np.concatenate([prob.G[:, 0], prob.G[:, 1], prob.h])  # the filter's row layout
        problems.append((np.asfortranarray(prob.G), prob.h.copy(), prob.q.copy(), prob, record, prob.m, -prob.q))
    time_exact(problems[:500])  # warm up
    bare_solvers: dict[int, tuple[piqp.DenseSolver, np.ndarray]] = {}
    for G, *_ in problems:
        if G.shape[0] not in bare_solvers:
            configured = PiqpDense(np.eye(2), G.shape[0])  # same settings and setup as the filter's
            solver = configured._solver
            bare_solvers[G.shape[0]] = (solver, solver.result.x)

    # Gurobi at its best: one persistent model with fixed rows (enough for the largest row
    # count; unused rows free) updated in place, dual simplex, one thread. A second one
    # stands in for the filter's direct piqp instances, on the same staging buffers.
    gurobi_error = ""
    exact_direct = cbf._solve_record
    gurobi_direct: _OnGurobi | None = None
    try:
        from companion.qp.gurobi_adapter import GurobiPersistent

        g_model = GurobiPersistent(2, max(G.shape[0] for G, *_ in problems), np.eye(2))
        step_model = GurobiPersistent(2, f._direct_rows, np.eye(2))
        gurobi_direct = _OnGurobi(f, step_model)
        time_gurobi(g_model, problems[:500])  # warm up
        cbf._solve_record = gurobi_direct
        time_full_step(f, qp_states[:500], core)
        cbf._solve_record = exact_direct
    except ImportError:
        gurobi_error = "not installed (pip install '.[bench]')"
    except Exception as exc:  # licence problems are reported, not fatal
        gurobi_error = f"unavailable ({type(exc).__name__}: {exc})"
    # The 100k states are long-lived objects; freeze them so the collector does not rescan
    # them during timing (the service does the same before flight).
    gc.collect()
    gc.freeze()

    # Interleaved rounds: each chunk of states is timed through the full step, then its QPs
    # through the exact solver, bare piqp, Gurobi alone and the full step on Gurobi, so a slow spell of this
    # shared machine weighs on every side of a ratio alike (timed one after the other, the
    # bare piqp p50 alone moved 14-22 us between runs). Each loop stays tight within a chunk.
    chunk = max(1000, n // 20)
    full: list[int] = []
    full_qp: list[int] = []
    bare: list[int] = []
    bare_x: list[np.ndarray] = []
    exact: list[int] = []
    exact_x: list[np.ndarray] = []
    g_times: list[int] = []
    g_x: list[np.ndarray | None] = []
    gurobi_full: list[int] = []
    round_ratios: list[tuple[float, float, float]] = []  # step/piqp, gurobi/piqp, gurobi/exact
    qi = 0
    for start in range(0, n, chunk):
        block = states[start : start + chunk]
        count = sum(needed[start : start + chunk])
        t, nd = time_full_step(f, block, core)
        full += t
        block_qp = [ti for ti, ndi in zip(t, nd, strict=True) if ndi]
        full_qp += block_qp
        et, ex = time_exact(problems[qi : qi + count])
        exact += et
        exact_x += ex
        bt, bx = time_bare(problems[qi : qi + count], bare_solvers)
        bare += bt
        bare_x += bx
        if gurobi_direct is not None:
            gt, gx = time_gurobi(g_model, problems[qi : qi + count])
            g_times += gt
            g_x += gx
            cbf._solve_record = gurobi_direct
            gurobi_full += time_full_step(f, qp_states[qi : qi + count], core)[0]
            cbf._solve_record = exact_direct
            if bt:
                b0 = pct(bt)[0]
                round_ratios.append((pct(block_qp)[0] / b0, pct(gt)[0] / b0, pct(gt)[0] / pct(et)[0]))
        elif bt:
            round_ratios.append((pct(block_qp)[0] / pct(bt)[0], math.nan, math.nan))
        qi += count

    # Where the time goes in the full step (same states).
    from companion.barriers import fill_rows

    kernel = []
    settings = f._settings
    for pos, vel, u_ref in qp_states:
        ids = f.barriers.all_ids
        t0 = time.perf_counter_ns()
        record = np.empty(6 * ids.shape[0])
        fill_rows(pos, vel, u_ref, settings, f._kinds, f._data, ids, 0.0, record, f._stage, f._field)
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

    # The same full steps with the exact solver replaced by a replay of its answers:
    # what the step costs without the QP (a lower bound of the non-QP share; full minus
    # this is the exact solver's cost inside the step).
    replay_t = replay_without_qp(f, qp_states, core)

    if gurobi_direct is not None:
        g_fail = sum(x is None for x in g_x)
        g_dx = max(
            (float(np.max(np.abs(x - xp))) for x, xp in zip(g_x, bare_x, strict=True) if x is not None), default=0.0
        )
        g50, g99 = pct(g_times)
        gf50, gf99 = pct(gurobi_full)
        gurobi_lines = [
            f"gurobi QP alone, in place    p50 {g50:8.1f}  p99 {g99:8.1f}  ({len(g_times)} QPs; "
            f"max |x - x_piqp| {g_dx:.1e}; {g_fail} not optimal)",
            f"full step, Gurobi for exact  p50 {gf50:8.1f}  p99 {gf99:8.1f}  (QP states)",
        ]
    else:
        gurobi_lines = [f"gurobi: {gurobi_error}"]

    from companion.qp import solve_problem

    c_times = []
    for _, _, _, prob, *_ in problems[: min(len(problems), 5000)]:
        t0 = time.perf_counter_ns()
        solve_problem(prob, "clarabel")
        c_times.append(time.perf_counter_ns() - t0)

    f50, f99 = pct(full)
    fq50, fq99 = pct(full_qp)
    b50, b99 = pct(bare)
    e50, e99 = pct(exact)
    e_dx = max((float(np.max(np.abs(x - xp))) for x, xp in zip(exact_x, bare_x, strict=True)), default=0.0)
    print(f"CBF filter benchmark: paper_hallway, {n} random states ({len(qp_states)} needed the QP), us per call")
    print(f"  full step, all states        p50 {f50:8.1f}  p99 {f99:8.1f}")
    print(f"  full step, states with a QP  p50 {fq50:8.1f}  p99 {fq99:8.1f}")
    print(f"  exact 2-D QP alone (filter's) p50 {e50:7.2f}  p99 {e99:8.2f}  (max |x - x_piqp| {e_dx:.1e})")
    print(f"  bare piqp update+solve       p50 {b50:8.1f}  p99 {b99:8.1f}")
    print(f"    of which: barrier kernel p50 {pct(kernel)[0]:.1f}, force law p50 {pct(force_t)[0]:.1f}")
    r50 = pct(replay_t)[0]
    print(
        f"  full step, QP replayed       p50 {r50:8.1f}  (exact QP in the step ~{fq50 - r50:.1f}, the rest {r50:.1f})"
    )
    print(
        f"    full - exact QP p50 {fq50 - e50:+.1f}: the step without its QP {r50:.1f}, "
        f"exact QP inside the step vs alone {fq50 - r50 - e50:+.1f}"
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
        ge_rounds = [r[2] for r in round_ratios]
        print(
            f"  gurobi QP / exact QP p50, QP states    {g50 / e50:6.2f}   (>= 8)  "
            f"[{min(ge_rounds):.2f}-{max(ge_rounds):.2f}]"
        )
        print(f"  gurobi QP / exact QP p99, QP states    {g99 / e99:6.2f}")
        print(f"  gurobi QP alone / full step p50, QP states {g50 / fq50:6.2f}")
        print(f"  gurobi QP / bare piqp p50, QP states   {g50 / b50:6.2f}  [{min(g_rounds):.2f}-{max(g_rounds):.2f}]")
        print(f"  gurobi QP / bare piqp p99, QP states   {g99 / b99:6.2f}")
        print(f"  full step on Gurobi / on exact p50     {pct(gurobi_full)[0] / fq50:6.2f}")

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

    from companion.gridmaps import as_grid_map

    grid_map = as_grid_map(hallway, 0.05)
    fg, fp = CBFFilter(grid_map, core), CBFFilter(hallway, core)
    st = random_states(hallway, per_size, seed=3, core=core)
    st = [s for s in st if grid_map.clearance(s[0]) > 0.0]  # the same free space, both maps
    time_full_step(fg, st[:500], core)
    time_full_step(fp, st[:500], core)
    gc.collect()
    gc.freeze()
    rounds_g: list[int] = []
    rounds_p: list[int] = []
    for k in range(4):  # interleaved, so that a noisy spell hits both
        chunk = st[k::4]
        rounds_p += time_full_step(fp, chunk, core)[0]
        rounds_g += time_full_step(fg, chunk, core)[0]
    gp50, gp99 = pct(rounds_p)
    gg50, gg99 = pct(rounds_g)
    print(f"occupancy-grid map (paper_hallway rasterised at 5 cm, {len(st)} states, interleaved):")
    print(f"  paper map (analytic)   p50 {gp50:8.1f}  p99 {gp99:8.1f}")
    print(f"  grid map (B-spline SDF) p50 {gg50:7.1f}  p99 {gg99:8.1f}")
    print(f"  grid / paper map p99 {gg99 / gp99:6.2f}   (<= 2)")

    # Sensor barriers: the map hidden, a 72-sector lidar scan plus the memory of the 10 scans
    # before it (1 s at 10 Hz, flown back along the vehicle's velocity), as the service's feed
    # publishes them. The servo solves one disc set for 100 ticks (scans at 10 Hz), so each
    # set is timed on 10 states at its position (velocities and u_ref of other states), and
    # the same 10 states on the analytic map just before: both sides see the same noise.
    from companion.scans import ObstacleMemory, coarsen_discs, decode_obstacle_distance
    from companion.service.config import SensorsConfig
    from sim.lidar import LidarConfig, PlanarLidar

    lidar = PlanarLidar(LidarConfig(noise_m=0.03, dropout=0.05), hallway, seed=5)
    fields = ("time_usec", "sensor_type", "distances", "increment", "min_distance", "max_distance", "increment_f",
              "angle_offset", "frame")  # fmt: skip
    sensors = SensorsConfig()  # the feed's defaults: radius, level of detail
    fs = CBFFilter(hallway.without_obstacles(), core, sensor_capacity=sensors.max_discs + 72)
    groups = max(200, per_size // 20)
    base = st[:groups]
    motion = st[groups : groups + 10 * groups]
    disc_sets = []
    group_states = []
    for g, (pos, vel, _u) in enumerate(base):
        memory = ObstacleMemory()
        for k in range(11):  # oldest first; the last scan is at the state
            origin = pos - vel * (10 - k) * 0.1
            scan = decode_obstacle_distance(dict(zip(fields, lidar.scan(origin[0], origin[1], 0.0, k * 0.1),
                                                     strict=True)))  # fmt: skip
            memory.insert(k * 0.1, (origin[0], origin[1]), scan.bearings, scan.ranges, scan.half_width_rad)
        discs, _virtual = memory.discs(1.0, (pos[0], pos[1]), sensors.radius_m)
        disc_sets.append(coarsen_discs(discs, (pos[0], pos[1]), sensors.fine_radius_m, sensors.coarse_cell_m))
        group_states.append([(pos, v, u) for _p, v, u in motion[10 * g : 10 * g + 10]])
    for discs, states_g in zip(disc_sets[:30], group_states, strict=False):  # warm up
        fs.set_sensor_discs(discs)
        time_full_step(fs, states_g, core)
        time_full_step(fp, states_g, core)
    gc.collect()
    gc.freeze()
    rounds_s: list[int] = []
    rounds_q: list[int] = []
    counts: list[int] = []
    for discs, states_g in zip(disc_sets, group_states, strict=True):
        rounds_q += time_full_step(fp, states_g, core)[0]
        fs.set_sensor_discs(discs)  # (not timed: the servo does it at the scan rate)
        counts.append(fs.sensor_count)
        rounds_s += time_full_step(fs, states_g, core)[0]
    sp50, sp99 = pct(rounds_q)
    ss50, ss99 = pct(rounds_s)
    print(f"sensor barriers (72-sector scan + 1 s of memory, 3 cm noise, 5 % dropouts, the feed's level of detail;"
          f" {len(disc_sets)} scans x 10 states, median {np.median(counts):.0f} discs, interleaved):")  # fmt: skip
    print(f"  paper map (analytic)   p50 {sp50:8.1f}  p99 {sp99:8.1f}")
    print(f"  sensors only           p50 {ss50:8.1f}  p99 {ss99:8.1f}")
    print(f"  sensors / paper map p99 {ss99 / sp99:6.2f}   (<= 2)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
