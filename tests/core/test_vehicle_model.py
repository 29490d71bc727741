"""The velocity-loop model: prediction against a fine simulation, identification from
synthetic flights, the disturbance observer, and the estimator margin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.vehicle_model import (
    DisturbanceObserver,
    SetpointHistory,
    VelocityResponse,
    estimator_margin,
    fit_velocity_response,
    velocity_for_acceleration,
)


def simulate(
    t_end: float, setpoints: list[tuple[float, float]], tau: float, delay: float, v0: float = 0.0,
    disturbance: float = 0.0, dt: float = 1e-4,
) -> tuple[float, float]:  # fmt: skip
    """Euler (fine steps) of v' = (c(t - delay) - v)/tau + b, from t = 0, p = 0; ``setpoints``
    are (time decided, value); before the first one the velocity is held (c = v)."""
    p, v, t = 0.0, v0, 0.0
    while t < t_end - 1e-12:
        decided = [value for when, value in setpoints if when <= t - delay]
        c = decided[-1] if decided else v
        v += ((c - v) / tau + disturbance) * dt
        p += v * dt
        t += dt
    return p, v


@pytest.mark.parametrize("disturbance", [0.0, 0.4])
def test_prediction_matches_the_delayed_first_order_loop(disturbance: float) -> None:
    response = VelocityResponse(0.5, 0.2)
    history = SetpointHistory(64)
    decided = [(-0.5, 1.0), (0.1, 0.0), (0.35, -0.5)]
    for when, value in decided:
        history.record(when, value, 2.0 * value)
    # measured at t = 0 (p = 0, v = 0.3), predicted at t = 0.8: the setpoints act 0.2 s late
    start_v = 0.3
    (pn, pe), (vn, ve) = history.predict((0.0, 0.0), (start_v, 2 * start_v), 0.0, 0.8, response,
                                         (disturbance, 2 * disturbance))  # fmt: skip
    # the reference, from t = 0 with the setpoint decided at -0.5 already acting
    shifted = [(when, value) for when, value in decided]
    p_ref, v_ref = simulate(0.8, shifted, 0.5, 0.2, v0=start_v, disturbance=disturbance)
    assert pn == pytest.approx(p_ref, abs=2e-4) and vn == pytest.approx(v_ref, abs=2e-4)
    assert pe == pytest.approx(2 * pn, abs=1e-9) and ve == pytest.approx(2 * vn, abs=1e-9)


def test_prediction_holds_the_velocity_without_setpoints_and_not_backwards_in_time() -> None:
    history = SetpointHistory(8)
    response = VelocityResponse(0.5, 0.3)
    assert history.predict((1.0, 2.0), (0.5, -0.5), 10.0, 11.0, response) == ((1.5, 1.5), (0.5, -0.5))
    assert history.predict((1.0, 2.0), (0.5, -0.5), 10.0, 9.0, response) == ((1.0, 2.0), (0.5, -0.5))
    for i in range(20):  # the ring keeps the newest
        history.record(float(i), float(i), 0.0)
    assert history.acting(15.5) == (15.0, 0.0) and history.acting(-1.0) is None
    assert history.last_time == 19.0


def test_realising_an_acceleration_through_the_loop() -> None:
    assert velocity_for_acceleration(1.0, -2.0, VelocityResponse(0.5, 0.1)) == pytest.approx(0.0)


def test_identification_recovers_a_known_loop() -> None:
    """A synthetic flight: the step programme of ``haptic-cbf identify`` through a delayed
    first-order loop with gain 0.8, sampled at 50 Hz with 1 cm/s noise."""
    rng = np.random.default_rng(1)
    dt = 0.02
    t = np.arange(0.0, 40.0, dt)
    programme = [(0.0, 0.0), (3.0, 1.0), (7.0, 0.0), (11.0, -1.0), (15.0, 0.0), (19.0, 2.0), (22.0, 0.0),
                 (26.0, -2.0), (29.0, 0.0)]  # fmt: skip
    sp = np.array([next(v for when, v in reversed(programme) if when <= ti) for ti in t])
    tau, delay, gain = 0.45, 0.26, 0.8
    v = np.zeros_like(t)
    lag = round(delay / dt)
    for i in range(1, len(t)):
        c = sp[i - lag] if i >= lag else 0.0
        v[i] = v[i - 1] + (gain * c - v[i - 1]) / tau * dt
    fit = fit_velocity_response(t, sp, v + rng.normal(0.0, 0.01, len(t)))
    print(fit)
    assert fit.response.tau_s == pytest.approx(tau, rel=0.1)
    assert fit.response.delay_s == pytest.approx(delay, abs=0.03)
    assert fit.gain == pytest.approx(gain, abs=0.03)
    assert fit.steps == 8 and fit.rms < 0.03
    with pytest.raises(ValueError, match="no setpoint step"):
        fit_velocity_response(t, np.zeros_like(t), v)
    with pytest.raises(ValueError, match="finite"):
        fit_velocity_response(t, sp * np.nan, v)


def test_disturbance_observer_finds_a_constant_push_and_forgets_gaps() -> None:
    """A loop pushed by b = 0.3 m/s^2 (PX4's integrator after a stop): the observer finds it."""
    response = VelocityResponse(0.5, 0.0)
    dob = DisturbanceObserver(time_constant_s=0.5)
    v, c, b, dt = 0.0, 0.0, 0.3, 0.02
    decay = math.exp(-dt / 0.5)
    for i in range(300):
        v = c + 0.5 * b + (v - c - 0.5 * b) * decay  # the loop's exact step
        dob.update(i * dt, (v, -v), (c, -c), response)
    assert dob.value[0] == pytest.approx(b, rel=0.05) and dob.value[1] == pytest.approx(-b, rel=0.05)
    before = dob.value
    dob.update(300 * dt + 5.0, (v, -v), (c, -c), response)  # a 5 s gap (a lost link): ignored
    assert dob.value == before
    dob.update(300 * dt + 5.02, (math.nan, 0.0), (c, -c), response)
    assert dob.value == before
    dob.reset()
    assert dob.value == (0.0, 0.0)


def test_estimator_margin() -> None:
    # a velocity bias sigma_v leaves a second-order barrier with gain p at 2 sigma_v / p inside
    assert estimator_margin(0.1, 0.2, 2.0, 2.0) == pytest.approx(2.0 * (0.1 + 0.2))
    assert estimator_margin(0.29, 0.135, 2.0) == pytest.approx(0.85)  # PX4 SIH's reported accuracy
    assert estimator_margin(math.nan, 0.1, 2.0) == math.inf
    with pytest.raises(ValueError, match="tau_s"):
        VelocityResponse(0.0, 0.1)
