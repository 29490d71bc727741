"""Ground truth from a real autopilot SITL, for judging flights against external autopilots.

The service flies what the autopilot's estimator says; a SITL also knows where the
simulated vehicle really is. This module reads that truth live, as horizontal NED metres
from where the vehicle booted (both autopilots boot at local (0, 0)), so a flight can be
judged against the map placed at the true boot pose:

- **PX4 SIH**: the SIH display link sends HIL_STATE_QUATERNION (id 115, 25 Hz) to UDP
  127.0.0.1:19410+i, filled from the ``*_groundtruth`` topics (PX4
  ``src/modules/mavlink/streams/HIL_STATE_QUATERNION.hpp``); listen only.
- **ArduPilot SITL**: SIM_STATE (id 108) on request (SET_MESSAGE_INTERVAL) on any MAVLink
  port (``libraries/GCS_MAVLink/GCS_Common.cpp:6613-6623``); the recipe's second port
  (SERIAL0) is free for it.

:class:`TruthRecorder` runs one of them in a thread and keeps (t, north, east, yaw) rows.

:class:`LidarBridge` is a MAVLink lidar on the simulated vehicle: it ray-casts the map at
the SITL's true pose (:mod:`sim.lidar`) and sends OBSTACLE_DISTANCE to the service's
MAVLink endpoint as a component of the vehicle (MAV_COMP_ID_PERIPHERAL), the way a lidar
on a real vehicle reaches the companion: PX4 streams OBSTACLE_DISTANCE only from its
collision prevention, which runs in Position mode, not in Offboard.

:class:`VisionBridge` makes a PX4 SIH fly the way PX4 flies indoors: it turns the SIH
truth into an external-vision ODOMETRY (truth plus white noise, with that noise as its
reported covariance) and sends it to PX4, whose EKF2 fuses it with
``EKF2_EV_CTRL = 15``, ``EKF2_GPS_CTRL = 0`` and ``EKF2_HGT_REF = 3``
(:data:`VISION_PARAMS`; set them at boot with ``PX4_PARAM_<NAME>=<value>``, which PX4 SITL's
rcS applies). It also sets the EKF origin (SET_GPS_GLOBAL_ORIGIN) as a ground station does
indoors: PX4 without a global position cannot run Hold, nor arm in it
(``commander/HealthAndArmingChecks/checks/modeCheck.cpp``: "No valid global position
estimate" for the modes that need one, AUTO_LOITER among them). PX4 accepts ODOMETRY with
``estimator_type`` VISION as visual odometry, frame
LOCAL_NED (``src/modules/mavlink/mavlink_receiver.cpp``, ``handle_message_odometry``).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

__all__ = ["VISION_PARAMS", "LidarBridge", "TruthRecorder", "TruthSource", "VisionBridge", "parse_truth"]

EARTH_RADIUS_M = 6_371_000.0

#: PX4 parameters for EKF2 to fuse the bridge's vision odometry instead of GPS.
VISION_PARAMS = {
    # horizontal position, vertical position, velocity, yaw: the bridge's velocity is fused. With
    # position and yaw only (11) EKF2 on SIH was off the truth by p95 0.17 m (velocity sd 0.16
    # m/s) while it reported eph 0.024 m: 3-4x overconfident, beyond the CBF's estimator margin
    # (PX4 SITL hallway runs touched by up to 0.06 m). Fused, p95 0.07 m (eph 0.013 m reported).
    "EKF2_EV_CTRL": 15,
    "EKF2_GPS_CTRL": 0,  # no GNSS: indoors
    "EKF2_HGT_REF": 3,  # height from vision
    "EKF2_MAG_TYPE": 5,  # no magnetometer: heading from vision
    "EKF2_BARO_CTRL": 0,  # no barometer: it would set a height before the origin is known
    "EKF2_EVP_NOISE": 0.01,  # m: lower bounds of the reported noise (the bridge reports its own)
    "EKF2_EVV_NOISE": 0.01,  # m/s
    "EKF2_EVA_NOISE": 0.05,  # rad
}


@dataclass(frozen=True)
class TruthSource:
    """Where the truth comes from: ``kind`` "px4-sih" or "ardupilot-sitl", and the pymavlink
    connection string (PX4: ``udpin:127.0.0.1:19410``; ArduPilot: ``udpin:127.0.0.1:14750``)."""

    kind: str
    url: str


def parse_truth(text: str) -> TruthSource:
    """``px4-sih[:URL]`` or ``ardupilot-sitl[:URL]`` (URL as pymavlink takes it)."""
    kind, _, url = text.partition("=")
    kind = kind.strip().lower()
    if kind == "px4-sih":
        return TruthSource(kind, url or "udpin:127.0.0.1:19410")
    if kind == "ardupilot-sitl":
        return TruthSource(kind, url or "udpin:127.0.0.1:14750")
    raise ValueError(f"unknown truth source {text!r}: want px4-sih[=URL] or ardupilot-sitl[=URL]")


@dataclass
class TruthRecorder:
    """Reads a :class:`TruthSource` in a daemon thread; ``rows`` are (monotonic s, north m,
    east m, yaw rad) relative to the first fix."""

    source: TruthSource
    rows: list[tuple[float, float, float, float]] = field(default_factory=list)
    error: str = ""
    #: called with every truth message (e.g. :meth:`VisionBridge.handle`), on the reader thread
    forward: Callable[[Any], None] | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None
    _origin: tuple[float, float] | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="sitl-truth", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def array(self) -> np.ndarray:
        """(N, 4): t, north, east, yaw."""
        return np.array(self.rows, dtype=float).reshape(-1, 4)

    def boot_pose(self) -> tuple[float, float, float] | None:
        """The first fix: (0, 0, yaw) by construction, or None."""
        return (0.0, 0.0, self.rows[0][3]) if self.rows else None

    def _local(self, lat: float, lon: float) -> tuple[float, float]:
        if self._origin is None:
            self._origin = (lat, lon)
        lat0, lon0 = self._origin
        north = math.radians(lat - lat0) * EARTH_RADIUS_M
        east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        return north, east

    def _run(self) -> None:
        from pymavlink import mavutil

        try:
            conn = mavutil.mavlink_connection(self.source.url, source_system=250, dialect="ardupilotmega")
        except Exception as exc:  # a bad URL or a busy port: report, do not crash the flight
            self.error = f"truth source {self.source.url}: {exc}"
            return
        ardupilot = self.source.kind == "ardupilot-sitl"
        asked = -math.inf
        try:
            while not self._stop.is_set():
                if ardupilot and time.monotonic() - asked > 2.0 and conn.target_system:
                    conn.mav.command_long_send(
                        conn.target_system, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 108, 40_000,
                        0, 0, 0, 0, 0,
                    )  # fmt: skip
                    asked = time.monotonic()
                msg = conn.recv_match(
                    type=["HIL_STATE_QUATERNION", "SIM_STATE", "HEARTBEAT"], blocking=True, timeout=0.2
                )
                if msg is None:
                    continue
                kind = msg.get_type()
                if getattr(msg, "lat", 1) == 0 and getattr(msg, "lon", 1) == 0:
                    continue  # no fix yet (SIH before its first step)
                if kind == "HIL_STATE_QUATERNION":
                    q = msg.attitude_quaternion
                    yaw = math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2))
                    north, east = self._local(msg.lat * 1e-7, msg.lon * 1e-7)
                elif kind == "SIM_STATE":
                    yaw = float(msg.yaw)
                    north, east = self._local(msg.lat_int * 1e-7, msg.lon_int * 1e-7)
                else:
                    continue
                self.rows.append((time.monotonic(), north, east, yaw))
                if self.forward is not None:
                    self.forward(msg)
        finally:
            conn.close()


class VisionBridge:
    """SIH truth (HIL_STATE_QUATERNION) -> noisy external-vision ODOMETRY to PX4.

    ``sigma_m``, ``sigma_mps``, ``sigma_rad``: the white noise added (1 sigma);
    ``reported_sigma_m``: the position noise the odometry claims (a conservative 2.5x by
    default, as motion-capture and VIO drivers do: EKF2 refuses to arm while an innovation
    exceeds about 2 sigma, ``EKF2.cpp`` ``kMinTestRatioPreflight``); ``seed`` makes it
    repeatable. Either :meth:`start` it on its own truth port, or :meth:`open` it and
    :meth:`handle` each truth message (a :class:`TruthRecorder` with ``forward``)."""

    def __init__(
        self,
        truth_url: str = "udpin:127.0.0.1:19410",
        px4_url: str = "udpout:127.0.0.1:18570",
        *,
        sigma_m: float = 0.02,
        sigma_mps: float = 0.02,
        sigma_rad: float = 0.01,
        reported_sigma_m: float | None = None,
        seed: int = 0,
    ) -> None:
        self.truth_url = truth_url
        self.px4_url = px4_url
        self.sigma_m, self.sigma_mps, self.sigma_rad = sigma_m, sigma_mps, sigma_rad
        self.reported_sigma_m = reported_sigma_m if reported_sigma_m is not None else 2.5 * sigma_m
        self.sent = 0
        self.error = ""
        self._rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._px4: Any = None
        self._origin: tuple[float, float, float] | None = None
        self._origin_asked = 0
        self._origin_last = -math.inf
        self._last_heartbeat = -math.inf
        rp, sv, sa = self.reported_sigma_m, sigma_mps, sigma_rad
        self._pose_cov = [math.nan] * 21
        self._vel_cov = [math.nan] * 21
        for i, var in (
            (0, rp * rp),
            (6, rp * rp),
            (11, rp * rp),
            (15, 4 * sa * sa),
            (18, 4 * sa * sa),
            (20, 4 * sa * sa),
        ):
            self._pose_cov[i] = var
        for i in (0, 6, 11):
            self._vel_cov[i] = 4 * sv * sv

    def open(self) -> None:
        """Open the link to PX4 (for :meth:`handle`)."""
        from pymavlink import mavutil

        self._px4 = mavutil.mavlink_connection(self.px4_url, source_system=1, source_component=197, dialect="common")

    def close(self) -> None:
        if self._px4 is not None:
            self._px4.close()
            self._px4 = None

    def start(self) -> None:
        """Read the truth port and send odometry in a daemon thread."""
        self._thread = threading.Thread(target=self._run, name="vision-bridge", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _run(self) -> None:
        from pymavlink import mavutil

        try:
            truth = mavutil.mavlink_connection(self.truth_url, dialect="common")
            self.open()
        except Exception as exc:  # a busy port: report it
            self.error = f"vision bridge: {exc}"
            return
        try:
            while not self._stop.is_set():
                msg = truth.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.2)
                if msg is not None:
                    self.handle(msg)
        finally:
            truth.close()
            self.close()

    def handle(self, msg: Any) -> None:
        """One HIL_STATE_QUATERNION in: one ODOMETRY out (after the EKF origin is set)."""
        from pymavlink import mavutil

        px4 = self._px4
        if px4 is None or msg.get_type() != "HIL_STATE_QUATERNION" or (msg.lat == 0 and msg.lon == 0):
            return  # (no fix: SIH before its first step)
        now = time.monotonic()
        if now - self._last_heartbeat > 1.0:  # so that PX4's GCS link knows where to answer
            px4.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                   0, 0, 0)  # fmt: skip
            self._last_heartbeat = now
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
        if self._origin is None:
            # the EKF origin, as a ground station sets it indoors: without it PX4 has no global
            # position, and Hold (and arming in it) needs one. It must be set before the first
            # odometry: set later, PX4 keeps its global estimate and shifts the local frame
            # instead (measured: the local position 5,227 km off); altitude 0, where EKF2's
            # vision height puts it (another altitude shifts local z by the difference: 489 m).
            # Set it once per PX4 boot: a second bridge re-setting it would reset the EKF, so
            # one bridge serves a whole SITL session.
            if self._origin_asked >= 20:
                self.error = "vision bridge: PX4 never confirmed the EKF origin (GPS_GLOBAL_ORIGIN)"
                return
            if now - self._origin_last < 0.25:
                return
            self._origin_last = now
            self._origin_asked += 1
            px4.mav.set_gps_global_origin_send(1, round(lat * 1e7), round(lon * 1e7), 0, int(time.time() * 1e6))
            if px4.recv_match(type="GPS_GLOBAL_ORIGIN", blocking=True, timeout=0.2) is None:
                return  # PX4 not listening yet: ask again
            self._origin = (lat, lon, alt)
        lat0, lon0, alt0 = self._origin
        noise = self._rng.normal
        sp, sv, sa = self.sigma_m, self.sigma_mps, self.sigma_rad
        north = math.radians(lat - lat0) * EARTH_RADIUS_M
        east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        down = alt0 - alt
        w, x, y, z = msg.attitude_quaternion
        half = 0.5 * float(noise(0.0, sa))  # heading noise: a small rotation about down
        cw, sw = math.cos(half), math.sin(half)
        q = (cw * w - sw * z, cw * x - sw * y, cw * y + sw * x, cw * z + sw * w)
        px4.mav.odometry_send(
            int(time.time() * 1e6), mavutil.mavlink.MAV_FRAME_LOCAL_NED, mavutil.mavlink.MAV_FRAME_LOCAL_NED,
            north + noise(0.0, sp), east + noise(0.0, sp), down + noise(0.0, sp), q,
            msg.vx * 0.01 + noise(0.0, sv), msg.vy * 0.01 + noise(0.0, sv), msg.vz * 0.01 + noise(0.0, sv),
            math.nan, math.nan, math.nan, self._pose_cov, self._vel_cov, 0, mavutil.mavlink.MAV_ESTIMATOR_TYPE_VISION,
            100,
        )  # fmt: skip
        self.sent += 1


class LidarBridge:
    """SITL truth -> the emulator's planar lidar on ``world`` -> OBSTACLE_DISTANCE to ``url``.

    Feed it the truth rows (:meth:`handle_row`, e.g. from a :class:`TruthRecorder`'s
    ``forward``); the map is placed at the true boot pose as the demo judges the flight
    (``align_heading`` as the service's placement). Scans go out at the lidar's rate,
    stamped with this process's monotonic clock (the service syncs to any sender clock)."""

    def __init__(
        self, world: Any, url: str, config: Any = None, *, align_heading: bool = True, seed: int = 0
    ) -> None:
        from sim.lidar import LidarConfig, PlanarLidar

        self.world = world
        self.url = url
        self.lidar = PlanarLidar(config or LidarConfig(), world, seed=seed)
        self.align_heading = align_heading
        self.sent = 0
        self.error = ""
        self.paused = False  #: set: the lidar falls silent (a stale-scan test)
        self._link: Any = None
        self._placement: Any = None
        self._next = -math.inf
        self._last_heartbeat = -math.inf

    def open(self) -> None:
        from pymavlink import mavutil

        self._link = mavutil.mavlink_connection(self.url, source_system=1, source_component=158, dialect="common")

    def close(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None

    def handle_row(self, row: tuple[float, float, float, float]) -> None:
        """One truth row (monotonic s, north m, east m, yaw rad from the boot fix)."""
        from pymavlink import mavutil

        from companion.placement import MapPlacement

        link = self._link
        if link is None:
            return
        t, north, east, yaw = row
        if self._placement is None:  # the first fix is the boot pose: (0, 0, yaw)
            self._placement = MapPlacement.at_start_pose(self.world, 0.0, 0.0, yaw, align_heading=self.align_heading)
        if t < self._next or self.paused:
            return
        self._next = max(self._next + 1.0 / self.lidar.config.rate_hz, t)
        if t - self._last_heartbeat > 1.0:
            link.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GENERIC, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._last_heartbeat = t
        placement = self._placement
        mn, me = placement.to_map(north, east)
        values = self.lidar.scan(mn, me, placement.yaw_to_map(yaw), t)
        try:
            link.mav.obstacle_distance_send(*values)
            self.sent += 1
        except OSError as exc:  # the service not listening yet: the next scan tries again
            self.error = f"lidar bridge: {exc}"
