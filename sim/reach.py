"""How far the pilot family can reach: PRF and CBF side by side at chosen responses to force.

``python -m sim.reach`` flies condition N once (the base pilot of :mod:`sim.pilot`, as
published), then PRF and CBF with the same subjects at each of a list of force-response
settings (:class:`sim.pilot.ForceResponse` values), and prints for each: the failures of
PRF and CBF, the three failure ratios with their p, the mean trust per condition, the
stage-2 calibration loss of the setting (:func:`sim.calibrate.force_loss`: how well it
fits the paper's PRF), and which of the paper's seven findings it reproduces.

The question it answers is not the calibration's. Calibration fits the response to force
on PRF and predicts CBF (held out). This asks what the model family *can* do for CBF at
all, and at what cost to PRF, so it flies CBF at settings the calibration never chose:
it is a diagnosis of the family, run after CBF's results were seen. The default settings
(:data:`SETTINGS`) go from the published point towards the pilot most favourable to the
CBF that the family holds: fully compliant with a trusted cue, never losing trust, no
co-contraction, the fastest voluntary response (0.10 s, Lee & Tatton 1975). The closing
lines give the lowest CBF failures among the settings that fit PRF about as well as the
published point (or, without it in the list, the best-fitting setting; loss within
:data:`LOSS_SLACK`), and the most findings any setting reproduces. ``--grid KEY=V1,V2``
(repeatable) flies every combination of the axes, and ``--setting NAME:KEY=V,...``
(repeatable) a named setting, before the grid; either replaces the default list.
``--rectangle-barrier distance`` flies CBF with the signed-distance box.

Each setting costs about two thirds of a default study (PRF and CBF, 192 trials): the
default list took 260-450 s on 2 cores here, a 25-setting grid 1,127 s.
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
from sim.calibrate import (
    base_population,
    force_loss,
    force_population,
    published_base,
    published_force,
    with_rectangle_barrier,
)
from sim.findings import judge_findings
from sim.pilot import ForceResponse
from sim.stats import analyse
from sim.study import LocalExecutor, StudyConfig, TrialExecutor, run_study

__all__ = [
    "LOSS_SLACK",
    "SETTINGS",
    "Reach",
    "grid_settings",
    "main",
    "parse_axis",
    "parse_setting",
    "reach",
    "reach_table",
]

#: A setting "fits PRF about as well as the published point" when its stage-2 loss is at
#: most this much above the published point's (the calibration's own flatness: on the
#: two-axis stage-2 grid 12 of 25 points lay within 0.4 of the best; on the three-axis
#: grid 6 of 100 lie within 0.4 and 17 within 0.6; see :mod:`sim.pilot`).
LOSS_SLACK = 0.4

#: (name, ForceResponse values replaced): the published point, the previous calibration
#: (stage 2 on two axes, trust loss held at 1 /s), then towards the pilot most favourable
#: to the CBF; the remaining values stay as published.
SETTINGS: tuple[tuple[str, dict[str, float]], ...] = (
    ("published", {}),
    ("previous (two-axis) calibration", {"compliance_gain": 0.25, "trust_loss_per_s": 1.0}),
    ("trust lost at 1 /s", {"trust_loss_per_s": 1.0}),
    ("trust lost slowly", {"trust_loss_per_s": 0.25}),
    ("trust never lost", {"trust_loss_per_s": 0.0}),
    ("most favourable to CBF", {"compliance_gain": 1.0, "trust_loss_per_s": 0.0, "cocontraction_gain": 0.0,
                                "correction_delay_s": 0.10, "correction_build_s": 0.05}),
)  # fmt: skip


@dataclass(frozen=True)
class Reach:
    """One setting's result: its values, failures (of subjects x trials), the ratios as
    text, mean trust per condition (0-1), the stage-2 loss and the findings reproduced."""

    name: str
    values: dict[str, float]
    failures: dict[str, int]
    ratios: dict[str, str]
    trust: dict[str, float]
    prf_loss: float
    reproduced: tuple[str, ...]


def parse_setting(text: str) -> tuple[str, dict[str, float]]:
    """``"name:key=value,key=value"`` (or without ``name:``) -> (name, values); the keys
    must be :class:`ForceResponse` fields and the values numbers."""
    name, _, body = text.rpartition(":")
    values: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in body.split(","))):
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq:
            raise ValueError(f"setting {text!r}: {item!r} is not key=value")
        try:
            values[key] = float(raw)
        except ValueError:
            raise ValueError(f"setting {text!r}: {key} = {raw!r} is not a number") from None
    ForceResponse().with_updates(**values)  # unknown keys and bad values fail here, named
    return (name.strip() or body.strip() or "published"), values


def parse_axis(text: str) -> tuple[str, tuple[float, ...]]:
    """``"key=v1,v2,..."`` -> (key, values): one axis of a grid of settings; the key must
    be a :class:`ForceResponse` field and every value a number."""
    key, eq, body = text.partition("=")
    key = key.strip()
    if not eq or not body.strip():
        raise ValueError(f"axis {text!r}: expected key=v1,v2,...")
    values: list[float] = []
    for raw in body.split(","):
        try:
            values.append(float(raw))
        except ValueError:
            raise ValueError(f"axis {text!r}: {raw.strip()!r} is not a number") from None
        ForceResponse().with_updates(**{key: values[-1]})  # an unknown key or bad value fails here
    return key, tuple(values)


def grid_settings(axes: Sequence[tuple[str, tuple[float, ...]]]) -> list[tuple[str, dict[str, float]]]:
    """Every combination of the axes' values, each named by its values, the first axis
    slowest."""
    names = [k for k, _ in axes]
    if len(set(names)) != len(names):
        raise ValueError(f"grid: an axis is given twice in {names}")
    combos = itertools.product(*(vals for _, vals in axes))
    return [(" ".join(f"{k} {v:g}" for k, v in zip(names, c, strict=True)), dict(zip(names, c, strict=True)))
            for c in combos]  # fmt: skip


def _mean_trust(rows: Sequence[dict[str, Any]], condition: str) -> float:
    vals = [float(r["trust_mean"]) for r in rows if r["condition"] == condition]
    return sum(vals) / max(len(vals), 1)


def reach(
    executor: TrialExecutor,
    settings: Sequence[tuple[str, dict[str, float]]] = SETTINGS,
    *,
    config: StudyConfig | None = None,
    rectangle_barrier: str = "super_ellipse",
    report: Callable[[str], None] = print,
) -> list[Reach]:
    """Fly N once and PRF + CBF at every setting; one :class:`Reach` per setting.

    ``config`` is the study flown (default: the default study with the published base
    pilot); each setting replaces some values of its population's force response, and
    ``rectangle_barrier`` is the CBF's box barrier (N and PRF do not depend on it)."""
    if config is None:
        config = StudyConfig(population=base_population(published_base()))
    config = with_rectangle_barrier(replace(config, fly_only=(Condition.N,)), rectangle_barrier)
    base = config.population
    n_rows = run_study(config, executor, progress=False).rows
    report(f"  N: {sum(bool(r['failed']) for r in n_rows)} failures of {len(n_rows)}")
    out: list[Reach] = []
    for name, values in settings:
        pop = force_population(base, values)
        rows = run_study(replace(config, population=pop, fly_only=(Condition.PRF, Condition.CBF)),
                         executor, progress=False).rows  # fmt: skip
        every = [*n_rows, *rows]
        analysis = analyse(every, ["N", "PRF", "CBF"])
        findings = judge_findings(analysis)
        ratios = {f.key: f.this_run for f in findings if f.key in ("cbf_vs_n", "cbf_vs_prf", "prf_vs_n")}
        loss, _ = force_loss([r for r in every if r["condition"] in ("N", "PRF")])
        result = Reach(
            name=name, values=dict(values), failures=dict(analysis.poisson.failures), ratios=ratios,
            trust={c: _mean_trust(rows, c) for c in ("PRF", "CBF")}, prf_loss=loss,
            reproduced=tuple(f.key for f in findings if f.reproduced),
        )  # fmt: skip
        out.append(result)
        report(f"  {name}: PRF {result.failures['PRF']}, CBF {result.failures['CBF']}, "
               f"PRF loss {loss:.2f}, {len(result.reproduced)} of 7 findings")  # fmt: skip
    return out


