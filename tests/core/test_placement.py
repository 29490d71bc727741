"""Map placement: the rigid transform between the autopilot's local frame and the map, and
the fit check that names the obstacle and the distance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.maps import load_map
from companion.placement import EARTH_RADIUS_M, MapPlacement, check_fit

finite = st.floats(-50.0, 50.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


@given(finite, finite, angle, finite, finite)
def test_local_and_map_are_inverse_transforms(on: float, oe: float, yaw: float, n: float, e: float) -> None:
    p = MapPlacement(on, oe, yaw)
    back = p.to_map(*p.to_local(n, e))
    assert back == pytest.approx((n, e), abs=1e-9)
    vn, ve = p.vector_to_local(*p.vector_to_map(n, e))
    assert (vn, ve) == pytest.approx((n, e), abs=1e-9)
    assert math.hypot(*p.vector_to_map(n, e)) == pytest.approx(math.hypot(n, e), abs=1e-9)  # rigid


def test_start_pose_placement_puts_the_maps_start_where_the_vehicle_is() -> None:
    m = load_map("paper_hallway")  # start (1, 1), yaw 0
    p = MapPlacement.at_start_pose(m, 3.0, -2.0, math.radians(30.0))
    assert p.to_map(3.0, -2.0) == pytest.approx((1.0, 1.0))
    assert p.yaw_to_map(math.radians(30.0)) == pytest.approx(0.0)
    # the map's north (its x axis) is the vehicle's heading: 30 deg east of local north
    assert p.vector_to_local(1.0, 0.0) == pytest.approx((math.cos(math.radians(30)), math.sin(math.radians(30))))
    flat = MapPlacement.at_start_pose(m, 3.0, -2.0, math.radians(30.0), align_heading=False)
    assert flat.yaw == 0.0 and flat.to_map(3.0, -2.0) == pytest.approx((1.0, 1.0))
    # PX4 and ArduPilot boot at local (0, 0): the map's origin lands 1 m south-west of it
    boot = MapPlacement.at_start_pose(m, 0.0, 0.0, 0.0)
    assert (boot.origin_north, boot.origin_east) == pytest.approx((-1.0, -1.0))


def test_fixed_and_geodetic_placements() -> None:
    p = MapPlacement.fixed(-1.0, -1.0, 90.0)
    assert p.to_local(1.0, 0.0) == pytest.approx((-1.0, 0.0))  # the map's x axis points east
    home = (47.397742, 8.545594)
    # an origin 10 m north and 20 m east of a home that is itself at local (2, 3)
    lat = home[0] + math.degrees(10.0 / EARTH_RADIUS_M)
    lon = home[1] + math.degrees(20.0 / (EARTH_RADIUS_M * math.cos(math.radians(home[0]))))
    g = MapPlacement.from_geodetic(lat, lon, 0.0, home_latitude_deg=home[0], home_longitude_deg=home[1],
                                   home_north=2.0, home_east=3.0)  # fmt: skip
    assert (g.origin_north, g.origin_east) == pytest.approx((12.0, 23.0), abs=1e-6)
    with pytest.raises(ValueError, match="finite"):
        MapPlacement(math.nan, 0.0, 0.0)


def test_fit_names_the_obstacle_and_the_distance() -> None:
    m = load_map("paper_hallway")
    ok = check_fit(m, 1.0, 1.0, 0.25, 0.1)
    assert ok.ok and ok.clearance == pytest.approx(0.65)
    wall = check_fit(m, 1.0, 0.1, 0.25)
    assert not wall.ok and wall.clearance == pytest.approx(-0.15)
    assert wall.message() == "the vehicle disc overlaps wall boundary.east_min by 0.15 m (at map N 1.00 E 0.10 m)"
    box = check_fit(m, 1.0, 2.1, 0.25)  # against the west divider (east 2.0-2.5)
    assert "rectangle west_divider by 0.35 m" in box.message()
    outside = check_fit(m, -2.0, 1.0, 0.25)
    assert not outside.ok and not outside.inside and "outside the map" in outside.message()
    margin = check_fit(m, 1.0, 0.5, 0.25, 0.3)  # fits the disc, not the disc plus margin
    assert not margin.ok and margin.clearance == pytest.approx(-0.05)
    nan = check_fit(m, math.nan, 1.0, 0.25)
    assert not nan.ok


def test_map_nearest_reports_the_surface() -> None:
    m = load_map("paper_hallway")
    contact = m.nearest(np.array((5.0, 1.0)))
    assert contact.label == "wall boundary.east_min" and contact.distance == pytest.approx(1.0)
