"""A Markdown report of a (simulated or real) study run, with PNG figures.

- ``fig3_failures.png``: failed trials per condition as bars stacked by subject (the
  paper's Fig. 3).
- ``fig4_metrics.png``: D_total, T_trial, V_avg and T_collision per condition, mean +-
  s.e.m. over subjects' means of successful trials with the subjects as dots, and the
  Tukey-significant pairs bracketed (the paper's Fig. 4).
- ``report.md``: the run's setup, the pilot calibration, the table of this run next to
  the paper's reported numbers (Sec. V), and notes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sim.findings import Finding, judge_findings, order_text
from sim.metrics import METRIC_NAMES
from sim.stats import Analysis, analyse, failure_table, subject_means

__all__ = ["PAPER", "crash_anatomy", "figure_failures", "figure_metrics", "write_report"]

#: The paper's reported numbers (Zhang, Yang & Khurshid, Sec. V). The PRF-vs-N ratio is
#: only in a LaTeX comment of the source, not in the printed text.
PAPER: dict[str, Any] = {
    "failures": {"N": 23, "PRF": 25, "CBF": 3},
    "trials_per_condition": 96,
    "rate_ratios": {
        ("CBF", "N"): (0.18, 0.067, 0.541, "<0.001"),
        ("CBF", "PRF"): (0.16, 0.0559, 0.46, "<0.001"),
        ("PRF", "N"): (1.07, 0.41, 3.38, "0.773 (source comment)"),
    },
    "anova": {
        "d_total": (9.15, 0.0013, "PRF > N, PRF > CBF; N vs CBF n.s."),
        "t_trial": (6.34, 0.0067, "CBF < PRF; N vs PRF, N vs CBF n.s."),
        "v_avg": (1.97, 0.16, "n.s."),
        "t_collision": (1.34, 0.28, "n.s."),
    },
}

_LABELS = {
    "d_total": ("D_total", "m"),
    "t_trial": ("T_trial", "s"),
    "v_avg": ("V_avg", "m/s"),
    "t_collision": ("T_collision", "s"),
}


def figure_failures(rows: pd.DataFrame, conditions: Sequence[str], path: Path) -> Path:
    """Fig. 3: failures per condition stacked by subject."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = failure_table(rows, conditions)
    wide = table.pivot(index="subject", columns="condition", values="failures").reindex(columns=list(conditions))
    fig, ax = plt.subplots(figsize=(5.5, 4.0))
    bottom = np.zeros(len(conditions))
    cmap = plt.get_cmap("tab20")
    for i, (subject, counts) in enumerate(wide.iterrows()):
        vals = counts.to_numpy(float)
        if vals.sum() == 0:
            continue
        ax.bar(list(conditions), vals, bottom=bottom, color=cmap(i % 20), edgecolor="white", linewidth=0.5)
        for j, v in enumerate(vals):
            if v > 0:
                ax.text(j, bottom[j] + v / 2, f"S{int(str(subject)) + 1}", ha="center", va="center", fontsize=7)
        bottom += vals
    for j, total in enumerate(bottom):
        ax.text(j, total + 0.3, f"{int(total)}", ha="center", va="bottom", fontsize=9, fontweight="bold")
    ax.set_ylabel("failed trials")
    ax.set_title("Failed trials per condition (segments: subjects)")
    ax.set_ylim(0, max(5.0, float(bottom.max()) * 1.15 + 1))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def figure_metrics(rows: pd.DataFrame, analysis: Analysis, path: Path) -> Path:
    """Fig. 4: the four metrics per condition with Tukey brackets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = list(analysis.conditions)
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.6))
    for ax, metric in zip(axes, METRIC_NAMES, strict=True):
        wide = subject_means(rows, metric, conditions)
        means = wide.mean(axis=0)
        sems = wide.std(axis=0, ddof=1) / np.sqrt(wide.notna().sum(axis=0).clip(lower=1))
        x = np.arange(len(conditions))
        ax.bar(x, means.to_numpy(float), yerr=np.nan_to_num(sems.to_numpy(float)), color="#9ecae1",
               edgecolor="#3182bd", capsize=4)  # fmt: skip
        for j, c in enumerate(conditions):
            vals = wide[c].dropna().to_numpy(float)
            ax.scatter(np.full(len(vals), j) + np.linspace(-0.15, 0.15, max(len(vals), 1))[: len(vals)], vals,
                       s=8, color="k", alpha=0.6, zorder=3)  # fmt: skip
        name, unit = _LABELS[metric]
        res = analysis.anovas.get(metric)
        title = name
        if res is not None:
            title += f"\nF({res.df_num:g},{res.df_den:g})={res.f:.2f}, p={res.p:.3g}"
            top = float(np.nanmax(wide.to_numpy(float))) if wide.notna().any().any() else 1.0
            level = 0
            for pair in res.tukey:
                if not pair.significant:
                    continue
                level += 1
                xa, xb = conditions.index(pair.a), conditions.index(pair.b)
                y = top * (1.0 + 0.08 * level)
                ax.plot([xa, xa, xb, xb], [y * 0.98, y, y, y * 0.98], color="k", lw=1)
                ax.text((xa + xb) / 2, y, "*", ha="center", va="bottom")
            ax.set_ylim(0, top * (1.15 + 0.08 * level) if top > 0 else 1.0)
        ax.set_title(title, fontsize=9)
        ax.set_xticks(x, conditions)
        ax.set_ylabel(f"{name} ({unit})")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _fmt(v: float, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}g}"


def crash_anatomy(df: pd.DataFrame, conditions: Sequence[str], notice_n: float | None = None) -> list[str]:
    """The report's crash table: per condition, the crashes by obstacle; how many had no
    force of at least ``notice_n`` N (default: the force a pilot notices,
    ``ForceResponse.notice_n`` in :mod:`sim.pilot`) over the ``PRE_CRASH_WINDOW_S`` before
    impact (row field ``pre_crash_force_n``), and how many had none at impact
    (``impact_force_n``): a force that faded as the vehicle closed in. Empty without those
    fields (tables of older runs)."""
    if not {"pre_crash_force_n", "impact_force_n", "outcome"} <= set(df.columns):
        return []
    from sim.pilot import ForceResponse
    from sim.study import PRE_CRASH_WINDOW_S

    if notice_n is None:
        notice_n = ForceResponse.notice_n

    lines = ["## Crashes", "",
             f"Where each condition's crashes happened, and the force commanded to the device before impact. A "
             f"crash with no force of {notice_n:g} N or more over its last {PRE_CRASH_WINDOW_S:g} s is one no "
             "response to force could have prevented at the end: the pilot had only its view, as in N. "
             "*No force at impact*: the force had faded by the last tick (a CBF barrier that stops asking for "
             "braking as the approach speeds up, see companion/barriers.py).", "",
             f"| condition | crashes | by obstacle | no force in the last {PRE_CRASH_WINDOW_S:g} s | "
             "no force at impact | median largest force (N) |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for c in conditions:
        crashed = df[(df["condition"] == c) & (df["outcome"] == "crash")]
        if crashed.empty:
            lines.append(f"| {c} | 0 | | | | |")
            continue
        by = crashed["crash_obstacle"].astype(str).value_counts()
        where = ", ".join(f"{name} {n}" for name, n in by.items())
        largest = crashed["pre_crash_force_n"].astype(float)
        at_impact = crashed["impact_force_n"].astype(float)
        lines.append(f"| {c} | {len(crashed)} | {where} | {int((largest < notice_n).sum())} | "
                     f"{int((at_impact < notice_n).sum())} | {float(largest.median()):.2g} |")  # fmt: skip
    lines.append("")
    return lines


def _pattern_lines(findings: Sequence[Finding]) -> list[str]:
    """For each Tukey pattern this run misses, what it would have needed of the means
    (:class:`sim.findings.PatternCheck`): the order of the condition means, when this run
    breaks it (then no spread could give the pattern), and, at this run's spread, the range
    the held-out condition's mean would have to lie in."""
    lines: list[str] = []
    for f in findings:
        c = f.check
        if c is None or f.reproduced:
            continue
        name, unit = _LABELS.get(f.key, (f.key, ""))
        means = ", ".join(f"{k} {m:.2f}" for k, m in c.means.items())
        text = f"- {name} (this run's means {means} {unit}): "
        if not c.order_met:
            text += (f"the pattern needs the means in the order {order_text(c.order)} (one Tukey critical "
                     "difference for every pair), which these break, so no spread of the data could give it. ")
        others = " and ".join(k for k in c.means if k != c.held)
        at = f"{'A' if not c.order_met else 'a'}t this run's critical difference ({c.critical_difference:.2f} {unit})"
        if c.held_range is None:
            text += f"{at}, no {c.held} mean would give it: {others} already break it."
        else:
            lo, hi = c.held_range
            bound = (f"between {lo:.2f} and {hi:.2f}" if math.isfinite(lo) and math.isfinite(hi)
                     else f"below {hi:.2f}" if math.isfinite(hi) else f"above {lo:.2f}")  # fmt: skip
            text += f"{at} and {others} as they are, {c.held}'s mean would have to lie {bound} {unit}."
        lines.append(text)
    return [*lines, ""] if lines else []


