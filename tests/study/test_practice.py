"""Practice across a session: the power law on the cruise speed, and the protocol that
flies each block at its place in the subject's order (also when only some conditions fly)."""

from __future__ import annotations

import dataclasses

import pytest

from companion.feedback import Condition
from sim.pilot import PilotParams, practised
from sim.study import StudyConfig, trial_specs


def test_practised_speed_follows_the_power_law_by_hand() -> None:
    base = PilotParams(v_pref=1.2, practice_exponent=0.1)
    # a 24-trial session: the middle is trial 12.5
    assert practised(base, 1, 24).v_pref == pytest.approx(1.2 * (1 / 12.5) ** 0.1)  # 0.932 m/s
    assert practised(base, 1, 24).v_pref == pytest.approx(0.93216, abs=1e-5)
    assert practised(base, 24, 24).v_pref == pytest.approx(1.28089, abs=1e-5)  # 1.2 * 1.92 ** 0.1
    # rising through the session, below v_pref before its middle and above after
    speeds = [practised(base, n, 24).v_pref for n in range(1, 25)]
    assert speeds == sorted(speeds) and speeds[11] < 1.2 < speeds[12]


def test_practice_leaves_the_rest_of_the_subject_alone() -> None:
    base = PilotParams(v_pref=1.1, pos_noise_m=0.09, practice_exponent=0.1)
    later = practised(base, 20, 24)
    assert dataclasses.replace(later, v_pref=base.v_pref) == base
    assert practised(base, 1, 1) == base  # a one-trial session: the middle is that trial
    assert practised(dataclasses.replace(base, practice_exponent=0.0), 1, 24) == dataclasses.replace(
        base, practice_exponent=0.0
    )


@pytest.mark.parametrize("n", [0, 25, -3])
def test_a_trial_outside_the_session_is_refused(n: int) -> None:
    with pytest.raises(ValueError, match="trial_number"):
        practised(PilotParams(), n, 24)


def test_each_block_flies_at_its_place_in_the_subjects_order() -> None:
    specs = trial_specs(StudyConfig(subjects=6, trials=8))
    for s in range(6):
        mine = [t for t in specs if t.subject == s]
        assert [t.block * 8 + t.trial for t in mine] == list(range(24))  # protocol order
        speeds = [t.pilot.v_pref for t in mine]
        assert speeds == sorted(speeds) and speeds[0] < speeds[-1]
    # the Latin square puts each condition first for some subjects and last for others
    first = {t.condition for t in specs if t.block == 0}
    assert first == {Condition.N, Condition.PRF, Condition.CBF}


def test_flying_only_some_conditions_gives_the_full_protocols_trials() -> None:
    full = StudyConfig(subjects=4, trials=3)
    only_n = dataclasses.replace(full, fly_only=(Condition.N,))
    n_specs = trial_specs(only_n)
    assert n_specs == [t for t in trial_specs(full) if t.condition is Condition.N]
    assert {t.block for t in n_specs} == {0, 1, 2}  # not all in block 0


@pytest.mark.parametrize("fly_only", [(), (Condition.CBF,)])
def test_fly_only_must_be_some_of_the_conditions(fly_only: tuple[Condition, ...]) -> None:
    with pytest.raises(ValueError, match="fly_only"):
        StudyConfig(conditions=(Condition.N, Condition.PRF), fly_only=fly_only)
