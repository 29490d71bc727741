"""A simulated planar lidar: ray-cast against the emulator's own map, reported as PX4 does.

Each of ``beams`` sectors (centred at ``angle_offset_deg + i * 360 / beams``, clockwise
from the nose) casts ``sub_rays`` rays spread over its width against the true geometry
(walls, boxes and pillars, not the super-ellipses), and reports the nearest hit: the
minimum over the sector, as PX4's collision-prevention map and ArduPilot's proximity
sectors bin it. Gaussian range noise (``noise_m``, 1 sigma) and dropouts (``dropout``, the
probability a sector reports nothing, UINT16_MAX) are drawn from the emulator's seed.

The message is PX4's OBSTACLE_DISTANCE stream as ``OBSTACLE_DISTANCE.hpp`` fills it:
``frame = MAV_FRAME_BODY_FRD``, ``increment = 0`` with ``increment_f`` the sector width,
72 distances in cm (UINT16_MAX unknown or unused, ``max_distance + 1`` no obstacle), and
``time_usec`` the time of the scan since boot. A real PX4 sends it only while its
collision prevention runs (Position mode): in Offboard it is silent, so on a real vehicle
the lidar speaks MAVLink on the companion's link itself; the service reads either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numba import njit

from sim.errors import EmulatorConfigError

if TYPE_CHECKING:
    from companion.maps import Map

__all__ = ["LidarConfig", "PlanarLidar", "cast_rays"]

UINT16_MAX = 65535
_SECTORS = 72


@dataclass(frozen=True)
class LidarConfig:
    """The simulated lidar (counts, Hz, m, deg; ``dropout`` a probability per sector)."""

    beams: int = 72
    rate_hz: float = 10.0
    max_range_m: float = 12.0
    min_range_m: float = 0.1
    noise_m: float = 0.0
    dropout: float = 0.0
    sub_rays: int = 5
    angle_offset_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.beams, int) and 1 <= self.beams <= _SECTORS and 360 % self.beams == 0):
            raise EmulatorConfigError(f"lidar.beams: must divide 360 and be in 1..72, got {self.beams!r}")
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 50.0):
            raise EmulatorConfigError(f"lidar.rate_hz: must be in [1, 50] Hz, got {self.rate_hz!r}")
        if not (math.isfinite(self.max_range_m) and 0.5 <= self.max_range_m <= 600.0):
            raise EmulatorConfigError(f"lidar.max_range_m: must be in [0.5, 600] m, got {self.max_range_m!r}")
        if not (math.isfinite(self.min_range_m) and 0.0 <= self.min_range_m < self.max_range_m):
            raise EmulatorConfigError(f"lidar.min_range_m: must be in [0, max_range_m), got {self.min_range_m!r}")
        if not (math.isfinite(self.noise_m) and 0.0 <= self.noise_m <= 1.0):
            raise EmulatorConfigError(f"lidar.noise_m: must be in [0, 1] m, got {self.noise_m!r}")
        if not (math.isfinite(self.dropout) and 0.0 <= self.dropout <= 1.0):
            raise EmulatorConfigError(f"lidar.dropout: must be in [0, 1], got {self.dropout!r}")
        if not (isinstance(self.sub_rays, int) and 1 <= self.sub_rays <= 32):
            raise EmulatorConfigError(f"lidar.sub_rays: must be in 1..32, got {self.sub_rays!r}")
        if not math.isfinite(self.angle_offset_deg):
            raise EmulatorConfigError(f"lidar.angle_offset_deg: must be finite, got {self.angle_offset_deg!r}")


@njit(cache=True)
def cast_rays(
    ox: float,
    oy: float,
    angles: np.ndarray,
    walls: np.ndarray,
    boxes: np.ndarray,
    circles: np.ndarray,
    max_range: float,
) -> np.ndarray:
    """Range (m) along each ray from (ox, oy) at ``angles`` (rad, map frame, clockwise from
    north) to the first surface, +inf beyond ``max_range``; 0 from inside a solid.

    ``walls`` (k, 3): n_x, n_y, offset of half-planes n.x >= offset (free side);
    ``boxes`` (k, 6): c_x, c_y, cos yaw, sin yaw, half length, half width; ``circles``
    (k, 3): c_x, c_y, radius."""
    out = np.empty(angles.shape[0])
    for r in range(angles.shape[0]):
        dx = math.cos(angles[r])
        dy = math.sin(angles[r])
        best = math.inf
        for k in range(walls.shape[0]):
            nx, ny, off = walls[k, 0], walls[k, 1], walls[k, 2]
            s0 = nx * ox + ny * oy - off
            nd = nx * dx + ny * dy
            if s0 <= 0.0:
                best = 0.0
            elif nd < 0.0:
                best = min(best, s0 / -nd)
        for k in range(circles.shape[0]):
            qx, qy = ox - circles[k, 0], oy - circles[k, 1]
            rad = circles[k, 2]
            c = qx * qx + qy * qy - rad * rad
            if c <= 0.0:
                best = 0.0
                continue
            b = qx * dx + qy * dy
            disc = b * b - c
            if b < 0.0 and disc >= 0.0:
                best = min(best, -b - math.sqrt(disc))
        for k in range(boxes.shape[0]):
            cs, sn = boxes[k, 2], boxes[k, 3]
            px, py = ox - boxes[k, 0], oy - boxes[k, 1]
            q = (cs * px + sn * py, -sn * px + cs * py)
            d = (cs * dx + sn * dy, -sn * dx + cs * dy)
            h = (boxes[k, 4], boxes[k, 5])
            t_in, t_out = -math.inf, math.inf
            miss = False
            for i in range(2):
                if abs(d[i]) < 1e-12:
                    if abs(q[i]) > h[i]:
                        miss = True
                else:
                    t1 = (-h[i] - q[i]) / d[i]
                    t2 = (h[i] - q[i]) / d[i]
                    t_in = max(t_in, min(t1, t2))
                    t_out = min(t_out, max(t1, t2))
            if not miss and t_out >= max(t_in, 0.0):
                best = min(best, max(t_in, 0.0))
        out[r] = best if best <= max_range else math.inf
    return out


class PlanarLidar:
    """The lidar on the emulated vehicle: :meth:`scan` at a true pose gives OBSTACLE_DISTANCE's fields."""

    def __init__(self, config: LidarConfig, world: Map, seed: int = 0) -> None:
        if world.grid is not None:
            raise EmulatorConfigError("lidar: the emulator ray-casts walls, boxes and pillars; a grid map has none")
        self.config = config
        walls = world.all_walls()
        self._walls = np.array([(w.normal[0], w.normal[1], w.offset) for w in walls], dtype=np.float64).reshape(-1, 3)
        self._boxes = np.array(
            [(r.center[0], r.center[1], math.cos(r.yaw), math.sin(r.yaw), r.size[0] / 2, r.size[1] / 2)
             for r in world.rectangles], dtype=np.float64,
        ).reshape(-1, 6)  # fmt: skip
        self._circles = np.array(
            [(c.center[0], c.center[1], c.radius) for c in world.circles], dtype=np.float64
        ).reshape(-1, 3)
        width = 360.0 / config.beams
        self.increment_deg = width
        centres = np.radians(config.angle_offset_deg + width * np.arange(config.beams))
        n = config.sub_rays
        spread = (np.arange(n) + 0.5) / n - 0.5 if n > 1 else np.zeros(1)
        #: body-frame ray angles (rad): beams x sub_rays
        self._rays = (centres[:, None] + math.radians(width) * spread[None, :]).reshape(-1)
        self._rng = np.random.default_rng(seed)
        self.scans = 0

    def ranges(self, north: float, east: float, yaw: float) -> np.ndarray:
        """True sector ranges (m) from (north, east) heading ``yaw`` (map frame), +inf for none."""
        cfg = self.config
        hits = cast_rays(north, east, self._rays + yaw, self._walls, self._boxes, self._circles, cfg.max_range_m)
        result: np.ndarray = hits.reshape(cfg.beams, cfg.sub_rays).min(axis=1)
        return result

    def scan(self, north: float, east: float, yaw: float, time_s: float) -> tuple[Any, ...]:
        """OBSTACLE_DISTANCE's field values, in pymavlink's ``obstacle_distance_encode`` order:
        time_usec, sensor_type, distances, increment, min_distance, max_distance,
        increment_f, angle_offset, frame."""
        cfg = self.config
        ranges = self.ranges(north, east, yaw)
        if cfg.noise_m > 0.0:
            ranges = ranges + self._rng.normal(0.0, cfg.noise_m, ranges.shape)
        max_cm = round(cfg.max_range_m * 100.0)
        min_cm = round(cfg.min_range_m * 100.0)
        cm = np.full(_SECTORS, UINT16_MAX, dtype=np.int64)
        hit = np.isfinite(ranges) & (ranges <= cfg.max_range_m)
        values = np.where(hit, np.clip(np.round(np.nan_to_num(ranges, posinf=0.0) * 100.0), min_cm, max_cm), max_cm + 1)
        if cfg.dropout > 0.0:
            values = np.where(self._rng.random(cfg.beams) < cfg.dropout, UINT16_MAX, values)
        cm[: cfg.beams] = values
        self.scans += 1
        return (
            int(time_s * 1e6), 0, [int(v) for v in cm], 0, min_cm, max_cm, float(self.increment_deg),
            float(cfg.angle_offset_deg), 12,
        )  # fmt: skip
