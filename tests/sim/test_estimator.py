"""sim.estimator: the error model is seeded, has the profile's statistics, and resets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.errors import EmulatorConfigError
from sim.estimator import PROFILES, EstimatorModel, EstimatorProfile, estimator_profile

DT = 0.01


def run(model: EstimatorModel, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    pos, vel = [], []
    for _ in range(round(seconds / DT)):
        model.step(DT)
        pos.append(list(model.pos_error))
        vel.append(list(model.vel_error))
    return np.array(pos), np.array(vel)


def correlation_time(x: np.ndarray) -> float:
    z = x - x.mean()
    acf = np.correlate(z, z, "full")[len(z) - 1 :] / (z.var() * len(z))
    return float(np.argmax(acf < 1 / math.e)) * DT


def test_ideal_is_exactly_zero() -> None:
    m = EstimatorModel("ideal", seed=3)
    pos, vel = run(m, 10.0)
    assert not m.active and not pos.any() and not vel.any() and m.reset_count == 0
    assert m.sample_noise() == (0.0,) * 6


def test_same_seed_same_errors_other_seed_other_errors() -> None:
    a, b, c = (EstimatorModel("gps-sih", seed=s) for s in (1, 1, 2))
    pa, _ = run(a, 5.0)
    pb, _ = run(b, 5.0)
    pc, _ = run(c, 5.0)
    assert np.array_equal(pa, pb)
    assert not np.allclose(pa, pc)


def test_reporting_noise_does_not_change_the_error_process() -> None:
    """Telemetry samples draw from their own generator: how often one asks does not matter."""
    a, b = EstimatorModel("vision", seed=5), EstimatorModel("vision", seed=5)
    for i in range(500):
        a.step(DT)
        b.step(DT)
        if i % 3 == 0:
            b.sample_noise()
    assert a.pos_error == b.pos_error and a.vel_error == b.vel_error


def horizontal_statistics(
    profile: EstimatorProfile, seconds: float, seeds: int, lags: tuple[float, ...] = ()
) -> tuple[float, float, float, float, dict[float, float]]:
    """Means over ``seeds`` runs and both horizontal axes: velocity sigma (m/s), position
    sigma (m), their correlation times (s), and the velocity error's increment sd over each lag."""
    sv, sp, tv, tp = [], [], [], []
    increments: dict[float, list[float]] = {lag: [] for lag in lags}
    for seed in range(seeds):
        pos, vel = run(EstimatorModel(profile, seed=seed), seconds)
        for axis in (0, 1):
            sv.append(vel[:, axis].std())
            sp.append(pos[:, axis].std())
            tv.append(correlation_time(vel[:, axis]))
            tp.append(correlation_time(pos[:, axis]))
            for lag, seen in increments.items():
                k = round(lag / DT)
                seen.append(float((vel[k:, axis] - vel[:-k, axis]).std()))
    means = {lag: float(np.mean(seen)) for lag, seen in increments.items()}
    return float(np.mean(sv)), float(np.mean(sp)), float(np.mean(tv)), float(np.mean(tp)), means


def test_gps_sih_statistics_match_the_measured_ekf() -> None:
    """PX4 SIH's EKF against truth (ulog, /work/runs/px4-sysid1): velocity sigma 0.13-0.28 m/s,
    position 0.09-0.19 m, both with correlation times of about 3-5 s."""
    prof = PROFILES["gps-sih"]
    no_resets = EstimatorProfile(**{**prof.__dict__, "name": "gps-sih-no-resets", "reset_rate_hz": 0.0})
    sv, sp, tv, tp, _ = horizontal_statistics(no_resets, 400.0, 3)
    print(f"velocity sigma {sv:.3f} m/s tau {tv:.1f} s; position sigma {sp:.3f} m "
          f"tau {tp:.1f} s (model sigma_pos {prof.sigma_pos_m:.3f})")  # fmt: skip
    assert 0.13 <= sv <= 0.28
    assert 0.09 <= sp <= 0.19
    assert 2.5 <= tv <= 5.0 and 2.5 <= tp <= 5.5
    assert sp == pytest.approx(prof.sigma_pos_m, rel=0.25)
    assert prof.reported_pos_m == 0.29 and prof.reported_vel_mps == 0.135


def test_vision_statistics_match_the_measured_ekf_and_report_less() -> None:
    """PX4 SIH's EKF2 on the external-vision bridge (EV_CTRL 15, ulog of a 57 s hallway flight):
    position sd 0.017 / 0.035 m per axis (rms 0.028; 0.026 without the motion part, which a
    still vehicle does not have), velocity 0.040 / 0.092 m/s (rms 0.071; 0.067), 1/e times
    0.7-1.7 s; velocity-error increments 0.016 / 0.040 / 0.087 m/s over 0.04 / 0.2 / 1 s.
    It reported eph 0.0126 m and evh 0.0234 m/s: 3x and 4x below its real error."""
    prof = PROFILES["vision"]
    sv, sp, tv, tp, increments = horizontal_statistics(prof, 120.0, 4, (0.04, 0.2, 1.0))
    print(f"velocity sigma {sv:.3f} m/s tau {tv:.2f} s; position sigma {sp:.4f} m "
          f"tau {tp:.2f} s; increments " + " ".join(f"{k}: {v:.4f}" for k, v in increments.items()))
    assert 0.060 <= sv <= 0.080
    assert 0.023 <= sp <= 0.032
    assert 0.6 <= tv <= 1.7 and 0.8 <= tp <= 1.7
    for (lag, seen), measured in zip(increments.items(), (0.0158, 0.0404, 0.0871), strict=True):
        assert seen == pytest.approx(measured, rel=0.25), lag
    # the reported accuracy is the EKF's own, well below the error it describes
    true_horizontal = math.sqrt(2.0) * sp
    assert prof.reported_pos_m == 0.0126 and prof.reported_vel_mps == 0.0234
    assert true_horizontal / prof.reported_pos_m > 2.5
    assert math.sqrt(2.0) * sv / prof.reported_vel_mps > 3.5


