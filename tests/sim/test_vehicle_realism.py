"""The opt-in velocity-loop realism of sim.vehicle (dead time, PI + drag, shaping, the
estimate the loops fly on) and that the defaults are the ideal loop, bit for bit."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from companion.maps import load_map
from sim.errors import EmulatorConfigError
from sim.vehicle import Setpoint, Vehicle, VehicleParams

DT = 0.005


def hover(params: VehicleParams) -> Vehicle:
    v = Vehicle(None, 0.25, params=params, start=(0.0, 0.0, -2.0), airborne=True)
    v.set_setpoint(Setpoint.hold(0.0, 0.0, -2.0, 0.0))
    for _ in range(200):
        v.step(DT)
    return v


def step_response(params: VehicleParams, seconds: float, speed: float = 1.0) -> np.ndarray:
    """North velocity (m/s) every step after a ``speed`` m/s north step at t = 0."""
    v = hover(params)
    v.set_setpoint(Setpoint(position=(math.nan, math.nan, -2.0), velocity=(speed, 0.0, math.nan), yaw=0.0))
    out = []
    for _ in range(round(seconds / DT)):
        v.step(DT)
        out.append(v.vn)
    return np.array(out)


def test_defaults_are_the_ideal_loop_bit_for_bit() -> None:
    """Explicit zero realism and the defaults give the same bytes (the study depends on it)."""
    m = load_map("paper_hallway")

    def digest(params: VehicleParams | None) -> str:
        v = Vehicle.from_map(m, params=params, airborne=True, fixed_altitude=True)
        for i in range(3000):
            if i % 5 == 0:
                v.set_setpoint(Setpoint.velocity_ned(math.sin(i / 300), 2.0 * math.cos(i / 170), 0.0, 0.2))
            v.step(0.001 if i % 3 else DT)
        return hashlib.sha256(v.ground_truth.as_array().tobytes()).hexdigest()

    zero = VehicleParams(vel_delay_s=0.0, vel_i_xy=0.0, drag_xy=0.0, shape_accel_xy=0.0, shape_jerk_xy=0.0)
    assert digest(None) == digest(zero)
    # and the ideal first-order response: v(t) = 1 - exp(-t / tau) from rest
    vn = step_response(VehicleParams(), 1.0)
    tau = VehicleParams().vel_tau_xy
    t = DT * np.arange(1, len(vn) + 1)
    assert np.allclose(vn, 1.0 - np.exp(-t / tau), atol=0.01)


def test_dead_time_delays_every_setpoint() -> None:
    delay = 0.25
    vn = step_response(VehicleParams(vel_delay_s=delay), 1.0)
    k = round(delay / DT)
    assert np.all(vn[: k - 1] == pytest.approx(0.0, abs=1e-9))
    assert vn[k + 10] > 0.02
    ideal = step_response(VehicleParams(), 1.0 - delay)
    assert vn[k:] == pytest.approx(ideal[: len(vn) - k], abs=0.01)


def test_dead_time_keeps_the_order_and_the_latest_setpoint_wins() -> None:
    v = hover(VehicleParams(vel_delay_s=0.1))
    v.set_setpoint(Setpoint.velocity_ned(1.0, 0.0))
    v.step(DT)
    v.set_setpoint(Setpoint.velocity_ned(0.0, 1.0))
    assert v.setpoint.velocity[:2] == (0.0, 1.0)  # the last one given
    assert v.active_setpoint.position[0] == 0.0  # still the hold
    for _ in range(25):
        v.step(DT)
    assert v.active_setpoint.velocity[:2] == (0.0, 1.0)
    v.params = VehicleParams()  # dead time off: nothing is left pending
    assert v.active_setpoint.velocity[:2] == (0.0, 1.0)


def test_pi_loop_against_drag_has_a_steady_gain_below_one_for_seconds() -> None:
    """SIH-like: P 1.9, I 0.3, drag 0.96: ~1 / (1 + c tau) = 0.66 quickly, 1 eventually."""
    vn = step_response(VehicleParams(vel_tau_xy=1 / 1.9, vel_i_xy=0.3, drag_xy=0.96), 40.0)
    at = lambda s: vn[round(s / DT) - 1]  # noqa: E731
    assert 0.62 < at(1.5) < 0.80
    assert at(2.5) < 0.85
    assert at(40.0) == pytest.approx(1.0, abs=0.01)
    assert vn.max() < 1.05


def test_drag_alone_settles_at_the_p_gain_ratio() -> None:
    vn = step_response(VehicleParams(drag_xy=1.0), 10.0)
    tau = VehicleParams().vel_tau_xy
    assert vn[-1] == pytest.approx(1.0 / (1.0 + tau), abs=0.005)


def test_shaper_limits_acceleration_and_jerk_without_overshoot() -> None:
    accel, jerk = 2.5, 5.0
    for speed in (1.0, 3.0):
        vn = step_response(VehicleParams(vel_tau_xy=0.5, shape_accel_xy=accel, shape_jerk_xy=jerk), 5.0, speed)
        a = np.diff(vn) / DT
        assert a.max() <= accel * 1.1
        assert np.abs(np.diff(a)).max() / DT <= jerk * 4  # the loop follows the shaped target closely
        assert vn.max() <= speed * 1.01
        assert vn[-1] == pytest.approx(speed, abs=0.01)
        # a jerk-limited start: after 0.1 s at most jerk t^2 / 2 (plus the loop's lag)
        assert vn[round(0.1 / DT)] <= 0.5 * jerk * 0.1**2 + 0.01


def test_loops_fly_the_estimate_so_the_truth_drifts() -> None:
    v = hover(VehicleParams())
    v.set_estimate_error((0.3, -0.2, 0.0), (0.0, 0.0, 0.0))
    for _ in range(2000):
        v.step(DT)
    # the position loop holds the *estimate* at (0, 0): the truth sits at -error
    assert (v.n, v.e) == pytest.approx((-0.3, 0.2), abs=0.01)
    assert v.estimate()[:2] == pytest.approx((0.0, 0.0), abs=0.01)
    # a velocity error: holding the estimated velocity at 0 moves the truth
    v.set_estimate_error((0.0, 0.0, 0.0), (0.1, 0.0, 0.0))
    v.set_setpoint(Setpoint.velocity_ned(0.0, 0.0))
    for _ in range(1000):
        v.step(DT)
    assert v.vn == pytest.approx(-0.1, abs=0.005)


@pytest.mark.parametrize(
    "kwargs",
    [{"vel_delay_s": -0.1}, {"vel_delay_s": 3.0}, {"drag_xy": math.nan}, {"shape_accel_xy": 2.0}, {"vel_i_xy": -1.0}],
)
def test_realism_fields_are_validated(kwargs: dict[str, float]) -> None:
    with pytest.raises(EmulatorConfigError):
        VehicleParams(**kwargs)
