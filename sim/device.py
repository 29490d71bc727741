"""The held-out prediction over the CBF device's own parameters, which the paper leaves out.

The paper gives the CBF's form (b'' + 2p b' + p^2 b >= 0, F = K_f (u_safe - u_ref)) but
not its gain p (1/s) or force gain K_f (N per m/s^2). The study flies the service's
defaults, p 2 and K_f 1.5 (:mod:`companion.params`; chosen for the service, before the
study existed). ``python -m sim.device`` asks how much the held-out CBF prediction rests
on that choice. It flies N and PRF once with the published pilot (their trials do not
depend on the CBF's parameters), then CBF at every point of a grid of (p, K_f) and box
barriers, and judges the seven findings at each.

The pilot is the calibrated one, fitted on N and PRF before any of this was flown, so
each row is a prediction for that device: what the model says subjects would do with a
CBF tuned that way. Of the grid (:data:`P_VALUES`, :data:`K_F_VALUES`), p 1-4 and the
three K_f were fixed before any of it was flown; p 6 and 8 were added after the first
super-ellipse rows (p 1-4) were seen, to find where the trend turns. Choosing a device
from the table after reading it would not be a prediction: the table is a sensitivity,
not a fit.

``--cbf-speed F1,F2`` is a what-if, not a model: CBF's pilots cruise F times faster than
the calibrated ones (every subject's ``v_pref`` x F, for the CBF trials only; N's and
PRF's pilots are unchanged). It measures how far a finding lies from the pilot family,
for instance how much faster CBF's pilots would have to fly for T_trial CBF < PRF, which
no cue in the model can bring about (a cue only slows a pilot or draws its eyes).

The table also gives, per device, CBF's T_trial mean over subjects and the range it would
have had to lie in for T_trial's pattern at that point's spread (:class:`sim.findings.PatternCheck`),
and its closing lines count the devices whose means keep each pattern's necessary order.

Each point costs about a third of a default study (96 CBF trials, 17-20 s on 2 cores
here); the default grid (6 x 3 points, the paper's super-ellipse) about 6-7 minutes.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

from companion.feedback import Condition
from companion.params import RECTANGLE_BARRIERS
from sim.calibrate import base_population, published_base
from sim.findings import FINDINGS, PATTERN_ORDERS, judge_findings, order_text
from sim.stats import analyse
from sim.study import LocalExecutor, StudyConfig, TrialExecutor, run_study

__all__ = [
    "K_F_VALUES",
    "P_VALUES",
    "DevicePoint",
    "device_sweep",
    "device_table",
    "main",
    "parse_values",
]

#: CBF gains p (1/s) of the default grid: from half the service's 2 to four times it (1
#: makes a wall's cue start 2 s before contact at a steady approach, 8 a quarter of a
#: second).
P_VALUES: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 6.0, 8.0)
#: CBF force gains K_f (N per m/s^2) of the default grid: the service's 1.5, half it and
#: double it (at 3 the device's 3.3 N is reached by a 1.1 m/s^2 correction).
K_F_VALUES: tuple[float, ...] = (0.75, 1.5, 3.0)


@dataclass(frozen=True)
class DevicePoint:
    """One device's result: its box barrier, p (1/s) and K_f (N per m/s^2); failures per
    condition (of subjects x trials); CBF/N and CBF/PRF as text; the findings reproduced;
    and for CBF: the mean time per trial its cue was felt (s), the crashes with no force
    at impact (less than the pilots' ``notice_n``, as the report's crash table counts),
    and the mean D_total (m) and T_trial (s) of its successful trials; ``cbf_speed``: the
    what-if factor on CBF's pilots' cruise speed (1: the calibrated pilots);
    ``order_broken``: the Tukey-pattern findings whose necessary order of condition means
    (:func:`sim.findings.necessary_order`) this device's means break; ``t_trial_needed``:
    the range CBF's T_trial mean (s, over subjects) would have to lie in for T_trial's
    pattern at this point's spread, and ``t_trial_cbf_s`` that mean
    (:class:`sim.findings.PatternCheck`)."""

    rectangle_barrier: str
    p: float
    k_f: float
    failures: dict[str, int]
    ratios: dict[str, str]
    reproduced: tuple[str, ...]
    cue_s: float
    silent_crashes: int
    d_total_m: float
    t_trial_s: float
    cbf_speed: float = 1.0
    order_broken: tuple[str, ...] = ()
    t_trial_needed: tuple[float, float] | None = None
    t_trial_cbf_s: float = float("nan")


def parse_values(text: str, name: str) -> tuple[float, ...]:
    """``"1,2,3"`` -> (1.0, 2.0, 3.0); every value a finite number above 0, else a
    ValueError naming ``name`` and the value."""
    values: list[float] = []
    for raw in text.split(","):
        try:
            value = float(raw)
        except ValueError:
            raise ValueError(f"{name}: {raw.strip()!r} is not a number") from None
        if not (value > 0.0 and value < float("inf")):
            raise ValueError(f"{name}: {raw.strip()!r} must be a finite number above 0")
        values.append(value)
    return tuple(values)


def _mean(rows: Sequence[dict[str, Any]], key: str) -> float:
    vals = [float(r[key]) for r in rows]
    return sum(vals) / len(vals) if vals else float("nan")


def device_sweep(
    executor: TrialExecutor,
    p_values: Sequence[float] = P_VALUES,
    k_f_values: Sequence[float] = K_F_VALUES,
    *,
    rectangle_barriers: Sequence[str] = ("super_ellipse",),
    cbf_speeds: Sequence[float] = (1.0,),
    config: StudyConfig | None = None,
    report: Callable[[str], None] = print,
) -> list[DevicePoint]:
    """Fly N and PRF once, then CBF at every (barrier, p, K_f, speed), barriers slowest,
    speeds fastest; one :class:`DevicePoint` each.

    ``config`` is the study flown (default: the default study with the published pilot);
    each point replaces its CBF's ``p``, box barrier and ``k_f`` in ``config.params``, and
    a speed other than 1 multiplies the CBF pilots' ``v_pref`` median (a what-if: the same
    subjects, each cruising that much faster)."""
    if config is None:
        config = StudyConfig(population=base_population(published_base()))
    # every point's parameters are validated (companion.errors.ConfigError) before anything is flown
    devices = [
        (barrier, float(p), float(k_f), float(speed),
         config.params.with_updates(cbf={"p": p, "rectangle_barrier": barrier}, force={"k_f": k_f}))
        for barrier, p, k_f, speed in itertools.product(rectangle_barriers, p_values, k_f_values, cbf_speeds)
    ]  # fmt: skip
    for speed in cbf_speeds:
        if not (speed > 0.0 and speed < float("inf")):
            raise ValueError(f"cbf_speeds: {speed!r} must be a finite number above 0")
    notice_n = config.population.force_response.notice_n  # the report's crash table counts as it does
    base_rows = run_study(replace(config, fly_only=(Condition.N, Condition.PRF)), executor, progress=False).rows
    report("  N: {} and PRF: {} failures of {} each".format(
        *(sum(bool(r["failed"]) for r in base_rows if r["condition"] == c) for c in ("N", "PRF")),
        config.subjects * config.trials))  # fmt: skip
    out: list[DevicePoint] = []
    for barrier, p, k_f, speed, params in devices:
        pop = config.population
        if speed != 1.0:
            pop = pop.with_updates(v_pref=(pop.v_pref[0] * speed, pop.v_pref[1]))
        rows = run_study(replace(config, params=params, population=pop, fly_only=(Condition.CBF,)),
                         executor, progress=False).rows  # fmt: skip
        analysis = analyse([*base_rows, *rows], ["N", "PRF", "CBF"])
        findings = judge_findings(analysis)
        t_check = next(f.check for f in findings if f.key == "t_trial")
        crashes = [r for r in rows if r["failed"]]
        successes = [r for r in rows if not r["failed"]]
        point = DevicePoint(
            rectangle_barrier=barrier, p=p, k_f=k_f, failures=dict(analysis.poisson.failures),
            ratios={f.key: f.this_run for f in findings if f.key in ("cbf_vs_n", "cbf_vs_prf")},
            reproduced=tuple(f.key for f in findings if f.reproduced),
            cue_s=_mean(rows, "cue_judged_s"),
            silent_crashes=sum(float(r["impact_force_n"]) < notice_n for r in crashes),
            d_total_m=_mean(successes, "d_total"), t_trial_s=_mean(successes, "t_trial"), cbf_speed=speed,
            order_broken=tuple(f.key for f in findings if f.check is not None and not f.check.order_met),
            t_trial_needed=t_check.held_range if t_check else None,
            t_trial_cbf_s=t_check.means["CBF"] if t_check else float("nan"),
        )  # fmt: skip
        out.append(point)
        report(f"  {_name(point)}: CBF {point.failures['CBF']}, "
               f"{len(point.reproduced)} of 7 findings")  # fmt: skip
    return out


def _name(d: DevicePoint) -> str:
    what_if = f", CBF's pilots x{d.cbf_speed:g} faster (what-if)" if d.cbf_speed != 1.0 else ""
    return f"{d.rectangle_barrier} p {d.p:g} K_f {d.k_f:g}{what_if}"


def _range_text(needed: tuple[float, float] | None) -> str:
    if needed is None:
        return "none"
    lo, hi = needed
    return f"{lo:.2f}-{hi:.2f}" if lo > float("-inf") and hi < float("inf") else (
        f"< {hi:.2f}" if hi < float("inf") else f"> {lo:.2f}")  # fmt: skip


def device_table(points: Sequence[DevicePoint]) -> list[str]:
    """Markdown lines: one row per device, then the range of CBF's failures and the
    most findings any device reproduces."""
    lines = [
        "| box barrier | p (1/s) | K_f (N per m/s^2) | CBF cruise (x) | CBF failures | CBF/N | CBF/PRF | "
        "cue felt (s/trial) | no force at impact | CBF D_total (m) | CBF T_trial (s) | "
        "T_trial: CBF's mean, and the range it needs (s) | findings |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for d in points:
        lines.append(
            f"| {d.rectangle_barrier} | {d.p:g} | {d.k_f:g} | {d.cbf_speed:g} | {d.failures['CBF']} | "
            f"{d.ratios['cbf_vs_n']} | {d.ratios['cbf_vs_prf']} | {d.cue_s:.1f} | {d.silent_crashes} | "
            f"{d.d_total_m:.1f} | {d.t_trial_s:.1f} | {d.t_trial_cbf_s:.2f}: {_range_text(d.t_trial_needed)} | "
            f"{len(d.reproduced)}: {', '.join(d.reproduced) or 'none'} |"
        )
    if not points:
        return lines
    fewest = min(points, key=lambda d: d.failures["CBF"])
    most = max(points, key=lambda d: len(d.reproduced))
    lines += [
        "",
        f"- N {points[0].failures['N']}, PRF {points[0].failures['PRF']} failures (the paper: 23, 25). "
        f"CBF: {fewest.failures['CBF']} to {max(d.failures['CBF'] for d in points)} over these devices "
        f"(the paper: 3); fewest at {_name(fewest)}.",
        f"- Most findings reproduced: {len(most.reproduced)} of 7, at {_name(most)}. Never reproduced here: "
        + (", ".join(k for k, _, _ in FINDINGS if all(k not in d.reproduced for d in points)) or "none") + ".",
    ]
    for key, order in PATTERN_ORDERS.items():
        kept = sum(key not in d.order_broken for d in points)
        lines.append(f"- {key}: its pattern needs the condition means in the order {order_text(order)} "
                     f"(one Tukey critical difference for every pair); kept at {kept} of {len(points)} devices.")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.device", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--p", default=",".join(f"{v:g}" for v in P_VALUES), metavar="P1,P2,...",
                    help="CBF gains p, 1/s (default: %(default)s)")  # fmt: skip
    ap.add_argument("--k-f", default=",".join(f"{v:g}" for v in K_F_VALUES), metavar="K1,K2,...",
                    help="CBF force gains K_f, N per m/s^2 (default: %(default)s)")  # fmt: skip
    ap.add_argument("--rectangle-barrier", default="super_ellipse", metavar="B1,B2",
                    help=f"box barriers, of {', '.join(RECTANGLE_BARRIERS)} (default: the paper's super_ellipse)")
    ap.add_argument("--cbf-speed", default="1", metavar="F1,F2,...",
                    help="what-if, not a model: CBF's pilots cruise F times faster (v_pref x F; N's and PRF's "
                         "unchanged; default 1)")  # fmt: skip
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    ap.add_argument("--seed", type=int, default=0, help="the study's seed (0: the default study)")
    args = ap.parse_args(argv)
    try:
        p_values = parse_values(args.p, "--p")
        k_f_values = parse_values(args.k_f, "--k-f")
        speeds = parse_values(args.cbf_speed, "--cbf-speed")
        barriers = [b.strip() for b in args.rectangle_barrier.split(",")]
        unknown = [b for b in barriers if b not in RECTANGLE_BARRIERS]
        if unknown:
            raise ValueError(f"--rectangle-barrier: {', '.join(map(repr, unknown))} is not one of "
                             f"{', '.join(RECTANGLE_BARRIERS)}")  # fmt: skip
    except ValueError as exc:
        ap.error(str(exc))
    print(f"published pilot; CBF devices: p {args.p}, K_f {args.k_f}, box barrier {', '.join(barriers)}; "
          f"CBF cruise x {args.cbf_speed}; "
          f"seed {args.seed}")  # fmt: skip
    executor = LocalExecutor(args.workers)
    t0 = time.perf_counter()
    try:
        config = StudyConfig(population=base_population(published_base()), seed=args.seed)
        points = device_sweep(executor, p_values, k_f_values, rectangle_barriers=barriers,
                              cbf_speeds=speeds, config=config)  # fmt: skip
    finally:
        executor.close()
    print()
    print("\n".join(device_table(points)))
    print(f"\n{len(points)} devices in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
