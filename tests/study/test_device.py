"""sim/device.py: the held-out CBF prediction over the CBF's own p and K_f (small studies
here; the full default grid is the README's run)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest
from conftest import RecordStudies

import sim.device
from companion.errors import ConfigError
from companion.feedback import Condition
from sim.calibrate import base_population, published_base
from sim.device import K_F_VALUES, P_VALUES, DevicePoint, device_sweep, device_table, main, parse_values
from sim.findings import judge_findings
from sim.stats import analyse
from sim.study import LocalExecutor, StudyConfig, run_study

SMALL = StudyConfig(subjects=3, trials=1, max_trial_s=15.0, population=base_population(published_base()))


def test_values_are_parsed_and_bad_ones_named() -> None:
    assert parse_values("1,2.5, 4", "--p") == (1.0, 2.5, 4.0)
    with pytest.raises(ValueError, match=r"--p: 'x' is not a number"):
        parse_values("1,x", "--p")
    for bad in ("0", "-1", "nan", "inf"):
        with pytest.raises(ValueError, match=rf"--k-f: '{bad}' must be a finite number above 0"):
            parse_values(f"1,{bad}", "--k-f")


def test_the_default_grid_holds_the_services_own_device() -> None:
    """The study's default device (the service's p and K_f) is a point of the grid."""
    assert SMALL.params.cbf.p in P_VALUES and SMALL.params.force.k_f in K_F_VALUES
    assert tuple(sorted(P_VALUES)) == P_VALUES and tuple(sorted(K_F_VALUES)) == K_F_VALUES


def test_the_sweep_flies_n_and_prf_once_and_cbf_per_device(record_run_study: RecordStudies) -> None:
    """N and PRF are flown once with the study's own device; each point flies CBF alone
    with its p, K_f and barrier, and its CBF rows are those of a full study of that
    device (checked against run_study directly)."""
    flown = record_run_study(sim.device)
    lines: list[str] = []
    ex = LocalExecutor(1)
    try:
        points = device_sweep(ex, (2.0, 4.0), (3.0,), rectangle_barriers=("distance",), config=SMALL,
                              report=lines.append)  # fmt: skip
        direct = run_study(replace(SMALL, params=flown[2].params), ex, progress=False)
    finally:
        ex.close()
    assert [c.fly_only for c in flown] == [(Condition.N, Condition.PRF), (Condition.CBF,), (Condition.CBF,)]
    assert flown[0].params == SMALL.params
    assert [(c.params.cbf.p, c.params.force.k_f, c.params.cbf.rectangle_barrier) for c in flown[1:]] == [
        (2.0, 3.0, "distance"), (4.0, 3.0, "distance")]  # fmt: skip
    assert all(c.population == SMALL.population for c in flown)
    assert [(d.rectangle_barrier, d.p, d.k_f) for d in points] == [("distance", 2.0, 3.0), ("distance", 4.0, 3.0)]
    assert points[1].failures == direct.failures()
    direct_cbf = [r for r in direct.rows if r["condition"] == "CBF"]
    assert points[1].cue_s == pytest.approx(sum(r["cue_judged_s"] for r in direct_cbf) / len(direct_cbf))
    for d in points:
        assert set(d.ratios) == {"cbf_vs_n", "cbf_vs_prf"}
        assert 0 <= d.silent_crashes <= d.failures["CBF"] and d.cue_s >= 0.0
    notice = SMALL.population.force_response.notice_n
    assert points[1].silent_crashes == sum(float(r["impact_force_n"]) < notice for r in direct_cbf if r["failed"])
    direct_findings = judge_findings(analyse(direct.rows, ["N", "PRF", "CBF"]))
    assert points[1].order_broken == tuple(f.key for f in direct_findings if f.check and not f.check.order_met)
    t_check = next(f.check for f in direct_findings if f.key == "t_trial")  # None: 15 s trials, no successes
    assert points[1].t_trial_needed == (t_check.held_range if t_check else None)
    assert points[1].reproduced == tuple(f.key for f in direct_findings if f.reproduced)
    assert lines[0].startswith("  N: ") and len(lines) == 3


def test_a_faster_cbf_pilot_is_a_what_if_on_cbf_alone(record_run_study: RecordStudies) -> None:
    """--cbf-speed: the CBF trials fly the same subjects with v_pref's median x F (each
    subject x F: the same draws); N and PRF keep the calibrated pilots."""
    flown = record_run_study(sim.device)
    ex = LocalExecutor(1)
    try:
        points = device_sweep(ex, (2.0,), (1.5,), cbf_speeds=(1.0, 1.1), config=SMALL, report=lambda _: None)
    finally:
        ex.close()
    median, sigma = SMALL.population.v_pref
    assert flown[0].population == SMALL.population and flown[1].population == SMALL.population
    assert flown[2].population.v_pref == pytest.approx((median * 1.1, sigma))
    assert flown[2].population.force_response == SMALL.population.force_response
    assert [d.cbf_speed for d in points] == [1.0, 1.1]
    with pytest.raises(ValueError, match=r"cbf_speeds: 0\.0 must be a finite number above 0"):
        device_sweep(ex, (2.0,), (1.5,), cbf_speeds=(0.0,), config=SMALL)


def test_a_bad_device_is_refused_before_anything_flies(monkeypatch: pytest.MonkeyPatch) -> None:
    def never(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("flew a study")

    monkeypatch.setattr(sim.device, "run_study", never)
    with pytest.raises(ConfigError, match=r"cbf\.p"):
        device_sweep(LocalExecutor(1), (2.0, -1.0), (1.5,), config=SMALL)
    with pytest.raises(ConfigError, match=r"cbf\.rectangle_barrier: 'ellipse' is not one of"):
        device_sweep(LocalExecutor(1), (2.0,), (1.5,), rectangle_barriers=("ellipse",), config=SMALL)


def _point(barrier: str, p: float, k_f: float, cbf: int, reproduced: tuple[str, ...]) -> DevicePoint:
    return DevicePoint(rectangle_barrier=barrier, p=p, k_f=k_f, failures={"N": 22, "PRF": 28, "CBF": cbf},
                       ratios={"cbf_vs_n": "r", "cbf_vs_prf": "q"}, reproduced=reproduced, cue_s=2.25,
                       silent_crashes=1, d_total_m=35.64, t_trial_s=34.06)  # fmt: skip


def test_the_table_names_the_range_the_best_device_and_what_none_reproduces() -> None:
    points = [
        replace(_point("super_ellipse", 1.0, 1.5, 50, ("prf_vs_n",)), order_broken=("d_total",)),
        _point("super_ellipse", 4.0, 3.0, 8, ("failures", "cbf_vs_n", "cbf_vs_prf", "prf_vs_n", "d_total")),
        _point("distance", 2.0, 1.5, 6, ("failures", "cbf_vs_prf", "prf_vs_n")),
    ]
    points[1] = replace(points[1], t_trial_needed=(31.6, 33.6), t_trial_cbf_s=34.03)
    points[2] = replace(points[2], t_trial_needed=(-math.inf, 33.1), t_trial_cbf_s=34.0)
    lines = device_table(points)
    assert lines[2] == "| super_ellipse | 1 | 1.5 | 1 | 50 | r | q | 2.2 | 1 | 35.6 | 34.1 | nan: none | 1: prf_vs_n |"
    assert "| 34.1 | 34.03: 31.60-33.60 | 5: failures," in lines[3] and "| 34.00: < 33.10 | 3:" in lines[4]
    assert "CBF: 6 to 50 over these devices (the paper: 3); fewest at distance p 2 K_f 1.5." in lines[-4]
    assert lines[-3] == ("- Most findings reproduced: 5 of 7, at super_ellipse p 4 K_f 3. "
                         "Never reproduced here: t_trial, v_avg_t_collision.")  # fmt: skip
    assert lines[-2:] == [
        "- d_total: its pattern needs the condition means in the order CBF < PRF, N < PRF (one Tukey critical "
        "difference for every pair); kept at 2 of 3 devices.",
        "- t_trial: its pattern needs the condition means in the order CBF < N < PRF (one Tukey critical "
        "difference for every pair); kept at 3 of 3 devices."]  # fmt: skip
    assert device_table([]) == lines[:2]
    faster = device_table([replace(points[2], cbf_speed=1.03)])
    assert "| distance | 2 | 1.5 | 1.03 | 6 |" in faster[2]
    assert "fewest at distance p 2 K_f 1.5, CBF's pilots x1.03 faster (what-if)." in faster[-4]


def test_the_cli_rejects_bad_values_before_flying(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--p", "2,fast"])
    assert "--p: 'fast' is not a number" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--rectangle-barrier", "super_ellipse,box"])
    assert "'box' is not one of" in capsys.readouterr().err
