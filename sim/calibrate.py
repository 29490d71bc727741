"""Calibrate the simulated pilot on the paper's numbers, with condition CBF held out.

``python -m sim.calibrate`` runs two stages on the default study (12 subjects x 8
trials, seed 0, the paper's map, servo 100 Hz / physics 200 Hz, the force laws rendered
without the passivity controller, as the paper's device) and prints every grid point,
the point chosen and whether it is the one published in :mod:`sim.pilot` (exit 0) or
not (exit 1):

1. **Base pilot, on condition N** (no force: nothing of the force response acts). The
   medians of ``v_pref`` and ``pos_noise_m`` on a grid; loss |failures - 23| (the paper's
   23 of 96).
2. **Response to force, on condition PRF**, with the base pilot of stage 1 and its N
   trials as the reference. ``compliance_gain``, ``distraction_gain`` and
   ``trust_loss_per_s`` on a grid (``distraction_tau_s`` 0.5 s stays at the value an
   earlier calibration chose, at a 25 Hz servo); loss
   |failures - 25| / 5 (the paper's 25 of 96, in Poisson standard deviations) plus 1 for
   each of the paper's PRF-vs-N metric results the run misses: D_total PRF > N (Tukey p <
   0.05) and V_avg, T_trial, T_collision PRF vs N n.s.

CBF is not run before both choices are made: every CBF result of the study is a
prediction. A tie in loss goes to the point nearest the grid's centre (the middle of the
prior ranges), then to the first in the order printed. ``--quick`` evaluates only the
published point and its neighbours along each axis (what the tests run); the published
point must still win.

``--held-out`` then flies CBF at every stage-2 point, after the choice, and prints its
failures beside each point's loss: how far the prediction depends on parameters the
calibration conditions cannot tell apart (the stage-2 grid is flat within the noise).
``--held-out-within LOSS`` keeps those CBF runs to the points within LOSS of the best.
``--rectangle-barrier distance`` flies those CBF runs with the signed-distance box barrier
instead of the paper's super-ellipse (a diagnosis: see the README's study section).
``--trust-carryover C`` runs stage 2 (and ``--held-out``) with the pilots' trust carried
from trial to trial within each block (``ForceResponse.trust_carryover``; published 0):
a diagnosis of that mechanism, which then reports "differs".
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from companion.feedback import Condition
from companion.params import RECTANGLE_BARRIERS
from sim.pilot import ForceResponse, Population
from sim.stats import analyse
from sim.study import LocalExecutor, StudyConfig, TrialExecutor, run_study

__all__ = [
    "BASE_GRID",
    "FORCE_GRID",
    "GridPoint",
    "base_loss",
    "calibrate_base",
    "calibrate_force",
    "fit_rows",
    "force_loss",
    "force_population",
    "held_out_failures",
    "main",
    "points_within",
    "published_base",
    "published_force",
    "with_rectangle_barrier",
]

#: The paper's targets (Sec. V).
PAPER_N_FAILURES = 23
PAPER_PRF_FAILURES = 25

BASE_GRID: dict[str, tuple[float, ...]] = {
    "v_pref": (1.15, 1.20, 1.25, 1.30),
    "pos_noise_m": (0.075, 0.078, 0.081, 0.084),
}
FORCE_GRID: dict[str, tuple[float, ...]] = {
    "compliance_gain": (0.0, 0.25, 0.5, 0.75, 1.0),
    "distraction_gain": (1.5, 2.0, 2.5, 3.0, 3.5),
    "trust_loss_per_s": (0.5, 1.0, 2.0, 3.0),
}


@dataclass(frozen=True)
class GridPoint:
    """One evaluated point: the values tried, the loss, and what the run showed."""

    values: dict[str, float]
    loss: float
    summary: str


def published_base() -> dict[str, float]:
    """The base medians published in :class:`sim.pilot.Population`."""
    pop = Population()
    return {"v_pref": pop.v_pref[0], "pos_noise_m": pop.pos_noise_m[0]}


def published_force() -> dict[str, float]:
    """The force-response values published in :class:`sim.pilot.ForceResponse`."""
    fr = ForceResponse()
    return {name: float(getattr(fr, name)) for name in FORCE_GRID}


def base_population(values: dict[str, float], population: Population | None = None) -> Population:
    pop = population or Population()
    return pop.with_updates(
        v_pref=(values["v_pref"], pop.v_pref[1]), pos_noise_m=(values["pos_noise_m"], pop.pos_noise_m[1])
    )


def force_population(population: Population, values: dict[str, float]) -> Population:
    """``population`` with some of its force-response values replaced (a stage-2 point)."""
    return replace(population, force_response=population.force_response.with_updates(**values))


def with_rectangle_barrier(config: StudyConfig, rectangle_barrier: str) -> StudyConfig:
    """``config`` with the CBF's box barrier ``rectangle_barrier`` (unchanged if it has it)."""
    if rectangle_barrier == config.params.cbf.rectangle_barrier:
        return config
    return replace(config, params=config.params.with_updates(cbf={"rectangle_barrier": rectangle_barrier}))


