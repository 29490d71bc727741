"""Estimator error model: what the autopilot believes versus where the vehicle is (pure, seeded).

An autopilot flies on its state estimate, not on the truth. PX4's EKF2 on the SIH GPS
simulation was 0.09-0.19 m (1 sigma per axis) off the simulator's truth in position and
0.13-0.28 m/s in velocity, with correlation times of 3-5 s (ulog ``vehicle_local_position``
against ``vehicle_local_position_groundtruth``, /work/runs/px4-sysid1/ulog.npz); ArduPilot's
EKF3 in SITL about 0.03 m (SITL README fact 10). Because the loops track the estimate, the
true vehicle drifts by the estimate's error, and the telemetry reports the estimate.

Model, per horizontal axis (the vertical axis uses the same processes, scaled by
``vertical_scale``)::

    velocity error  ev:  Ornstein-Uhlenbeck, sigma_v, correlation time tau_v
    position error  ep:  ep' = ev - ep / tau_p   (consistent with the velocity error at
                         short time scales, as an EKF's position follows its velocity;
                         the GNSS / vision correction pulls it back with time constant
                         tau_p; its stationary sigma is sigma_v tau_p sqrt(tau_v / (tau_p + tau_v)))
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

import math
import random
from dataclasses import dataclass

from sim.errors import EmulatorConfigError

__all__ = ["PROFILES", "EstimatorModel", "EstimatorProfile", "estimator_profile"]


@dataclass(frozen=True)
class EstimatorProfile:
    """Error statistics of one estimator set-up (see module docstring for the model).

    sigma_vel_mps: stationary 1-sigma velocity error per horizontal axis (m/s);
    tau_vel_s: its correlation time (s); tau_pos_s: position correction time constant (s);
    vertical_scale: vertical errors relative to horizontal; reset_rate_hz / reset_sigma_m:
    position resets; noise_pos_m / noise_vel_mps: white noise on reported samples;
    reported_pos_m / reported_vel_mps / reported_vert_m: the accuracy the autopilot
    reports (1 sigma; horizontal position, horizontal velocity, vertical position);
    gps_h_acc_m / gps_v_acc_m: GPS_RAW_INT accuracies; home_alt_corrections: PX4 corrects
    its home altitude against GNSS (needs a GNSS, see :mod:`sim.px4`).
    """

    name: str
    sigma_vel_mps: float = 0.0
    tau_vel_s: float = 1.0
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

    def __post_init__(self) -> None:
        for name in (
            "sigma_vel_mps", "vertical_scale", "reset_rate_hz", "reset_sigma_m", "noise_pos_m", "noise_vel_mps",
            "reported_pos_m", "reported_vel_mps", "reported_vert_m", "gps_h_acc_m", "gps_v_acc_m",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise EmulatorConfigError(f"estimator profile {self.name}: {name} must be >= 0, got {value!r}")
        for name in ("tau_vel_s", "tau_pos_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise EmulatorConfigError(f"estimator profile {self.name}: {name} must be > 0 s, got {value!r}")

    @property
    def sigma_pos_m(self) -> float:
        """Stationary 1-sigma position error per horizontal axis (m), without resets."""
        tp, tv = self.tau_pos_s, self.tau_vel_s
        return self.sigma_vel_mps * tp * math.sqrt(tv / (tp + tv))


#: The built-in profiles (``EmulatorConfig.estimator``).
PROFILES: dict[str, EstimatorProfile] = {
    # no error at all, and nothing reported (the emulator as it was)
    "ideal": EstimatorProfile("ideal"),
    # indoor external vision (motion capture / VIO) fused by EKF2: ~2 cm, ~2 cm/s; reports
    # 0.03 m / 0.03 m/s. An assumption for the demo, not a measurement.
    "vision": EstimatorProfile(
        "vision",
        sigma_vel_mps=0.02,
        tau_vel_s=1.0,
        tau_pos_s=1.4,
        vertical_scale=0.5,
        noise_pos_m=0.003,
        noise_vel_mps=0.005,
        reported_pos_m=0.03,
        reported_vel_mps=0.03,
        reported_vert_m=0.03,
        gps_h_acc_m=0.03,
        gps_v_acc_m=0.05,
    ),
    # PX4 v1.17 SIH with its simulated GNSS, measured (ulog of /work/runs/px4-sysid1): velocity
    # error sigma 0.13-0.28 m/s with 3-4 s correlation, position 0.09-0.19 m with ~4 s;
    # reported eph 0.29 m, evh 0.135 m/s (medians); rare EKF resets (GNSS corrections: "jumped
    # by up to 1 m in 4 s", PX4 SITL README fact 7).
    "gps-sih": EstimatorProfile(
        "gps-sih",
        sigma_vel_mps=0.2,
        tau_vel_s=3.5,
        tau_pos_s=0.85,
        vertical_scale=0.5,
        reset_rate_hz=1.0 / 120.0,
        reset_sigma_m=0.3,
        noise_pos_m=0.01,
        noise_vel_mps=0.02,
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


class EstimatorModel:
    """The estimate's error, advanced on the simulated clock (see module docstring).

    ``pos_error`` / ``vel_error``: current error (estimate - truth) in local NED, m and
    m/s; ``reset_count``: resets so far. Not thread-safe: the autopilot steps it.
    """

    def __init__(self, profile: str | EstimatorProfile = "ideal", seed: int = 0) -> None:
        self.profile = estimator_profile(profile)
        self._rng = random.Random(seed)
        self._noise_rng = random.Random(seed + 0x5EED)
        self.pos_error = [0.0, 0.0, 0.0]
        self.vel_error = [0.0, 0.0, 0.0]
        self.reset_count = 0
        self.active = self.profile.sigma_vel_mps > 0.0 or self.profile.reset_rate_hz > 0.0
        p = self.profile
        if self.active:  # start in the stationary distribution (the EKF has been running)
            s = (p.sigma_vel_mps, p.sigma_vel_mps, p.sigma_vel_mps * p.vertical_scale)
            sp = p.sigma_pos_m
            for i in range(3):
                scale = 1.0 if i < 2 else p.vertical_scale
                self.vel_error[i] = self._rng.gauss(0.0, s[i])
                self.pos_error[i] = self._rng.gauss(0.0, sp * scale)

    def step(self, dt: float) -> None:
        """Advance the error processes by ``dt`` s (> 0)."""
        if not self.active:
            return
        p = self.profile
        gauss = self._rng.gauss
        decay = math.exp(-dt / p.tau_vel_s)
        drive = math.sqrt(1.0 - decay * decay)
        for i in range(3):
            sigma = p.sigma_vel_mps if i < 2 else p.sigma_vel_mps * p.vertical_scale
            ev = self.vel_error[i] * decay + sigma * drive * gauss(0.0, 1.0)  # exact OU update
            self.vel_error[i] = ev
            self.pos_error[i] += (ev - self.pos_error[i] / p.tau_pos_s) * dt
        if p.reset_rate_hz > 0.0 and self._rng.random() < p.reset_rate_hz * dt:
            self.reset_count += 1
            self.pos_error[0] += gauss(0.0, p.reset_sigma_m)
            self.pos_error[1] += gauss(0.0, p.reset_sigma_m)

    def sample_noise(self) -> tuple[float, float, float, float, float, float]:
        """White noise for one reported sample: (n, e, d) m and (vn, ve, vd) m/s."""
        p = self.profile
        if p.noise_pos_m == 0.0 and p.noise_vel_mps == 0.0:
            return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        g = self._noise_rng.gauss
        sp, sv = p.noise_pos_m, p.noise_vel_mps
        return g(0.0, sp), g(0.0, sp), g(0.0, sp), g(0.0, sv), g(0.0, sv), g(0.0, sv)
