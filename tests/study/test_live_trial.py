"""The in-process study and the live system (emulator + service over MAVLink) agree.

Same subject, condition and seed: the pilot model, its noise and the control law are the
same; the live path adds MAVSDK, UDP, 50 Hz setpoints and telemetry latency. Both
paths run from the first command to the last target (the live flight brakes on after it).
Stated tolerance: the two paths reach the same targets, their lengths agree within 10 %,
and they lie within 0.25 m of each other on average and 1 m (half the hallway) at worst.
On a quiet machine they agree far better (seen: 0.007 m mean, 0.03 m max); on a loaded
2-core CI host the real-time servo ticks late, the pilot decides at other states, and its
seeded noise is drawn at other moments (seen there: 0.12 m mean, 0.83 m max, lengths
within 1.5 %). The bound is on what the paths share, not on the host's timing.
"""

from __future__ import annotations

from companion.feedback import Condition
from sim.live_trial import compare_paths, run_live_trial
from sim.study import StudyConfig, run_trial, trial_specs


def test_live_trial_follows_the_in_process_path() -> None:
    # the in-process trial at the service's own 1 kHz (the study's default is the calibrated 100 Hz)
    config = StudyConfig(subjects=2, trials=1, conditions=(Condition.CBF,), keep_trajectories=True, servo_hz=1000.0,
                         min_physics_hz=100.0)  # fmt: skip
    spec = trial_specs(config)[0]
    in_process = run_trial(spec)
    live = run_live_trial(spec, timeout_s=150.0)
    assert in_process.trajectory is not None
    comparison = compare_paths(in_process.trajectory.position, live.positions)
    print(comparison, "faults:", live.report.faults, "hand control ended:", live.report.hand_control_ends)
    assert in_process.row["outcome"] == "success"
    assert live.reached == in_process.row["targets_reached"] == 5
    assert not live.crashed
    assert comparison.mean_m < 0.25
    assert comparison.max_m < 1.0
    assert abs(comparison.length_live_m - comparison.length_in_process_m) < 0.1 * comparison.length_in_process_m
