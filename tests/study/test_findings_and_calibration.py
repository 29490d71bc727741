"""The findings judge (sim/findings.py) on hand-built analyses, and the calibration
script (sim/calibrate.py) reproducing the parameters published in sim/pilot.py."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from conftest import RecordStudies
from scipy import stats as sps

import sim.calibrate
from companion.feedback import Condition
from sim.calibrate import (
    BASE_GRID,
    FORCE_GRID,
    GridPoint,
    calibrate_base,
    calibrate_force,
    force_loss,
    force_population,
    held_out_failures,
    main,
    points_within,
    published_base,
    published_force,
)
from sim.findings import _PATTERNS as PATTERNS
from sim.findings import PATTERN_ORDERS, held_out_range, judge_findings, necessary_order, order_text
from sim.report import _pattern_lines
from sim.stats import (
    Analysis,
    AnovaResult,
    PoissonResult,
    RateRatio,
    TukeyPair,
    tukey_critical_difference,
    tukey_within,
)
from sim.study import LocalExecutor, StudyConfig, run_study

CONDS = ("N", "PRF", "CBF")


def anova(metric: str, p: float, means: dict[str, float], tukey: tuple[TukeyPair, ...] = ()) -> AnovaResult:
    return AnovaResult(metric, 5.0 if p < 0.05 else 1.0, 2, 22, p, means, dict.fromkeys(means, 0.1), 12, 1.0, tukey)


def the_paper() -> Analysis:
    """The paper's Sec. V as an analysis."""
    poisson = PoissonResult(
        (RateRatio("PRF", "N", 1.07, 0.41, 3.38, 0.77), RateRatio("CBF", "N", 0.18, 0.067, 0.54, 0.0005),
         RateRatio("CBF", "PRF", 0.16, 0.056, 0.46, 0.0009)),
        {"N": 23, "PRF": 25, "CBF": 3}, 12,
    )  # fmt: skip
    d_total = anova("d_total", 0.0013, {"N": 36.0, "PRF": 39.0, "CBF": 36.5},
                    (TukeyPair("PRF", "N", 3.0, 5.0, 0.002), TukeyPair("CBF", "N", 0.5, 0.8, 0.8),
                     TukeyPair("CBF", "PRF", -2.5, 4.5, 0.01)))  # fmt: skip
    t_trial = anova("t_trial", 0.0067, {"N": 33.0, "PRF": 34.0, "CBF": 31.0},
                    (TukeyPair("PRF", "N", 1.0, 1.0, 0.4), TukeyPair("CBF", "N", -2.0, 2.0, 0.1),
                     TukeyPair("CBF", "PRF", -3.0, 4.0, 0.005)))  # fmt: skip
    anovas = {
        "d_total": d_total,
        "t_trial": t_trial,
        "v_avg": anova("v_avg", 0.16, {"N": 1.1, "PRF": 1.1, "CBF": 1.1}),
        "t_collision": anova("t_collision", 0.28, {"N": 0.1, "PRF": 0.1, "CBF": 0.05}),
    }
    return Analysis(poisson, anovas, CONDS)


def test_the_papers_own_numbers_reproduce_every_finding_and_cbf_is_held_out() -> None:
    findings = judge_findings(the_paper())
    assert [f.reproduced for f in findings] == [True] * 7
    assert [f.key for f in findings if not f.held_out] == ["prf_vs_n"]  # the only one without CBF
    assert findings[1].this_run == "0.18 (0.067-0.54), p = 0.0005"


