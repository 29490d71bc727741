"""Statistics against hand-computed values.

rmANOVA data set (4 subjects x 3 conditions), by hand::

    s1: 2 4 7   s2: 3 5 6   s3: 1 4 5   s4: 2 3 6
    grand mean 4; condition means 2, 4, 6 -> SS_cond = 4 * (4 + 0 + 4) = 32
    subject means 13/3, 14/3, 10/3, 11/3 -> SS_subj = 3 * (1/9 + 4/9 + 4/9 + 1/9) = 10/3
    SS_total = 13 + 6 + 10 + 9 = 38 -> SS_err = 38 - 32 - 10/3 = 8/3
    F = (32 / 2) / ((8/3) / 6) = 36 with df (2, 6)
    Tukey: SE = sqrt(MS_err / n) = sqrt((4/9) / 4) = 1/3; q = |diff| / SE = 6, 12, 6

Poisson regression with subject fixed effects: in the log-linear model the condition
totals are sufficient, so the rate ratio of conditions a and b is total_a / total_b and
the Wald s.e. of its log is sqrt(1/total_a + 1/total_b) (delta method on the margins).
With the paper's totals N 23, PRF 25, CBF 3: CBF/N = 3/23 = 0.1304, 95 % CI
exp(log(3/23) -+ 1.96 sqrt(1/3 + 1/23)) = 0.0390 .. 0.436.
"""

from __future__ import annotations

import math

import pandas as pd
import pytest
from scipy import stats as sps

from sim.stats import analyse, failure_table, poisson_failures, rm_anova, tukey_within

DATA = {"A": [2, 4, 7], "B": [3, 5, 6], "C": [1, 4, 5], "D": [2, 3, 6]}


def rows_from_means() -> list[dict[str, object]]:
    rows = []
    for s, (subject, values) in enumerate(DATA.items()):
        del subject
        for c, v in zip(("N", "PRF", "CBF"), values, strict=True):
            rows.append({"subject": s, "condition": c, "trial": 0, "outcome": "success", "failed": False,
                         "d_total": float(v), "t_trial": float(v), "v_avg": float(v), "t_collision": float(v)})
    return rows


def test_rm_anova_hand_computed() -> None:
    res = rm_anova(rows_from_means(), "d_total", ["N", "PRF", "CBF"])
    assert res is not None
    assert res.f == pytest.approx(36.0)
    assert (res.df_num, res.df_den) == (2.0, 6.0)
    assert res.p == pytest.approx(float(sps.f.sf(36.0, 2, 6)))
    assert res.ms_error == pytest.approx(4.0 / 9.0)
    assert res.means == pytest.approx({"N": 2.0, "PRF": 4.0, "CBF": 6.0})
    q = {(t.a, t.b): t.q for t in res.tukey}
    assert q[("PRF", "N")] == pytest.approx(6.0)
    assert q[("CBF", "N")] == pytest.approx(12.0)
    assert q[("CBF", "PRF")] == pytest.approx(6.0)
    for t in res.tukey:
        assert t.p == pytest.approx(float(sps.studentized_range.sf(t.q, 3, 6)))
        assert t.significant


def test_rm_anova_ignores_failed_trials_and_drops_incomplete_subjects() -> None:
    rows = rows_from_means()
    rows.append({"subject": 0, "condition": "N", "trial": 1, "outcome": "crash", "failed": True,
                 "d_total": 100.0, "t_trial": 100.0, "v_avg": 100.0, "t_collision": 100.0})
    rows.append({"subject": 9, "condition": "N", "trial": 0, "outcome": "success", "failed": False,
                 "d_total": 50.0, "t_trial": 50.0, "v_avg": 50.0, "t_collision": 50.0})
    res = rm_anova(rows, "t_trial", ["N", "PRF", "CBF"])
    assert res is not None and res.subjects_used == 4 and res.f == pytest.approx(36.0)


def test_tukey_within_without_error_variance() -> None:
    wide = pd.DataFrame({"a": [1.0, 2.0], "b": [2.0, 3.0]})
    (pair,) = tukey_within(wide, 0.0, 1.0)
    assert pair.diff == pytest.approx(1.0) and math.isinf(pair.q) and pair.p == 0.0


def paper_rows() -> list[dict[str, object]]:
    """The paper's totals (23, 25, 3 of 96) spread over 12 subjects x 8 trials."""
    per_subject = {
        "N": [5, 4, 3, 3, 2, 2, 1, 1, 1, 1, 0, 0],
        "PRF": [4, 4, 3, 3, 3, 2, 2, 1, 1, 1, 1, 0],
        "CBF": [1, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 0],
    }
    rows = []
    for c, counts in per_subject.items():
        for s, k in enumerate(counts):
            for t in range(8):
                rows.append({"subject": s, "condition": c, "trial": t, "failed": t < k,
                             "outcome": "crash" if t < k else "success"})
    return rows


def test_poisson_rate_ratios_hand_computed() -> None:
    res = poisson_failures(paper_rows(), ["N", "PRF", "CBF"])
    assert dict(res.failures) == {"N": 23, "PRF": 25, "CBF": 3}
    assert res.subjects_used == 11  # the subject without failures is dropped
    z = float(sps.norm.ppf(0.975))
    for (a, b), (na, nb) in {("CBF", "N"): (3, 23), ("CBF", "PRF"): (3, 25), ("PRF", "N"): (25, 23)}.items():
        rr = res.get(a, b)
        assert rr is not None
        se = math.sqrt(1 / na + 1 / nb)
        assert rr.ratio == pytest.approx(na / nb, rel=1e-5)
        assert rr.ci_low == pytest.approx(na / nb * math.exp(-z * se), rel=1e-4)
        assert rr.ci_high == pytest.approx(na / nb * math.exp(z * se), rel=1e-4)
        assert rr.p == pytest.approx(2 * sps.norm.sf(abs(math.log(na / nb)) / se), rel=1e-3)
    cbf_n = res.get("CBF", "N")
    assert cbf_n is not None
    assert cbf_n.ci_low == pytest.approx(0.0390, abs=5e-4) and cbf_n.ci_high == pytest.approx(0.436, abs=2e-3)
    assert cbf_n.p < 0.001


def test_poisson_with_a_condition_without_failures() -> None:
    rows = [r for r in paper_rows() if r["condition"] != "CBF"]
    rows += [{"subject": s, "condition": "CBF", "trial": 0, "failed": False, "outcome": "success"} for s in range(12)]
    res = poisson_failures(rows, ["N", "PRF", "CBF"])
    rr = res.get("CBF", "N")
    assert rr is not None and rr.ratio == 0.0 and math.isnan(rr.p)
    assert res.note


def test_failure_table_fills_missing_cells() -> None:
    rows = [{"subject": 0, "condition": "N", "failed": True}, {"subject": 1, "condition": "CBF", "failed": False}]
    table = failure_table(rows, ["N", "CBF"])
    assert len(table) == 4
    assert int(table["failures"].sum()) == 1 and int(table["trials"].sum()) == 2


def test_analyse_runs_all_metrics() -> None:
    res = analyse(rows_from_means(), ["N", "PRF", "CBF"])
    assert set(res.anovas) == {"d_total", "t_trial", "v_avg", "t_collision"}
    for a in res.anovas.values():
        assert a is not None and a.f == pytest.approx(36.0)
