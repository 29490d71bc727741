"""Rate-control mapping: dead-zone, scaling, first-person frame, forces back to the device."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.params import TeleopParams
from companion.teleop import (
    body_to_world,
    reference_acceleration,
    safe_velocity,
    stylus_to_velocity,
    world_force_to_device,
    world_to_body,
    yaw_rate_command,
)

P = TeleopParams()


def stylus(forward: float, right: float) -> np.ndarray:
    """Device-frame position (x right, y up, z towards the operator)."""
    return np.array([right, 0.0, -forward])


def test_dead_zone_is_one_centimetre() -> None:
    inside = stylus_to_velocity(stylus(0.0099, 0.0), 0.0, P)
    assert inside.in_dead_zone and np.all(inside.velocity == 0.0)
    diagonal = stylus_to_velocity(stylus(0.007, 0.007), 0.0, P)  # 9.9 mm radially
    assert diagonal.in_dead_zone
    outside = stylus_to_velocity(stylus(0.0101, 0.0), 0.0, P)
    assert not outside.in_dead_zone and outside.velocity[0] == pytest.approx(0.005)


def test_two_centimetres_per_metre_per_second_beyond_the_dead_zone() -> None:
    cmd = stylus_to_velocity(stylus(0.03, 0.0), 0.0, P)  # 2 cm past the dead-zone
    assert cmd.velocity == pytest.approx([1.0, 0.0])
    cmd = stylus_to_velocity(stylus(0.0, -0.05), 0.0, P)  # 4 cm past, to the left
    assert cmd.velocity == pytest.approx([0.0, -2.0])
    capped = stylus_to_velocity(stylus(0.5, 0.0), 0.0, P)
    assert capped.velocity == pytest.approx([P.max_speed, 0.0])


def test_first_person_frame_rotates_with_yaw() -> None:
    east = stylus_to_velocity(stylus(0.03, 0.0), math.pi / 2, P)  # facing east, stylus forward
    assert east.velocity == pytest.approx([0.0, 1.0])
    assert east.body == pytest.approx([1.0, 0.0])
    right_when_east = stylus_to_velocity(stylus(0.0, 0.03), math.pi / 2, P)  # camera right = south
    assert right_when_east.velocity == pytest.approx([-1.0, 0.0])
    v = np.array([0.3, -1.2])
    for yaw in np.linspace(-3, 3, 13):
        assert world_to_body(body_to_world(v, yaw), yaw) == pytest.approx(v)


def test_world_forces_rotate_back_into_the_device_frame() -> None:
    # facing east, a force pushing west (towards the operator's back) pulls the stylus towards the operator (+z)
    device = world_force_to_device(np.array([0.0, -2.0]), math.pi / 2)
    assert device == pytest.approx([0.0, 0.0, 2.0])
    # facing north, a force to the east is a force to the operator's right (+x)
    assert world_force_to_device(np.array([0.0, 1.5]), 0.0) == pytest.approx([1.5, 0.0, 0.0])


def test_yaw_buttons() -> None:
    assert yaw_rate_command(True, False, P) == pytest.approx(-0.038)
    assert yaw_rate_command(False, True, P) == pytest.approx(0.038)
    assert yaw_rate_command(True, True, P) == 0.0
    assert yaw_rate_command(False, False, P) == 0.0


def test_reference_acceleration_and_safe_velocity_invert_each_other() -> None:
    v_c, v = np.array([1.0, 0.5]), np.array([0.2, 0.7])
    u_ref = reference_acceleration(v_c, v, P)
    assert u_ref == pytest.approx((v_c - v) / P.horizon_s)
    assert safe_velocity(v, u_ref, P) == pytest.approx(v_c)


def test_non_finite_stylus_gives_zero_command() -> None:
    cmd = stylus_to_velocity(np.array([np.nan, 0.0, 0.0]), 0.0, P)
    assert np.all(cmd.velocity == 0.0) and not cmd.in_dead_zone