def reach_table(results: Sequence[Reach], slack: float = LOSS_SLACK) -> list[str]:
    """Markdown lines: one row per setting, then what the rows say about the family."""
    lines = [
        "| setting | values changed | N | PRF | CBF | PRF/N | CBF/N | CBF/PRF | trust PRF, CBF | PRF loss | findings |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        changed = ", ".join(f"{k} {v:g}" for k, v in r.values.items()) or "none"
        lines.append(
            f"| {r.name} | {changed} | {r.failures['N']} | {r.failures['PRF']} | {r.failures['CBF']} | "
            f"{r.ratios['prf_vs_n']} | {r.ratios['cbf_vs_n']} | {r.ratios['cbf_vs_prf']} | "
            f"{r.trust['PRF']:.2f}, {r.trust['CBF']:.2f} | {r.prf_loss:.2f} | "
            f"{len(r.reproduced)}: {', '.join(r.reproduced) or 'none'} |"
        )
    if not results:
        return lines
    reference = next((r for r in results if not r.values), min(results, key=lambda r: r.prf_loss))
    fitting = [r for r in results if r.prf_loss <= reference.prf_loss + slack + 1e-9]
    best_fit = min(fitting, key=lambda r: r.failures["CBF"])
    most = max(results, key=lambda r: len(r.reproduced))
    lines += [
        "",
        f"- Settings that fit PRF within {slack:g} of the loss of '{reference.name}' ({reference.prf_loss:.2f}): "
        f"{', '.join(r.name for r in fitting)}. Their lowest CBF failures: {best_fit.failures['CBF']} "
        f"('{best_fit.name}'; the paper: 3).",
        f"- Most findings reproduced: {len(most.reproduced)} of 7, by '{most.name}' "
        f"(PRF {most.failures['PRF']}, the paper 25; PRF loss {most.prf_loss:.2f}).",
    ]
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.reach", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--setting", action="append", default=[], metavar="NAME:KEY=V,...",
                    help="a force-response setting to fly instead of the default list (repeatable)")  # fmt: skip
    ap.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="an axis of a grid of settings, flown after any --setting (repeatable)")  # fmt: skip
    ap.add_argument("--rectangle-barrier", choices=RECTANGLE_BARRIERS, default="super_ellipse",
                    help="the CBF box barrier (default: the paper's super-ellipse)")  # fmt: skip
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    ap.add_argument("--seed", type=int, default=0, help="the study's seed (0: the default study)")
    args = ap.parse_args(argv)
    try:
        settings = [parse_setting(s) for s in args.setting]
        if args.grid:
            settings += grid_settings([parse_axis(a) for a in args.grid])
        settings = settings or list(SETTINGS)
    except (TypeError, ValueError) as exc:
        ap.error(str(exc))
    print(f"published force response: {published_force()}; box barrier {args.rectangle_barrier}; seed {args.seed}")
    executor = LocalExecutor(args.workers)
    t0 = time.perf_counter()
    try:
        config = StudyConfig(population=base_population(published_base()), seed=args.seed)
        results = reach(executor, settings, config=config, rectangle_barrier=args.rectangle_barrier)
    finally:
        executor.close()
    print()
    print("\n".join(reach_table(results)))
    print(f"\n{len(settings)} settings in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
