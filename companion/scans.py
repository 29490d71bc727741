"""Range sensors: OBSTACLE_DISTANCE and DISTANCE_SENSOR decoded, and the obstacle memory (pure).

**Decoding** (:func:`decode_obstacle_distance`, :func:`decode_distance_sensor`) turns a
message's fields (a mapping, as MAVSDK's MavlinkDirect or pymavlink give them) into a
:class:`RangeScan`, or raises :class:`~companion.errors.ScanError` naming the field. The
special values are common.xml's, which PX4's ``obstacle_distance`` topic repeats:

- ``distances[i] == UINT16_MAX``: unknown / not used (NaN in the scan);
- ``0 <= distances[i] <= max_distance``: an obstacle at that range (0 is valid: touching);
- ``distances[i] == max_distance + 1``: no obstacle within ``max_distance`` (+inf);
- anything between ``max_distance + 1`` and ``UINT16_MAX``: out of range, unused (NaN,
  counted in :attr:`RangeScan.out_of_range`).

Sector ``i`` is centred at ``angle_offset + i * increment`` degrees, clockwise, from north
(``MAV_FRAME_GLOBAL`` / ``MAV_FRAME_LOCAL_NED``) or from the nose (``MAV_FRAME_BODY_FRD``),
and is ``increment`` wide (PX4's ``ObstacleMath::get_lower_bound_angle``). Any other frame
is refused, as PX4's collision prevention refuses it. ``increment_f`` overrides
``increment`` when non-zero; only the first ``360 / |increment|`` sectors are used.
DISTANCE_SENSOR is one sector along its orientation (``ROTATION_NONE`` forward,
``ROTATION_YAW_45 * k`` clockwise, as PX4 and ArduPilot read it); up- and down-facing
sensors say nothing about the horizontal plane and are skipped.

**Shape of a return.** Each return at range r in a sector of width w becomes a *disc*
centred on the return, of radius r tan(w/2) (half the sector's arc), as a pillar: b =
|x - c| - (r tan(w/2) + r_e), with the pillar's analytic gradient and Hessian
(:func:`companion.barriers.circle_barrier`). Discs rather than half-planes normal to the
beam because a half-plane through a return seen at a grazing angle (a corridor's side wall
ahead) cuts across the free corridor, while a disc only claims where the return could be.
Adjacent discs on a wall facing the sensor touch; on a wall seen at incidence a their
spacing grows as 1/cos a, and the vehicle's own radius r_e closes the gaps up to spacing 2
r_e (the returns get denser as the vehicle closes in). A sector's range is the nearest
obstacle in it (PX4 and ArduPilot bin the minimum), so a sector also *clears*: remembered
discs inside it and nearer than its range less ``clear_margin_m`` are forgotten.

**Memory** (:class:`ObstacleMemory`, map frame): discs are kept one per ``cell_m`` cell
(the newest wins) for ``keep_s`` after they were last seen, so returns that leave the
field of view stay barriers for that long. **Unknown space** is conservative by default
(``unknown="blocked"``): a bearing (72 bins of 5 degrees, centred on k 5 degrees from
north) that no sector has measured for ``unknown_hold_s`` gets a virtual disc ``unknown_range_m`` from the vehicle,
re-placed at every scan, so the vehicle moves into space nobody has looked at only as fast
as it could stop within that range; ``unknown="free"`` treats it as empty.

Everything here is pure: times are arguments, nothing is logged.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.errors import ScanError

__all__ = [
    "FRAME_BODY_FRD",
    "FRAME_GLOBAL",
    "FRAME_LOCAL_NED",
    "UINT16_MAX",
    "ObstacleMemory",
    "RangeScan",
    "coarsen_discs",
    "decode_distance_sensor",
    "decode_obstacle_distance",
    "map_bearings",
]

UINT16_MAX = 65535
FRAME_GLOBAL = 0  #: MAV_FRAME_GLOBAL: north aligned
FRAME_LOCAL_NED = 1  #: MAV_FRAME_LOCAL_NED: north aligned
FRAME_BODY_FRD = 12  #: MAV_FRAME_BODY_FRD: the vehicle's nose
_FRAMES = {
    FRAME_GLOBAL: "MAV_FRAME_GLOBAL", FRAME_LOCAL_NED: "MAV_FRAME_LOCAL_NED", FRAME_BODY_FRD: "MAV_FRAME_BODY_FRD",
}  # fmt: skip
_SECTORS = 72
#: DISTANCE_SENSOR orientations in the horizontal plane: MAV_SENSOR_ROTATION_NONE .. YAW_315
_HORIZONTAL_ORIENTATIONS = range(8)
_ROTATION_CUSTOM = 100
#: half-width (rad) of a DISTANCE_SENSOR that reports no horizontal field of view
DEFAULT_HALF_WIDTH_RAD = math.radians(2.5)
_BINS = 72
_BIN_WIDTH = 2.0 * math.pi / _BINS


@dataclass(frozen=True)
class RangeScan:
    """One decoded scan: sectors of one sensor at one time.

    ``bearings`` (rad): sector centres, clockwise, from north (``body_frame`` False) or from
    the nose; ``ranges`` (m): finite a return, +inf no obstacle within ``max_range_m``, NaN
    unknown; ``half_width_rad``: half a sector's width; ``time_s``: the sender's timestamp
    (s since its boot); ``out_of_range``: sectors with an out-of-range value (unused).
    """

    source: str
    time_s: float
    bearings: np.ndarray
    ranges: np.ndarray
    half_width_rad: float
    min_range_m: float
    max_range_m: float
    body_frame: bool
    out_of_range: int = 0

    @property
    def measured(self) -> int:
        """Sectors with a return or a clear 'no obstacle' (not unknown)."""
        return int(np.count_nonzero(~np.isnan(self.ranges)))

    @property
    def returns(self) -> int:
        """Sectors with an obstacle."""
        return int(np.count_nonzero(np.isfinite(self.ranges)))


def _field(fields: Mapping[str, Any], name: str, source: str, default: Any = None) -> Any:
    if name in fields:
        return fields[name]
    if default is not None:
        return default
    raise ScanError(source, name, "missing")


def _integer(fields: Mapping[str, Any], name: str, source: str, lo: int, hi: int, default: int | None = None) -> int:
    value = _field(fields, name, source, default)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not number or not math.isfinite(value) or value != int(value):
        raise ScanError(source, name, f"must be an integer, got {value!r}")
    if not lo <= int(value) <= hi:
        raise ScanError(source, name, f"must be in {lo}..{hi}, got {int(value)}")
    return int(value)


def _real(fields: Mapping[str, Any], name: str, source: str, default: float | None = None) -> float:
    value = _field(fields, name, source, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScanError(source, name, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ScanError(source, name, f"must be finite, got {value!r}")
    return float(value)


def decode_obstacle_distance(fields: Mapping[str, Any]) -> RangeScan:
    """An OBSTACLE_DISTANCE message's fields as a scan (raises ScanError naming the field)."""
    source = "OBSTACLE_DISTANCE"
    distances = _field(fields, "distances", source)
    if not isinstance(distances, (list, tuple, np.ndarray)) or len(distances) != _SECTORS:
        size = len(distances) if hasattr(distances, "__len__") else "no array"
        raise ScanError(source, "distances", f"must be {_SECTORS} values, got {size}")
    try:
        raw = np.asarray(distances, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ScanError(source, "distances", f"not numbers: {exc}") from None
    if not np.all(np.isfinite(raw)) or np.any(raw < 0) or np.any(raw > UINT16_MAX) or np.any(raw != np.round(raw)):
        raise ScanError(source, "distances", "every value must be an integer in 0..65535 (cm)")
    frame = _integer(fields, "frame", source, 0, 255, default=FRAME_GLOBAL)
    if frame not in _FRAMES:
        raise ScanError(source, "frame", f"{frame} is not supported (only {', '.join(_FRAMES.values())})")
    min_cm = _integer(fields, "min_distance", source, 0, UINT16_MAX)
    max_cm = _integer(fields, "max_distance", source, 1, UINT16_MAX - 2)
    if min_cm > max_cm:
        raise ScanError(source, "min_distance", f"{min_cm} cm exceeds max_distance {max_cm} cm")
    increment = _real(fields, "increment_f", source, default=0.0)
    if increment == 0.0:
        increment = float(_integer(fields, "increment", source, 0, 255))
    if increment == 0.0 or abs(increment) > 360.0:
        raise ScanError(source, "increment", f"sector width must be in (0, 360] deg, got {increment:g}")
    offset = _real(fields, "angle_offset", source, default=0.0)
    time_us = _integer(fields, "time_usec", source, 0, 2**64 - 1)
    used = min(_SECTORS, int(360.0 / abs(increment) + 1e-9))
    raw = raw[:used]
    ranges = raw / 100.0
    ranges[raw == max_cm + 1] = math.inf
    out_of_range = (raw > max_cm + 1) & (raw < UINT16_MAX)
    ranges[(raw > max_cm + 1)] = math.nan  # out of range and UINT16_MAX: unknown
    bearings = np.radians(offset + increment * np.arange(used))
    return RangeScan(
        source, time_us * 1e-6, bearings, ranges, math.radians(abs(increment)) / 2.0, min_cm / 100.0,
        max_cm / 100.0, frame == FRAME_BODY_FRD, int(np.count_nonzero(out_of_range)),
    )  # fmt: skip


def _quaternion_yaw(q: Any, source: str) -> float:
    if not isinstance(q, (list, tuple, np.ndarray)) or len(q) != 4:
        raise ScanError(source, "quaternion", "must be 4 numbers (w, x, y, z) for ROTATION_CUSTOM")
    w, x, y, z = (float(v) for v in q)
    if not all(math.isfinite(v) for v in (w, x, y, z)) or w * w + x * x + y * y + z * z < 1e-6:
        raise ScanError(source, "quaternion", f"must be a finite non-zero quaternion, got {list(q)!r}")
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def decode_distance_sensor(fields: Mapping[str, Any]) -> RangeScan | None:
    """A DISTANCE_SENSOR message's fields as a one-sector body-frame scan; None for an up- or
    down-facing sensor (raises ScanError naming the field)."""
    ident = fields.get("id", "?")
    source = f"DISTANCE_SENSOR id {ident}"
    orientation = _integer(fields, "orientation", source, 0, 255)
    if orientation in _HORIZONTAL_ORIENTATIONS:
        bearing = math.radians(45.0 * orientation)
    elif orientation == _ROTATION_CUSTOM:
        bearing = _quaternion_yaw(_field(fields, "quaternion", source), source)
    else:
        return None
    min_cm = _integer(fields, "min_distance", source, 0, UINT16_MAX)
    max_cm = _integer(fields, "max_distance", source, 1, UINT16_MAX)
    if min_cm > max_cm:
        raise ScanError(source, "min_distance", f"{min_cm} cm exceeds max_distance {max_cm} cm")
    current = _integer(fields, "current_distance", source, 0, UINT16_MAX)
    fov = _real(fields, "horizontal_fov", source, default=0.0)
    if fov < 0.0 or fov >= math.pi:
        raise ScanError(source, "horizontal_fov", f"must be in [0, pi) rad, got {fov!r}")
    half = fov / 2.0 if fov > 0.0 else DEFAULT_HALF_WIDTH_RAD
    if min_cm <= current <= max_cm:
        value = current / 100.0
    elif current > max_cm and current != UINT16_MAX:
        value = math.inf  # beyond its range: nothing within max_distance
    else:
        value = math.nan  # below its minimum, or UINT16_MAX: unknown
    time_ms = _integer(fields, "time_boot_ms", source, 0, 2**32 - 1)
    return RangeScan(
        source, time_ms * 1e-3, np.array([bearing]), np.array([value]), half, min_cm / 100.0, max_cm / 100.0, True,
    )  # fmt: skip


def map_bearings(scan: RangeScan, vehicle_yaw: float, north_yaw: float) -> np.ndarray:
    """The scan's sector bearings in the map frame (rad): each plus the vehicle's yaw (rad,
    map frame) for a body-frame scan, plus the map's yaw of north for a north-aligned one."""
    return np.asarray(scan.bearings) + (vehicle_yaw if scan.body_frame else north_yaw)


def coarsen_discs(discs: np.ndarray, centre: tuple[float, float], fine_radius_m: float, cell_m: float) -> np.ndarray:
    """Discs (k, 3) with those farther than ``fine_radius_m`` from ``centre`` (their nearest
    point) merged per ``cell_m`` cell into one bounding disc each: a level of detail that
    keeps the filter's rows few. A bounding disc contains its members, so the barrier only
    gets more conservative where it is coarse, and the detail is kept where the vehicle can
    get to before the next scan. Nearest-first order is kept for the fine discs."""
    arr = np.asarray(discs, dtype=np.float64).reshape(-1, 3)
    if arr.shape[0] == 0:
        return arr
    gap = np.hypot(arr[:, 0] - centre[0], arr[:, 1] - centre[1]) - arr[:, 2]
    fine = gap <= fine_radius_m
    far = arr[~fine]
    if far.shape[0] == 0:
        return arr
    keys = np.floor(far[:, :2] / cell_m).astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.reshape(-1)
    count = np.bincount(group)
    cx = np.bincount(group, far[:, 0]) / count
    cy = np.bincount(group, far[:, 1]) / count
    reach = np.hypot(far[:, 0] - cx[group], far[:, 1] - cy[group]) + far[:, 2]
    radius = np.zeros(count.shape[0])
    np.maximum.at(radius, group, reach)
    return np.concatenate((arr[fine], np.column_stack((cx, cy, radius))))


class ObstacleMemory:
    """Discs from range returns in the map frame, kept for a while (see the module docstring).

    ``insert`` adds a scan (bearings already in the map frame); ``discs`` lists the barriers
    near a point, with the virtual discs for unknown space. m, s, rad throughout.
    """

    def __init__(
        self,
        *,
        keep_s: float = 2.0,
        cell_m: float = 0.1,
        capacity: int = 2048,
        clear_margin_m: float = 0.1,
        unknown: str = "blocked",
        unknown_range_m: float = 1.0,
        unknown_hold_s: float = 0.5,
        min_disc_m: float = 0.01,
    ) -> None:
        if unknown not in ("blocked", "free"):
            raise ValueError(f"unknown must be 'blocked' or 'free', got {unknown!r}")
        for name, value in (("keep_s", keep_s), ("cell_m", cell_m), ("unknown_range_m", unknown_range_m)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if not (math.isfinite(clear_margin_m) and clear_margin_m >= 0.0):
            raise ValueError(f"clear_margin_m must be >= 0 m, got {clear_margin_m!r}")
        if not (math.isfinite(unknown_hold_s) and unknown_hold_s >= 0.0):
            raise ValueError(f"unknown_hold_s must be >= 0 s, got {unknown_hold_s!r}")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.keep_s = float(keep_s)
        self.cell_m = float(cell_m)
        self.capacity = int(capacity)
        self.clear_margin_m = float(clear_margin_m)
        self.unknown = unknown
        self.unknown_range_m = float(unknown_range_m)
        self.unknown_hold_s = float(unknown_hold_s)
        self.min_disc_m = float(min_disc_m)
        self._xy = np.zeros((0, 2))
        self._radius = np.zeros(0)
        self._stamp = np.zeros(0)
        self._cells = np.zeros(0, dtype=np.int64)
        #: when each map-frame bearing bin was last measured (s)
        self.bin_seen = np.full(_BINS, -math.inf)
        self.dropped = 0  #: discs dropped because the memory was full

    def __len__(self) -> int:
        return int(self._radius.shape[0])

    def _cell_keys(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor(xy / self.cell_m).astype(np.int64)
        return (ij[:, 0] << 32) ^ (ij[:, 1] & 0xFFFFFFFF)

    def insert(
        self, t: float, origin: tuple[float, float], bearings: np.ndarray, ranges: np.ndarray, half_width: float
    ) -> tuple[int, int]:
        """Add one scan taken at ``t`` (s) from ``origin`` (map m) with sector ``bearings``
        (rad, map frame) and ``ranges`` (m; inf free, NaN unknown); return (discs added,
        discs cleared)."""
        bearings = np.asarray(bearings, dtype=np.float64)
        ranges = np.asarray(ranges, dtype=np.float64)
        ox, oy = float(origin[0]), float(origin[1])
        measured = ~np.isnan(ranges)
        cleared = 0
        # 1. forget what the measured sectors see through, and what is too old
        if len(self) and measured.any():
            d = self._xy - (ox, oy)
            dist = np.hypot(d[:, 0], d[:, 1])
            bearing = np.arctan2(d[:, 1], d[:, 0])
            diff = np.abs((bearing[:, None] - bearings[None, measured] + math.pi) % (2.0 * math.pi) - math.pi)
            inside = diff <= half_width
            limit = np.where(inside, ranges[None, measured] - self.clear_margin_m, -math.inf)
            through = (dist[:, None] < limit).any(axis=1)
            cleared = int(np.count_nonzero(through))
            keep = ~through & (t - self._stamp <= self.keep_s)
        elif len(self):
            keep = t - self._stamp <= self.keep_s
        else:
            keep = np.zeros(0, dtype=bool)
        # 2. the bins these sectors measured
        for b in bearings[measured].tolist():
            lo = math.ceil((b - half_width) / _BIN_WIDTH)  # bins centred within the sector
            hi = math.floor((b + half_width) / _BIN_WIDTH)
            if hi < lo:  # a sector narrower than a bin: its nearest bin
                lo = hi = round(b / _BIN_WIDTH)
            self.bin_seen[np.arange(lo, hi + 1) % _BINS] = t
        # 3. new discs, one per cell (the newest wins)
        hit = np.isfinite(ranges)
        r = ranges[hit]
        b = bearings[hit]
        xy_new = np.column_stack((ox + r * np.cos(b), oy + r * np.sin(b)))
        radius_new = np.maximum(r * math.tan(half_width), self.min_disc_m)
        cells_new = self._cell_keys(xy_new)
        xy, radius, stamp, cells = self._xy[keep], self._radius[keep], self._stamp[keep], self._cells[keep]
        if cells_new.size:
            _, first = np.unique(cells_new[::-1], return_index=True)  # the last return per cell
            pick = np.sort(len(cells_new) - 1 - first)
            xy_new, radius_new, cells_new = xy_new[pick], radius_new[pick], cells_new[pick]
            stale = np.isin(cells, cells_new)
            xy, radius, stamp, cells = xy[~stale], radius[~stale], stamp[~stale], cells[~stale]
            xy = np.concatenate((xy, xy_new))
            radius = np.concatenate((radius, radius_new))
            stamp = np.concatenate((stamp, np.full(len(cells_new), t)))
            cells = np.concatenate((cells, cells_new))
        if len(cells) > self.capacity:  # oldest first out
            order = np.argsort(stamp, kind="stable")[len(cells) - self.capacity :]
            self.dropped += len(cells) - self.capacity
            xy, radius, stamp, cells = xy[order], radius[order], stamp[order], cells[order]
        self._xy, self._radius, self._stamp, self._cells = xy, radius, stamp, cells
        return len(cells_new), cleared

    def unknown_bins(self, t: float) -> np.ndarray:
        """Indices of the bearing bins not measured within ``unknown_hold_s`` of ``t``."""
        return np.flatnonzero(t - self.bin_seen > self.unknown_hold_s)

    def discs(self, t: float, centre: tuple[float, float], radius_m: float) -> tuple[np.ndarray, int]:
        """Barrier discs (k, 3): north, east, radius (m) within ``radius_m`` of ``centre``
        and no older than ``keep_s`` at ``t``, then the virtual discs for unknown bearings
        (``unknown="blocked"``); also how many of them are virtual."""
        cx, cy = float(centre[0]), float(centre[1])
        fresh = t - self._stamp <= self.keep_s
        near = np.hypot(self._xy[:, 0] - cx, self._xy[:, 1] - cy) - self._radius <= radius_m
        sel = fresh & near
        real = np.column_stack((self._xy[sel], self._radius[sel]))
        if self.unknown != "blocked":
            return real, 0
        bins = self.unknown_bins(t)
        if not bins.size:
            return real, 0
        angle = bins * _BIN_WIDTH
        d = self.unknown_range_m
        virtual = np.column_stack(
            (cx + d * np.cos(angle), cy + d * np.sin(angle), np.full(bins.size, d * math.tan(_BIN_WIDTH / 2)))
        )
        return np.concatenate((real, virtual)), int(bins.size)
