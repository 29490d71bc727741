"""Per-trial metrics as the paper defines them (Sec. IV-D), on a recorded trajectory.

- ``D_total`` (m): distance travelled, the length of the polyline of recorded positions.
- ``T_trial`` (s): end minus start; start at the first non-zero velocity command, end
  over the last target or at the crash.
- ``V_avg`` (m/s): time average of the linear speed |v| over the trial (trapezoidal).
- ``T_collision`` (s): total time in contact with a wall; from a cumulative contact clock
  when one is recorded (exact), otherwise from contact flags (sample-and-hold).
- failure: the trial ended in a crash ("lost flight").

Positions m (NED), velocities m/s, times s. Pure functions; no simulation here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "Trajectory",
    "TrialMetrics",
    "average_speed",
    "collision_time",
    "compute_metrics",
    "total_distance",
    "trial_start",
]

#: The four continuous metrics, in the paper's order (Fig. 4 a-d).
METRIC_NAMES = ("d_total", "t_trial", "v_avg", "t_collision")


@dataclass(frozen=True)
class Trajectory:
    """Samples of one trial: ``t`` (n,) s, ``position`` (n, 2) m, ``velocity`` (n, 2) m/s,
    ``in_contact`` (n,) bool, optional ``contact_clock`` (n,) s cumulative contact time."""

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    in_contact: np.ndarray
    contact_clock: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.position.shape != (n, 2) or self.velocity.shape != (n, 2) or self.in_contact.shape != (n,):
            raise ValueError("Trajectory: t (n,), position/velocity (n, 2), in_contact (n,) required")
        if n > 1 and np.any(np.diff(self.t) < 0):
            raise ValueError("Trajectory: t must be non-decreasing")


@dataclass(frozen=True)
class TrialMetrics:
    """The paper's metrics for one trial (m, s, m/s, s) and its outcome."""

    d_total: float
    t_trial: float
    v_avg: float
    t_collision: float
    failed: bool
    outcome: str  # "success", "crash" or "timeout"
    targets_reached: int

    def as_dict(self) -> dict[str, float | bool | str | int]:
        return asdict(self)


def total_distance(position: np.ndarray) -> float:
    """Length (m) of the polyline through ``position`` (n, 2)."""
    if len(position) < 2:
        return 0.0
    d = np.diff(np.asarray(position, dtype=float), axis=0)
    return float(np.hypot(d[:, 0], d[:, 1]).sum())


def average_speed(t: np.ndarray, velocity: np.ndarray) -> float:
    """Time-averaged speed (m/s) over [t0, tn] (trapezoidal rule); 0 for < 2 samples."""
    if len(t) < 2 or float(t[-1] - t[0]) <= 0.0:
        return 0.0
    speed = np.hypot(velocity[:, 0], velocity[:, 1])
    area = float(np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t)))
    return area / float(t[-1] - t[0])


def collision_time(t: np.ndarray, in_contact: np.ndarray, contact_clock: np.ndarray | None = None) -> float:
    """Time in contact (s): clock difference if given, else sum of intervals whose start
    sample is in contact (sample-and-hold)."""
    if contact_clock is not None and len(contact_clock) >= 1:
        return float(contact_clock[-1] - contact_clock[0])
    if len(t) < 2:
        return 0.0
    flags = np.asarray(in_contact, dtype=bool)[:-1]
    return float(np.sum(np.diff(t)[flags]))


def trial_start(t: np.ndarray, command_speed: np.ndarray) -> float | None:
    """Time (s) of the first non-zero velocity command; None if there is none."""
    nz = np.flatnonzero(np.asarray(command_speed) > 0.0)
    return float(t[nz[0]]) if len(nz) else None


def compute_metrics(traj: Trajectory, t_start: float, t_end: float, outcome: str, targets_reached: int) -> TrialMetrics:
    """Metrics on the part of ``traj`` within [t_start, t_end] (s)."""
    if outcome not in ("success", "crash", "timeout"):
        raise ValueError(f"unknown outcome {outcome!r}")
    sel = (traj.t >= t_start - 1e-9) & (traj.t <= t_end + 1e-9)
    t = traj.t[sel]
    clock = traj.contact_clock[sel] if traj.contact_clock is not None else None
    return TrialMetrics(
        d_total=total_distance(traj.position[sel]),
        t_trial=float(t_end - t_start),
        v_avg=average_speed(t, traj.velocity[sel]),
        t_collision=collision_time(t, traj.in_contact[sel], clock),
        failed=outcome == "crash",
        outcome=outcome,
        targets_reached=int(targets_reached),
    )