def test_each_finding_fails_on_its_own_miss() -> None:
    paper = the_paper()
    # PRF significantly better than N: the PRF/N finding fails, and only it
    poisson = replace(paper.poisson, ratios=(RateRatio("PRF", "N", 0.4, 0.2, 0.8, 0.01), *paper.poisson.ratios[1:]))
    assert [f.key for f in judge_findings(replace(paper, poisson=poisson)) if not f.reproduced] == ["prf_vs_n"]
    # CBF/PRF only given the other way round (PRF/CBF): inverted, and n.s. fails it
    inverted = (paper.poisson.ratios[0], paper.poisson.ratios[1], RateRatio("PRF", "CBF", 1.5, 0.7, 3.2, 0.3))
    missed = judge_findings(replace(paper, poisson=replace(paper.poisson, ratios=inverted)))
    assert [f.key for f in missed if not f.reproduced] == ["cbf_vs_prf"]
    assert missed[2].this_run.startswith("0.67 (0.31-1.4)")
    # D_total's ANOVA n.s.: the pattern of pairs does not count
    anovas = {**paper.anovas, "d_total": replace(paper.anovas["d_total"], p=0.2)}
    assert [f.key for f in judge_findings(replace(paper, anovas=anovas)) if not f.reproduced] == ["d_total"]
    # V_avg significant: the last finding fails
    anovas = {**paper.anovas, "v_avg": replace(paper.anovas["v_avg"], p=0.01)}
    assert [f.key for f in judge_findings(replace(paper, anovas=anovas)) if not f.reproduced] == ["v_avg_t_collision"]
    # CBF failing as often as N: the count and the CBF/N ratio
    poisson = replace(paper.poisson, failures={"N": 23, "PRF": 25, "CBF": 23},
                      ratios=(paper.poisson.ratios[0], RateRatio("CBF", "N", 1.0, 0.5, 2.0, 0.99),
                              paper.poisson.ratios[2]))  # fmt: skip
    assert [f.key for f in judge_findings(replace(paper, poisson=poisson)) if not f.reproduced] == [
        "failures", "cbf_vs_n"]  # fmt: skip
    with pytest.raises(ValueError, match="missing"):
        judge_findings(replace(paper, conditions=("N", "CBF")))


def test_a_tukey_pattern_orders_the_means_it_needs() -> None:
    """One critical difference H for every pair: a pair that must differ and a pair that
    must not, sharing a condition, order the third (worked by hand)."""
    # T_trial: PRF - CBF > H and |PRF - N| < H give N > PRF - H > CBF; |N - CBF| < H gives N < CBF + H < PRF
    assert PATTERN_ORDERS["t_trial"] == (("CBF", "N"), ("CBF", "PRF"), ("N", "PRF"))
    assert order_text(PATTERN_ORDERS["t_trial"]) == "CBF < N < PRF"
    # D_total: PRF above both, and N vs CBF n.s. orders nothing more
    assert PATTERN_ORDERS["d_total"] == (("CBF", "PRF"), ("N", "PRF"))
    assert order_text(PATTERN_ORDERS["d_total"]) == "CBF < PRF, N < PRF"
    # the n.s. pair shares the lower member: C < A; shares the upper one: B < C
    assert necessary_order([("A", "B", 1)], [("B", "C")]) == (("B", "A"), ("C", "A"))
    assert necessary_order([("A", "B", 1)], [("A", "C")]) == (("B", "A"), ("B", "C"))
    # nothing shared: only the differing pair; two differing pairs chain by transitivity
    assert necessary_order([("A", "B", 1)], [("C", "D")]) == (("B", "A"),)
    assert necessary_order([("A", "B", 1), ("C", "A", 1)], []) == (("A", "C"), ("B", "A"), ("B", "C"))
    assert order_text((("A", "C"), ("B", "A"), ("B", "C"))) == "B < A < C"


