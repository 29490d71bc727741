"""Rate control: stylus displacement to velocity command, and forces back to the device.

Frames:

- **device** (OpenHaptics convention): x to the operator's right, y up, z towards the
  operator; metres from the workspace centre, newtons.
- **body** (first-person): forward, right. Stylus forward (away from the operator, -z)
  commands motion along the camera, stylus right (+x) to the camera's right.
- **world**: the map's NED horizontal frame (x north, y east); yaw psi from north
  towards east. forward = (cos psi, sin psi), right = (-sin psi, cos psi).

The mapping (paper Sec. IV-A): the planar displacement d = (forward, right) of the
stylus beyond a 1 cm dead-zone maps to speed (|d| - dead_zone) / gain with gain 2 cm per
m/s, along d, saturated at ``max_speed``; two buttons command yaw at +-0.038 rad/s
(button 0 counter-clockwise seen from above, i.e. negative NED yaw rate; button 1
clockwise). u_ref = (v_c - v) / horizon (see :class:`~companion.params.TeleopParams`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from companion.params import TeleopParams

__all__ = [
    "VelocityCommand",
    "body_to_world",
    "reference_acceleration",
    "safe_velocity",
    "stylus_to_velocity",
    "world_force_to_device",
    "world_to_body",
    "world_to_body_floats",
    "yaw_rate_command",
]


class VelocityCommand(NamedTuple):
    """A velocity command: ``velocity`` (m/s, world NED x, y), ``body`` (m/s, forward,
    right), ``in_dead_zone`` (the stylus is inside the dead-zone: a hover command)."""

    velocity: np.ndarray
    body: np.ndarray
    in_dead_zone: bool


def _body_to_world(forward: float, right: float, yaw: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * forward - s * right, s * forward + c * right)


def world_to_body_floats(north: float, east: float, yaw: float) -> tuple[float, float]:
    """:func:`world_to_body` on floats: (north, east) -> (forward, right) for yaw (rad)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * north + s * east, -s * north + c * east)


def body_to_world(vector_body: np.ndarray, yaw: float) -> np.ndarray:
    """(forward, right) -> (north, east) for the vehicle's yaw (rad)."""
    return np.array(_body_to_world(float(vector_body[0]), float(vector_body[1]), yaw))


def world_to_body(vector_world: np.ndarray, yaw: float) -> np.ndarray:
    """(north, east) -> (forward, right) for the vehicle's yaw (rad)."""
    return np.array(world_to_body_floats(float(vector_world[0]), float(vector_world[1]), yaw))


def stylus_to_velocity(
    stylus_device: Sequence[float] | np.ndarray, yaw: float, params: TeleopParams
) -> VelocityCommand:
    """Velocity command (m/s, world) from the stylus position (m, device frame).

    Non-finite input gives a zero command flagged ``in_dead_zone=False`` with NaN-free
    arrays; the service treats a non-finite sample as a device fault before this.
    """
    forward = -float(stylus_device[2])
    right = float(stylus_device[0])
    if not (math.isfinite(forward) and math.isfinite(right) and math.isfinite(yaw)):
        return VelocityCommand(np.zeros(2), np.zeros(2), False)
    distance = math.hypot(forward, right)
    if distance <= params.dead_zone_m:
        return VelocityCommand(np.zeros(2), np.zeros(2), True)
    speed = min((distance - params.dead_zone_m) / params.gain_m_per_mps, params.max_speed)
    scale = speed / distance
    f, r = forward * scale, right * scale
    return VelocityCommand(np.array(_body_to_world(f, r, yaw)), np.array((f, r)), False)


def yaw_rate_command(ccw_pressed: bool, cw_pressed: bool, params: TeleopParams) -> float:
    """Yaw rate (rad/s, NED: positive clockwise seen from above); both or none -> 0."""
    if ccw_pressed == cw_pressed:
        return 0.0
    return -params.yaw_rate if ccw_pressed else params.yaw_rate


def reference_acceleration(v_command: np.ndarray, v_vehicle: np.ndarray, params: TeleopParams) -> np.ndarray:
    """u_ref = (v_c - v) / horizon (m/s^2)."""
    h = params.horizon_s
    return np.array(
        ((float(v_command[0]) - float(v_vehicle[0])) / h, (float(v_command[1]) - float(v_vehicle[1])) / h)
    )


def safe_velocity(v_vehicle: np.ndarray, u_safe: np.ndarray, params: TeleopParams) -> np.ndarray:
    """The velocity command that realises u_safe over the horizon: v + u_safe * horizon (m/s)."""
    h = params.horizon_s
    return np.array((float(v_vehicle[0]) + float(u_safe[0]) * h, float(v_vehicle[1]) + float(u_safe[1]) * h))


def world_force_to_device(force_world: np.ndarray, yaw: float) -> np.ndarray:
    """A world-frame horizontal force (N) as a device-frame force (N, x right, y up, z to operator)."""
    return np.array(force_world_to_device(float(force_world[0]), float(force_world[1]), yaw))


def force_world_to_device(north: float, east: float, yaw: float) -> tuple[float, float, float]:
    """:func:`world_force_to_device` on floats: (north, east) N -> (x, y, z) N, device frame."""
    forward, right = world_to_body_floats(north, east, yaw)
    return (right, 0.0, -forward)
