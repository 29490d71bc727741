"""The paper's seven findings (Sec. V), judged on a study's analysis in direction and
significance (p < 0.05), and which conditions each one rests on.

A finding that involves CBF is a *prediction* when the pilot model was calibrated on N
(the base pilot) and PRF (its response to force) only: CBF is the held-out condition.
:func:`judge_findings` is pure: an :class:`sim.stats.Analysis` in, :class:`Finding` rows out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from sim.stats import Analysis, AnovaResult, RateRatio

__all__ = ["FINDINGS", "Finding", "judge_findings"]

#: (key, the paper's statement, the conditions it involves)
FINDINGS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("failures", "failures N 23, PRF 25, CBF 3 of 96: CBF fails least", ("N", "PRF", "CBF")),
    ("cbf_vs_n", "CBF/N failure rate 0.18 (CI 0.067-0.54), p < 0.001", ("N", "CBF")),
    ("cbf_vs_prf", "CBF/PRF 0.16 (CI 0.056-0.46), p < 0.001", ("PRF", "CBF")),
    ("prf_vs_n", "PRF/N about 1 (CI 0.41-3.4), n.s.", ("N", "PRF")),
    ("d_total", "D_total: F(2,22) = 9.15, PRF > N and PRF > CBF, N vs CBF n.s.", ("N", "PRF", "CBF")),
    ("t_trial", "T_trial: F(2,22) = 6.34, CBF < PRF, N vs either n.s.", ("N", "PRF", "CBF")),
    ("v_avg_t_collision", "V_avg n.s. (F = 1.97), T_collision n.s. (F = 1.34)", ("N", "PRF", "CBF")),
)


#: metric -> (pairs (a, b, sign) that must differ significantly with sign(a - b), pairs that
#: must not differ): the paper's Tukey pattern
_PATTERNS: dict[str, tuple[tuple[tuple[str, str, int], ...], tuple[tuple[str, str], ...]]] = {
    "d_total": ((("PRF", "N", 1), ("PRF", "CBF", 1)), (("N", "CBF"),)),
    "t_trial": ((("CBF", "PRF", -1),), (("N", "PRF"), ("N", "CBF"))),
}


@dataclass(frozen=True)
class Finding:
    """One finding: the paper's statement, what this run shows, whether it reproduces (in
    direction and significance), and whether it rests on a held-out condition."""

    key: str
    paper: str
    this_run: str
    reproduced: bool
    held_out: bool


def _ratio(analysis: Analysis, a: str, b: str) -> RateRatio | None:
    rr = analysis.poisson.get(a, b)
    if rr is not None:
        return rr
    inv = analysis.poisson.get(b, a)
    if inv is None or not inv.ratio > 0:
        return None
    lo = 1.0 / inv.ci_high if inv.ci_high > 0 else math.inf
    hi = 1.0 / inv.ci_low if inv.ci_low > 0 else math.inf
    return RateRatio(a, b, 1.0 / inv.ratio, lo, hi, inv.p)


def _ratio_text(rr: RateRatio | None) -> str:
    if rr is None:
        return "n/a"
    return f"{rr.ratio:.2g} ({rr.ci_low:.2g}-{rr.ci_high:.2g}), p = {rr.p:.2g}"


def _pair(res: AnovaResult, a: str, b: str) -> tuple[float, bool]:
    """Tukey difference a - b and its significance (n.s. when the ANOVA was n.s.)."""
    for t in res.tukey:
        if (t.a, t.b) == (a, b):
            return t.diff, t.significant and res.significant
        if (t.a, t.b) == (b, a):
            return -t.diff, t.significant and res.significant
    return res.means[a] - res.means[b], False


def _anova_text(res: AnovaResult | None) -> str:
    if res is None:
        return "n/a"
    sig = [f"{t.a} {'>' if t.diff > 0 else '<'} {t.b}" for t in res.tukey if t.significant and res.significant]
    return f"F = {res.f:.3g}, p = {res.p:.2g}" + (f", {', '.join(sig)}" if sig else ", no pair")


def judge_findings(analysis: Analysis, held_out: Sequence[str] = ("CBF",)) -> list[Finding]:
    """The seven findings on ``analysis`` (which must cover N, PRF and CBF)."""
    missing = {"N", "PRF", "CBF"} - set(analysis.conditions)
    if missing:
        raise ValueError(f"judge_findings needs the conditions N, PRF and CBF (missing {sorted(missing)})")
    out: list[Finding] = []
    fails = analysis.poisson.failures
    for key, paper, involves in FINDINGS:
        text, ok = "n/a", False
        if key == "failures":
            text = f"N {fails['N']}, PRF {fails['PRF']}, CBF {fails['CBF']}"
            ok = fails["CBF"] < fails["N"] and fails["CBF"] < fails["PRF"]
        elif key in ("cbf_vs_n", "cbf_vs_prf", "prf_vs_n"):
            a, b = {"cbf_vs_n": ("CBF", "N"), "cbf_vs_prf": ("CBF", "PRF"), "prf_vs_n": ("PRF", "N")}[key]
            rr = _ratio(analysis, a, b)
            text = _ratio_text(rr)
            if rr is not None:
                ok = rr.p >= 0.05 if key == "prf_vs_n" else (rr.ratio < 1.0 and rr.p < 0.05)
        elif key in _PATTERNS:
            res = analysis.anovas.get(key)
            text = _anova_text(res)
            if res is not None:
                differ, same = _PATTERNS[key]
                pairs = [(_pair(res, a, b), sign) for a, b, sign in differ]
                ok = (res.significant and all(sig and sign * diff > 0 for (diff, sig), sign in pairs)
                      and not any(_pair(res, a, b)[1] for a, b in same))  # fmt: skip
        elif key == "v_avg_t_collision":
            v, c = analysis.anovas.get("v_avg"), analysis.anovas.get("t_collision")
            text = f"V_avg {_anova_text(v)}; T_collision {_anova_text(c)}"
            ok = v is not None and c is not None and not v.significant and not c.significant
        out.append(Finding(key, paper, text, ok, any(c in held_out for c in involves)))
    return out
