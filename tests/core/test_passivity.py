"""The device port's passivity observer and controller, the latency rule and the coupling
damper (companion.passivity), on hand-checked cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.passivity import COUPLING_FADE_N, PortPassivity, coupling_force, latency_gain, observed_energy


def test_observer_sums_force_times_velocity() -> None:
    port = PortPassivity(enabled=False, reservoir_j=None)
    port.step((1.0, 0.0, 0.0), (0.2, 0.0, 0.0), 0.001)  # 1 N held from 0.2 m/s for 1 ms
    port.step((-1.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.001)  # then -1 N from 0.1 m/s
    assert port.energy_j == pytest.approx(2e-4 - 1e-4)
    forces = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    velocities = np.array([[0.2, 0.0, 0.0], [0.1, 0.0, 0.0]])
    assert observed_energy(forces, velocities, 0.001) == pytest.approx([2e-4, 1e-4])


def test_controller_damps_exactly_the_excess() -> None:
    # E = 0, a force of 1 N along a velocity of 0.1 m/s would put 1e-4 J into the hand in 1 ms:
    # alpha = 1e-4 / (0.1^2 * 1e-3) = 10 N s/m, and F - alpha v = 0
    port = PortPassivity(max_damping=20.0, reservoir_j=None)
    out = port.step((1.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.001)
    assert port.alpha == pytest.approx(10.0)
    assert out == pytest.approx((0.0, 0.0, 0.0))
    assert port.dissipated_j == pytest.approx(1e-4)


def test_controller_damping_beyond_the_push_is_capped() -> None:
    port = PortPassivity(max_damping=5.0, reservoir_j=None)
    port.step((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.001)
    # the device applied 5 N where 0 was asked: 5e-4 J went into the hand; to take it back
    # in one step would need 50 N s/m, the cap allows 5 (there is no push to cancel)
    out = port.step((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.001, applied=(5.0, 0.0, 0.0))
    assert port.max_energy_j == pytest.approx(5e-4)
    assert port.alpha == 5.0
    assert out == pytest.approx((-0.5, 0.0, 0.0))
    assert port.energy_j == pytest.approx(5e-4 - 0.5 * 0.1 * 0.001)


def test_controller_never_grows_the_force_from_a_passive_state() -> None:
    port = PortPassivity(max_damping=0.0, reservoir_j=None)
    out = port.step((1.0, 1.0, 0.0), (0.001, 0.0, 0.0), 0.001)  # slow: alpha = 1000 N s/m
    assert port.alpha == pytest.approx(1000.0)
    assert out == pytest.approx((0.0, 1.0, 0.0))  # the push along v cancelled, the rest kept
    assert port.energy_j <= 1e-18


def test_controller_leaves_a_passive_force_alone() -> None:
    port = PortPassivity(reservoir_j=None)
    out = port.step((-1.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.001)  # opposes the motion: absorbs
    assert out == (-1.0, 0.0, 0.0)
    assert port.alpha == 0.0


def test_observer_books_what_the_device_applied() -> None:
    port = PortPassivity(enabled=False, reservoir_j=None)
    port.step((3.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.001)  # asked 3 N from 0.1 m/s: 3e-4 J booked
    # the device saturated it to 1 N: the port did 1 N * 0.1 m/s * 1 ms, a third of that
    port.step((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.001, applied=(1.0, 0.0, 0.0))
    assert port.energy_j == pytest.approx(1e-4)


def test_reservoir_floors_the_energy() -> None:
    port = PortPassivity(enabled=False, reservoir_j=0.01)
    for _ in range(1000):  # the hand pushes 1 N against 0.1 m/s for 1 s: 0.1 J absorbed
        port.step((-1.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.001)
    assert port.energy_j == pytest.approx(-0.01)


def test_an_active_force_is_held_passive() -> None:
    """A negative damper (F = +2 v) on a stylus oscillating at 5 Hz, 2 cm: it would put
    energy in every cycle; observed without the controller, held at E <= 0 with it."""
    dt = 0.001
    t = np.arange(0.0, 2.0, dt)
    v = 0.02 * 2 * math.pi * 5 * np.cos(2 * math.pi * 5 * t)
    for enabled, check in ((False, lambda e: e > 0.01), (True, lambda e: e <= 1e-12)):
        port = PortPassivity(max_damping=50.0, reservoir_j=None, enabled=enabled)
        worst = -math.inf
        for vk in v:
            vel = (float(vk), 0.0, 0.0)
            port.step((2.0 * vel[0], 0.0, 0.0), vel, dt)
            worst = max(worst, port.energy_j)
        assert check(worst), (enabled, worst)


def test_latency_gain_hand_checked() -> None:
    # 150 N/m behind 20 ms + half a 1 ms period with a 2 N s/m damper: 2 / (150 * 0.0205)
    assert latency_gain(150.0, 2.0, 0.020, 0.001) == pytest.approx(2.0 / (150.0 * 0.0205))
    assert latency_gain(150.0, 2.0, 0.005, 0.001) == 1.0  # 150 * 0.0055 = 0.83 < 2
    assert latency_gain(150.0, 0.0, 0.020, 0.001) == 1.0  # no damper: the paper's law


def test_coupling_damper_acts_along_the_force_only() -> None:
    assert coupling_force((0.0, 0.0, 1.0), (0.0, 0.0, 0.1), 2.0) == pytest.approx((0.0, 0.0, 0.8))
    assert coupling_force((0.0, 0.0, 1.0), (0.1, 0.0, 0.0), 2.0) == pytest.approx((0.0, 0.0, 1.0))
    assert coupling_force((0.0, 0.0, 0.0), (0.0, 0.0, 0.1), 2.0) == (0.0, 0.0, 0.0)  # free motion
    half = COUPLING_FADE_N / 2  # fading in: half the damping at half the fade force
    assert coupling_force((0.0, 0.0, half), (0.0, 0.0, 0.1), 2.0)[2] == pytest.approx(half - 0.1)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="max_damping"):
        PortPassivity(max_damping=-1.0)
    with pytest.raises(ValueError, match="dt"):
        PortPassivity().step((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
