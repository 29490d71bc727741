"""The paper's analysis (Sec. IV-D) with statsmodels and scipy.

- Failures: Poisson regression (GLM, log link) of the number of failed trials per
  subject and condition on condition, with subject as a fixed effect and log(trials) as
  offset; rate ratios between every pair of conditions with Wald 95 % CIs and p-values.
  Subjects without any failure are dropped before the fit: their fixed effect goes to
  -inf (separation) and they carry no information on the condition effect (the
  conditional likelihood of a Poisson FE model does not depend on them).
- Metrics: one-way repeated-measures ANOVA (statsmodels ``AnovaRM``) of each subject's
  mean over successful trials, condition within subjects: F(k-1, (k-1)(n-1)), p. Subjects
  without a successful trial in some condition are dropped (AnovaRM needs a balanced
  design), which changes the denominator df; the result reports it.
- Tukey HSD for repeated measures where the ANOVA is significant (alpha 0.05): q =
  |mean_i - mean_j| / sqrt(MS_error / n) against the studentized range with k means and
  the ANOVA's error df (the textbook within-subject Tukey, e.g. Maxwell & Delaney ch. 13).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats as sps

from sim.metrics import METRIC_NAMES

__all__ = [
    "Analysis",
    "AnovaResult",
    "PoissonResult",
    "RateRatio",
    "TukeyPair",
    "analyse",
    "failure_table",
    "poisson_failures",
    "rm_anova",
    "subject_means",
    "tukey_critical_difference",
    "tukey_within",
]


@dataclass(frozen=True)
class RateRatio:
    """Failure rate of ``a`` relative to ``b``: ratio, 95 % CI, Wald p."""

    a: str
    b: str
    ratio: float
    ci_low: float
    ci_high: float
    p: float


@dataclass(frozen=True)
class PoissonResult:
    """Rate ratios for every ordered pair (a vs b, a after b in the conditions' order)."""

    ratios: tuple[RateRatio, ...]
    failures: Mapping[str, int]
    subjects_used: int
    note: str = ""

    def get(self, a: str, b: str) -> RateRatio | None:
        for r in self.ratios:
            if (r.a, r.b) == (a, b):
                return r
        return None


@dataclass(frozen=True)
class TukeyPair:
    """One Tukey comparison: mean difference a - b, studentized range q, p."""

    a: str
    b: str
    diff: float
    q: float
    p: float

    @property
    def significant(self) -> bool:
        return self.p < 0.05


@dataclass(frozen=True)
class AnovaResult:
    """rmANOVA of one metric: F(df_num, df_den), p, per-condition means over subjects."""

    metric: str
    f: float
    df_num: float
    df_den: float
    p: float
    means: Mapping[str, float]
    sems: Mapping[str, float]
    subjects_used: int
    ms_error: float
    tukey: tuple[TukeyPair, ...] = ()

    @property
    def significant(self) -> bool:
        return bool(self.p < 0.05)


@dataclass(frozen=True)
class Analysis:
    """Everything :func:`analyse` computes."""

    poisson: PoissonResult
    anovas: Mapping[str, AnovaResult | None]
    conditions: tuple[str, ...]
    notes: tuple[str, ...] = field(default_factory=tuple)


def _frame(rows: Iterable[Mapping[str, Any]] | pd.DataFrame) -> pd.DataFrame:
    return rows.copy() if isinstance(rows, pd.DataFrame) else pd.DataFrame(list(rows))


def failure_table(rows: Iterable[Mapping[str, Any]] | pd.DataFrame, conditions: Sequence[str]) -> pd.DataFrame:
    """Failures and trials per subject x condition (long format: subject, condition,
    failures, trials)."""
    df = _frame(rows)
    df["failed"] = df["failed"].astype(bool).astype(int)
    g = df.groupby(["subject", "condition"])["failed"].agg(["sum", "count"]).reset_index()
    g.columns = ["subject", "condition", "failures", "trials"]
    subjects = sorted(df["subject"].unique())
    full = pd.MultiIndex.from_product([subjects, list(conditions)], names=["subject", "condition"])
    g = g.set_index(["subject", "condition"]).reindex(full).reset_index()
    g["failures"] = g["failures"].fillna(0).astype(int)
    g["trials"] = g["trials"].fillna(0).astype(int)
    return g


def poisson_failures(rows: Iterable[Mapping[str, Any]] | pd.DataFrame, conditions: Sequence[str]) -> PoissonResult:
    """Poisson regression of failures on condition + subject fixed effect (module docstring)."""
    import statsmodels.api as sm  # type: ignore[import-untyped]

    table = failure_table(rows, conditions)
    table = table[table["trials"] > 0]
    totals = {c: int(table.loc[table["condition"] == c, "failures"].sum()) for c in conditions}
    keep = table.groupby("subject")["failures"].transform("sum") > 0
    data = table[keep].copy()
    subjects = sorted(data["subject"].unique())
    if len(conditions) < 2 or not subjects:
        return PoissonResult((), totals, len(subjects), "no failures: no rate ratios")
    note = ""
    if any(totals[c] == 0 for c in conditions):
        note = "a condition without failures: its rate ratio is 0 and the Wald CI/p are not meaningful"
    cols: dict[str, np.ndarray] = {"const": np.ones(len(data))}
    for c in conditions[1:]:
        cols[f"c_{c}"] = (data["condition"] == c).to_numpy(float)
    for s in subjects[1:]:
        cols[f"s_{s}"] = (data["subject"] == s).to_numpy(float)
    X = pd.DataFrame(cols, index=data.index)
    y = data["failures"].to_numpy(float)
    offset = np.log(data["trials"].to_numpy(float))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit = sm.GLM(y, X, family=sm.families.Poisson(), offset=offset).fit()
    names = list(X.columns)
    ratios: list[RateRatio] = []
    z = sps.norm.ppf(0.975)
    nan = float("nan")
    for i, a in enumerate(conditions):
        for b in conditions[:i]:
            if totals[a] == 0 or totals[b] == 0:  # no finite MLE: report the ratio of totals only
                ratio = totals[a] / totals[b] if totals[b] else (math.inf if totals[a] else nan)
                ratios.append(RateRatio(a, b, ratio, nan, nan, nan))
                continue
            L = np.zeros(len(names))
            if a != conditions[0]:
                L[names.index(f"c_{a}")] += 1.0
            if b != conditions[0]:
                L[names.index(f"c_{b}")] -= 1.0
            est = float(L @ fit.params.to_numpy())
            se = float(math.sqrt(max(L @ fit.cov_params().to_numpy() @ L, 0.0)))
            p = float(2.0 * sps.norm.sf(abs(est) / se)) if se > 0 else float("nan")
            ratios.append(RateRatio(a, b, math.exp(est), math.exp(est - z * se), math.exp(est + z * se), p))
    return PoissonResult(tuple(ratios), totals, len(subjects), note)


def subject_means(
    rows: Iterable[Mapping[str, Any]] | pd.DataFrame, metric: str, conditions: Sequence[str]
) -> pd.DataFrame:
    """Each subject's mean of ``metric`` over successful trials (subjects x conditions);
    NaN where a subject has no successful trial in a condition."""
    df = _frame(rows)
    ok = df[df["outcome"] == "success"]
    wide = ok.pivot_table(index="subject", columns="condition", values=metric, aggfunc="mean")
    return wide.reindex(index=sorted(df["subject"].unique()), columns=list(conditions))


def tukey_within(means: pd.DataFrame, ms_error: float, df_error: float) -> tuple[TukeyPair, ...]:
    """Tukey HSD for a within-subject factor: ``means`` is subjects x conditions (complete)."""
    n = len(means)
    k = means.shape[1]
    se = math.sqrt(ms_error / n) if ms_error > 0 else 0.0
    col_means = means.mean(axis=0)
    out: list[TukeyPair] = []
    cols = list(means.columns)
    for i, a in enumerate(cols):
        for b in cols[:i]:
            diff = float(col_means[a] - col_means[b])
            q = abs(diff) / se if se > 0 else math.inf
            p = float(sps.studentized_range.sf(q, k, df_error)) if math.isfinite(q) else 0.0
            out.append(TukeyPair(a, b, diff, q, min(max(p, 0.0), 1.0)))
    return tuple(out)


def tukey_critical_difference(res: AnovaResult, alpha: float = 0.05) -> float:
    """The smallest difference of two condition means that :func:`tukey_within` calls
    significant at ``alpha``: q(1 - alpha; k means, error df) sqrt(MS_error / n), in the
    metric's unit (NaN without error df)."""
    if not res.df_den > 0:
        return math.nan
    q = float(sps.studentized_range.ppf(1.0 - alpha, len(res.means), res.df_den))
    return q * math.sqrt(max(res.ms_error, 0.0) / res.subjects_used)


def rm_anova(
    rows: Iterable[Mapping[str, Any]] | pd.DataFrame | None,
    metric: str,
    conditions: Sequence[str],
    *,
    means: pd.DataFrame | None = None,
) -> AnovaResult | None:
    """One-way rmANOVA of ``metric`` (subject means over successful trials), Tukey if
    significant. ``means`` (subjects x conditions) may be given instead of ``rows``.
    None when fewer than 2 subjects have data in every condition."""
    from statsmodels.stats.anova import AnovaRM  # type: ignore[import-untyped]

    wide = means if means is not None else subject_means(rows if rows is not None else [], metric, conditions)
    wide = wide.dropna(axis=0, how="any")
    n, k = wide.shape
    if n < 2 or k < 2:
        return None
    framed = wide.copy()
    framed.index.name = "subject"
    long = framed.reset_index().melt(id_vars=["subject"], var_name="condition", value_name="y")
    res = AnovaRM(long, "y", "subject", within=["condition"]).fit()
    tab = res.anova_table
    f = float(tab["F Value"].iloc[0])
    df_num = float(tab["Num DF"].iloc[0])
    df_den = float(tab["Den DF"].iloc[0])
    p = float(tab["Pr > F"].iloc[0])
    # MS_error from the two-way decomposition (needed by Tukey)
    y = wide.to_numpy(float)
    grand = y.mean()
    ss_cond = n * float(((y.mean(axis=0) - grand) ** 2).sum())
    ss_subj = k * float(((y.mean(axis=1) - grand) ** 2).sum())
    ss_err = float(((y - grand) ** 2).sum()) - ss_cond - ss_subj
    ms_err = max(ss_err, 0.0) / ((n - 1) * (k - 1))
    scale = float(((y - grand) ** 2).sum()) + float(grand**2) + 1e-300
    if ss_err <= 1e-12 * scale:  # no error variance: F is inf (or undefined without an effect)
        f, p = (math.inf, 0.0) if ss_cond > 1e-12 * scale else (float("nan"), float("nan"))
    tukey = tukey_within(wide, ms_err, df_den) if p < 0.05 else ()
    col_means = {str(c): float(wide[c].mean()) for c in wide.columns}
    col_sems = {str(c): float(wide[c].std(ddof=1) / math.sqrt(n)) for c in wide.columns}
    return AnovaResult(metric, f, df_num, df_den, p, col_means, col_sems, n, ms_err, tukey)


def analyse(rows: Iterable[Mapping[str, Any]] | pd.DataFrame, conditions: Sequence[str]) -> Analysis:
    """Poisson regression of failures and rmANOVA (+ Tukey) of the four metrics."""
    df = _frame(rows)
    conds = tuple(conditions)
    notes: list[str] = []
    poisson = poisson_failures(df, conds)
    if poisson.note:
        notes.append(poisson.note)
    anovas: dict[str, AnovaResult | None] = {}
    for metric in METRIC_NAMES:
        a = rm_anova(df, metric, conds)
        anovas[metric] = a
        if a is None:
            notes.append(f"{metric}: too few subjects with a success in every condition for an rmANOVA")
        elif a.subjects_used < df["subject"].nunique():
            notes.append(
                f"{metric}: {df['subject'].nunique() - a.subjects_used} subject(s) without a success in some "
                f"condition dropped (F({a.df_num:g},{a.df_den:g}))"
            )
    return Analysis(poisson, anovas, conds, tuple(notes))
