"""The range-sensor feed: scans from the link into the obstacle memory, barriers to the servo.

::

    MAVSDK callback thread                       servo loop (thread or process)
    OBSTACLE_DISTANCE / DISTANCE_SENSOR
      -> SensorFeed.on_message()                 SensorBox.get() -> SensorObstacles
         decode (companion.scans)                  discs to the map frame (placement)
         pose at the measurement time              CBFFilter.set_sensor_discs()
         ObstacleMemory.insert / discs             stale scan -> fault (the usual hold)
         -> SensorBox.put(SensorObstacles)

The memory is kept in the autopilot's local frame (where the vehicle's pose is), so scans
before the map is placed count, and a new placement only moves the discs. The pose at a
scan's measurement time is the latest position extrapolated at its velocity to that time;
the measurement time is the sender's timestamp plus the smallest (sender to here) offset
seen, which tracks the sender's clock to within the link's fastest delivery.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.errors import ScanError
from companion.placement import MapPlacement
from companion.scans import (
    ObstacleMemory,
    RangeScan,
    coarsen_discs,
    decode_distance_sensor,
    decode_obstacle_distance,
    map_bearings,
)
from companion.service.config import SensorsConfig
from companion.service.state import VehicleBox

__all__ = ["SCAN_MESSAGES", "ClockSync", "SensorBox", "SensorFeed", "SensorObstacles", "discs_to_map"]

#: the messages the feed reads (MAVLink ids)
SCAN_MESSAGES = {"OBSTACLE_DISTANCE": 330, "DISTANCE_SENSOR": 132}


@dataclass(frozen=True, slots=True)
class SensorObstacles:
    """The feed's latest output (local NED m; monotonic s).

    ``discs`` (k, 3): north, east, radius of each barrier disc, nearest first, the last
    ``virtual`` of them placed for unknown bearings; ``received``: arrival of the newest
    usable scan (-inf: none yet); ``returns`` (j, 2): the newest scan's return points."""

    seq: int
    received: float
    discs: np.ndarray
    virtual: int
    origin: tuple[float, float]
    returns: np.ndarray


