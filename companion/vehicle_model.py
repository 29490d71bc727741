"""The autopilot's closed velocity loop as the service sees it, and what follows from it.

The CBF (:mod:`companion.cbf`) is written for a double integrator, x'' = u. A real
autopilot flying velocity setpoints is not one: it follows a setpoint with a lag and a
dead time, seen from the companion computer as (per horizontal axis)

    v(t)' = (v_sp(t - delay) - v(t)) / tau            first order plus dead time (FOPDT)

where ``delay`` covers the MAVLink uplink, the autopilot's attitude loop and the
telemetry downlink, and ``tau`` the velocity loop itself. Two things make the CBF hold for
that model rather than for the ideal one:

- **prediction**: the setpoints sent in the last ``delay`` seconds have not yet shown in
  the telemetry, and the setpoint sent now acts ``delay`` from now. So the filter is run
  on the state predicted ``delay`` ahead under the setpoints already sent
  (:meth:`SetpointHistory.predict`), a Smith predictor for the FOPDT;
- **realisation**: to get an acceleration u from the loop, send v_sp = v + tau u
  (:func:`velocity_for_acceleration`), not v + horizon u with an arbitrary horizon.

:func:`fit_velocity_response` identifies ``tau``, ``delay`` and the steady-state gain
from a flight's setpoints and telemetry (``haptic-cbf identify`` flies the steps).

:func:`estimator_margin` turns the estimator's reported accuracy into CBF margin: a
position error of sigma_p needs sigma_p of margin, and a velocity bias of sigma_v (the
filter then settles with the *estimated* velocity sigma_v off the true one) leaves the
vehicle 2 sigma_v / p inside a second-order barrier with gain p.

Pure: arrays and floats in, arrays and floats out; no clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = [
    "DisturbanceObserver",
    "SetpointHistory",
    "VelocityFit",
    "VelocityResponse",
    "estimator_margin",
    "fit_velocity_response",
    "velocity_for_acceleration",
]


@dataclass(frozen=True, slots=True)
class VelocityResponse:
    """FOPDT closed velocity loop: time constant ``tau_s`` (s) and dead time ``delay_s`` (s)."""

    tau_s: float = 0.5
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau_s) and 0.01 <= self.tau_s <= 10.0):
            raise ValueError(f"tau_s must be in [0.01, 10] s, got {self.tau_s!r}")
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 2.0):
            raise ValueError(f"delay_s must be in [0, 2] s, got {self.delay_s!r}")


def velocity_for_acceleration(v: float, u: float, response: VelocityResponse) -> float:
    """The setpoint (m/s) that makes the FOPDT loop accelerate at ``u`` (m/s^2) from ``v`` (m/s)."""
    return v + response.tau_s * u


@njit(cache=True)
def _predict_kernel(
    times: np.ndarray, vns: np.ndarray, ves: np.ndarray, count: int, capacity: int,
    pn: float, pe: float, vn: float, ve: float, t_measured: float, t_target: float, tau: float, delay: float,
    bn: float, be: float,
) -> tuple[float, float, float, float]:  # fmt: skip
    """See :meth:`SetpointHistory.predict` (in place of a Python loop: it runs every servo tick)."""
    n = min(count, capacity)
    sn, se = tau * bn, tau * be  # a disturbance b acts as a command offset of tau b
    cn, ce = vn + sn, ve + se  # no setpoint recorded yet: the velocity is held (but for b)
    t = t_measured
    t_from = t_measured - delay
    for j in range(count - n, count):
        i = j % capacity
        ti = times[i]
        if ti <= t_from:
            cn, ce = vns[i] + sn, ves[i] + se
            continue
        t_act = ti + delay
        if t_act >= t_target:
            break
        dt = t_act - t
        if dt > 0.0:
            decay = math.exp(-dt / tau)
            grow = tau * (1.0 - decay)
            pn += cn * dt + (vn - cn) * grow
            pe += ce * dt + (ve - ce) * grow
            vn = cn + (vn - cn) * decay
            ve = ce + (ve - ce) * decay
            t = t_act
        cn, ce = vns[i] + sn, ves[i] + se
    dt = t_target - t
    if dt > 0.0:
        decay = math.exp(-dt / tau)
        grow = tau * (1.0 - decay)
        pn += cn * dt + (vn - cn) * grow
        pe += ce * dt + (ve - ce) * grow
        vn = cn + (vn - cn) * decay
        ve = ce + (ve - ce) * decay
    return pn, pe, vn, ve


class SetpointHistory:
    """The horizontal velocity setpoints sent recently (m/s), oldest first, in a fixed ring
    of ``capacity`` entries; times are the caller's clock (s), non-decreasing."""

    def __init__(self, capacity: int = 256) -> None:
        self.capacity = int(capacity)
        self._t = np.full(self.capacity, -math.inf)
        self._vn = np.zeros(self.capacity)
        self._ve = np.zeros(self.capacity)
        self._count = 0

    def clear(self) -> None:
        self._t[:] = -math.inf
        self._count = 0

    @property
    def last_time(self) -> float:
        """Time of the newest entry (-inf if empty)."""
        return float(self._t[(self._count - 1) % self.capacity]) if self._count else -math.inf

    def record(self, t: float, vn: float, ve: float) -> None:
        """The setpoint (vn, ve) m/s was decided at ``t`` s."""
        i = self._count % self.capacity
        self._t[i] = t
        self._vn[i] = vn
        self._ve[i] = ve
        self._count += 1

    def acting(self, t: float) -> tuple[float, float] | None:
        """The setpoint decided last at or before ``t`` (None if none was)."""
        n = min(self._count, self.capacity)
        for j in range(self._count - 1, self._count - n - 1, -1):
            i = j % self.capacity
            if self._t[i] <= t:
                return float(self._vn[i]), float(self._ve[i])
        return None

    def predict(
        self,
        position: tuple[float, float],
        velocity: tuple[float, float],
        t_measured: float,
        t_target: float,
        response: VelocityResponse,
        disturbance: tuple[float, float] = (0.0, 0.0),
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """Position (m) and velocity (m/s) at ``t_target`` from a measurement at ``t_measured``,
        under the FOPDT ``response`` driven by the setpoints recorded here, each acting
        ``delay`` after it was decided (with none recorded, the velocity is held), plus a
        constant ``disturbance`` acceleration b (m/s^2): v' = (v_sp - v)/tau + b.

        Exact for piecewise-constant setpoints: over a span dt with c = v_sp + tau b,
        v <- c + (v - c) e^(-dt/tau), p <- p + c dt + (v - c) tau (1 - e^(-dt/tau)).
        """
        pn, pe, vn, ve = _predict_kernel(
            self._t, self._vn, self._ve, self._count, self.capacity,
            float(position[0]), float(position[1]), float(velocity[0]), float(velocity[1]),
            float(t_measured), float(t_target), response.tau_s, response.delay_s,
            float(disturbance[0]), float(disturbance[1]),
        )  # fmt: skip
        return (pn, pe), (vn, ve)


class DisturbanceObserver:
    """What the FOPDT model leaves out, estimated from the telemetry: the acceleration
    b = v' - (v_sp(t - delay) - v)/tau (m/s^2, per axis), low-pass filtered with time
    constant ``time_constant_s`` and bounded by ``limit``.

    A PX4 velocity loop runs a PI controller against drag: in cruise its integrator holds
    the drag off (b < 0: the vehicle lags the setpoint), and after a stop command it keeps
    pushing for a second or two (b > 0 along the old motion: measured on SIH, 0.1-0.2 m/s
    of creep after a zero setpoint). Predicted with b, and cancelled in the safe command
    (v_sp - tau b), the CBF holds for the loop as it is, not as the model has it.

    The time constant must let it follow that integrator through a stop: on the emulator's
    PX4 loop a filter-mode push at the north wall (1.2 m/s, 3 seeds) ended 0.05-0.11 m clear
    without the observer, 0.11-0.18 m with 0.8 s, 0.16-0.21 m with 0.3 s (0.18-0.21 m with
    0.15 s, noisier)."""

    def __init__(self, time_constant_s: float = 0.3, limit: float = 3.0) -> None:
        if not (time_constant_s > 0.0 and limit > 0.0):
            raise ValueError("time_constant_s and limit must be > 0")
        self.time_constant_s = float(time_constant_s)
        self.limit = float(limit)
        self.reset()

    def reset(self) -> None:
        self.value = (0.0, 0.0)
        self._last: tuple[float, float, float] | None = None  # t, vn, ve

    def update(self, t: float, velocity: tuple[float, float], acting: tuple[float, float], response: VelocityResponse) -> tuple[float, float]:  # noqa: E501
        """A new velocity sample (m/s) at ``t`` (s), with the setpoint acting on the loop since
        the previous one (m/s); returns the estimate (m/s^2)."""
        vn, ve = float(velocity[0]), float(velocity[1])
        last = self._last
        self._last = (t, vn, ve)
        if last is None or not all(math.isfinite(x) for x in (vn, ve, acting[0], acting[1])):
            return self.value
        dt = t - last[0]
        if not 1e-3 <= dt <= 0.5:  # a gap (link loss) or a duplicate: start again
            return self.value
        tau = response.tau_s
        # the model's own step over dt from the last sample, against what happened
        decay = math.exp(-dt / tau)
        model_n = acting[0] + (last[1] - acting[0]) * decay
        model_e = acting[1] + (last[2] - acting[1]) * decay
        gain = tau * (1.0 - decay)  # velocity change per unit b over dt
        raw_n, raw_e = (vn - model_n) / gain, (ve - model_e) / gain
        alpha = dt / (self.time_constant_s + dt)
        bn = self.value[0] + alpha * (raw_n - self.value[0])
        be = self.value[1] + alpha * (raw_e - self.value[1])
        norm = math.hypot(bn, be)
        if norm > self.limit:
            bn, be = bn * self.limit / norm, be * self.limit / norm
        self.value = (bn, be)
        return self.value


@dataclass(frozen=True, slots=True)
class VelocityFit:
    """An identified FOPDT: ``response``, steady-state ``gain``, RMS error (m/s) of the fit,
    the number of steps it used, and ``overshoot`` (fraction of the step, measured)."""

    response: VelocityResponse
    gain: float
    rms: float
    steps: int
    overshoot: float


def fit_velocity_response(
    t: np.ndarray,
    setpoint: np.ndarray,
    velocity: np.ndarray,
    *,
    window_s: float = 2.5,
    max_delay_s: float = 0.6,
    dt: float = 0.01,
) -> VelocityFit:
    """Identify K, tau and delay of K e^(-delay s) / (tau s + 1) from one axis of a flight:
    setpoint and measured velocity (m/s) at times ``t`` (s, increasing). Uses the
    ``window_s`` after every setpoint step of at least 0.3 m/s, simulated from the measured
    velocity at the step, jointly over all steps (grid over delay, least squares in K, tau)."""
    t = np.asarray(t, dtype=float)
    sp = np.asarray(setpoint, dtype=float)
    v = np.asarray(velocity, dtype=float)
    if not (t.ndim == sp.ndim == v.ndim == 1 and len(t) == len(sp) == len(v) and len(t) > 10):
        raise ValueError("t, setpoint and velocity must be 1-D arrays of one length (> 10 samples)")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(sp)) and np.all(np.isfinite(v))):
        raise ValueError("t, setpoint and velocity must be finite")
    grid = np.arange(t[0], t[-1], dt)
    spg = sp[np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)]  # held between samples
    vg = np.interp(grid, t, v)
    jumps = np.flatnonzero(np.abs(np.diff(spg)) >= 0.3) + 1
    n_win = round(window_s / dt)
    n_pre = round(max_delay_s / dt) + 1
    windows = [j for j in jumps if n_pre <= j and j + n_win <= len(grid)]
    if not windows:
        raise ValueError("no setpoint step of >= 0.3 m/s with a full window in the data")
    overshoots = []
    for j in windows:
        step = spg[j] - spg[j - 1]
        beyond = (vg[j : j + n_win] - spg[j]) * math.copysign(1.0, step)  # > 0: past the new setpoint
        overshoots.append(max(0.0, float(beyond.max()) / abs(step)))

    from scipy.optimize import least_squares
    from scipy.signal import lfilter

    def residuals(params: np.ndarray, lag: int) -> np.ndarray:
        gain, tau = float(params[0]), float(params[1])
        a = math.exp(-dt / tau)
        out = []
        for j in windows:  # x[i] = a x[i-1] + (1 - a) K cmd[i], from the measured v at the step
            cmd = spg[j - lag : j - lag + n_win]
            sim, _ = lfilter([(1.0 - a) * gain], [1.0, -a], cmd, zi=[a * vg[j]])
            out.append(sim - vg[j : j + n_win])
        return np.concatenate(out)

    best: tuple[float, float, float, int] | None = None
    for lag in range(0, n_pre):
        fit = least_squares(residuals, [1.0, 0.5], bounds=([0.3, 0.02], [1.5, 5.0]), args=(lag,))
        err = float(np.sqrt(np.mean(fit.fun**2)))
        if best is None or err < best[0]:
            best = (err, float(fit.x[0]), float(fit.x[1]), lag)
    assert best is not None
    err, gain, tau, lag = best
    return VelocityFit(VelocityResponse(tau, lag * dt), gain, err, len(windows), float(np.median(overshoots)))


def estimator_margin(position_sigma_m: float, velocity_sigma_mps: float, p: float, k_sigma: float = 2.0) -> float:
    """CBF margin (m) for an estimator that reports 1-sigma horizontal position and velocity
    accuracy: k (sigma_p + 2 sigma_v / p). Non-finite accuracy (not reported) gives inf."""
    if not (math.isfinite(position_sigma_m) and math.isfinite(velocity_sigma_mps)):
        return math.inf
    return k_sigma * (max(position_sigma_m, 0.0) + 2.0 * max(velocity_sigma_mps, 0.0) / p)
