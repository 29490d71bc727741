"""The paper's seven findings (Sec. V), judged on a study's analysis in direction and
significance (p < 0.05), and which conditions each one rests on.

A finding that involves CBF is a *prediction* when the pilot model was calibrated on N
(the base pilot) and PRF (its response to force) only: CBF is the held-out condition.
:func:`judge_findings` is pure: an :class:`sim.stats.Analysis` in, :class:`Finding` rows out.

A Tukey pattern (D_total's, T_trial's) also orders the condition means, whatever the
spread: the study's test (:func:`sim.stats.tukey_within`) has one critical difference H
for every pair, so a pair that must differ (hi - lo > H) and a pair sharing one of its
conditions that must not (|hi - x| < H, or |lo - x| < H) force lo < x (or x < hi).
:func:`necessary_order` derives these; T_trial's pattern (CBF < PRF; N vs either n.s.)
needs CBF < N < PRF. A run whose means break the order cannot reproduce the pattern
with any spread, and :class:`Finding` says so. At the run's own spread it also says
where the held-out condition's mean would have to lie (:func:`held_out_range`): for
T_trial, below PRF's mean less the critical difference and within it of N's.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from sim.stats import Analysis, AnovaResult, RateRatio, tukey_critical_difference

__all__ = [
    "FINDINGS",
    "PATTERN_ORDERS",
    "Finding",
    "PatternCheck",
    "held_out_range",
    "judge_findings",
    "necessary_order",
    "order_text",
]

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


#: a Tukey pattern: pairs (a, b, sign) that must differ, pairs (c, d) that must not
Pattern = tuple[tuple[tuple[str, str, int], ...], tuple[tuple[str, str], ...]]

#: metric -> (pairs (a, b, sign) that must differ significantly with sign(a - b), pairs that
#: must not differ): the paper's Tukey pattern
_PATTERNS: dict[str, Pattern] = {
    "d_total": ((("PRF", "N", 1), ("PRF", "CBF", 1)), (("N", "CBF"),)),
    "t_trial": ((("CBF", "PRF", -1),), (("N", "PRF"), ("N", "CBF"))),
}


def necessary_order(
    differ: Sequence[tuple[str, str, int]], same: Sequence[tuple[str, str]]
) -> tuple[tuple[str, str], ...]:
    """The orderings (lo, hi), mean lo < mean hi, without which a Tukey pattern cannot hold
    when every pair is judged against one critical difference H (the pattern of
    :data:`_PATTERNS`: pairs (a, b, sign) with sign (a - b) > H, pairs (c, d) with
    |c - d| < H). They are the differing pairs themselves, plus, for a differing pair
    hi - lo > H and a non-differing pair that shares one of its conditions with a third x:
    lo < x (from |hi - x| < H) or x < hi (from |lo - x| < H); then closed under
    transitivity. Necessary, not sufficient. Sorted, no duplicates."""
    orders: set[tuple[str, str]] = set()
    for a, b, sign in differ:
        lo, hi = (b, a) if sign > 0 else (a, b)
        orders.add((lo, hi))
        for c, d in same:
            for shared, x in ((c, d), (d, c)):
                if shared == hi and x != lo:
                    orders.add((lo, x))
                elif shared == lo and x != hi:
                    orders.add((x, hi))
    changed = True
    while changed:
        changed = False
        for (a, b), (c, d) in itertools.product(list(orders), repeat=2):
            if b == c and a != d and (a, d) not in orders:
                orders.add((a, d))
                changed = True
    return tuple(sorted(orders))


def order_text(orders: Sequence[tuple[str, str]]) -> str:
    """``(("CBF", "N"), ("CBF", "PRF"), ("N", "PRF"))`` -> ``"CBF < N < PRF"`` when the
    orders chain every condition they name; else the pairs, ``"CBF < PRF, N < PRF"``."""
    names = {c for pair in orders for c in pair}
    rank = {c: sum(lo == c for lo, _ in orders) for c in names}  # conditions each one lies below
    chain = sorted(names, key=lambda c: -rank[c])
    if sorted(rank.values()) == list(range(len(names))) and all(
            (lo, hi) in orders for lo, hi in itertools.pairwise(chain)):  # fmt: skip
        return " < ".join(chain)
    return ", ".join(f"{lo} < {hi}" for lo, hi in orders)


#: metric -> the orders of condition means its Tukey pattern needs (:func:`necessary_order`)
PATTERN_ORDERS: dict[str, tuple[tuple[str, str], ...]] = {k: necessary_order(*v) for k, v in _PATTERNS.items()}


def held_out_range(
    pattern: Pattern, means: Mapping[str, float], critical: float, held: str
) -> tuple[float, float] | None:
    """The open interval (lo, hi) in which ``held``'s mean must lie for ``pattern``'s pairs
    to come out against the critical difference ``critical``, the other conditions' means
    staying as in ``means``: a differing pair sign (a - b) > critical bounds it from one
    side, a pair that must not differ to within ``critical`` of the other's mean. None
    when no mean of ``held`` gives the pattern (the pairs without it already break it,
    or the bounds cross). Necessary, not sufficient: the ANOVA must be significant too."""
    lo, hi = -math.inf, math.inf
    differ, same = pattern
    for a, b, sign in differ:
        if held == a:
            lo, hi = (max(lo, means[b] + critical), hi) if sign > 0 else (lo, min(hi, means[b] - critical))
        elif held == b:
            lo, hi = (lo, min(hi, means[a] - critical)) if sign > 0 else (max(lo, means[a] + critical), hi)
        elif not sign * (means[a] - means[b]) > critical:
            return None
    for c, d in same:
        if held in (c, d):
            other = means[d if held == c else c]
            lo, hi = max(lo, other - critical), min(hi, other + critical)
        elif not abs(means[c] - means[d]) < critical:
            return None
    return (lo, hi) if lo < hi else None


@dataclass(frozen=True)
class PatternCheck:
    """What a Tukey pattern needs of a run's means: the order of the condition means
    (:func:`necessary_order`) and whether they keep it; the means; the run's Tukey
    critical difference (alpha 0.05); and the range the held-out condition's mean would
    have to lie in at that spread (:func:`held_out_range`; None: no mean of it would do)."""

    order: tuple[tuple[str, str], ...]
    order_met: bool
    means: dict[str, float]
    critical_difference: float
    held: str
    held_range: tuple[float, float] | None


@dataclass(frozen=True)
class Finding:
    """One finding: the paper's statement, what this run shows, whether it reproduces (in
    direction and significance), and whether it rests on a held-out condition; for a
    Tukey pattern (D_total, T_trial) also what the pattern needs of this run's means
    (None for the other findings, or without an ANOVA)."""

    key: str
    paper: str
    this_run: str
    reproduced: bool
    held_out: bool
    check: PatternCheck | None = None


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


def _check(key: str, res: AnovaResult, held_out: Sequence[str]) -> PatternCheck:
    means = {c: float(res.means[c]) for c in ("N", "PRF", "CBF")}
    order = PATTERN_ORDERS[key]
    critical = tukey_critical_difference(res)
    held = next((c for c in held_out if c in means), "CBF")
    return PatternCheck(order, all(means[lo] < means[hi] for lo, hi in order), means, critical, held,
                        held_out_range(_PATTERNS[key], means, critical, held))  # fmt: skip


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
                out.append(Finding(key, paper, text, ok, any(c in held_out for c in involves),
                                   _check(key, res, held_out)))  # fmt: skip
                continue
        elif key == "v_avg_t_collision":
            v, c = analysis.anovas.get("v_avg"), analysis.anovas.get("t_collision")
            text = f"V_avg {_anova_text(v)}; T_collision {_anova_text(c)}"
            ok = v is not None and c is not None and not v.significant and not c.significant
        out.append(Finding(key, paper, text, ok, any(c in held_out for c in involves)))
    return out