class SensorBox:
    """The latest :class:`SensorObstacles` (written by the feed, read by the servo)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: SensorObstacles | None = None

    def put(self, value: SensorObstacles) -> None:
        with self._lock:
            self._value = value

    def get(self) -> SensorObstacles | None:
        with self._lock:
            return self._value


def discs_to_map(discs: np.ndarray, placement: MapPlacement) -> np.ndarray:
    """Local-frame discs (k, 3) in the map frame (the radius is unchanged)."""
    out = np.array(discs, dtype=np.float64, copy=True).reshape(-1, 3)
    c, s = math.cos(placement.yaw), math.sin(placement.yaw)
    dn = out[:, 0] - placement.origin_north
    de = out[:, 1] - placement.origin_east
    out[:, 0] = c * dn + s * de
    out[:, 1] = -s * dn + c * de
    return out


class ClockSync:
    """A sender's clock on ours: t_local = t_sender + the smallest offset seen, allowed to
    rise by ``drift`` s per s (clock drift, a slower path); a jump of more than ``reset_s``
    (the sender rebooted) starts over."""

    def __init__(self, drift: float = 1e-3, reset_s: float = 1.0) -> None:
        self.drift = drift
        self.reset_s = reset_s
        self._best = math.nan
        self._last = -math.inf

    def local_time(self, sender_time: float, now: float) -> float:
        offset = now - sender_time
        if not math.isfinite(self._best) or abs(offset - self._best) > self.reset_s:
            self._best = offset
        else:
            self._best = min(offset, self._best + self.drift * max(now - self._last, 0.0))
        self._last = now
        return sender_time + self._best


@dataclass
class FeedStats:
    """What the feed saw (counts)."""

    scans: int = 0  #: usable scans inserted
    blind: int = 0  #: scans with every sector unknown
    skipped: int = 0  #: up- or down-facing DISTANCE_SENSOR messages
    unplaced: int = 0  #: scans before the vehicle had a position
    out_of_range: int = 0  #: sectors with an out-of-range value
    malformed: collections.Counter[str] = field(default_factory=collections.Counter)  #: by message.field


class SensorFeed:
    """Range-sensor messages in, :class:`SensorObstacles` out (see the module docstring)."""

    def __init__(
        self,
        config: SensorsConfig,
        vehicle_box: VehicleBox,
        box: SensorBox | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.vehicle_box = vehicle_box
        self.box = box or SensorBox()
        self.clock = clock
        self.memory = ObstacleMemory(
            keep_s=config.keep_s, cell_m=config.cell_m, capacity=config.capacity,
            clear_margin_m=config.clear_margin_m, unknown=config.unknown, unknown_range_m=config.unknown_range_m,
            unknown_hold_s=config.unknown_hold_s,
        )  # fmt: skip
        self.stats = FeedStats()
        #: (monotonic s, level, text), drained by the service into its event log
        self.events: collections.deque[tuple[float, str, str]] = collections.deque(maxlen=200)
        self._clocks: dict[str, ClockSync] = {}
        self._lock = threading.Lock()
        self._seq = 0
        self._received = -math.inf
        self._blind = False
        self._clear = False
        self.last_scan: RangeScan | None = None

    def _event(self, now: float, level: str, text: str) -> None:
        self.events.append((now, level, text))

    def on_message(self, name: str, fields: Mapping[str, Any], now: float | None = None) -> None:
        """One OBSTACLE_DISTANCE or DISTANCE_SENSOR message's fields (any thread). A malformed
        message is counted and reported, and changes nothing else."""
        t = self.clock() if now is None else now
        with self._lock:
            scan: RangeScan | None
            try:
                if name == "OBSTACLE_DISTANCE":
                    scan = decode_obstacle_distance(fields)
                elif name == "DISTANCE_SENSOR":
                    scan = decode_distance_sensor(fields)
                else:
                    raise ScanError(name, "", "not a range-sensor message")
            except ScanError as exc:
                key = f"{exc.message}.{exc.field}"
                self.stats.malformed[key] += 1
                count = self.stats.malformed[key]
                if count == 1 or count % 100 == 0:
                    self._event(t, "warning", f"range scan rejected ({count} so far): {exc}")
                return
            if scan is None:
                self.stats.skipped += 1
                return
            self._insert(scan, t)

    def _insert(self, scan: RangeScan, now: float) -> None:
        snap = self.vehicle_box.snapshot()
        if not math.isfinite(snap.position[0]):
            self.stats.unplaced += 1
            return
        sync = self._clocks.setdefault(scan.source, ClockSync())
        t_meas = min(sync.local_time(scan.time_s, now), now)
        dt = t_meas - snap.received
        origin = (float(snap.position[0] + snap.velocity[0] * dt), float(snap.position[1] + snap.velocity[1] * dt))
        bearings = map_bearings(scan, snap.yaw, 0.0)  # the memory's frame is the autopilot's local one
        self.stats.out_of_range += scan.out_of_range
        usable = scan.measured > 0
        if not usable:
            self.stats.blind += 1
            if not self._blind:
                self._event(now, "error", f"range scan blind: every sector of {scan.source} unknown")
            self._blind = True
        else:
            if self._blind:
                self._event(now, "info", f"range scan usable again ({scan.measured} sectors measured)")
            self._blind = False
            self.stats.scans += 1
            self._received = now
            clear = scan.returns == 0
            if clear and not self._clear:
                self._event(now, "info", f"range scan: no obstacle within {scan.max_range_m:g} m in any sector")
            self._clear = clear
        self.memory.insert(t_meas, origin, bearings, scan.ranges, scan.half_width_rad)
        self.last_scan = scan
        cfg = self.config
        discs, virtual = self.memory.discs(t_meas, origin, cfg.radius_m)
        real = coarsen_discs(discs[: discs.shape[0] - virtual], origin, cfg.fine_radius_m, cfg.coarse_cell_m)
        if real.shape[0]:  # nearest first, so that a full filter drops the farthest
            gap = np.hypot(real[:, 0] - origin[0], real[:, 1] - origin[1]) - real[:, 2]
            real = real[np.argsort(gap, kind="stable")]
        discs = np.concatenate((real[: max(cfg.max_discs - virtual, 0)], discs[discs.shape[0] - virtual :]))
        hit = np.isfinite(scan.ranges)
        returns = np.column_stack((
            origin[0] + scan.ranges[hit] * np.cos(bearings[hit]), origin[1] + scan.ranges[hit] * np.sin(bearings[hit])
        ))  # fmt: skip
        self._seq += 1
        self.box.put(SensorObstacles(self._seq, self._received, discs, virtual, origin, returns))