def write_report(
    rows: Sequence[Mapping[str, Any]] | pd.DataFrame,
    conditions: Sequence[str],
    out_dir: str | Path,
    *,
    title: str = "Simulated user study",
    setup: Mapping[str, Any] | None = None,
    calibration: str = "",
    extra_sections: Sequence[tuple[str, str]] = (),
    held_out: Sequence[str] = ("CBF",),
    calibration_fit: Sequence[tuple[str, str, str, str]] = (),
    calibrated: bool = True,
    notice_n: float | None = None,
) -> Path:
    """Write ``report.md`` and the figures into ``out_dir``; returns the report's path.

    ``held_out``: the conditions the pilot model was not calibrated on (findings resting
    on them are predictions); ``calibration_fit``: rows (parameter, condition that
    informed it, target, this run) shown apart from the findings; ``calibrated`` False:
    the pilots are not the calibrated ones (a changed response to force), so no finding
    is a prediction and none rests on calibration alone; ``notice_n`` (N): the force the
    crash table counts as felt (default: the published ``ForceResponse.notice_n``)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    df = rows.copy() if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))
    conds = list(conditions)
    analysis = analyse(df, conds)
    figure_failures(df, conds, out / "fig3_failures.png")
    figure_metrics(df, analysis, out / "fig4_metrics.png")
    n_subjects = int(df["subject"].nunique())
    lines: list[str] = [f"# {title}", ""]
    if setup:
        lines += ["## Setup", ""]
        lines += [f"- **{k}**: {v}" for k, v in setup.items()]
        lines.append("")
    if calibration:
        lines += ["## Pilot model and calibration", "", calibration.strip(), ""]
    if {"N", "PRF", "CBF"} <= set(conds):
        if calibrated:
            basis = (f"Findings that involve {', '.join(held_out) or 'no condition'} rest on conditions the "
                     "pilot model was not calibrated on: they are predictions.")  # fmt: skip
        else:
            held_out = ()
            basis = ("The pilots' response to force was changed for this run and not calibrated: no finding is "
                     "a prediction, and none is a calibration fit.")  # fmt: skip
        lines += ["## The paper's findings", "",
                  f"Each finding judged in direction and significance (p < 0.05). {basis}", "",
                  "| finding (paper) | this run | reproduced | rests on |", "|---|---|---|---|"]  # fmt: skip
        findings = judge_findings(analysis, held_out)
        for f in findings:
            rests = ("held out (prediction)" if f.held_out else "calibration conditions") if calibrated else (
                "not calibrated (changed response to force)")  # fmt: skip
            lines.append(f"| {f.paper} | {f.this_run} | {'yes' if f.reproduced else 'no'} | {rests} |")
        held = [f for f in findings if f.held_out]
        tail = f" ({sum(f.reproduced for f in held)} of the {len(held)} held-out predictions)" if calibrated else (
            ", none of them a prediction")  # fmt: skip
        lines += ["", f"Reproduced: {sum(f.reproduced for f in findings)} of {len(findings)}{tail}.", ""]
        lines += _pattern_lines(findings)
    if calibration_fit:
        lines += ["## Calibration fit (not evidence: these were tuned)", "",
                  "| parameter | informed by | target (paper) | this run |", "|---|---|---|---|"]  # fmt: skip
        lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in calibration_fit]
        lines.append("")
    lines += ["## Failures (Fig. 3)", "", "![failures](fig3_failures.png)", ""]
    lines += ["| condition | trials | failures (this run) | failures (paper, of 96) | timeouts |",
              "|---|---|---|---|---|"]  # fmt: skip
    for c in conds:
        sub = df[df["condition"] == c]
        paper = PAPER["failures"].get(c, "")
        lines.append(
            f"| {c} | {len(sub)} | {int(sub['failed'].astype(bool).sum())} | {paper} | "
            f"{int((sub['outcome'] == 'timeout').sum())} |"
        )
    lines += ["", "Poisson regression, failures ~ condition + subject (fixed effect), offset log(trials); "
              f"{analysis.poisson.subjects_used} subject(s) with at least one failure used.", ""]  # fmt: skip
    lines += ["| rate ratio | this run | 95 % CI | p | paper | paper 95 % CI | paper p |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for (a, b), (pr, lo, hi, pp) in PAPER["rate_ratios"].items():
        rr = analysis.poisson.get(a, b)
        if rr is None:
            inv = analysis.poisson.get(b, a)
            if inv is not None and inv.ratio > 0:
                rr_txt = f"{1 / inv.ratio:.3g}"
                ci = f"{1 / inv.ci_high:.3g}-{1 / inv.ci_low:.3g}" if inv.ci_low > 0 else "n/a"
                p_txt = _fmt(inv.p)
            else:
                rr_txt, ci, p_txt = "n/a", "n/a", "n/a"
        else:
            ci = f"{rr.ci_low:.3g}-{rr.ci_high:.3g}" if math.isfinite(rr.ci_low) else "n/a"
            rr_txt, p_txt = f"{rr.ratio:.3g}", _fmt(rr.p)
        lines.append(f"| {a} / {b} | {rr_txt} | {ci} | {p_txt} | {pr:.3g} | {lo:.3g}-{hi:.3g} | {pp} |")
    lines += ["", *crash_anatomy(df, conds, notice_n)]
    lines += ["## Metrics of successful trials (Fig. 4)", "", "![metrics](fig4_metrics.png)", ""]
    header = "| metric | " + " | ".join(f"{c} mean +- sem" for c in conds) + " | F (this run) | p | Tukey p<0.05 | paper F(2,22) | paper p | paper post-hoc |"  # noqa: E501
    lines += [header, "|" + "---|" * (len(conds) + 6)]
    for metric in METRIC_NAMES:
        res = analysis.anovas.get(metric)
        name, unit = _LABELS[metric]
        pf, pp, ptxt = PAPER["anova"][metric]
        if res is None:
            cells = " | ".join("n/a" for _ in conds)
            lines.append(f"| {name} ({unit}) | {cells} | n/a | n/a | n/a | {pf} | {pp} | {ptxt} |")
            continue
        cells = " | ".join(f"{res.means[c]:.3g} +- {res.sems[c]:.2g}" for c in conds)
        sig = ", ".join(f"{t.a} vs {t.b} ({t.diff:+.3g})" for t in res.tukey if t.significant) or "none"
        if not res.tukey:
            sig = "not tested (ANOVA n.s.)"
        lines.append(
            f"| {name} ({unit}) | {cells} | F({res.df_num:g},{res.df_den:g}) = {res.f:.3g} | {_fmt(res.p)} | {sig} | "
            f"{pf} | {pp} | {ptxt} |"
        )
    lines += ["", "The paper gives the metric values only in its Fig. 4 (not as numbers), so only the"
              " test statistics and post-hoc pattern can be compared.", ""]  # fmt: skip
    extra = df.groupby("condition")[["mean_force_n", "max_force_n", "lapses", "contact_events"]].mean()
    if not extra.empty:
        lines += ["## Other per-trial means (all trials)", "",
                  "| condition | mean force (N) | max force (N) | lapses | contact events |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for c in conds:
            if c in extra.index:
                e = extra.loc[c]
                lines.append(f"| {c} | {e['mean_force_n']:.3g} | {e['max_force_n']:.3g} | {e['lapses']:.3g} | "
                             f"{e['contact_events']:.3g} |")  # fmt: skip
        lines.append("")
    if {"max_port_energy_mj", "max_rms_force_n", "continuous_force_n"} <= set(df.columns):
        energy = df.groupby("condition")["max_port_energy_mj"].max()
        rms = df.groupby("condition")["max_rms_force_n"].max()
        bound = float(df["continuous_force_n"].min())
        lines += ["## Device port (every trial)", "",
                  "The passivity observer's largest energy into the hand, E (<= 0 is passive), and the",
                  "largest running RMS of the device force against its continuous-force budget.", "",
                  "| condition | max E (mJ) | passive in every trial | max RMS force (N) | budget (N) | held |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for c in conds:
            if c in energy.index:
                e_max, r_max = float(energy.loc[c]), float(rms.loc[c])
                lines.append(f"| {c} | {e_max:+.3g} | {'yes' if e_max <= 1e-6 else 'no'} | {r_max:.3g} | {bound:.3g} | "
                             f"{'yes' if r_max <= bound + 1e-9 else 'no'} |")  # fmt: skip
        lines.append("")
    for heading, body in extra_sections:
        lines += [f"## {heading}", "", body.strip(), ""]
    notes = list(analysis.notes)
    notes.append(f"{n_subjects} subject(s), {len(df)} trial(s); the table of trials is trials.csv.")
    notes.append("NASA-TLX: the simulated study invents no workload scores (sim/tlx.py is for real studies).")
    lines += ["## Notes", "", *[f"- {n}" for n in notes], ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
