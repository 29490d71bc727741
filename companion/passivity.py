"""Time-domain passivity at the device port: observer and controller (pure).

Hannaford and Ryu, "Time-domain passivity control of haptic interfaces", IEEE T-RA 18(1),
2002. The CBF force law renders a stiff coupling (about 150 N/m, see
:class:`~companion.params.ForceParams`) behind a sampled loop with delay (device latency,
the vehicle's velocity loop); spring plus delay can put energy into the hand and make the
stylus buzz. Nothing in the paper checks this; this module does, sample by sample.

Sign convention: the power the device delivers to the hand is P = F . v (W), with F the
force the device writes (N) and v the stylus velocity (m/s), both in the device frame.

- **Passivity observer (PO)**: E(n) = sum_k F(k) . v(k) dt(k) (J), each force paired with
  the velocity at the start of the period it is held for: the energy the device has put
  into the hand since the observer was reset (H&R's E_obs with the opposite sign).
  A passive port never gives back more than it received: E(n) <= 0 for all n.
- **Passivity controller (PC)**: when the force about to be written would make E > 0, a
  damping force -alpha v is added with alpha = E'/(|v|^2 dt) (N s/m), E' the would-be
  energy, so that the step dissipates exactly the excess (H&R eq. 13, impedance
  causality). From E <= 0 that alpha only cancels the force's push along v, so the force
  never grows; beyond that (an excess left by earlier steps: the device applied more
  than asked, or too late) alpha adds at most ``max_damping`` of real damping, and what
  it could not dissipate stays in E for the next samples. At |v| below ``min_speed`` no
  damping can act and none is tried.
- **Bounded reservoir**: E is floored at ``-reservoir_j``, the most a passive coupling
  could have stored (a 150 N/m spring at the Touch's 3.3 N holds 3.3^2 / 300 = 0.036 J),
  so that energy the hand put in long ago cannot pay for a limit cycle now. The floor
  only ever raises E: the check E <= 0 gets stricter, never looser.
- **Slew margin**: the driver limits how fast the force may change (``max_step`` N per
  period); a push the controller cancels goes on while the force ramps down, about
  P dt |F| / (2 max_step) of energy. With ``max_step`` given the controller acts that
  much earlier, so that the ramp ends with E <= 0.
- **What the port did**: the observer corrects each period with the force that was really
  on the motors (``applied``), which can differ from what the PC wrote: saturation, the
  driver's slew limit and ramp-in, and transport latency (a device that reports the
  force it applies with each sample shows it; else the driver's last write stands in).

:func:`observed_energy` gives E(n) for recorded samples (tests, trial reports).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PortPassivity", "coupling_force", "latency_gain", "observed_energy"]

Vec3 = tuple[float, float, float]

#: the coupling damper fades in over the first this many newtons of CBF force
COUPLING_FADE_N = 0.2


def latency_gain(stiffness: float, coupling_damping: float, latency_s: float, period_s: float) -> float:
    """The scale (0, 1] on a spring of ``stiffness`` (N/m) behind ``latency_s`` (s) of delay
    and a ZOH of ``period_s`` (s) so that k (latency + period/2) <= ``coupling_damping``
    (N s/m). A spring delayed by T pushes back late: over a cycle at w it returns
    k sin(wT)/w of damping's worth of energy, at most k T; the coupling's damper must
    outweigh it (Colgate and Schenkel's b > K T/2 for a ZOH is the same rule with the
    hold's T/2 of effective delay). No damper: no scaling (the paper's law)."""
    delay = latency_s + 0.5 * period_s
    if stiffness <= 0.0 or delay <= 0.0 or coupling_damping <= 0.0:
        return 1.0
    return min(1.0, coupling_damping / (stiffness * delay))


def coupling_force(force: Vec3, velocity: Vec3, damping: float) -> Vec3:
    """``force`` (N) plus a damper (N s/m) on the stylus ``velocity`` (m/s) along the force's
    direction, faded in over the first :data:`COUPLING_FADE_N`: it damps motion into and
    out of the barrier and leaves motion along it, and free motion, alone."""
    fx, fy, fz = force
    mag = math.sqrt(fx * fx + fy * fy + fz * fz)
    if damping <= 0.0 or mag <= 1e-9:
        return force
    nx, ny, nz = fx / mag, fy / mag, fz / mag
    along = velocity[0] * nx + velocity[1] * ny + velocity[2] * nz
    d = damping * min(1.0, mag / COUPLING_FADE_N) * along
    return (fx - d * nx, fy - d * ny, fz - d * nz)


def observed_energy(forces: np.ndarray, velocities: np.ndarray, dt: np.ndarray | float) -> np.ndarray:
    """E(n) (J) for forces (n, 3) N written at samples with stylus velocities (n, 3) m/s,
    ``dt`` (s, scalar or (n,)) the period each force was held."""
    f = np.asarray(forces, dtype=float)
    v = np.asarray(velocities, dtype=float)
    return np.cumsum(np.einsum("ij,ij->i", f, v) * np.asarray(dt, dtype=float))


@dataclass(slots=True)
class PortPassivity:
    """PO + PC for one device port (state updated in place; no clock: ``dt`` is given).

    ``max_damping`` N s/m caps the PC's damping beyond cancelling the push; ``min_speed`` m/s is where it gives up;
    ``reservoir_j`` J floors E (None: unbounded, H&R's original);
    ``enabled=False`` observes only (the control case). Read ``energy_j`` (E), and
    ``dissipated_j`` (J) and ``alpha`` (N s/m, last step) for reports."""

    max_damping: float = 10.0
    min_speed: float = 1e-6
    reservoir_j: float | None = 0.05
    enabled: bool = True
    energy_j: float = 0.0
    dissipated_j: float = 0.0
    max_energy_j: float = 0.0
    alpha: float = 0.0
    _last_force: Vec3 = (0.0, 0.0, 0.0)
    _last_travel: Vec3 = (0.0, 0.0, 0.0)  #: v dt of the last step (m)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_damping) and self.max_damping >= 0.0):
            raise ValueError(f"max_damping must be >= 0 N s/m, got {self.max_damping!r}")
        if not (math.isfinite(self.min_speed) and self.min_speed > 0.0):
            raise ValueError(f"min_speed must be > 0 m/s, got {self.min_speed!r}")
        if self.reservoir_j is not None and not (math.isfinite(self.reservoir_j) and self.reservoir_j >= 0.0):
            raise ValueError(f"reservoir_j must be >= 0 J or None, got {self.reservoir_j!r}")

    def reset(self) -> None:
        """Forget the energy (at engagement: the port starts from rest)."""
        self.energy_j = self.dissipated_j = self.max_energy_j = self.alpha = 0.0
        self._last_force = self._last_travel = (0.0, 0.0, 0.0)

    def step(
        self, force: Vec3, velocity: Vec3, dt: float, applied: Vec3 | None = None, max_step: float | None = None
    ) -> Vec3:
        """The force (N) to write instead of ``force`` (N), to be held for ``dt`` (s) from
        now, with the stylus at ``velocity`` (m/s) now. ``applied`` (N): the force that
        was really on the motors over the last period, as the device reports it, when it
        differs from what this returned then (None: it did not). ``max_step`` (N): the
        device's slew limit per period, if it has one (see the slew margin above)."""
        fx, fy, fz = force
        vx, vy, vz = velocity
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        if applied is not None:  # book what the port really did over the last period
            lf, lv = self._last_force, self._last_travel
            self.energy_j += (applied[0] - lf[0]) * lv[0] + (applied[1] - lf[1]) * lv[1] + (applied[2] - lf[2]) * lv[2]
            self.max_energy_j = max(self.max_energy_j, self.energy_j)
        power = fx * vx + fy * vy + fz * vz  # W, if written as asked
        margin = 0.0
        if max_step is not None and max_step > 0.0 and power > 0.0:
            # a slew-limited device takes |F| / max_step periods to take a push away, and
            # the push goes on meanwhile: start early by the energy of that ramp
            margin = 0.5 * power * dt * math.sqrt(fx * fx + fy * fy + fz * fz) / max_step
        would_be = self.energy_j + margin + power * dt
        alpha = 0.0
        v2 = vx * vx + vy * vy + vz * vz
        if self.enabled and would_be > 0.0 and v2 > self.min_speed * self.min_speed:
            # enough to cancel the force's push along v (|F - alpha v| <= |F| then), plus at
            # most max_damping of real damping for an excess left from earlier steps
            push = max(0.0, fx * vx + fy * vy + fz * vz) / v2
            alpha = min(would_be / (v2 * dt), push + self.max_damping)
            fx, fy, fz = fx - alpha * vx, fy - alpha * vy, fz - alpha * vz
            self.dissipated_j += alpha * v2 * dt
        self.alpha = alpha
        self.energy_j += (fx * vx + fy * vy + fz * vz) * dt
        if self.reservoir_j is not None and self.energy_j < -self.reservoir_j:
            self.energy_j = -self.reservoir_j
        self.max_energy_j = max(self.max_energy_j, self.energy_j)
        out = (fx, fy, fz)
        self._last_force = out
        self._last_travel = (vx * dt, vy * dt, vz * dt)
        return out
