"""Where the map lies in the autopilot's local frame, and whether the vehicle fits in it.

PX4 and ArduPilot boot at local (0, 0) wherever the vehicle stands and know nothing of a
map. A :class:`MapPlacement` is the rigid transform between the autopilot's local NED
frame and the map frame (both metres, x north, y east, yaw from north towards east):

    local = origin + R(yaw) map          map = R(-yaw) (local - origin)

Three ways to get one (``[placement]`` in the service config):

- :meth:`MapPlacement.at_start_pose`: the map's ``[start]`` pose is wherever the vehicle
  is when the operator engages (translation, and heading unless ``align_heading`` is off);
- :meth:`MapPlacement.fixed`: a surveyed origin in the local frame;
- :meth:`MapPlacement.from_geodetic`: a surveyed origin as latitude, longitude (deg),
  turned into local metres through the autopilot's home (flat earth over the map).

:func:`check_fit` says whether the vehicle disc, grown by a margin, is inside the map and
clear of every obstacle, naming the nearest obstacle and the distance when it is not.

Pure: no clocks, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.maps import Map

__all__ = ["EARTH_RADIUS_M", "Fit", "MapPlacement", "check_fit"]

EARTH_RADIUS_M = 6_371_000.0


@dataclass(frozen=True, slots=True)
class MapPlacement:
    """The map frame in the local frame: origin (m, local NED) and yaw (rad) of the map's x axis."""

    origin_north: float = 0.0
    origin_east: float = 0.0
    yaw: float = 0.0
    how: str = "identity"  #: where it came from, for messages

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.origin_north, self.origin_east, self.yaw)):
            raise ValueError(f"map placement must be finite, got {self!r}")

    # ------------------------------------------------------------ constructors
    @classmethod
    def at_start_pose(
        cls, m: Map, local_north: float, local_east: float, local_yaw: float, *, align_heading: bool = True
    ) -> MapPlacement:
        """The placement that puts ``m.start`` at the vehicle's local pose (m, m, rad); with
        ``align_heading`` off the map keeps the local frame's orientation."""
        yaw = _wrap(local_yaw - m.start.yaw) if align_heading else 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        sn, se = m.start.north, m.start.east
        return cls(local_north - (c * sn - s * se), local_east - (s * sn + c * se), yaw, "start pose at engagement")

    @classmethod
    def fixed(cls, origin_north: float, origin_east: float, yaw_deg: float) -> MapPlacement:
        """A surveyed placement: the map origin at (north, east) m of the local frame."""
        return cls(float(origin_north), float(origin_east), math.radians(yaw_deg), "fixed local origin")

    @classmethod
    def from_geodetic(
        cls,
        latitude_deg: float,
        longitude_deg: float,
        yaw_deg: float,
        *,
        home_latitude_deg: float,
        home_longitude_deg: float,
        home_north: float = 0.0,
        home_east: float = 0.0,
    ) -> MapPlacement:
        """A surveyed geodetic origin, placed through the autopilot's home: its latitude,
        longitude (deg) and its local position (m)."""
        north = math.radians(latitude_deg - home_latitude_deg) * EARTH_RADIUS_M
        east = (
            math.radians(_wrap_deg(longitude_deg - home_longitude_deg))
            * EARTH_RADIUS_M
            * math.cos(math.radians(home_latitude_deg))
        )
        return cls(home_north + north, home_east + east, math.radians(yaw_deg), "geodetic origin")

    # -------------------------------------------------------------- transforms
    def to_map(self, local_north: float, local_east: float) -> tuple[float, float]:
        """A local position (m) in the map frame (m)."""
        dn, de = local_north - self.origin_north, local_east - self.origin_east
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * dn + s * de, -s * dn + c * de

    def to_local(self, map_north: float, map_east: float) -> tuple[float, float]:
        """A map position (m) in the local frame (m)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return self.origin_north + c * map_north - s * map_east, self.origin_east + s * map_north + c * map_east

    def vector_to_map(self, north: float, east: float) -> tuple[float, float]:
        """A local vector (velocity, m/s) in the map frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * north + s * east, -s * north + c * east

    def vector_to_local(self, north: float, east: float) -> tuple[float, float]:
        """A map-frame vector (velocity, m/s) in the local frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * north - s * east, s * north + c * east

    def yaw_to_map(self, local_yaw: float) -> float:
        """A local heading (rad) in the map frame (rad)."""
        return _wrap(local_yaw - self.yaw)

    def describe(self) -> str:
        return (
            f"map origin at local N {self.origin_north:.2f} E {self.origin_east:.2f} m, "
            f"yaw {math.degrees(self.yaw):.1f} deg ({self.how})"
        )


@dataclass(frozen=True, slots=True)
class Fit:
    """Whether a disc fits at a map position: ``clearance`` (m) from the disc grown by the
    margin to the nearest surface (negative: overlap), that surface's ``obstacle`` label,
    and ``inside`` the map's boundary."""

    ok: bool
    clearance: float
    obstacle: str
    inside: bool
    position: tuple[float, float]

    def message(self) -> str:
        n, e = self.position
        if not self.inside:
            return f"the vehicle at map N {n:.2f} E {e:.2f} m is outside the map"
        if self.clearance < 0.0:
            return (
                f"the vehicle disc overlaps {self.obstacle} by {-self.clearance:.2f} m (at map N {n:.2f} E {e:.2f} m)"
            )
        return f"the vehicle is {self.clearance:.2f} m clear of {self.obstacle} (at map N {n:.2f} E {e:.2f} m)"


def check_fit(m: Map, map_north: float, map_east: float, radius_m: float, margin_m: float = 0.0) -> Fit:
    """Does a disc of ``radius_m`` + ``margin_m`` at the map position (m) fit? (exact geometry)."""
    position = (float(map_north), float(map_east))
    if not (math.isfinite(position[0]) and math.isfinite(position[1])):
        return Fit(False, -math.inf, "nothing (position not finite)", False, position)
    contact = m.nearest(position)
    inside = m.boundary.contains(np.array(position)) if m.boundary is not None else True
    clearance = float(contact.distance) - radius_m - margin_m
    return Fit(inside and clearance >= 0.0, clearance, contact.label, inside, position)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _wrap_deg(angle: float) -> float:
    return (angle + 180.0) % 360.0 - 180.0