def base_loss(failures: int) -> float:
    """Stage 1: distance (trials) from the paper's N failures."""
    return float(abs(failures - PAPER_N_FAILURES))


def force_loss(rows: Sequence[dict[str, Any]]) -> tuple[float, str]:
    """Stage 2 on the trials of N and PRF: the loss and a one-line summary."""
    analysis = analyse(rows, ["N", "PRF"])
    fails = analysis.poisson.failures["PRF"]
    loss = abs(fails - PAPER_PRF_FAILURES) / math.sqrt(PAPER_PRF_FAILURES)
    parts = [f"PRF failures {fails}"]
    for metric, want_greater in (("d_total", True), ("v_avg", False), ("t_trial", False), ("t_collision", False)):
        res = analysis.anovas.get(metric)
        if res is None:
            loss += 1.0
            parts.append(f"{metric} n/a")
            continue
        diff = res.means["PRF"] - res.means["N"]
        significant = res.significant
        hit = (significant and diff > 0) if want_greater else not significant
        loss += 0.0 if hit else 1.0
        parts.append(f"{metric} {diff:+.3g} (p {res.p:.2g}){'' if hit else ' miss'}")
    return loss, "; ".join(parts)


def fit_rows(
    rows: Sequence[dict[str, Any]], force_changes: Mapping[str, float] | None = None
) -> list[tuple[str, str, str, str]]:
    """The calibration fit for a study's report: (parameters, the condition that informed
    them, the paper's target, this run), with the values published in :mod:`sim.pilot`
    and any force-response values the run changed (``force_changes``), named as such."""
    conds = {r["condition"] for r in rows}
    out: list[tuple[str, str, str, str]] = []
    base = ", ".join(f"{k} {v:g}" for k, v in published_base().items())
    force = ", ".join(f"{k} {v:g}" for k, v in published_force().items())
    if force_changes:
        force += "; changed for this run (not calibrated): " + ", ".join(
            f"{k} {v:g}" for k, v in force_changes.items()
        )
    n_fail = sum(bool(r["failed"]) for r in rows if r["condition"] == "N")
    n_trials = sum(r["condition"] == "N" for r in rows)
    n_text = f"{n_fail} of {n_trials}" if "N" in conds else "N not run"
    out.append((f"base pilot medians: {base}", "N", f"{PAPER_N_FAILURES} failures of 96", n_text))
    if {"N", "PRF"} <= conds:
        _, summary = force_loss([r for r in rows if r["condition"] in ("N", "PRF")])
        this = summary
    else:
        this = "N and PRF not both run"
    out.append((f"force response: {force}", "PRF (against N)",
                f"{PAPER_PRF_FAILURES} failures of 96; D_total PRF > N; V_avg, T_trial, T_collision PRF vs N n.s.",
                this))  # fmt: skip
    return out


def _grid(grid: dict[str, tuple[float, ...]], published: dict[str, float], quick: bool) -> list[dict[str, float]]:
    names = list(grid)
    if quick:  # the published point, then one step either way along each axis
        points = [dict(published)]
        for name in names:
            axis = list(grid[name])
            i = axis.index(published[name])
            for j in (i - 1, i + 1):
                if 0 <= j < len(axis):
                    points.append({**published, name: axis[j]})
        return points
    points = [{}]
    for name in names:
        points = [{**p, name: v} for p in points for v in grid[name]]
    return points


