"""A small study (2 subjects x 2 trials x 3 conditions) end to end: CLI, table, report."""

from __future__ import annotations

import csv
import gc
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from companion.cli import main
from companion.feedback import Condition
from companion.params import CoreParams
from sim.calibrate import force_population
from sim.pilot import ForceResponse, Population
from sim.study import (
    CALIBRATED_PHYSICS_HZ,
    CALIBRATED_SERVO_HZ,
    LocalExecutor,
    SerialExecutor,
    StudyConfig,
    latin_square,
    physics_substeps,
    run_block,
    run_study,
    run_trial,
    trial_specs,
)
from sim.study_cli import _device_text

SERVO_HZ = CALIBRATED_SERVO_HZ  # the default rates: fast enough for the test suite
PHYSICS_HZ = CALIBRATED_PHYSICS_HZ


def test_latin_square_is_balanced() -> None:
    rows = latin_square(3)
    assert len(rows) == 6 and all(sorted(r) == [0, 1, 2] for r in rows)
    for pos in range(3):  # every condition in every position equally often
        assert sorted(r[pos] for r in rows) == [0, 0, 1, 1, 2, 2]
    pairs = [(r[i], r[i + 1]) for r in rows for i in range(2)]
    assert len(set(pairs)) == 6  # every ordered pair follows once: first-order carry-over balance
    even = latin_square(4)
    assert len(even) == 4 and len({(r[i], r[i + 1]) for r in even for i in range(3)}) == 12


def test_physics_substeps() -> None:
    assert physics_substeps(1000.0) == 1
    assert physics_substeps(25.0, 100.0) == 4
    assert physics_substeps(20.0, 50.0) == 3


def test_cli_small_study_writes_table_and_report(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code = main(["study", "--subjects", "2", "--trials", "2", "--servo-hz", "25", "--min-physics-hz", "200",
                 "--workers", "2", "--out", str(out), "--no-progress", "--seed", "3"])  # fmt: skip
    assert code == 0
    with (out / "trials.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 2 * 3
    assert {r["condition"] for r in rows} == {"N", "PRF", "CBF"}
    for r in rows:
        assert r["outcome"] in ("success", "crash", "timeout")
        assert float(r["t_trial"]) > 0 and float(r["d_total"]) > 0
        if r["outcome"] == "success":
            assert int(r["targets_reached"]) == 5
        if r["condition"] == "N":
            assert float(r["max_force_n"]) == 0.0
    report = (out / "report.md").read_text()
    assert "Fig. 3" in report and "F(2,22)" in report and "| CBF / N |" in report
    # the seven findings, CBF's marked as predictions, and the calibration fit apart from them
    assert "## The paper's findings" in report and report.count("held out (prediction)") == 6
    assert report.count("| calibration conditions |") == 1 and "## Calibration fit" in report
    assert "| base pilot medians: v_pref 1.2, pos_noise_m 0.078 | N |" in report
    assert "- **passivity controller**: off (the paper's rendering, as calibrated)" in report
    assert ("- **CBF device**: p 2 1/s, K_f 1.5 N per m/s^2 (the service's defaults; the paper reports "
            "neither)") in report  # fmt: skip
    for fig in ("fig3_failures.png", "fig4_metrics.png"):
        data = (out / fig).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert (out / "subjects.csv").read_text().count("\n") == 3


def test_the_report_names_a_cbf_device_other_than_the_services() -> None:
    """The paper gives neither p nor K_f; a study flown with other values says so, and
    that its CBF findings are predictions only for a device not chosen by them."""
    changed = _device_text(CoreParams().with_updates(cbf={"p": 4.0}, force={"k_f": 3.0}))
    assert changed == ("p 4 1/s, K_f 3 N per m/s^2 (changed from the service's p 2, K_f 1.5; the paper reports "
                       "neither: CBF's findings are predictions for this device only if it was not chosen by them)")
    assert _device_text(CoreParams()).endswith("(the service's defaults; the paper reports neither)")


def test_cli_study_with_a_changed_force_response_says_it_is_not_calibrated(tmp_path: Path) -> None:
    """``--force-response``: the pilots fly it (trust falls faster, so the report's mean
    trust differs from the published run's), and the report names the change and calls
    no finding a prediction or a calibration fit."""
    common = ["study", "--subjects", "2", "--trials", "1", "--servo-hz", "25", "--min-physics-hz", "200",
              "--workers", "1", "--no-progress", "--seed", "3", "--max-trial-s", "20"]  # fmt: skip
    assert main([*common, "--out", str(tmp_path / "published")]) == 0
    assert main([*common, "--out", str(tmp_path / "changed"), "--force-response", "trust_loss_per_s=4",
                 "--force-response", "compliance_gain=1", "--force-response", "notice_n=0.5"]) == 0  # fmt: skip

    def trust(run: str) -> list[float]:
        with (tmp_path / run / "trials.csv").open() as fh:
            return [float(r["trust_mean"]) for r in csv.DictReader(fh) if r["condition"] == "PRF"]

    assert trust("changed") != trust("published")
    report = (tmp_path / "changed" / "report.md").read_text()
    assert ("- **force response**: changed from the published: trust_loss_per_s 4, compliance_gain 1, "
            "notice_n 0.5 (not calibrated; CBF is not held out)") in report  # fmt: skip
    assert "## Crashes" in report and "no force of 0.5 N or more" in report  # the pilots' own threshold
    assert report.count("| not calibrated (changed response to force) |") == 7
    assert "held out (prediction)" not in report and "| calibration conditions |" not in report
    assert "none of them a prediction." in report
    assert ("changed for this run (not calibrated): trust_loss_per_s 4, compliance_gain 1, notice_n 0.5 | "
            "PRF (against N) |") in report  # fmt: skip
    published = (tmp_path / "published" / "report.md").read_text()
    assert "- **force response**: as published (calibrated on PRF)" in published
    assert "no force of 0.25 N or more" in published


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("hand_k=1", "ForceResponse has no field 'hand_k'"),
        ("compliance_gain=much", "could not convert"),
        ("compliance_gain", "expected NAME=VALUE"),
    ],
)
def test_cli_rejects_a_bad_force_response_change(item: str, message: str) -> None:
    from companion.errors import ConfigError
    from sim.study_cli import force_response_changes

    with pytest.raises(ConfigError, match=f"--force-response '{item}': .*{message}"):
        force_response_changes([item])
    assert force_response_changes(["compliance_gain=0.5", "trust_loss_per_s=2"]) == {
        "compliance_gain": 0.5, "trust_loss_per_s": 2.0
    }


