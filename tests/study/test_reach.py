"""sim/reach.py: the pilot family's reach, PRF and CBF side by side at chosen responses to
force (small studies here; the full default list is the README's run)."""

from __future__ import annotations

from dataclasses import replace

import pytest
from conftest import RecordStudies

import sim.reach
from companion.feedback import Condition
from sim.calibrate import base_population, force_population, published_base
from sim.reach import SETTINGS, Reach, grid_settings, main, parse_axis, parse_setting, reach, reach_table
from sim.study import LocalExecutor, StudyConfig, run_study

SMALL = StudyConfig(subjects=3, trials=1, max_trial_s=15.0, population=base_population(published_base()))


def test_a_setting_is_parsed_with_or_without_a_name() -> None:
    assert parse_setting("fast:compliance_gain=1,trust_loss_per_s=0.5") == (
        "fast", {"compliance_gain": 1.0, "trust_loss_per_s": 0.5}
    )
    assert parse_setting("compliance_gain=0.75") == ("compliance_gain=0.75", {"compliance_gain": 0.75})
    assert parse_setting("as published:") == ("as published", {})


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("x:hand_k=1", "ForceResponse has no field 'hand_k'"),
        ("x:compliance_gain=lots", "compliance_gain = 'lots' is not a number"),
        ("x:compliance_gain", "'compliance_gain' is not key=value"),
    ],
)
def test_a_bad_setting_is_named(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_setting(text)


def test_a_grid_is_every_combination_of_its_axes_the_first_slowest() -> None:
    axes = [parse_axis("compliance_gain=0,1"), parse_axis("trust_loss_per_s=0.5,1,2")]
    assert axes[0] == ("compliance_gain", (0.0, 1.0))
    grid = grid_settings(axes)
    assert len(grid) == 6
    assert grid[0] == ("compliance_gain 0 trust_loss_per_s 0.5", {"compliance_gain": 0.0, "trust_loss_per_s": 0.5})
    assert grid[3] == ("compliance_gain 1 trust_loss_per_s 0.5", {"compliance_gain": 1.0, "trust_loss_per_s": 0.5})
    assert grid_settings([]) == [("", {})]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("hand_k=1,2", "ForceResponse has no field 'hand_k'"),
        ("compliance_gain=0,x", "'x' is not a number"),
        ("compliance_gain", "expected key=v1,v2"),
        ("compliance_gain=", "expected key=v1,v2"),
    ],
)
def test_a_bad_axis_is_named(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_axis(text)


def test_an_axis_given_twice_is_refused() -> None:
    with pytest.raises(ValueError, match="given twice"):
        grid_settings([("compliance_gain", (0.0,)), ("compliance_gain", (1.0,))])


def test_the_cli_rejects_a_bad_setting_before_flying(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--setting", "x:no_such=1"])
    assert "ForceResponse has no field 'no_such'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--grid", "compliance_gain=0,1", "--grid", "trust_loss_per_s=fast"])
    assert "'fast' is not a number" in capsys.readouterr().err


def test_the_default_settings_start_at_the_published_point_and_name_real_fields() -> None:
    assert SETTINGS[0] == ("published", {})
    for _, values in SETTINGS:
        parse_setting("x:" + ",".join(f"{k}={v}" for k, v in values.items()))  # every key is a field
    favourable = dict(SETTINGS)["most favourable to CBF"]
    assert favourable["compliance_gain"] == 1.0 and favourable["trust_loss_per_s"] == 0.0


def test_reach_flies_n_once_and_each_setting_as_the_study_would(record_run_study: RecordStudies) -> None:
    """N is flown once; each setting's PRF and CBF rows are those of a study of that
    setting's population (checked against run_study directly); the barrier reaches CBF."""
    flown = record_run_study(sim.reach)
    settings = [("published", {}), ("compliant", {"compliance_gain": 1.0})]
    lines: list[str] = []
    ex = LocalExecutor(1)
    try:
        results = reach(ex, settings, config=SMALL, rectangle_barrier="distance", report=lines.append)
        pop = force_population(SMALL.population, {"compliance_gain": 1.0})
        direct = run_study(replace(SMALL, population=pop, params=flown[0].params), ex, progress=False)
    finally:
        ex.close()
    assert [c.fly_only for c in flown] == [(Condition.N,), (Condition.PRF, Condition.CBF),
                                           (Condition.PRF, Condition.CBF)]  # fmt: skip
    assert all(c.params.cbf.rectangle_barrier == "distance" for c in flown)
    assert flown[2].population.force_response.compliance_gain == 1.0
    assert flown[1].population == SMALL.population
    assert [r.name for r in results] == ["published", "compliant"]
    assert results[1].failures == direct.failures()
    for r in results:
        assert set(r.ratios) == {"prf_vs_n", "cbf_vs_n", "cbf_vs_prf"}
        assert all(0.0 <= t <= 1.0 for t in r.trust.values())
        assert r.prf_loss >= 0.0 and set(r.reproduced) <= {"failures", "cbf_vs_n", "cbf_vs_prf", "prf_vs_n",
                                                           "d_total", "t_trial", "v_avg_t_collision"}  # fmt: skip
    assert lines[0].startswith("  N: ") and len(lines) == 3


def _reach(name: str, prf: int, cbf: int, loss: float, reproduced: tuple[str, ...], **values: float) -> Reach:
    ratios = {"prf_vs_n": "a", "cbf_vs_n": "b", "cbf_vs_prf": "c"}
    return Reach(name, values, {"N": 22, "PRF": prf, "CBF": cbf}, ratios, {"PRF": 0.5, "CBF": 0.9}, loss, reproduced)


def test_the_table_picks_the_lowest_cbf_among_settings_that_fit_prf() -> None:
    """By hand: the published loss is 1.0, so 'b' (1.3) fits and 'c' (1.5) does not; the
    lowest CBF among published and b is b's 12; c reproduces the most findings."""
    results = [
        _reach("published", 25, 20, 1.0, ("failures", "prf_vs_n")),
        _reach("b", 24, 12, 1.3, ("failures",), compliance_gain=1.0),
        _reach("c", 12, 4, 1.5, ("failures", "cbf_vs_n", "cbf_vs_prf"), compliance_gain=1.0, trust_loss_per_s=0.0),
    ]
    lines = reach_table(results)
    assert lines[2].startswith("| published | none | 22 | 25 | 20 |")
    assert "| c | compliance_gain 1, trust_loss_per_s 0 | 22 | 12 | 4 |" in lines[4]
    assert lines[4].endswith("| 1.50 | 3: failures, cbf_vs_n, cbf_vs_prf |")
    summary = "\n".join(lines[-2:])
    assert "within 0.4 of the loss of 'published' (1.00): published, b." in summary
    assert "Their lowest CBF failures: 12 ('b'; the paper: 3)" in summary
    assert "Most findings reproduced: 3 of 7, by 'c' (PRF 12, the paper 25; PRF loss 1.50)" in summary


def test_an_empty_table_has_only_its_header() -> None:
    assert len(reach_table([])) == 2
