"""A hand pushing steadily into a wall under CBF force feedback: is the rendering stable?

Lockstep at the servo rate (1 kHz), no clocks or I/O. The pieces are the service's own:
:class:`~companion.controller.TeleopController` (condition CBF, the force and the safe
command: ``both`` mode, so the vehicle stops at the wall and the hand keeps pushing),
:class:`~companion.passivity.PortPassivity` and :class:`~drivers.sim.StylusModel` (stylus
mass, its damping and the paper's springs). Around them:

- **the hand**: a grip of stiffness ``grip_stiffness`` (N/m) around an intended stylus
  position that asks for ``intent_mps`` straight at the wall (ramped in over 0.2 s), with
  damping ``hand_damping`` (N s/m); the hand's mass is part of the stylus's. Grip
  stiffness of a hand holding a stylus spans about 60-600 N/m from relaxed to a tight
  grip (Hajian and Howe 1997; Kuchenbecker et al. 2003).
- **device latency**: ``latency_s`` of pure delay between the force the servo decides and
  the force on the motors (USB/CAN transport, the device's own filtering).
- **the vehicle**: a first-order velocity loop (time constant ``vehicle_tau_s``), starting
  at rest just outside the wall's barrier.

The force law is a stiff spring: near the wall F = K_f (u_safe - u_ref) changes by
K_f / (horizon * gain) = 150 N/m of stylus travel. Behind a delay T a spring k acts like a
negative damping of about k sin(w T) / w; against a light, lightly damped grip that can
outweigh the stylus's and the hand's damping and the stylus buzzes at the grip's natural
frequency.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, replace

import numpy as np

from companion.controller import CommandMode, TeleopController, VehicleSample
from companion.feedback import Condition
from companion.maps import Map, parse_map
from companion.params import CoreParams
from companion.passivity import PortPassivity
from drivers.sim import HandAction, StylusModel

__all__ = ["WallPush", "WallPushResult", "run_wall_push", "wall_map"]


def wall_map() -> Map:
    """A 20 m x 20 m room; the vehicle starts at rest on the edge of the north wall's barrier (b = 0.001 m)."""
    return parse_map(
        {
            "name": "wall_push",
            "altitude_m": 1.5,
            "vehicle_radius_m": 0.25,
            "boundary": {"north_min": 0.0, "north_max": 20.0, "east_min": 0.0, "east_max": 20.0},
            "start": {"north": 19.649, "east": 10.0, "yaw_deg": 0.0},
            "targets": [{"position": [10.0, 10.0], "radius": 0.5}],
        },
        source="<wall_push>",
    )


@dataclass(frozen=True)
class WallPush:
    """One case. ``rendering``: True renders for the device port as the service does
    (latency scaling, coupling damper, passivity controller: :mod:`companion.passivity`),
    False is the paper's bare law (the control case). Units: N/m, s, m/s, Hz."""

    grip_stiffness: float = 300.0
    hand_damping_ratio: float = 0.2
    latency_s: float = 0.0
    rendering: bool = True
    intent_mps: float = 1.0
    duration_s: float = 3.0
    rate_hz: float = 1000.0
    vehicle_tau_s: float = 1.0 / 1.8

    @property
    def hand_damping(self) -> float:
        """N s/m: the grip's damping at its damping ratio, with the stylus's mass."""
        return 2.0 * self.hand_damping_ratio * math.sqrt(self.grip_stiffness * StylusModel().mass)


@dataclass
class WallPushResult:
    """Time (s), the force written (N, device frame, (n, 3)), stylus velocity (m/s), the
    observed energy E (J, :mod:`companion.passivity`), the vehicle's north (m)."""

    t: np.ndarray
    force: np.ndarray
    stylus_velocity: np.ndarray
    energy: np.ndarray
    north: np.ndarray
    wall_north: float

    def peak_to_peak(self, after_s: float = 0.5) -> float:
        """Peak-to-peak (N) of the force's magnitude after ``after_s``."""
        f = np.linalg.norm(self.force[self.t >= after_s], axis=1)
        return float(f.max() - f.min()) if f.size else 0.0

    @property
    def max_energy(self) -> float:
        return float(self.energy.max())

    @property
    def final_force(self) -> float:
        return float(np.linalg.norm(self.force[-1]))