def test_trials_are_reproducible_and_force_moves_the_stylus() -> None:
    cfg = StudyConfig(
        subjects=1, trials=1, conditions=(Condition.CBF,), max_trial_s=20.0,
        servo_hz=SERVO_HZ, min_physics_hz=PHYSICS_HZ,
    )  # fmt: skip
    spec = trial_specs(cfg)[0]
    a, b = run_trial(spec), run_trial(spec)
    assert a.row == b.row
    assert a.row["mean_force_n"] > 0.0  # the CBF rendered a force on the hand


def test_one_kilohertz_path_runs() -> None:
    cfg = StudyConfig(subjects=1, trials=1, conditions=(Condition.PRF,), max_trial_s=3.0, servo_hz=1000.0,
                      min_physics_hz=100.0)  # fmt: skip
    row = run_trial(trial_specs(cfg)[0]).row
    assert row["servo_hz"] == 1000.0 and row["physics_hz"] == 1000.0
    assert row["outcome"] == "timeout" and row["t_trial"] == pytest.approx(3.0, abs=0.01)
    assert row["d_total"] > 0.5


def test_executors_agree() -> None:
    cfg = StudyConfig(
        subjects=1, trials=1, conditions=(Condition.N, Condition.CBF), max_trial_s=8.0,
        servo_hz=SERVO_HZ, min_physics_hz=PHYSICS_HZ,
    )  # fmt: skip
    serial = run_study(cfg, SerialExecutor(), progress=False)
    local = run_study(cfg, progress=False)
    assert serial.rows == local.rows
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.skip("ray is not installed (optional extra)")
    from sim.study import RayExecutor

    ex = RayExecutor(workers=2)
    try:
        remote = run_study(cfg, ex, progress=False)
    finally:
        ex.close()
    assert remote.rows == serial.rows and remote.workers == 2


def _frozen_objects(_: Any) -> int:
    return gc.get_freeze_count()


def test_local_workers_freeze_the_imported_objects_before_any_trial() -> None:
    """The pool's workers move the imported modules out of the collector's reach (a worker
    that did not would report 0 frozen objects), so trials run without re-walking them."""
    ex = LocalExecutor(2)
    try:
        counts = list(ex.run(_frozen_objects, [None] * 4))  # type: ignore[list-item, arg-type]
    finally:
        ex.close()
    assert len(counts) == 4 and min(counts) > 10_000


def _carry_config(carryover: float) -> StudyConfig:
    population = force_population(Population(), {"trust_carryover": carryover})
    return StudyConfig(
        subjects=1, trials=3, conditions=(Condition.PRF,), max_trial_s=12.0,
        servo_hz=SERVO_HZ, min_physics_hz=PHYSICS_HZ, population=population,
    )  # fmt: skip


@pytest.mark.parametrize("carryover", [1.0, 0.5])
def test_trust_is_carried_from_trial_to_trial_within_a_block(carryover: float) -> None:
    """Each trial after a block's first starts at trust_initial + c (T_prev - trust_initial):
    the carried run's trial k equals trial k flown alone from that trust."""
    cfg = _carry_config(carryover)
    rows = run_study(cfg, SerialExecutor(), progress=False).rows
    specs = trial_specs(cfg)
    assert [r["trial"] for r in rows] == [0, 1, 2]
    assert rows[0] == run_trial(specs[0]).row  # the first trial starts at trust_initial (1)
    assert rows[0]["trust_end"] < 1.0  # PRF's cue lowered the trust the next trial inherits
    for k in (1, 2):
        start = 1.0 + carryover * (rows[k - 1]["trust_end"] - 1.0)
        alone = replace(specs[k], pilot=replace(specs[k].pilot, trust_initial=start))
        assert rows[k] == run_trial(alone).row
        assert rows[k] != run_trial(specs[k]).row  # without the carry the trial differs
    # the local pool runs the blocks (in order inside each) and gives the same table
    assert run_study(cfg, progress=False).rows == rows


def test_without_carryover_trials_are_independent() -> None:
    cfg = _carry_config(0.0)
    specs = trial_specs(cfg)
    assert [r.row for r in run_block(specs)] == [run_trial(sp).row for sp in specs]


def test_trust_carryover_is_validated_and_a_block_is_one_subject_and_condition() -> None:
    with pytest.raises(ValueError, match="trust_carryover"):
        ForceResponse(trust_carryover=1.5)
    cfg = StudyConfig(subjects=2, trials=1, conditions=(Condition.PRF,), max_trial_s=2.0)
    with pytest.raises(ValueError, match="one subject's block"):
        run_block(trial_specs(cfg))
