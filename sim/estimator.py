"""Estimator error model: what the autopilot believes versus where the vehicle is (pure, seeded).

An autopilot flies on its state estimate, not on the truth. PX4's EKF2 on the SIH GPS
simulation was 0.09-0.19 m (1 sigma per axis) off the simulator's truth in position and
0.13-0.28 m/s in velocity, with correlation times of 3-5 s (ulog ``vehicle_local_position``
against ``vehicle_local_position_groundtruth``, /work/runs/px4-sysid1/ulog.npz); ArduPilot's
EKF3 in SITL about 0.03 m (SITL README fact 10). Because the loops track the estimate, the
true vehicle drifts by the estimate's error, and the telemetry reports the estimate.

Model, per horizontal axis (the vertical axis uses the same processes, scaled by
``vertical_scale``)::

    velocity error  ev:  an Ornstein-Uhlenbeck process (correlation time tau_v) through a
                         first-order low-pass (tau_f): smooth at short time scales, as an
                         EKF's velocity is (the measured error's increments grow about
                         linearly with the lag below a second); stationary sigma sigma_v
    position error  ep:  ep' = ev - ep / tau_p   (consistent with the velocity error at
                         short time scales, as an EKF's position follows its velocity;
                         the GNSS / vision correction pulls it back with time constant
                         tau_p; its stationary sigma is sigma_v tau_p sqrt(tau_v / (tau_p + tau_v)))
    motion:             ep += -lag_pos_s v,  ev += -lag_vel_s a   (v, a: the true velocity
                        and acceleration; to first order the estimate of a moment
                        lag_pos_s / lag_vel_s ago, as a fusion whose measurement delay
                        is not fully compensated reports it; only when the autopilot
                        passes the truth's velocity to :meth:`EstimatorModel.step`)
    resets:             Poisson with rate ``reset_rate_hz``; a reset adds a jump drawn from
                        N(0, reset_sigma) to the position error and counts one reset
                        (PX4 sends the count in ODOMETRY.reset_counter, EKF2.cpp:1710-1712
                        per autopilot_facts 5.2)
    white noise:        N(0, noise_pos) / N(0, noise_vel) on each reported sample only
                        (the loops see the smooth estimate)

and the *reported* accuracy: ``reported_pos_m`` (ESTIMATOR_STATUS.pos_horiz_accuracy = eph
= sqrt(P_xx + P_yy), ekf_helper.cpp:254-282 per facts 5.1; ODOMETRY position variance
P_xx = eph^2 / 2), ``reported_vel_mps`` (evh) and ``gps_h_acc_m`` (GPS_RAW_INT.h_acc, the
raw receiver's, not the EKF's: facts 5.5, 13.5).

Everything is in the autopilot's local NED frame (m, m/s) and runs on the simulated clock:
:meth:`EstimatorModel.step` advances it by ``dt``. Same seed, same steps: same errors.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sim.errors import EmulatorConfigError

__all__ = ["PROFILES", "EstimatorModel", "EstimatorProfile", "estimator_profile"]


@dataclass(frozen=True)
class EstimatorProfile:
    """Error statistics of one estimator set-up (see module docstring for the model).

    sigma_vel_mps: stationary 1-sigma velocity error per horizontal axis (m/s);
    tau_vel_s: its correlation time (s); tau_filter_s: its smoothing low-pass (s, 0: none);
    tau_pos_s: position correction time constant (s);
    vertical_scale: vertical errors relative to horizontal; reset_rate_hz / reset_sigma_m:
    position resets; noise_pos_m / noise_vel_mps: white noise on reported samples;
    reported_pos_m / reported_vel_mps / reported_vert_m: the accuracy the autopilot
    reports (1 sigma; horizontal position, horizontal velocity, vertical position);
    gps_h_acc_m / gps_v_acc_m: GPS_RAW_INT accuracies; home_alt_corrections: PX4 corrects
    its home altitude against GNSS (needs a GNSS, see :mod:`sim.px4`); lag_pos_s /
    lag_vel_s: the motion-correlated part, position error -lag_pos_s x velocity and
    velocity error -lag_vel_s x acceleration (s). The OU processes are the rest.
    """

    name: str
    sigma_vel_mps: float = 0.0
    tau_vel_s: float = 1.0
    tau_filter_s: float = 0.0
    tau_pos_s: float = 1.0
    vertical_scale: float = 0.5
    reset_rate_hz: float = 0.0
    reset_sigma_m: float = 0.0
    noise_pos_m: float = 0.0
    noise_vel_mps: float = 0.0
    reported_pos_m: float = 0.0
    reported_vel_mps: float = 0.0
    reported_vert_m: float = 0.0
    gps_h_acc_m: float = 0.0
    gps_v_acc_m: float = 0.0
    home_alt_corrections: bool = False
    lag_pos_s: float = 0.0
    lag_vel_s: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "sigma_vel_mps", "tau_filter_s", "vertical_scale", "reset_rate_hz", "reset_sigma_m", "noise_pos_m",
            "noise_vel_mps", "reported_pos_m", "reported_vel_mps", "reported_vert_m", "gps_h_acc_m", "gps_v_acc_m",
            "lag_pos_s", "lag_vel_s",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise EmulatorConfigError(f"estimator profile {self.name}: {name} must be >= 0, got {value!r}")
        for name in ("tau_vel_s", "tau_pos_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise EmulatorConfigError(f"estimator profile {self.name}: {name} must be > 0 s, got {value!r}")

    @property
    def drive_sigma(self) -> float:
        """Stationary sigma of the OU process before the low-pass (m/s)."""
        tv, tf = self.tau_vel_s, self.tau_filter_s
        return self.sigma_vel_mps * math.sqrt((tv + tf) / tv)

    @property
    def sigma_pos_m(self) -> float:
        """Stationary 1-sigma position error per horizontal axis (m), without resets: the
        integral of the error spectrum through the position correction (numerically)."""
        return _sigma_pos(self.drive_sigma, self.tau_vel_s, self.tau_filter_s, self.tau_pos_s)


@functools.lru_cache(maxsize=64)
def _sigma_pos(drive_sigma: float, tv: float, tf: float, tp: float) -> float:
    w = np.linspace(0.0, 200.0 / min(tv, tp), 20001)[1:]
    spectrum = 2.0 * drive_sigma**2 * tv / (1.0 + (tv * w) ** 2)
    gain = tp**2 / (1.0 + (tp * w) ** 2) / (1.0 + (tf * w) ** 2)
    return math.sqrt(float(np.trapezoid(spectrum * gain, w)) / math.pi)


#: The built-in profiles (``EmulatorConfig.estimator``).
PROFILES: dict[str, EstimatorProfile] = {
    # no error at all, and nothing reported (the emulator as it was)
    "ideal": EstimatorProfile("ideal"),
    # PX4 v1.17 SIH with external vision (``haptic-cbf sitl-vision``: the simulator's truth
    # plus 2 cm / 2 cm/s white noise, EKF2_EV_CTRL 15, position and velocity fused), measured:
    # ulog vehicle_local_position against vehicle_local_position_groundtruth over a 57 s
    # hallway flight (tests/sitl, HAPTIC_CBF_SITL_KEEP, 2026-12-24). Position error sd
    # 0.017 / 0.035 m (north / east; rms 0.028 per axis), 1/e times 1.7 / 0.9 s; velocity
    # 0.040 / 0.092 m/s (rms 0.071), 1/e 1.7 / 0.7 s; its increments 0.016 / 0.040 / 0.087
    # m/s over 0.04 / 0.2 / 1 s; vertical 0.020 m and 0.063 m/s; horizontal error p50 0.031,
    # p95 0.069, max 0.095 m. EKF2 *reports* much less: eph 0.0126 m, evh 0.0234 m/s, epv
    # 0.0092 m (medians), 3x and 4x below the truth, so this profile reports that too and a
    # margin built from the reported covariance under-covers the error as on the real one.
    # Part of the error goes with the motion (least squares on the true velocity and its
    # 0.1 s-smoothed acceleration, 95 % CIs from a 1 s block bootstrap): the position
    # estimate lags, -0.017 (-0.023..-0.009) / -0.023 (-0.042..-0.005) s x velocity, and
    # so does the velocity, -0.026 (-0.062..+0.006) / -0.084 (-0.122..-0.038) s x
    # acceleration (north / east). They explain 7-22 % of the error's variance; the OU
    # part is fitted to the rest (velocity rms 0.067 m/s, position 0.026 m per axis).
    # lag_pos_s is 0.02, the axes' mean. The velocity's lag (0.055 s, the mean) is left
    # at 0: the flavour's velocity loop is a fit to the velocity PX4 *reports*, which
    # already lags as its estimate does, and adding it moved the emulator's identified
    # loop further from PX4 SIH's (dead time 0.19 -> 0.25 s north; PX4 SIH on vision,
    # through the service: 0.11 s). The velocity also read 2-4 % low (-0.021, CI
    # -0.038..-0.004, north; -0.040, CI -0.083..+0.009, east), not modelled either.
    "vision": EstimatorProfile(
        "vision",
        sigma_vel_mps=0.067,
        lag_pos_s=0.02,
        tau_vel_s=0.8,
        tau_filter_s=0.05,
        tau_pos_s=0.48,
        vertical_scale=0.8,
        noise_pos_m=0.003,
        noise_vel_mps=0.004,
        reported_pos_m=0.0126,
        reported_vel_mps=0.0234,
        reported_vert_m=0.0092,
        gps_h_acc_m=0.03,
        gps_v_acc_m=0.05,
    ),
    # PX4 v1.17 SIH with its simulated GNSS, measured (ulog of /work/runs/px4-sysid1): velocity
    # error sigma 0.13-0.28 m/s with 3-4 s correlation, position 0.09-0.19 m with ~4 s; the
    # error's increments 0.005 / 0.014 / 0.034 / 0.10 m/s over 0.008 / 0.04 / 0.2 / 1 s;
    # reported eph 0.29 m, evh 0.135 m/s (medians); rare EKF resets (GNSS corrections: "jumped
    # by up to 1 m in 4 s", PX4 SITL README fact 7).
    "gps-sih": EstimatorProfile(
        "gps-sih",
        sigma_vel_mps=0.2,
        tau_vel_s=3.0,
        tau_filter_s=0.6,
        tau_pos_s=0.85,
        vertical_scale=0.5,
        reset_rate_hz=1.0 / 120.0,
        reset_sigma_m=0.3,
        noise_pos_m=0.001,
        noise_vel_mps=0.004,
        reported_pos_m=0.29,
        reported_vel_mps=0.135,
        reported_vert_m=0.5,
        gps_h_acc_m=0.5,
        gps_v_acc_m=0.8,
        home_alt_corrections=True,
    ),
    # ArduCopter 4.7 SITL EKF3: XKF1 vs SIM2 median 0.03 m, max 0.04 m, velocity max 0.035 m/s
    # (ArduPilot SITL README fact 10). ArduPilot reports no metric accuracy (facts 13.5) except
    # GPS_RAW_INT.h_acc (the simulated receiver's).
    "ardupilot-sitl": EstimatorProfile(
        "ardupilot-sitl",
        sigma_vel_mps=0.012,
        tau_vel_s=2.0,
        tau_filter_s=0.3,
        tau_pos_s=3.0,
        vertical_scale=0.5,
        noise_pos_m=0.002,
        noise_vel_mps=0.005,
        reported_pos_m=0.03,
        reported_vel_mps=0.03,
        reported_vert_m=0.03,
        gps_h_acc_m=0.3,
        gps_v_acc_m=0.5,
    ),
}


def estimator_profile(profile: str | EstimatorProfile) -> EstimatorProfile:
    """A profile by name (one of :data:`PROFILES`) or as given."""
    if isinstance(profile, EstimatorProfile):
        return profile
    try:
        return PROFILES[profile]
    except KeyError:
        names = ", ".join(sorted(PROFILES))
        raise EmulatorConfigError(f"unknown estimator profile {profile!r} (one of: {names})") from None


class _Normals:
    """Standard normal numbers from a seeded numpy generator, drawn in blocks (cheap to
    take one at a time from Python)."""

    BLOCK = 4096

    def __init__(self, seed: int) -> None:
        self._gen = np.random.default_rng(seed)
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        i = self._i
        if i >= len(self._buf):
            self._buf = self._gen.standard_normal(self.BLOCK).tolist()
            i = 0
        self._i = i + 1
        return self._buf[i]

    def uniform(self) -> float:
        return float(self._gen.random())


class EstimatorModel:
    """The estimate's error, advanced on the simulated clock (see module docstring).

    ``pos_error`` / ``vel_error``: current error (estimate - truth) in local NED, m and
    m/s, the OU part plus the motion part; ``reset_count``: resets so far. The processes advance every ``UPDATE_S`` of
    simulated time (the EKF's output changes smoothly; the exact OU update holds for any
    step), :meth:`step` accumulates the physics steps. Not thread-safe: the autopilot
    steps it.
    """

    UPDATE_S = 0.02

    def __init__(self, profile: str | EstimatorProfile = "ideal", seed: int = 0) -> None:
        self.profile = estimator_profile(profile)
        self._normals = _Normals(seed)
        self._noise = _Normals(seed + 0x5EED)
        self.pos_error = [0.0, 0.0, 0.0]
        self.vel_error = [0.0, 0.0, 0.0]
        self._ou_pos = [0.0, 0.0, 0.0]  # the OU part of the errors (the motion part is added on top)
        self._ou_vel = [0.0, 0.0, 0.0]
        self._drive = [0.0, 0.0, 0.0]  # the OU processes before the low-pass
        self._last_velocity: tuple[float, float, float] | None = None
        self._pending = 0.0
        self.reset_count = 0
        p = self.profile
        self.active = p.sigma_vel_mps > 0.0 or p.reset_rate_hz > 0.0 or p.lag_pos_s > 0.0 or p.lag_vel_s > 0.0
        if self.active:  # start near the stationary distribution (the EKF has been running)
            sp = p.sigma_pos_m
            for i in range(3):
                scale = 1.0 if i < 2 else p.vertical_scale
                self._drive[i] = self._ou_vel[i] = self.vel_error[i] = self._normals.next() * p.sigma_vel_mps * scale
                self._ou_pos[i] = self.pos_error[i] = self._normals.next() * sp * scale
        self.moves = self.active and (p.lag_pos_s > 0.0 or p.lag_vel_s > 0.0)  #: has a motion part

    def step(self, dt: float, velocity: Callable[[], tuple[float, float, float]] | None = None) -> bool:
        """Advance by ``dt`` s (> 0); True when the errors changed (every ``UPDATE_S``).
        ``velocity``: the true velocity (local NED, m/s), asked for at each update, for
        the motion part (None: the vehicle taken as still)."""
        if not self.active:
            return False
        self._pending += dt
        if self._pending < self.UPDATE_S - 1e-12:
            return False
        dt, self._pending = self._pending, 0.0
        p = self.profile
        normal = self._normals.next
        decay = math.exp(-dt / p.tau_vel_s)
        drive = math.sqrt(1.0 - decay * decay)
        tf = p.tau_filter_s
        sigma_xy = p.drive_sigma
        drives, vel, pos = self._drive, self._ou_vel, self._ou_pos
        k_pos = dt / p.tau_pos_s
        for i in range(3):
            sigma = sigma_xy if i < 2 else sigma_xy * p.vertical_scale
            x = drives[i] * decay + sigma * drive * normal()  # exact OU update
            drives[i] = x
            ev = vel[i] + (x - vel[i]) * dt / tf if tf > 0.0 else x
            vel[i] = ev
            pos[i] += ev * dt - pos[i] * k_pos
        if p.reset_rate_hz > 0.0 and self._normals.uniform() < p.reset_rate_hz * dt:
            self.reset_count += 1
            pos[0] += normal() * p.reset_sigma_m
            pos[1] += normal() * p.reset_sigma_m
        if self.moves and velocity is not None:
            v = velocity()
            last = self._last_velocity if self._last_velocity is not None else v
            self._last_velocity = v
        else:  # no truth given: the vehicle taken as still (and no acceleration from the switch)
            v = last = (0.0, 0.0, 0.0)
            self._last_velocity = None
        for i in range(3):
            self.pos_error[i] = pos[i] - p.lag_pos_s * v[i]
            self.vel_error[i] = vel[i] - p.lag_vel_s * (v[i] - last[i]) / dt
        return True

    def shift(self, north_m: float, east_m: float) -> None:
        """Move the position error by (north_m, east_m) at once; the OU part keeps it and
        decays it as any error. A stand-in for an EKF jump, not counted as a reset (the
        reset counter is what a real reset changes). The autopilot's loops see it at the
        next update (every ``UPDATE_S``)."""
        for i, d in enumerate((north_m, east_m)):
            self._ou_pos[i] += d
            self.pos_error[i] += d

    def sample_noise(self) -> tuple[float, float, float, float, float, float]:
        """White noise for one reported sample: (n, e, d) m and (vn, ve, vd) m/s."""
        p = self.profile
        if p.noise_pos_m == 0.0 and p.noise_vel_mps == 0.0:
            return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        g = self._noise.next
        sp, sv = p.noise_pos_m, p.noise_vel_mps
        return g() * sp, g() * sp, g() * sp, g() * sv, g() * sv, g() * sv