def run_wall_push(case: WallPush, params: CoreParams | None = None) -> WallPushResult:
    """Fly one case; see the module docstring."""
    m = wall_map()
    params = params or CoreParams()
    force_params = replace(params.force, device_latency_s=case.latency_s)
    if not case.rendering:
        force_params = replace(force_params, coupling_damping=0.0, passivity=False)
    params = replace(params, force=force_params)
    controller = TeleopController(m, params, Condition.CBF, CommandMode.BOTH)
    observer = PortPassivity(enabled=False, reservoir_j=params.force.pc_reservoir_j)  # E of the control case too
    stylus = StylusModel(max_force=params.force.max_force_n)
    dt = 1.0 / case.rate_hz
    n = round(case.duration_s * case.rate_hz)
    delay = round(case.latency_s * case.rate_hz)
    pipe: collections.deque[tuple[float, float, float]] = collections.deque([(0.0, 0.0, 0.0)] * delay)
    teleop = params.teleop
    target_offset = teleop.dead_zone_m + case.intent_mps * teleop.gain_m_per_mps  # m, forward = -z
    applied: tuple[float, float, float] = (0.0, 0.0, 0.0)
    north, east, vn, ve = m.start.north, m.start.east, 0.0, 0.0
    t_out = np.empty(n)
    f_out = np.empty((n, 3))
    v_out = np.empty((n, 3))
    e_out = np.empty(n)
    north_out = np.empty(n)
    for k in range(n):
        t = k * dt
        p, v = stylus.position, stylus.velocity
        vehicle = VehicleSample(np.array((north, east)), np.array((vn, ve)), 0.0)
        # the device reports the force on its motors over the last period (`applied`)
        out = controller.step(
            np.asarray(p), False, False, vehicle, stylus_velocity=v, period_s=dt, applied_force=applied
        )
        fd = out.force_device
        force = (float(fd[0]), float(fd[1]), float(fd[2]))
        observer.step(force, v, dt, applied)
        pipe.append(force)
        applied = pipe.popleft()
        ramp = min(1.0, t / 0.2)
        intent_z = -target_offset * ramp
        hand = HandAction(
            force=(
                -case.grip_stiffness * p[0] - case.hand_damping * v[0],
                0.0,
                case.grip_stiffness * (intent_z - p[2]) - case.hand_damping * v[2],
            )
        )
        stylus.step(dt, hand, applied)
        sp = out.velocity_setpoint
        vn += (float(sp[0]) - vn) * dt / case.vehicle_tau_s
        ve += (float(sp[1]) - ve) * dt / case.vehicle_tau_s
        north += vn * dt
        east += ve * dt
        t_out[k] = t
        f_out[k] = force
        v_out[k] = v
        e_out[k] = observer.energy_j
        north_out[k] = north
    assert m.boundary is not None
    return WallPushResult(t_out, f_out, v_out, e_out, north_out, m.boundary.north_max)


def _report(case: WallPush, result: WallPushResult) -> str:
    return (
        f"k {case.grip_stiffness:5.0f} N/m  latency {case.latency_s * 1e3:4.0f} ms"
        f"  {'rendered' if case.rendering else 'bare    '}"
        f"  force {result.final_force:.2f} N  p-p after 0.5 s {result.peak_to_peak():.3f} N"
        f"  max E {result.max_energy * 1e3:+.3f} mJ  closest {result.wall_north - result.north.max():.3f} m"
    )


if __name__ == "__main__":  # a quick table: python -m sim.haptic_stability
    for stiffness in (60.0, 150.0, 300.0, 600.0):
        for latency in (0.0, 0.005, 0.020):
            for rendering in (False, True):
                c = WallPush(grip_stiffness=stiffness, latency_s=latency, rendering=rendering)
                print(_report(c, run_wall_push(c)), flush=True)

