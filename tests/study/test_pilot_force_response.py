"""The simulated pilot's response to force, one mechanism at a time, on hand-checked cases
(sim/pilot.py: co-contraction, correction after a reaction time, trust and attention)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.maps import load_map
from drivers.sim import PaperSprings, StylusState
from sim.pilot import ForceResponse, Observation, Pilot, PilotParams, Population, Route, Scene, draw_subjects

QUIET = {"start_delay_s": 0.0, "lapse_rate_per_min": 0.0, "motor_noise": 0.0}


@pytest.fixture(scope="module")
def hallway() -> tuple[Route, Scene]:
    m = load_map("paper_hallway")
    return Route.plan(m), Scene(m)


def make_pilot(hallway: tuple[Route, Scene], **params: float) -> Pilot:
    route, scene = hallway
    m = scene.map
    obs = Observation(m.start.position, np.zeros(2), 0.0, 0)
    # no centring spring: the stylus rests at the centre, so the rendered force is the cue
    return Pilot(PilotParams(**{**QUIET, **params}), route, scene, lambda: obs, np.random.default_rng(0),
                 springs=PaperSprings(centring_stiffness=0.0))  # fmt: skip


def feel(pilot: Pilot, t: float, cue_x: float, cue_z: float = 0.0) -> None:
    pilot.respond_to_force(StylusState(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (cue_x, 0.0, cue_z)))


def test_cocontraction_stiffens_the_hand_on_unexpected_force_and_relaxes_as_it_becomes_expected(hallway) -> None:  # type: ignore[no-untyped-def]
    pilot = make_pilot(hallway, cocontraction_gain=0.5, correction_gain=0.0)
    k = pilot.params.hand_k
    feel(pilot, 0.0, 0.0)
    assert pilot.hand_stiffness == k
    feel(pilot, 0.01, 1.0)  # a 1 N step (the saturation level): surprise 1 N
    # first-order rise to 0.5 with tau 0.07 s over 10 ms: 0.5 (1 - e^(-1/7)) = 0.06656
    assert pilot.stiffening == pytest.approx(0.5 * (1.0 - math.exp(-0.01 / 0.07)), rel=1e-9)
    assert pilot.hand_stiffness == pytest.approx(k * (1.0 + 0.06656), rel=1e-4)
    # the expectation follows the force with tau 1 s: 1 - e^(-0.01)
    assert pilot.expected[0] == pytest.approx(1.0 - math.exp(-0.01), rel=1e-9)
    peak = 0.0
    for i in range(2, 5001):  # the same force for 5 s at 1 kHz
        feel(pilot, i * 0.001 + 0.008, 1.0)
        peak = max(peak, pilot.stiffening)
    assert 0.3 < peak < 0.5  # near the gain while the force is new (the expectation catches up meanwhile)
    assert pilot.stiffening < 0.05  # expected by now: the hand has relaxed
    # a relaxed hand, a plain spring: no stiffening at any force
    spring = make_pilot(hallway, cocontraction_gain=0.0, correction_gain=0.0)
    feel(spring, 0.0, 0.0)
    feel(spring, 0.01, 3.0)
    assert spring.hand_stiffness == spring.params.hand_k


def test_correction_pushes_back_after_the_reaction_time_as_far_as_the_cue_is_distrusted(hallway) -> None:  # type: ignore[no-untyped-def]
    for trust, expected in ((0.0, 1.0), (0.5, 0.5), (1.0, 0.0)):
        pilot = make_pilot(hallway, cocontraction_gain=0.0, correction_gain=1.0, compliance_gain=0.0,
                           trust_initial=trust, correction_delay_s=0.15, correction_build_s=0.2)  # fmt: skip
        feel(pilot, 0.0, 1.0)  # a 1 N cue from t = 0, held
        history = {}
        for i in range(1, 1001):
            t = i * 0.001
            feel(pilot, t, 1.0)
            history[i] = float(pilot.correction[0])
        assert history[149] == 0.0  # nothing before the reaction time
        # then a first-order build-up (tau 0.2 s) towards -(1 - trust) x the cue
        assert history[350] == pytest.approx(-expected * (1.0 - math.exp(-0.2 / 0.2)), abs=0.006)
        assert history[1000] == pytest.approx(-expected * (1.0 - math.exp(-0.85 / 0.2)), abs=0.006)
    # the correction is a force the hand adds: with trust 0 it comes to cancel the cue
    pilot = make_pilot(hallway, cocontraction_gain=0.0, correction_gain=1.0, compliance_gain=0.0, trust_initial=0.0)
    feel(pilot, 0.0, 0.0)
    for i in range(1, 3001):
        feel(pilot, i * 0.001, 1.0)
    assert pilot.correction[0] == pytest.approx(-1.0, abs=1e-4)  # it cancels the cue in the end
    action = pilot.act(StylusState(3.001, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    # at rest at the centre: the hand's spring towards the intent, plus the correction
    k = pilot.hand_stiffness
    assert action.force[0] == pytest.approx(k * float(pilot.intent[0]) + float(pilot.correction[0]), rel=1e-9)


def test_compliance_moves_with_a_trusted_cue_after_the_reaction_time(hallway) -> None:  # type: ignore[no-untyped-def]
    # the voluntary response is (compliance_gain trust - correction_gain (1 - trust)) x the
    # cue of 0.15 s ago, built up with tau 0.2 s; trust is held fixed here (no visual updates)
    # (trust, compliance_gain, the net gain: compliance trust - (1 - trust))
    cases = ((1.0, 0.8, 0.8), (0.5, 0.8, 0.4 - 0.5), (0.0, 1.0, -1.0), (0.5, 1.0, 0.0))
    for trust, compliance, gain in cases:
        pilot = make_pilot(hallway, cocontraction_gain=0.0, correction_gain=1.0, compliance_gain=compliance,
                           trust_initial=trust)  # fmt: skip
        feel(pilot, 0.0, 0.0, 2.0)  # a 2 N cue along device z from t = 0, held
        history = {}
        for i in range(1, 1001):
            feel(pilot, i * 0.001, 0.0, 2.0)
            history[i] = float(pilot.correction[1])
        assert history[149] == 0.0  # nothing before the reaction time
        assert history[1000] == pytest.approx(2.0 * gain * (1.0 - math.exp(-0.85 / 0.2)), abs=0.01)
        assert pilot.correction[0] == 0.0  # only along the cue
    # a fully trusted cue, followed in full (compliance 1): the hand adds the cue again
    pilot = make_pilot(hallway, cocontraction_gain=0.0, compliance_gain=1.0, trust_initial=1.0)
    feel(pilot, 0.0, 0.0, 1.0)
    for i in range(1, 3001):
        feel(pilot, i * 0.001, 0.0, 1.0)
    assert pilot.correction[1] == pytest.approx(1.0, abs=1e-4)
    with pytest.raises(ValueError, match="compliance_gain"):
        ForceResponse(compliance_gain=2.0)


def judge(pilot: Pilot, cue: tuple[float, float], velocity: tuple[float, float], clearance: float) -> None:
    pilot.cue = cue
    v = np.array(velocity)
    pilot.judge_cue(np.array((1.0, 1.0)), v, v, 0.0, clearance)


def test_trust_falls_on_needless_cues_rises_on_warranted_ones_and_distrust_distracts(hallway) -> None:  # type: ignore[no-untyped-def]
    # at (1, 1) in the paper's hallway (heading north): the divider is 1 m east, the north wall 9 m
    pilot = make_pilot(hallway, trust_initial=1.0, trust_loss_per_s=2.0, trust_gain_per_s=0.5,
                       distraction_gain=1.5, distraction_tau_s=0.5)  # fmt: skip
    dt = pilot.update_period
    # flying east at 1 m/s, 0.75 m from the divider: a push west opposes a motion that
    # reaches a surface in 0.75 s (< 3 s): warranted; device x is east at heading 0
    pilot.trust = 0.5
    judge(pilot, (-1.0, 0.0), (0.0, 1.0), 0.75)
    assert pilot.trust == pytest.approx(0.5 + 0.5 * (1.0 - math.exp(-0.5 * dt)), rel=1e-9)
    assert pilot.needless_s == 0.0 and pilot.distraction == 0.0
    # flying north (8.75 m of free way, 8.75 s): a push south explains nothing; nor does a
    # push north while flying east (it does not oppose the motion): needless
    pilot.trust = 1.0
    for _ in range(25):  # 1 s
        judge(pilot, (0.0, 1.0), (1.0, 0.0), 0.75)
    assert pilot.trust == pytest.approx(math.exp(-2.0), rel=1e-9)
    assert pilot.needless_s == pytest.approx(1.0)
    # a needless cue from a distrusted device holds attention: distraction = 1 - trust
    assert pilot.distraction == pytest.approx(1.0 - math.exp(-2.0), rel=1e-9)
    judge(pilot, (0.0, -1.0), (0.0, 1.0), 0.75)  # push north while flying east
    assert pilot.trust == pytest.approx(math.exp(-2.0 - 2.0 * dt), rel=1e-9)
    # a cue below notice_n is not judged; attention returns with tau 0.5 s
    before = pilot.distraction
    judge(pilot, (0.1, 0.0), (1.0, 0.0), 0.75)
    assert pilot.distraction == pytest.approx(before * math.exp(-dt / 0.5), rel=1e-9)
    # inside the pilot's own wall reflex every cue is warranted
    trust = pilot.trust
    judge(pilot, (0.0, 1.0), (1.0, 0.0), 0.2)
    assert pilot.trust > trust


def test_distraction_scales_the_perception_noise(hallway) -> None:  # type: ignore[no-untyped-def]
    a = make_pilot(hallway, distraction_gain=1.5)
    b = make_pilot(hallway, distraction_gain=1.5)
    b.distraction = 1.0
    for pilot in (a, b):
        pilot.rng = np.random.default_rng(7)
        pilot._perceive(0.0)
    # the same draws, 2.5 x the innovation (the first step of the OU noise is the innovation)
    np.testing.assert_allclose(b.noise_p, 2.5 * np.asarray(a.noise_p), rtol=1e-12)


def test_no_force_means_no_response_so_condition_n_is_the_base_pilot(hallway) -> None:  # type: ignore[no-untyped-def]
    pilot = make_pilot(hallway)
    for i in range(500):
        feel(pilot, i * 0.002, 0.0)
    assert pilot.stiffening == 0.0 and pilot.correction == (0.0, 0.0) and pilot.trust == 1.0
    # the population hands every subject the same force response
    fr = ForceResponse(distraction_gain=0.7)
    subjects = draw_subjects(3, 0, Population(force_response=fr))
    assert {s.distraction_gain for s in subjects} == {0.7}
    assert [s.v_pref for s in subjects] == [s.v_pref for s in draw_subjects(3, 0)]  # the base draws are unchanged
    with pytest.raises(ValueError, match=r"ForceResponse\.notice_n"):
        ForceResponse(notice_n=math.nan)
    with pytest.raises(ValueError, match="no field 'grip'"):
        fr.with_updates(grip=1.0)