def test_the_held_out_condition_gets_the_range_its_mean_would_need() -> None:
    """At a critical difference H, with the other means fixed (worked by hand)."""
    t_trial, d_total = PATTERNS["t_trial"], PATTERNS["d_total"]
    # T_trial: CBF < PRF - H, and within H of N
    assert held_out_range(t_trial, {"N": 34.0, "PRF": 36.0}, 2.4, "CBF") == pytest.approx((31.6, 33.6))
    # PRF already differs from N by more than H: no CBF mean gives the pattern
    assert held_out_range(t_trial, {"N": 34.0, "PRF": 36.5}, 2.4, "CBF") is None
    # D_total: PRF - N = 1.1 < H = 1.3 breaks it whatever CBF does; at H = 1 CBF must lie in (N - 1, PRF - 1)
    assert held_out_range(d_total, {"N": 35.7, "PRF": 36.8}, 1.3, "CBF") is None
    assert held_out_range(d_total, {"N": 35.7, "PRF": 36.8}, 1.0, "CBF") == pytest.approx((34.7, 35.8))
    # bounds that cross: A must exceed B by H and stay within H of C, far below B
    assert held_out_range(((("A", "B", 1),), (("A", "C"),)), {"B": 10.0, "C": 0.0}, 1.0, "A") is None
    assert held_out_range(((("A", "B", 1),), ()), {"B": 10.0}, 1.0, "A") == (11.0, math.inf)


def test_the_critical_difference_is_where_tukey_turns_significant() -> None:
    res = AnovaResult("t_trial", 5.0, 2, 22, 0.01, {"N": 0.0, "PRF": 0.0, "CBF": 0.0}, {}, 12, 1.0)
    h = tukey_critical_difference(res)
    assert h == pytest.approx(3.553 * math.sqrt(1.0 / 12), abs=0.003)  # q(0.95; 3, 22) = 3.553 (tables)
    rng = np.random.default_rng(0)
    base = rng.normal(size=12)
    for step, significant in ((h * 1.001, True), (h * 0.999, False)):
        frame = pd.DataFrame({"N": base, "PRF": base + step, "CBF": base + 0.5 * step})
        pair = next(t for t in tukey_within(frame, 1.0, 22) if {t.a, t.b} == {"N", "PRF"})
        assert pair.significant is significant
    assert math.isnan(tukey_critical_difference(replace(res, df_den=0.0)))


def test_a_missed_pattern_is_told_what_it_needed_of_the_means() -> None:
    paper = the_paper()
    findings = {f.key: f for f in judge_findings(paper)}
    check = findings["t_trial"].check
    assert check is not None and check.order_met and check.held == "CBF"
    assert check.means == {"N": 33.0, "PRF": 34.0, "CBF": 31.0}
    assert findings["cbf_vs_n"].check is None
    assert _pattern_lines(list(findings.values())) == []  # every pattern reproduced: nothing to explain
    # CBF's trials 0.4 s longer than N's, H = 2.4 s: out of reach whatever the spread
    ms_error = 12 * (2.4 / sps.studentized_range.ppf(0.95, 3, 22)) ** 2
    slow = replace(paper.anovas["t_trial"], p=0.1, ms_error=ms_error, means={"N": 34.0, "PRF": 36.0, "CBF": 34.4})
    broken = {f.key: f for f in judge_findings(replace(paper, anovas={**paper.anovas, "t_trial": slow}))}
    check = broken["t_trial"].check
    assert check is not None and not check.order_met and check.critical_difference == pytest.approx(2.4)
    assert check.held_range == pytest.approx((31.6, 33.6))
    assert not broken["t_trial"].reproduced and broken["d_total"].reproduced
    assert _pattern_lines(list(broken.values())) == [
        "- T_trial (this run's means N 34.00, PRF 36.00, CBF 34.40 s): the pattern needs the means in the order "
        "CBF < N < PRF (one Tukey critical difference for every pair), which these break, so no spread of the "
        "data could give it. At this run's critical difference (2.40 s) and N and PRF as they are, CBF's mean "
        "would have to lie between 31.60 and 33.60 s.", ""]  # fmt: skip
    # PRF over N by more than H: no CBF mean would do
    wide = replace(slow, means={"N": 34.0, "PRF": 36.6, "CBF": 33.0})
    lines = _pattern_lines(judge_findings(replace(paper, anovas={**paper.anovas, "t_trial": wide})))
    assert lines[0] == ("- T_trial (this run's means N 34.00, PRF 36.60, CBF 33.00 s): at this run's critical "
                        "difference (2.40 s), no CBF mean would give it: N and PRF already break it.")  # fmt: skip


