"""Metric functions on hand-made trajectories (values computed by hand)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.metrics import (
    Trajectory,
    average_speed,
    collision_time,
    compute_metrics,
    total_distance,
    trial_start,
)


def square_trajectory() -> Trajectory:
    """A 2 m x 2 m square at 1 m/s, sampled every 0.5 s (8 s, 17 samples)."""
    t = np.arange(17) * 0.5
    s = t * 1.0  # arc length
    pos = np.zeros((17, 2))
    vel = np.zeros((17, 2))
    for i, si in enumerate(s):
        side, r = divmod(si, 2.0)
        side = int(side) % 4
        if si >= 8.0:
            side, r = 3, 2.0
        corners = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)]
        dirs = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]
        c, d = corners[side], dirs[side]
        pos[i] = (c[0] + d[0] * r, c[1] + d[1] * r)
        vel[i] = d
    contact = np.zeros(17, dtype=bool)
    contact[4:7] = True  # in contact from t = 2.0 to t = 3.5 (sample-and-hold: 1.5 s)
    return Trajectory(t, pos, vel, contact)


def test_total_distance_of_the_square_is_its_perimeter() -> None:
    assert total_distance(square_trajectory().position) == pytest.approx(8.0)


def test_total_distance_of_a_diagonal_and_of_too_few_points() -> None:
    assert total_distance(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0]])) == pytest.approx(5.0)
    assert total_distance(np.array([[1.0, 1.0]])) == 0.0


def test_average_speed_constant_and_ramp() -> None:
    tr = square_trajectory()
    assert average_speed(tr.t, tr.velocity) == pytest.approx(1.0)
    # speed ramps 0 -> 2 m/s linearly over 4 s: mean 1 m/s
    t = np.linspace(0.0, 4.0, 9)
    v = np.stack([t / 2.0, np.zeros_like(t)], axis=1)
    assert average_speed(t, v) == pytest.approx(1.0)
    # a 3-4-5 velocity: speed 5
    assert average_speed(np.array([0.0, 1.0]), np.array([[3.0, 4.0], [3.0, 4.0]])) == pytest.approx(5.0)


def test_collision_time_from_flags_and_from_clock() -> None:
    tr = square_trajectory()
    assert collision_time(tr.t, tr.in_contact) == pytest.approx(1.5)
    clock = np.array([0.0, 0.0, 0.25, 0.9, 1.2])
    assert collision_time(np.arange(5.0), np.zeros(5, dtype=bool), clock) == pytest.approx(1.2)


def test_trial_start_is_the_first_nonzero_command() -> None:
    t = np.array([0.0, 0.1, 0.2, 0.3])
    assert trial_start(t, np.array([0.0, 0.0, 0.4, 0.0])) == pytest.approx(0.2)
    assert trial_start(t, np.zeros(4)) is None


def test_compute_metrics_windows_the_trial() -> None:
    tr = square_trajectory()
    m = compute_metrics(tr, 2.0, 6.0, "success", 5)
    assert m.d_total == pytest.approx(4.0)  # half the perimeter
    assert m.t_trial == pytest.approx(4.0)
    assert m.v_avg == pytest.approx(1.0)
    assert m.t_collision == pytest.approx(1.5)
    assert not m.failed and m.outcome == "success" and m.targets_reached == 5
    crash = compute_metrics(tr, 0.0, 1.0, "crash", 0)
    assert crash.failed and crash.d_total == pytest.approx(1.0)
    with pytest.raises(ValueError):
        compute_metrics(tr, 0.0, 1.0, "lost", 0)


def test_trajectory_validation() -> None:
    with pytest.raises(ValueError):
        Trajectory(np.zeros(3), np.zeros((2, 2)), np.zeros((3, 2)), np.zeros(3, dtype=bool))
    with pytest.raises(ValueError):
        Trajectory(np.array([0.0, 2.0, 1.0]), np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3, dtype=bool))
    assert math.isclose(total_distance(np.zeros((0, 2))), 0.0)