def _off_centre(grid: dict[str, tuple[float, ...]], values: dict[str, float]) -> int:
    """Grid steps from the grid's centre (its prior): how both stages break ties. Several
    parameters fitted to a few counts trade off along a ridge; a tie goes to the point
    nearest the middle of the prior ranges, then to the first in the order printed (an
    even-length axis counts its lower middle value as the centre)."""
    return sum(abs(axis.index(values[name]) - (len(axis) - 1) // 2) for name, axis in grid.items())


def _config(population: Population, conditions: tuple[Condition, ...], seed: int) -> StudyConfig:
    return StudyConfig(population=population, seed=seed, fly_only=conditions)


def calibrate_base(
    executor: TrialExecutor, *, quick: bool = False, seed: int = 0, report: Callable[[str], None] = print
) -> tuple[dict[str, float], list[GridPoint]]:
    """Stage 1 (condition N): the chosen medians and every grid point."""
    points: list[GridPoint] = []
    for values in _grid(BASE_GRID, published_base(), quick):
        result = run_study(_config(base_population(values), (Condition.N,), seed), executor, progress=False)
        fails = result.failures()["N"]
        ok = [r for r in result.rows if r["outcome"] == "success"]
        t_trial = sum(r["t_trial"] for r in ok) / max(len(ok), 1)
        gp = GridPoint(values, base_loss(fails), f"N failures {fails}, mean T_trial of successes {t_trial:.1f} s")
        points.append(gp)
        report(f"  base {values}: loss {gp.loss:.3g}; {gp.summary}")
    best = min(points, key=lambda g: (g.loss, _off_centre(BASE_GRID, g.values)))
    return best.values, points


def calibrate_force(
    executor: TrialExecutor,
    base: dict[str, float],
    *,
    quick: bool = False,
    seed: int = 0,
    report: Callable[[str], None] = print,
    fixed: Mapping[str, float] | None = None,
) -> tuple[dict[str, float], list[GridPoint]]:
    """Stage 2 (condition PRF, against N with the same subjects): chosen values and grid.
    ``fixed``: force-response values held at other than the published ones at every point
    (e.g. ``trust_carryover``; a diagnosis, not the published calibration)."""
    population = force_population(base_population(base), dict(fixed or {}))
    n_rows = run_study(_config(population, (Condition.N,), seed), executor, progress=False).rows
    points: list[GridPoint] = []
    for values in _grid(FORCE_GRID, published_force(), quick):
        pop = force_population(population, values)
        prf_rows = run_study(_config(pop, (Condition.PRF,), seed), executor, progress=False).rows
        loss, summary = force_loss([*n_rows, *prf_rows])
        gp = GridPoint(values, loss, summary)
        points.append(gp)
        report(f"  force {values}: loss {loss:.3g}; {summary}")
    best = min(points, key=lambda g: (g.loss, _off_centre(FORCE_GRID, g.values)))
    return best.values, points


def points_within(points: Sequence[GridPoint], loss: float) -> list[GridPoint]:
    """The grid points whose loss is within ``loss`` of the best one's, in their order
    (losses are sums of fifths and ones, so the bound allows for rounding)."""
    best = min(gp.loss for gp in points)
    return [gp for gp in points if gp.loss <= best + loss + 1e-9]


def held_out_failures(
    executor: TrialExecutor,
    base: dict[str, float],
    points: Sequence[GridPoint],
    *,
    seed: int = 0,
    rectangle_barrier: str = "super_ellipse",
    report: Callable[[str], None] = print,
    fixed: Mapping[str, float] | None = None,
) -> list[tuple[GridPoint, int]]:
    """After the choice: CBF's failures (of subjects x trials) at each stage-2 point, with
    the CBF's box barrier ``rectangle_barrier`` (the paper's super-ellipse by default;
    N and PRF, which the choice rests on, do not depend on it) and the stage's ``fixed``
    force-response values."""
    population = force_population(base_population(base), dict(fixed or {}))
    out: list[tuple[GridPoint, int]] = []
    for gp in points:
        config = with_rectangle_barrier(_config(force_population(population, gp.values), (Condition.CBF,), seed),
                                        rectangle_barrier)  # fmt: skip
        fails = run_study(config, executor, progress=False).failures()["CBF"]
        out.append((gp, fails))
        report(f"  held out: force {gp.values}: loss {gp.loss:.3g}; CBF failures {fails}")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.calibrate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--stage", choices=("base", "force", "both"), default="both")
    ap.add_argument("--quick", action="store_true", help="only the published point and its grid neighbours")
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    ap.add_argument("--seed", type=int, default=0, help="the study's seed (0: the default study)")
    ap.add_argument("--held-out", action="store_true",
                    help="after stage 2, fly CBF at every stage-2 point (the prediction's spread)")
    ap.add_argument("--held-out-within", type=float, default=math.inf, metavar="LOSS",
                    help="with --held-out, fly CBF only at the points whose stage-2 loss is within LOSS of "
                         "the best (default: every point)")  # fmt: skip
    ap.add_argument("--rectangle-barrier", choices=RECTANGLE_BARRIERS, default="super_ellipse",
                    help="the CBF box barrier of the --held-out runs (default: the paper's super-ellipse)")  # fmt: skip
    ap.add_argument("--trust-carryover", type=float, default=None, metavar="C",
                    help="stage 2 and --held-out with trust carried from trial to trial (0-1; a diagnosis "
                         "when it is not the published value)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.held_out and args.stage == "base":
        ap.error("--held-out needs stage 2 (--stage force or both)")
    if not args.held_out_within >= 0.0:
        ap.error(f"--held-out-within must be a loss >= 0, got {args.held_out_within:g}")
    fixed: dict[str, float] = {}
    if args.trust_carryover is not None:
        if not (0.0 <= args.trust_carryover <= 1.0):
            ap.error(f"--trust-carryover must be in [0, 1], got {args.trust_carryover}")
        if args.trust_carryover != ForceResponse().trust_carryover:
            fixed["trust_carryover"] = args.trust_carryover
    executor = LocalExecutor(args.workers)
    t0 = time.perf_counter()
    reproduced = True
    try:
        base = published_base()
        if args.stage in ("base", "both"):
            print("stage 1, base pilot, on condition N (target: 23 failures of 96)")
            base, _ = calibrate_base(executor, quick=args.quick, seed=args.seed)
            same = base == published_base()
            reproduced &= same
            print(f"  chosen {base}; published {published_base()}: {'reproduced' if same else 'DIFFERENT'}")
        if args.stage in ("force", "both"):
            print("stage 2, response to force, on condition PRF (target: 25 failures of 96, PRF vs N as the paper)"
                  + (f"; held at {fixed}, not the published values: a diagnosis" if fixed else ""))  # fmt: skip
            force, points = calibrate_force(executor, base, quick=args.quick, seed=args.seed, fixed=fixed)
            same = force == published_force() and not fixed
            reproduced &= same
            print(f"  chosen {force}; published {published_force()}: {'reproduced' if same else 'DIFFERENT'}")
            if args.held_out:
                points = points_within(points, args.held_out_within)
                which = "every stage-2 point"
                if not math.isinf(args.held_out_within):
                    which = f"the {len(points)} stage-2 points within {args.held_out_within:g} of the best loss"
                print(f"held out, after the choice: condition CBF at {which} (the paper: 3 of 96), "
                      f"box barrier {args.rectangle_barrier}")
                spread = held_out_failures(executor, base, points, seed=args.seed,
                                           rectangle_barrier=args.rectangle_barrier, fixed=fixed)  # fmt: skip
                fails = [f for _, f in spread]
                print(f"  CBF failures {min(fails)}-{max(fails)} over {len(fails)} points")
    finally:
        executor.close()
    cbf = "CBF was run only after the choice" if args.held_out else "CBF was not run"
    print(f"calibration {'reproduced the published parameters' if reproduced else 'differs'} "
          f"in {time.perf_counter() - t0:.0f} s; {cbf}")  # fmt: skip
    return 0 if reproduced else 1


if __name__ == "__main__":
    sys.exit(main())