def test_the_calibration_script_reproduces_the_published_parameters() -> None:
    """Stage 1 on N and stage 2 on PRF, each on the published point and its grid
    neighbours (``--quick``; the full grid's winner is in this set): the published values
    must win again. CBF is never run."""
    ex = LocalExecutor(2)
    lines: list[str] = []
    try:
        base, base_points = calibrate_base(ex, quick=True, report=lines.append)
        force, force_points = calibrate_force(ex, base, quick=True, report=lines.append)
    finally:
        ex.close()
    print("\n".join(lines))
    assert base == published_base()
    assert force == published_force()
    def neighbours(grid: dict[str, tuple[float, ...]], published: dict[str, float]) -> int:
        return sum((grid[k].index(v) > 0) + (grid[k].index(v) < len(grid[k]) - 1) for k, v in published.items())

    assert len(base_points) == 1 + neighbours(BASE_GRID, published_base())
    assert len(force_points) == 1 + neighbours(FORCE_GRID, published_force())
    # the published point's own numbers: near the paper's 23 (N) and 25 (PRF) failures
    assert base_points[0].values == published_base() and base_points[0].loss <= 2.0
    assert force_points[0].summary.startswith("PRF failures ")
    assert int(force_points[0].summary.split(";")[0].split()[-1]) in range(20, 31)


def test_force_loss_counts_each_missed_metric() -> None:
    rows = []
    for s in range(4):
        for cond, d in (("N", 30.0), ("PRF", 33.0)):
            for k in range(3):
                failed = cond == "PRF" and k == 0 and s < 2
                rows.append({"subject": s, "condition": cond, "block": 0, "trial": k, "failed": failed,
                             "outcome": "crash" if failed else "success", "d_total": d + 0.1 * k + 0.05 * s,
                             "t_trial": 30.0 + 0.1 * k, "v_avg": 1.0 + 0.01 * k, "t_collision": 0.01 * (k + s),
                             "targets_reached": 5})  # fmt: skip
    loss, summary = force_loss(rows)
    assert summary.startswith("PRF failures 2;")
    assert "d_total +3" in summary and "miss" not in summary.split(";")[1]
    assert loss == pytest.approx(abs(2 - 25) / 5.0)


def test_the_held_out_spread_flies_cbf_at_each_point_after_the_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    """``--held-out``: one CBF count per stage-2 point, each the CBF failures of that
    point's population (checked against a study run directly); small studies here."""
    monkeypatch.setattr(
        sim.calibrate, "_config",
        lambda pop, conds, seed: StudyConfig(subjects=2, trials=1, population=pop, seed=seed, fly_only=conds,
                                             max_trial_s=15.0),
    )  # fmt: skip
    points = [GridPoint({"compliance_gain": c, "distraction_gain": 3.0}, 1.0, "") for c in (0.0, 1.0)]
    lines: list[str] = []
    ex = LocalExecutor(1)
    try:
        spread = held_out_failures(ex, published_base(), points, report=lines.append)
        pop = force_population(sim.calibrate.base_population(published_base()), points[1].values)
        direct = run_study(StudyConfig(subjects=2, trials=1, population=pop, max_trial_s=15.0,
                                       fly_only=(Condition.CBF,)), ex, progress=False)  # fmt: skip
    finally:
        ex.close()
    assert [gp for gp, _ in spread] == points
    assert all(0 <= f <= 2 for _, f in spread)
    assert spread[1][1] == direct.failures()["CBF"]
    assert len(lines) == 2 and all("held out" in line and "CBF failures" in line for line in lines)