def test_the_motion_part_lags_the_truth_as_given() -> None:
    """No OU part: at a steady 1 m/s the position reads lag_pos_s x 1 m behind; during a
    2 m/s^2 ramp the velocity reads lag_vel_s x 2 m/s behind (hand-worked)."""
    prof = EstimatorProfile("lag only", lag_pos_s=0.02, lag_vel_s=0.055)
    m = EstimatorModel(prof, seed=0)
    assert m.active and m.moves
    velocity = [1.0, 0.0, 0.0]
    for _ in range(10):
        m.step(DT, lambda: (velocity[0], velocity[1], velocity[2]))
    assert m.pos_error == pytest.approx([-0.02, 0.0, 0.0]) and m.vel_error == pytest.approx([0.0, 0.0, 0.0])
    for _ in range(20):  # 2 m/s^2 east, sampled at each 0.02 s update
        velocity[1] += 2.0 * DT
        m.step(DT, lambda: (velocity[0], velocity[1], velocity[2]))
    assert m.vel_error == pytest.approx([0.0, -0.11, 0.0], abs=1e-9)
    assert m.pos_error == pytest.approx([-0.02, -0.02 * velocity[1], 0.0], abs=1e-9)
    m.step(0.03)  # no velocity given: the vehicle taken as still, the motion part gone
    assert m.pos_error == pytest.approx([0.0, 0.0, 0.0]) and m.vel_error == pytest.approx([0.0, 0.0, 0.0])
    assert not EstimatorModel(PROFILES["gps-sih"]).moves
    m.shift(0.3, -0.8)  # an EKF jump stands in the OU part, not counted as a reset
    assert m.pos_error[:2] == pytest.approx([0.3, -0.8]) and m.reset_count == 0
    m.step(0.03)  # then the correction pulls it back, 0.03 s / tau_pos_s (1 s) of it per update
    assert m.pos_error[:2] == pytest.approx([0.3 * 0.97, -0.8 * 0.97], abs=1e-9)
    with pytest.raises(EmulatorConfigError, match="lag_pos_s must be >= 0"):
        EstimatorProfile("bad", lag_pos_s=-0.01)


def test_the_vision_profiles_motion_part_is_recovered_as_it_was_measured() -> None:
    """The same least squares as on the PX4 SIH log (error on the true velocity and the
    acceleration), on the vision profile flown through a weave of 0.6-1.1 m/s: it recovers
    lag_pos_s 0.02, which the log measured at 0.017 / 0.023 s (north / east), and no
    velocity lag (the log's 0.026 / 0.084 s is in the loop's fit already: sim/estimator.py)."""
    t_all, pos_err, vel_err, vel, acc = [], [], [], [], []
    for seed in range(4):
        m = EstimatorModel("vision", seed=seed)
        for k in range(round(120.0 / DT)):
            t = k * DT
            v = (0.85 + 0.25 * math.sin(0.9 * t), 0.6 * math.sin(0.5 * t + seed), 0.0)
            if m.step(DT, lambda v=v: v):  # type: ignore[misc]
                t_all.append(t)
                pos_err.append(m.pos_error[:2])
                vel_err.append(m.vel_error[:2])
                vel.append(v[:2])
                acc.append((0.225 * math.cos(0.9 * t), 0.3 * math.cos(0.5 * t + seed)))
    pe, ve, vv, aa = (np.array(x).reshape(-1) for x in (pos_err, vel_err, vel, acc))
    x = np.column_stack([np.ones_like(vv), vv, aa])
    lag_pos = -np.linalg.lstsq(x, pe, rcond=None)[0][1]
    lag_vel = -np.linalg.lstsq(x, ve, rcond=None)[0][2]
    print(f"lag_pos {lag_pos:.4f} s, lag_vel {lag_vel:.4f} s")
    assert lag_pos == pytest.approx(0.02, abs=0.006) and lag_vel == pytest.approx(0.0, abs=0.02)


def test_ardupilot_is_centimetre_grade() -> None:
    pos, vel = run(EstimatorModel("ardupilot-sitl", seed=0), 300.0)
    assert np.abs(pos[:, :2]).std() < 0.04 and np.abs(vel[:, :2]).std() < 0.04
    assert PROFILES["ardupilot-sitl"].reported_pos_m == 0.03


def test_resets_jump_the_position_and_are_counted() -> None:
    prof = EstimatorProfile("resets", sigma_vel_mps=0.01, reset_rate_hz=1.0, reset_sigma_m=0.5)
    m = EstimatorModel(prof, seed=1)
    jumps = 0
    last = list(m.pos_error)
    for _ in range(round(20.0 / DT)):
        before = m.reset_count
        m.step(DT)
        step = math.hypot(m.pos_error[0] - last[0], m.pos_error[1] - last[1])
        if m.reset_count > before:
            jumps += 1
        else:
            assert step < 0.03  # smooth in between (the correction pulls back at most ~|error| dt / tau_pos)
        last = list(m.pos_error)
    assert m.reset_count == jumps and 8 <= jumps <= 40


def test_unknown_profile_and_bad_values_are_refused() -> None:
    with pytest.raises(EmulatorConfigError, match="unknown estimator profile"):
        estimator_profile("gnss-rtk")
    with pytest.raises(EmulatorConfigError):
        EstimatorProfile("bad", sigma_vel_mps=-1.0)
    with pytest.raises(EmulatorConfigError):
        EstimatorProfile("bad", tau_vel_s=0.0)
