"""The report's crash table, and the force a trial's row records before a crash."""

from __future__ import annotations

import dataclasses

import pandas as pd

from companion.feedback import Condition
from sim.report import crash_anatomy
from sim.study import StudyConfig, run_trial, trial_specs


def _row(
    condition: str, outcome: str, obstacle: str = "", largest: float = 0.0, impact: float = 0.0
) -> dict[str, object]:
    return {"condition": condition, "outcome": outcome, "crash_obstacle": obstacle,
            "pre_crash_force_n": largest, "impact_force_n": impact}  # fmt: skip


def test_the_crash_table_counts_by_hand() -> None:
    df = pd.DataFrame([
        _row("N", "crash", "rectangle central_block"),
        _row("N", "crash", "wall boundary.east_max"),
        _row("N", "success"),
        _row("CBF", "crash", "rectangle central_block", largest=3.3, impact=0.0),  # faded
        _row("CBF", "crash", "rectangle central_block", largest=0.1, impact=0.1),  # never there
        _row("CBF", "crash", "wall boundary.east_max", largest=3.0, impact=2.0),  # pushed through
        _row("CBF", "timeout", largest=9.0, impact=9.0),  # not a crash: not counted
    ])  # fmt: skip
    lines = crash_anatomy(df, ["N", "PRF", "CBF"])
    rows = {line.split(" | ")[0].lstrip("| "): line for line in lines if line.startswith("| ") and "---" not in line}
    assert rows["N"] == "| N | 2 | rectangle central_block 1, wall boundary.east_max 1 | 2 | 2 | 0 |"
    assert rows["PRF"] == "| PRF | 0 | | | | |"
    # CBF: 3 crashes; one without force over the window, two without force at impact;
    # the median of 3.3, 0.1 and 3.0 is 3.0
    assert rows["CBF"] == "| CBF | 3 | rectangle central_block 2, wall boundary.east_max 1 | 1 | 2 | 3 |"


def test_an_older_table_without_the_fields_gives_no_section() -> None:
    df = pd.DataFrame([{"condition": "N", "outcome": "crash", "crash_obstacle": "x"}])
    assert crash_anatomy(df, ["N"]) == []


def test_the_super_ellipse_force_fades_before_impact_where_the_distance_barriers_does_not() -> None:
    """Subject 8's (S9 in the report) third CBF trial, seed 0: the pilot crosses the east lane towards the
    central block's long side. With the paper's super-ellipse the force is at the maximum
    within the last 0.5 s and gone at impact (the barrier's curvature is credited as
    braking once the approach is fast, companion/barriers.py); with the distance barrier
    the same pilot and seed keep a force and reach the end."""
    (spec,) = [t for t in trial_specs(StudyConfig())
               if t.condition is Condition.CBF and t.subject == 8 and t.block == 0 and t.trial == 2]  # fmt: skip
    row = run_trial(spec).row
    assert row["outcome"] == "crash" and row["crash_obstacle"] == "rectangle central_block"
    assert row["pre_crash_force_n"] > 2.5
    assert row["impact_force_n"] < 0.25
    distance = dataclasses.replace(spec, params=spec.params.with_updates(cbf={"rectangle_barrier": "distance"}))
    other = run_trial(distance).row
    assert other["outcome"] == "success"
    assert other["pre_crash_force_n"] == 0.0 and other["impact_force_n"] == 0.0  # no crash: nothing recorded