def _fly_small_and_record(
    monkeypatch: pytest.MonkeyPatch, record: RecordStudies, small: StudyConfig
) -> list[StudyConfig]:
    """Make the calibration fly ``small`` studies (its population, seed and conditions
    kept) and return the list that will hold every config it flies, in order."""
    monkeypatch.setattr(
        sim.calibrate, "_config",
        lambda pop, conds, seed: replace(small, population=pop, seed=seed, fly_only=conds),
    )  # fmt: skip
    return record(sim.calibrate)


def test_the_held_out_spread_can_fly_the_distance_barrier(
    monkeypatch: pytest.MonkeyPatch, record_run_study: RecordStudies
) -> None:
    """``--held-out --rectangle-barrier distance``: the same CBF runs with the box barrier
    replaced, and nothing else (the configs flown are captured; small studies here)."""
    flown = _fly_small_and_record(monkeypatch, record_run_study, StudyConfig(subjects=2, trials=1, max_trial_s=15.0))
    point = GridPoint({"compliance_gain": 1.0, "distraction_gain": 3.0}, 1.0, "")
    ex = LocalExecutor(1)
    try:
        held_out_failures(ex, published_base(), [point], report=lambda _: None)
        ((gp, fails),) = held_out_failures(ex, published_base(), [point], rectangle_barrier="distance",
                                           report=lambda _: None)  # fmt: skip
    finally:
        ex.close()
    paper, distance = flown
    assert paper.params.cbf.rectangle_barrier == "super_ellipse"
    assert distance.params.cbf.rectangle_barrier == "distance"
    assert replace(distance, params=paper.params) == paper  # nothing else differs
    assert gp == point and 0 <= fails <= 2


def test_the_held_out_spread_needs_stage_two(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--stage", "base", "--held-out"])
    assert "--held-out needs stage 2" in capsys.readouterr().err


def test_stage_two_can_hold_the_trust_carryover(
    monkeypatch: pytest.MonkeyPatch, record_run_study: RecordStudies
) -> None:
    """``--trust-carryover C`` (a diagnosis): every stage-2 and held-out population carries
    trust at C and the grid is otherwise the same; small studies here, the configs captured."""
    flown = _fly_small_and_record(monkeypatch, record_run_study, StudyConfig(subjects=1, trials=2, max_trial_s=8.0))
    monkeypatch.setattr(sim.calibrate, "FORCE_GRID", {"compliance_gain": (0.25,), "distraction_gain": (3.0,)})
    ex = LocalExecutor(1)
    try:
        _, points = calibrate_force(ex, published_base(), report=lambda _: None, fixed={"trust_carryover": 1.0})
        held_out_failures(ex, published_base(), points, report=lambda _: None, fixed={"trust_carryover": 1.0})
    finally:
        ex.close()
    assert len(flown) == 3  # N, PRF at the one grid point, CBF after it
    assert all(c.population.force_response.trust_carryover == 1.0 for c in flown)


def test_a_bad_trust_carryover_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--stage", "force", "--trust-carryover", "1.5"])
    assert "--trust-carryover must be in [0, 1], got 1.5" in capsys.readouterr().err


def test_the_held_out_runs_can_keep_to_the_points_near_the_best_loss(capsys: pytest.CaptureFixture[str]) -> None:
    """``--held-out-within LOSS``: only the points within LOSS of the best, in grid order."""
    points = [GridPoint({"compliance_gain": c}, loss, "") for c, loss in ((0.0, 1.6), (0.5, 0.6), (1.0, 1.0))]
    assert points_within(points, 0.4) == [points[1], points[2]]
    assert points_within(points, 0.0) == [points[1]]
    # 0.6 + 0.4 lands on 1.0 only up to rounding; a loss of exactly 1.0 is within it
    assert points_within([GridPoint({}, 3 / 5, ""), GridPoint({}, 1.0, "")], 0.4)[1].loss == 1.0
    assert points_within(points, float("inf")) == points
    with pytest.raises(SystemExit):
        main(["--stage", "force", "--held-out", "--held-out-within", "-1"])
    assert "--held-out-within must be a loss >= 0, got -1" in capsys.readouterr().err
