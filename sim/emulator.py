"""The MAVLink 2 shell around an emulated autopilot: a PX4- or ArduCopter-flavoured
vehicle that MAVSDK and ground stations accept.

One loop (a thread, or the caller in lockstep) does, per physics tick of ``1 / rate_hz``:
read what the links have (bounded), handle it, step the autopilot and physics once,
send STATUSTEXT for new events, due delayed ACKs and due telemetry. All protocol timing
(rates, the offboard timeout, the DO_SET_MODE second ACK) runs on simulated time, so
lockstep and real time behave alike; real-time mode only adds sleeping to the wall clock.

The autopilot's quirks live in its flavour module (:mod:`sim.px4`, :mod:`sim.ardupilot`,
chosen by ``EmulatorConfig.autopilot``); this shell asks the flavour for its HEARTBEAT
fields, default stream rates (PX4's onboard link profile; ArduPilot streams nothing until
asked), which messages it streams, its parameter table and wire encoding, and the
COMMAND_ACKs of DO_SET_MODE (PX4 two, ArduPilot one). What is common:

* Every COMMAND_LONG / COMMAND_INT addressed to us gets a COMMAND_ACK (unknown ones
  MAV_RESULT_UNSUPPORTED); SET_MESSAGE_INTERVAL changes a stream per link (capped at the
  physics rate), REQUEST_MESSAGE sends one.
* Frames: the physics and its ground truth are in the map frame; the autopilot boots at
  local (0, 0) at the boot pose (default: the map's ``[start]``), so LOCAL_POSITION_NED,
  setpoints, HOME_POSITION and (through ``origin``, the geodetic position of the local
  origin) GLOBAL_POSITION_INT are in the autopilot's frame. :meth:`Emulator.local_to_map`
  and :meth:`Emulator.map_to_local` convert.
* Telemetry reports the autopilot's estimate (:mod:`sim.estimator`), with the accuracy it
  reports (PX4: ESTIMATOR_STATUS, ODOMETRY covariance; both: GPS_RAW_INT h_acc).
  Ground truth: ``emu.vehicle`` (map frame), over MAVLink SIM_STATE (ArduPilot SITL,
  on request) or HIL_STATE_QUATERNION (PX4 SIH, on request).
* Optional MAVLink 2 signing: outgoing frames signed; incoming unsigned frames other
  than HEARTBEAT/RADIO_STATUS and frames with a bad or replayed signature are dropped.

Several clients on one link (e.g. MAVSDK and a ground station on the same UDP port)
share that link's rates; use several links for separate rate tables.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import contextlib
import hashlib
import heapq
import math
import select
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mavlink

from sim.ardupilot import EKF_STATUS_REPORT_ID, ArduCopterAutopilot, stream_param
from sim.autopilot import (
    FORCE_MAGIC,
    AutopilotBase,
    CommandResult,
    Event,
    FrameTransform,
    Outcome,
    Severity,
)
from sim.collision import CollisionMap
from sim.errors import EmulatorConfigError
from sim.estimator import EstimatorModel, EstimatorProfile, estimator_profile
from sim.lidar import LidarConfig, PlanarLidar
from sim.links import Link, PeerKey, open_link, parse_endpoint
from sim.mavframe import FrameSpec, FrameWriter, decode_frame
from sim.px4 import DEFAULT_RATES_HZ, FLIGHT_SW_VERSION, PX4Autopilot, setpoint_or_rejection
from sim.vehicle import Vehicle, VehicleParams

if TYPE_CHECKING:
    from companion.maps import Map

__all__ = [
    "AUTOPILOTS",
    "DEFAULT_RATES_HZ",
    "FLIGHT_SW_VERSION",
    "Emulator",
    "EmulatorConfig",
    "EmulatorStats",
    "load_signing_key",
]

EARTH_RADIUS_M = 6_371_000.0
#: The autopilot flavours by ``EmulatorConfig.autopilot`` name.
AUTOPILOTS: dict[str, type[AutopilotBase]] = {"px4": PX4Autopilot, "ardupilot": ArduCopterAutopilot}
_SIGNING_EPOCH = 1420070400  # 2015-01-01, MAVLink signing timestamps count 10 us from here
_UNSIGNED_OK = {mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS}
_INPUT_BUDGET = 32 * 1024  # bytes per link per tick (a datagram counts >= 128)
_INPUT_SHARE = 0.4  # real time: at most this share of a tick goes to parsing input

#: Frames of one tick go out together, as PX4 batches its UDP output; datagrams stay
#: below this size (bytes) so they are never fragmented on an Ethernet-sized MTU.
_DATAGRAM_LIMIT = 1400
#: Links with a descriptor are read when it is readable, and every this many ticks anyway
#: (the link's housekeeping, such as forgetting silent UDP peers, runs inside poll).
_SWEEP_TICKS = 64

M = mavlink
_ODOMETRY_ESTIMATOR = M.MAV_ESTIMATOR_TYPE_AUTOPILOT
#: ESTIMATOR_STATUS.flags of a healthy EKF2 solution (attitude, velocity, position)
_ESTIMATOR_OK = (
    M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_VELOCITY_VERT | M.ESTIMATOR_POS_HORIZ_REL
    | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS | M.ESTIMATOR_PRED_POS_HORIZ_REL
    | M.ESTIMATOR_PRED_POS_HORIZ_ABS
)  # fmt: skip
#: Message classes beyond pymavlink's common dialect that the emulator sends.
_EXTRA_CLASSES: dict[int, Any] = {EKF_STATUS_REPORT_ID: apm.MAVLink_ekf_status_report_message}


def _message_class(msg_id: int) -> Any:
    cls = _EXTRA_CLASSES.get(msg_id) or mavlink.mavlink_map[msg_id]
    return cls


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink signing key from a file: 32 raw bytes, 64 hex digits, or a
    passphrase (key = SHA-256 of it, as MAVProxy's ``signing setup``)."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise EmulatorConfigError(f"cannot read signing key file {path}: {exc.strerror}") from None
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="replace").strip()
    if not text:
        raise EmulatorConfigError(f"signing key file {path} is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def _signing_now() -> int:
    return int((time.time() - _SIGNING_EPOCH) * 100_000)


class _MAVLink(mavlink.MAVLink):
    """pymavlink parser whose signature check verifies the HMAC before it touches the
    replay table (pymavlink's own lets a forged frame advance a stream's timestamp)."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        key = self.signing.secret_key
        assert key is not None
        h = hashlib.sha256()
        h.update(key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream_key = (msgbuf[-13], srcSystem, srcComponent)
        last = self.signing.stream_timestamps.get(stream_key)
        if last is not None:
            if timestamp <= last:
                return False
        elif timestamp + 6000 * 1000 < self.signing.timestamp:
            return False
        self.signing.stream_timestamps[stream_key] = timestamp
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        return True


class _Sink:
    """File-like target of the encoder: collects the last packed frame."""

    def __init__(self) -> None:
        self.data = b""

    def write(self, data: bytes) -> None:
        self.data = bytes(data)


@dataclass
class EmulatorConfig:
    """How to build the emulated vehicle.

    ``map``: obstacles and start pose (None: open space, start at the origin);
    ``autopilot``: the flavour, "px4" (PX4 v1.17) or "ardupilot" (ArduCopter 4.7);
    ``estimator``: the estimate's error profile (a name of :data:`sim.estimator.PROFILES` or
    an :class:`~sim.estimator.EstimatorProfile`; None: the flavour's, "vision" for PX4 and
    "ardupilot-sitl" for ArduPilot; "ideal" for none); ``realistic_loop``: fly the
    flavour's identified closed velocity loop (dead time, PI + drag or jerk-limited
    shaping) instead of the ideal first-order one (ignored when ``vehicle_params`` is
    given: those are used as they are); ``warmup_s``: simulated seconds from boot until
    the estimate is valid (None: the flavour's, 0 for PX4, 41 for ArduPilot; a vehicle
    that starts ``airborne`` starts warm); ``seed``: of every random process;
    ``rate_hz``: physics rate (>= 200 recommended); ``origin``: geodetic (lat deg, lon deg,
    alt m AMSL) of the autopilot's local origin (the boot position), from which
    GLOBAL_POSITION_INT / HOME_POSITION are computed (default: PX4 SITL's Zurich home);
    ``params``: parameter overrides (the flavour's names); ``fixed_altitude``: pin the
    flight height to the map altitude; ``airborne``: start armed and hovering (at the map
    altitude; 1.5 m in open space);
    ``signing_key``: 32-byte key enabling MAVLink 2 signing; ``lidar``: a planar lidar
    (:mod:`sim.lidar`) ray-casting the map and streaming OBSTACLE_DISTANCE at its rate.

    Placement of the map (the autopilot knows nothing of it): the vehicle boots at
    ``boot_position`` (map north, east m; default the map's start) heading ``boot_yaw``
    (rad in the map frame; default the start's), and the map's x axis points
    ``map_yaw_deg`` from true north. ``home_alt_corrections`` (PX4): None follows the
    estimator profile (on for "gps-sih", where PX4 has a GNSS to correct against).
    """

    map: Map | None = None
    autopilot: str = "px4"
    estimator: str | EstimatorProfile | None = None
    realistic_loop: bool = True
    warmup_s: float | None = None
    seed: int = 0
    rate_hz: float = 200.0
    system_id: int = 1
    component_id: int = 1
    origin: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    params: dict[str, float] = field(default_factory=dict)
    vehicle_params: VehicleParams | None = None
    fixed_altitude: bool = False
    airborne: bool = False
    signing_key: bytes | None = None
    record_interval: float = 0.02
    map_yaw_deg: float = 0.0
    boot_position: tuple[float, float] | None = None
    boot_yaw: float | None = None
    home_alt_corrections: bool | None = None
    lidar: LidarConfig | None = None

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise EmulatorConfigError(
                f"autopilot must be one of {', '.join(sorted(AUTOPILOTS))}, got {self.autopilot!r}"
            )
        if self.estimator is not None:
            estimator_profile(self.estimator)  # raises for an unknown name
        if not (math.isfinite(self.rate_hz) and 20.0 <= self.rate_hz <= 2000.0):
            raise EmulatorConfigError(f"rate_hz must be in [20, 2000] Hz, got {self.rate_hz!r}")
        if not (1 <= self.system_id <= 255 and 1 <= self.component_id <= 255):
            raise EmulatorConfigError("system_id and component_id must be in 1..255")
        lat, lon, _alt = self.origin
        if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0):
            raise EmulatorConfigError(f"origin latitude/longitude out of range: {self.origin!r}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise EmulatorConfigError("signing_key must be 32 bytes")
        if self.warmup_s is not None and not (math.isfinite(self.warmup_s) and self.warmup_s >= 0.0):
            raise EmulatorConfigError(f"warmup_s must be >= 0 s, got {self.warmup_s!r}")
        if not math.isfinite(self.map_yaw_deg):
            raise EmulatorConfigError(f"map_yaw_deg must be finite, got {self.map_yaw_deg!r}")
        if self.boot_position is not None and not all(math.isfinite(x) for x in self.boot_position):
            raise EmulatorConfigError(f"boot_position must be finite (north, east) m, got {self.boot_position!r}")
        if self.boot_yaw is not None and not math.isfinite(self.boot_yaw):
            raise EmulatorConfigError(f"boot_yaw must be finite rad, got {self.boot_yaw!r}")

    @property
    def flavour(self) -> type[AutopilotBase]:
        """The autopilot class of ``autopilot``."""
        return AUTOPILOTS[self.autopilot]


@dataclass
class EmulatorStats:
    """Counters of the MAVLink shell (for tests and diagnostics)."""

    ticks: int = 0
    late_ticks: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_unknown: int = 0
    rx_rejected_signature: int = 0
    rx_other_target: int = 0
    rx_dropped: int = 0
    tx_messages: int = 0
    commands: int = 0
    setpoints: int = 0
    setpoints_ignored: int = 0


class _LinkState:
    """Per-link encoder, telemetry schedule and per-peer parsers."""

    def __init__(self, link: Link, index: int, emu: Emulator) -> None:
        self.link = link
        self.sink = _Sink()
        self.encoder = mavlink.MAVLink(self.sink, emu.config.system_id, emu.config.component_id)
        #: unsigned frames; its ``seq`` is the link's sequence (the signed encoder follows it)
        self.writer = FrameWriter(emu.config.system_id, emu.config.component_id)
        #: frames of this tick, sent together at its end
        self.out: list[bytes] = []
        self.out_size = 0
        #: telemetry streams by message id, and their schedule: a heap of (due s, order, stream)
        self.streams: dict[int, _Stream] = {}
        self.schedule: list[tuple[float, int, _Stream]] = []
        self.next_due = math.inf
        self.parsers: dict[PeerKey, _MAVLink] = {}
        self.index = index
        self.fd = link.fileno()
        self.signed = emu.config.signing_key is not None
        self._emu = emu
        self._order = 0
        key = emu.config.signing_key
        if key is not None:
            self.encoder.signing.secret_key = key
            self.encoder.signing.sign_outgoing = True
            self.encoder.signing.link_id = index & 0xFF
            self.encoder.signing.timestamp = _signing_now()
        for msg_id, hz in emu.autopilot.default_rates_hz.items():
            self.set_rate(msg_id, hz, emu.config.rate_hz, 0.0)
        if emu.lidar is not None:  # the sensor's own rate, whatever the autopilot streams
            self.set_rate(M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, emu.lidar.config.rate_hz, emu.config.rate_hz, 0.0)

    def set_rate(self, msg_id: int, hz: float, cap_hz: float, now: float) -> None:
        """Stream ``msg_id`` at ``hz`` (capped at ``cap_hz``; <= 0 stops it), first at ``now``."""
        old = self.streams.pop(msg_id, None)
        if old is not None:
            old.live = False  # its heap entry is skipped when it comes up
        if hz <= 0.0:
            return
        emu = self._emu
        stream = _Stream(msg_id, 1.0 / min(hz, cap_hz), emu._builders[msg_id], emu._specs[msg_id])
        self.streams[msg_id] = stream
        self._order += 1
        heapq.heappush(self.schedule, (now, self._order, stream))
        self.next_due = self.schedule[0][0]

    def interval(self, msg_id: int) -> float | None:
        """Current streaming interval of ``msg_id`` (s), None if not streamed."""
        stream = self.streams.get(msg_id)
        return None if stream is None else stream.interval


class _Stream:
    """One telemetry stream of a link: what to build, how to frame it, how often."""

    __slots__ = ("build", "interval", "live", "msg_id", "spec")

    def __init__(
        self, msg_id: int, interval: float, build: Callable[[], tuple[Any, ...] | None], spec: FrameSpec | None
    ) -> None:
        self.msg_id = msg_id
        self.interval = interval
        self.build = build
        self.spec = spec
        self.live = True


Handler = Callable[[Any, "_LinkState", PeerKey], None]


class Emulator:
    """The emulated PX4 vehicle behind one or more MAVLink links.

    Lockstep: ``emu.step()`` runs one tick (no sleeping), ``emu.run_lockstep(seconds)``
    many. Real time: ``emu.run(stop_event)`` blocks, ``emu.start()`` / ``emu.stop()`` run it
    in a background thread; also a context manager. ``emu.lock`` guards the state when
    other threads read ``emu.vehicle`` / ``emu.autopilot`` while it runs.
    """

    def __init__(
        self,
        config: EmulatorConfig | None = None,
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        links: Sequence[Link] = (),
    ) -> None:
        self.config = config or EmulatorConfig()
        cfg = self.config
        self.dt = 1.0 / cfg.rate_hz
        #: radius of the parallel of latitude through the origin (m), for east <-> longitude
        self._east_radius_m = EARTH_RADIUS_M * math.cos(math.radians(cfg.origin[0]))
        flavour = cfg.flavour
        m = cfg.map
        vp = cfg.vehicle_params
        if vp is None:
            vp = VehicleParams(**flavour.flavour_vehicle)
            if cfg.realistic_loop:
                vp = replace(vp, **flavour.identified_loop)
        if cfg.fixed_altitude and m is not None:
            vp = replace(vp, fixed_altitude=m.altitude_m)
        if cfg.boot_position is not None:
            boot = (float(cfg.boot_position[0]), float(cfg.boot_position[1]))
        else:
            boot = (m.start.north, m.start.east) if m is not None else (0.0, 0.0)
        boot_yaw = cfg.boot_yaw if cfg.boot_yaw is not None else (m.start.yaw if m is not None else 0.0)
        down = -(m.altitude_m if m is not None else 1.5) if cfg.airborne else 0.0
        #: the vehicle: physics, collisions and ground truth, in the map frame
        self.vehicle = Vehicle(
            CollisionMap.from_map(m) if m is not None else None,
            m.vehicle_radius_m if m is not None else 0.25,
            params=vp,
            start=(boot[0], boot[1], down),
            yaw=boot_yaw,
            airborne=cfg.airborne,
            record_interval=cfg.record_interval,
        )
        #: where the autopilot's local frame sits in the map
        self.frame = FrameTransform(boot, math.radians(cfg.map_yaw_deg))
        profile = estimator_profile(cfg.estimator if cfg.estimator is not None else flavour.default_estimator)
        overrides = flavour.params_from_vehicle(vp)
        if m is not None and flavour is PX4Autopilot:
            overrides["MIS_TAKEOFF_ALT"] = m.altitude_m
        overrides.update(cfg.params)
        self.params = flavour.make_params(overrides)
        self.autopilot: AutopilotBase = flavour(
            self.vehicle,
            self.params,
            frame=self.frame,
            estimator=EstimatorModel(profile, seed=cfg.seed),
            warmup_s=cfg.warmup_s,
            origin_alt=cfg.origin[2],
            seed=cfg.seed,
        )
        if isinstance(self.autopilot, PX4Autopilot):
            corrections = cfg.home_alt_corrections
            self.autopilot.home_alt_corrections = profile.home_alt_corrections if corrections is None else corrections
        self._streamable = flavour.streamable
        self._quaternion_at = math.nan
        self._quaternion_cache = (1.0, 0.0, 0.0, 0.0)
        self.params.listeners.append(self._stream_param_changed)
        self.stats = EmulatorStats()
        self.lock = threading.RLock()
        self._links: list[_LinkState] = []
        self._poller = select.poll()
        self._fd_less = False  # some link has no descriptor: poll it every tick
        self._pending_acks: list[tuple[float, _LinkState, Any]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        #: Exception that ended the background loop, if any.
        self.loop_error: BaseException | None = None
        self._periods = np.zeros(1 << 16)
        self._period_count = 0
        self._statustext_id = 0
        self._shared_stream_timestamps: dict[tuple[int, int, int], int] = {}
        self._rejection_texts: dict[str, float] = {}
        self._handlers: dict[int, Handler] = {
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_setpoint_local,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_setpoint_global,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
        }
        #: telemetry: message id -> its field values (pymavlink's ``*_encode`` argument order),
        #: or None when the autopilot would not send it now
        self._builders: dict[int, Callable[[], tuple[Any, ...] | None]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            M.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            M.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self._estimator_status,
            M.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target,
            M.MAVLINK_MSG_ID_SIM_STATE: self._sim_state,
            M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: self._hil_state_quaternion,
            EKF_STATUS_REPORT_ID: self._ekf_status_report,
            M.MAVLINK_MSG_ID_DISTANCE_SENSOR: self._distance_sensor,
        }
        #: the simulated lidar (None: no range sensor)
        self.lidar: PlanarLidar | None = None
        self._lidar_scan: tuple[float, tuple[Any, ...]] = (math.nan, ())
        if cfg.lidar is not None:
            if m is None:
                raise EmulatorConfigError("lidar: needs a map to ray-cast")
            self.lidar = PlanarLidar(cfg.lidar, m, seed=cfg.seed + 7919)
            self._builders[M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE] = self._obstacle_distance
        if isinstance(self.autopilot, PX4Autopilot):  # ArduPilot SITL's, not PX4's
            del self._builders[M.MAVLINK_MSG_ID_SIM_STATE], self._builders[EKF_STATUS_REPORT_ID]
        else:  # ArduCopter sends neither (facts 13.2); HIL_STATE_QUATERNION is PX4 SIH's
            for msg_id in (M.MAVLINK_MSG_ID_ESTIMATOR_STATUS, M.MAVLINK_MSG_ID_ODOMETRY,
                           M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, M.MAVLINK_MSG_ID_DISTANCE_SENSOR):  # fmt: skip
                del self._builders[msg_id]
        #: input types decoded without pymavlink's byte-wise parser (see mavframe.decode_frame)
        self._rx_specs: dict[int, FrameSpec | None] = {
            msg_id: FrameSpec.of(mavlink.mavlink_map[msg_id])
            for msg_id in (*self._handlers, M.MAVLINK_MSG_ID_HEARTBEAT)
        }
        self._classes = {msg_id: _message_class(msg_id) for msg_id in self._builders}
        self._encoders = {msg_id: f"{cls.msgname.lower()}_encode" for msg_id, cls in self._classes.items()}
        self._specs: dict[int, FrameSpec | None] = {  # other dialects' messages go through pymavlink
            msg_id: None if msg_id in _EXTRA_CLASSES else FrameSpec.of(self._classes[msg_id], arrays=True)
            for msg_id in self._builders
        }
        try:
            for url in listen:
                self.add_link(open_link(parse_endpoint(url, listen=True)))
            for url in connect:
                self.add_link(open_link(parse_endpoint(url, listen=False)))
            for link in links:
                self.add_link(link)
        except BaseException:
            self.close()
            raise

    def _message(self, ls: _LinkState, msg_id: int, values: tuple[Any, ...]) -> Any:
        """A pymavlink message object (for signed links and array messages): through the
        link's encoder (its ``*_encode`` fills defaults), the class for other dialects."""
        if msg_id in _EXTRA_CLASSES:
            return self._classes[msg_id](*values)
        return getattr(ls.encoder, self._encoders[msg_id])(*values)

    # ------------------------------------------------------------------ lifecycle
    def add_link(self, link: Link) -> Link:
        """Serve an already opened transport as well."""
        with self.lock:
            ls = _LinkState(link, len(self._links), self)
            self._links.append(ls)
            self._apply_stream_params(ls)
            if ls.fd is not None:
                self._poller.register(ls.fd, select.POLLIN)
            else:
                self._fd_less = True
        return link

    def _apply_stream_params(self, ls: _LinkState) -> None:
        """ArduPilot's MAVn_<group> rates for a new link (non-zero ones only)."""
        if self.params.encoding != "cast":
            return
        for name in self.params.names:
            sp = stream_param(name)
            if sp is not None and sp[0] == ls.index and self.params[name] > 0:
                for msg_id in sp[1]:
                    if msg_id in self._builders:
                        ls.set_rate(msg_id, self.params[name], self.config.rate_hz, self.vehicle.t)

    def _stream_param_changed(self, name: str, value: float) -> None:
        sp = stream_param(name) if self.params.encoding == "cast" else None
        if sp is None or sp[0] >= len(self._links):
            return
        ls = self._links[sp[0]]
        for msg_id in sp[1]:
            if msg_id in self._builders:
                ls.set_rate(msg_id, value, self.config.rate_hz, self.vehicle.t)

    @property
    def links(self) -> list[Link]:
        return [ls.link for ls in self._links]

    def endpoint_addresses(self) -> list[tuple[str, int]]:
        """Local (host, port) of each link (useful with port 0)."""
        return [ls.link.address() for ls in self._links]

    def close(self) -> None:
        """Stop the loop if running and close every link (idempotent)."""
        self.stop()
        with self.lock:
            for ls in self._links:
                if ls.fd is not None:
                    with contextlib.suppress(KeyError, ValueError):
                        self._poller.unregister(ls.fd)
                with contextlib.suppress(OSError):
                    ls.link.close()
            self._links.clear()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------------- loops
    @property
    def time(self) -> float:
        """Simulated time since boot (s)."""
        return self.vehicle.t

    def step(self, input_time_budget: float | None = None) -> None:
        """One tick: input, autopilot + physics step, events, due ACKs and telemetry.

        ``input_time_budget`` (s, real-time mode): stop parsing input after this long;
        what was read but not parsed is dropped, as a full socket buffer would.
        """
        with self.lock:
            self._poll_links(input_time_budget)
            self.autopilot.step(self.dt)
            now = self.vehicle.t
            for event in self.autopilot.pop_events():
                self._send_statustext(event)
            if self._pending_acks:
                due = [a for a in self._pending_acks if a[0] <= now + 1e-9]
                if due:
                    self._pending_acks = [a for a in self._pending_acks if a[0] > now + 1e-9]
                    for _, ls, msg in due:
                        self._send(ls, msg)
            for ls in self._links:
                if ls.next_due <= now + 1e-9:
                    self._send_telemetry(ls, now)
                if ls.out:
                    self._flush(ls)
            self.stats.ticks += 1

    def run_lockstep(self, seconds: float) -> None:
        """Run ticks until ``seconds`` more simulated time has passed (no sleeping)."""
        for _ in range(max(0, round(seconds / self.dt))):
            self.step()

    def run(self, stop: threading.Event | None = None, duration: float | None = None) -> None:
        """Real-time loop until ``stop`` is set (or ``duration`` wall seconds passed)."""
        stop = stop or self._stop
        period = self.dt
        start = time.perf_counter()
        next_t = start
        last_start = math.nan
        while not stop.is_set():
            tick_start = time.perf_counter()
            if duration is not None and tick_start - start >= duration:
                break
            if last_start == last_start:
                self._periods[self._period_count % len(self._periods)] = tick_start - last_start
                self._period_count += 1
            last_start = tick_start
            self.step(_INPUT_SHARE * period)
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0.0:
                stop.wait(delay)
            elif delay < -5.0 * period:  # far behind (machine stalled): drop the backlog
                next_t = time.perf_counter()
                self.stats.late_ticks += 1

    def start(self) -> None:
        """Run the real-time loop in a daemon thread."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self.loop_error = None
        self._thread = threading.Thread(target=self._thread_main, name="sim-emulator", daemon=True)
        self._thread.start()

    def _thread_main(self) -> None:
        try:
            self.run(self._stop)
        except BaseException as exc:  # surfaced through loop_error, never swallowed silently
            self.loop_error = exc
            raise

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the background loop (if any) and wait for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def loop_periods(self) -> np.ndarray:
        """Measured real-time tick periods (s), oldest first (last 65536)."""
        n = self._period_count
        size = len(self._periods)
        if n <= size:
            return self._periods[:n].copy()
        i = n % size
        return np.concatenate([self._periods[i:], self._periods[:i]])

    # ---------------------------------------------------------------------- input
    def _poll_links(self, time_budget: float | None) -> None:
        ready = self._poller.poll(0)  # one cheap syscall for every link with a descriptor
        if not ready and not self._fd_less and self.stats.ticks % _SWEEP_TICKS:
            return  # nothing waiting anywhere (the common tick)
        ready_fds = {fd for fd, _ in ready}
        sweep = self.stats.ticks % _SWEEP_TICKS == 0
        deadline = time.perf_counter() + time_budget if time_budget is not None else math.inf
        fast_rx = self.config.signing_key is None  # signed links: pymavlink checks every frame
        for ls in self._links:
            if ls.fd is not None and not sweep and ls.fd not in ready_fds:
                continue
            try:
                chunks = ls.link.poll(_INPUT_BUDGET)
            except OSError:
                continue
            if not chunks:
                continue
            for peer, data in chunks:
                if deadline != math.inf and time.perf_counter() > deadline:
                    self.stats.rx_dropped += 1
                    continue
                if fast_rx and not ls.link.stream:
                    msg = decode_frame(data, self._rx_specs)
                    if msg is not None:  # one plain frame of a type we handle: no byte-wise parse
                        self._dispatch(msg, ls, peer)
                        continue
                parser = ls.parsers.get(peer)
                if parser is None:
                    parser = self._new_parser()
                    if len(ls.parsers) > 64:
                        ls.parsers.clear()
                    ls.parsers[peer] = parser
                try:
                    msgs = parser.parse_buffer(data) or []
                except Exception:  # pymavlink raises assorted errors on hostile input
                    msgs = []
                    self.stats.rx_bad += 1
                if not ls.link.stream:  # a datagram carries whole frames: drop leftovers
                    parser.buf = bytearray()
                    parser.buf_index = 0
                    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
                for msg in msgs:
                    self._dispatch(msg, ls, peer)

    def _new_parser(self) -> _MAVLink:
        p = _MAVLink(None, self.config.system_id, self.config.component_id)
        p.robust_parsing = True
        key = self.config.signing_key
        if key is not None:
            p.signing.secret_key = key
            p.signing.timestamp = _signing_now()
            p.signing.stream_timestamps = self._shared_stream_timestamps
            p.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in _UNSIGNED_OK
        return p

    def _dispatch(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        msg_id = msg.get_msgId()
        if msg_id == mavlink.MAVLINK_MSG_ID_BAD_DATA:
            if "signature" in str(getattr(msg, "reason", "")):
                self.stats.rx_rejected_signature += 1
            else:
                self.stats.rx_bad += 1
            return
        if msg_id < 0 or isinstance(msg, mavlink.MAVLink_unknown):
            self.stats.rx_unknown += 1
            return
        self.stats.rx_messages += 1
        handler = self._handlers.get(msg_id)
        if handler is None:
            return
        try:
            handler(msg, ls, peer)
        except (ValueError, TypeError, OverflowError, struct.error, UnicodeError):
            self.stats.rx_bad += 1

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.config.system_id) and (
            target_component is None or target_component in (0, self.config.component_id)
        )
        if not ok:
            self.stats.rx_other_target += 1
        return ok

    # ---------------------------------------------------------------------- output
    def _send(self, ls: _LinkState, msg: Any) -> None:
        """Queue a pymavlink message on ``ls`` (sent at the end of the tick)."""
        if not ls.link.has_peers():
            return
        if ls.signed:
            enc = ls.encoder
            enc.seq = ls.writer.seq
            enc.send(msg)
            ls.writer.seq = enc.seq
            self._queue(ls, ls.sink.data)
        else:
            self._queue(ls, ls.writer.frame_message(msg))

    def _emit(self, ls: _LinkState, msg_id: int) -> None:
        """Queue one telemetry message ``msg_id`` (a key of ``_builders``) on ``ls``."""
        values = self._builders[msg_id]()
        if values is None:
            return
        spec = self._specs[msg_id]
        if spec is None or ls.signed:
            self._send(ls, self._message(ls, msg_id, values))
        elif ls.link.has_peers():
            self._queue(ls, ls.writer.frame(spec, values))

    def _queue(self, ls: _LinkState, frame: bytes) -> None:
        if ls.out and not ls.link.stream and ls.out_size + len(frame) > _DATAGRAM_LIMIT:
            self._flush(ls)
        ls.out.append(frame)
        ls.out_size += len(frame)
        self.stats.tx_messages += 1

    def _flush(self, ls: _LinkState) -> None:
        data = ls.out[0] if len(ls.out) == 1 else b"".join(ls.out)
        ls.out.clear()
        ls.out_size = 0
        ls.link.send(data)

    def _broadcast(self, build: Callable[[mavlink.MAVLink], Any]) -> None:
        for ls in self._links:
            self._send(ls, build(ls.encoder))

    def _send_telemetry(self, ls: _LinkState, now: float) -> None:
        if not ls.link.has_peers():
            return  # the schedule waits: a new peer gets every stream at once
        limit = now + 1e-9
        schedule = ls.schedule
        writer = ls.writer
        while schedule and schedule[0][0] <= limit:
            due, order, stream = heapq.heappop(schedule)
            if not stream.live:
                continue  # replaced by a rate change
            due += stream.interval
            heapq.heappush(schedule, (due if due > now else now + stream.interval, order, stream))
            values = stream.build()
            if values is None:
                continue  # not sent now (e.g. no position estimate yet)
            spec = stream.spec
            if spec is None or ls.signed:
                self._send(ls, self._message(ls, stream.msg_id, values))
            else:
                self._queue(ls, writer.frame(spec, values))
        ls.next_due = schedule[0][0] if schedule else math.inf

    def _send_statustext(self, event: Event) -> None:
        text = event.text.encode("ascii", errors="replace")
        if len(text) <= 50:
            self._broadcast(lambda enc: enc.statustext_encode(int(event.severity), text))
            return
        self._statustext_id = (self._statustext_id % 65535) + 1
        chunks = [text[i : i + 50] for i in range(0, len(text), 50)]
        for seq, chunk in enumerate(chunks):

            def build(enc: mavlink.MAVLink, c: bytes = chunk, s: int = seq) -> Any:
                return enc.statustext_encode(int(event.severity), c, self._statustext_id, s)

            self._broadcast(build)

    def _ack(
        self, ls: _LinkState, msg: Any, command: int, outcome: Outcome | CommandResult, delay: float = 0.0
    ) -> None:
        result = outcome.result if isinstance(outcome, Outcome) else outcome
        ack = ls.encoder.command_ack_encode(command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        if delay > 0.0:
            self._pending_acks.append((self.vehicle.t + delay, ls, ack))
        else:
            self._send(ls, ack)

    # ------------------------------------------------------------------- geodesy
    def local_to_global(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m AMSL) of a local NED point (flat earth at the origin)."""
        lat0, lon0, alt0 = self.config.origin
        lat = lat0 + math.degrees(north / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(east / self._east_radius_m)
        return lat, lon, alt0 - down

    def global_to_local(self, lat: float, lon: float) -> tuple[float, float]:
        """(north, east) m of a geodetic point (flat earth at the origin)."""
        lat0, lon0, _ = self.config.origin
        north = math.radians(lat - lat0) * EARTH_RADIUS_M
        east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        return north, east

    def local_to_map(self, north: float, east: float) -> tuple[float, float]:
        """A point of the autopilot's local frame (m) in the map frame (the transform the
        emulator uses: :attr:`frame`)."""
        return self.frame.to_map(north, east)

    def map_to_local(self, north: float, east: float) -> tuple[float, float]:
        """A map point (m) in the autopilot's local frame."""
        return self.frame.to_local(north, east)

    def truth_map(self) -> tuple[float, float, float, float, float, float]:
        """True (north, east, down) m and velocity m/s in the map frame (thread-safe)."""
        with self.lock:
            return self.vehicle.kinematics()

    def truth_local(self) -> tuple[float, float, float, float, float, float]:
        """True position and velocity in the autopilot's local frame (thread-safe)."""
        with self.lock:
            return self.autopilot.truth_local()

    def estimate_local(self) -> tuple[float, float, float, float, float, float]:
        """The autopilot's estimate (local frame, no reporting noise; thread-safe)."""
        with self.lock:
            return self.autopilot.estimate_local()

    # ------------------------------------------------------------------ telemetry
    def _boot_ms(self) -> int:
        return int(self.vehicle.t * 1000.0) & 0xFFFFFFFF

    def base_mode(self) -> int:
        """HEARTBEAT.base_mode as the autopilot fills it."""
        return self.autopilot.heartbeat()[2]

    def system_status(self) -> int:
        """HEARTBEAT.system_status (MAV_STATE) as the autopilot fills it."""
        return self.autopilot.heartbeat()[4]

    def _heartbeat(self) -> tuple[Any, ...]:
        return self.autopilot.heartbeat()

    def _sys_status(self) -> tuple[Any, ...]:
        v = self.vehicle
        present, enabled, health = self.autopilot.sys_status_sensors()
        return (present, enabled, health, 250, 16200, 100 if v.armed else 0, 100, 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self) -> tuple[Any, ...]:
        return (M.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state())

    def _attitude(self) -> tuple[Any, ...]:
        v = self.vehicle
        roll, pitch = v.attitude()
        return (self._boot_ms(), roll, pitch, self.autopilot.yaw, 0.0, 0.0, v.yaw_rate)

    def _quaternion(self) -> tuple[float, float, float, float]:
        t = self.vehicle.t
        if t == self._quaternion_at:
            return self._quaternion_cache
        self._quaternion_at = t
        self._quaternion_cache = self._compute_quaternion()
        return self._quaternion_cache

    def _compute_quaternion(self) -> tuple[float, float, float, float]:
        roll, pitch = self.vehicle.attitude()
        yaw = self.autopilot.yaw
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        return (
            cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
        )  # fmt: skip

    def _attitude_quaternion(self) -> tuple[Any, ...]:
        return (self._boot_ms(), *self._quaternion(), 0.0, 0.0, self.vehicle.yaw_rate)

    def _local_position(self) -> tuple[Any, ...] | None:
        ap = self.autopilot
        if not ap.position_valid():
            return None  # no estimate yet: PX4 publishes none, ArduPilot sends none (probe)
        return (self._boot_ms(), *ap.reported_kinematics())

    def _position_target(self) -> tuple[Any, ...] | None:
        """POSITION_TARGET_LOCAL_NED: the setpoint the loops fly, in the local frame; unset
        components flagged in type_mask. Both autopilots send it (PX4 10 Hz by default on the
        offboard link, SITL README fact 12; ArduCopter on request: the GUIDED target, zero
        after GUID_TIMEOUT, mode_guided.cpp)."""
        ap = self.autopilot
        if not ap.vehicle.armed:
            return None
        sp = ap.vehicle.setpoint
        frame = ap.frame
        pn, pe = sp.position[0], sp.position[1]
        if pn == pn and pe == pe:
            pn, pe = frame.to_local(pn, pe)
        vn, ve = frame.vector_to_local(sp.velocity[0], sp.velocity[1])
        an, ae = frame.vector_to_local(sp.acceleration[0], sp.acceleration[1])
        values = (pn, pe, sp.position[2], vn, ve, sp.velocity[2], an, ae, sp.acceleration[2])
        mask = 0
        for bit, value in enumerate(values):
            if value != value:
                mask |= 1 << bit
        yaw = sp.yaw if sp.yaw == sp.yaw else 0.0
        if sp.yaw != sp.yaw:
            mask |= 1024
        yaw_rate = sp.yaw_rate if sp.yaw_rate == sp.yaw_rate else 0.0
        if sp.yaw_rate != sp.yaw_rate:
            mask |= 2048
        clean = tuple(v if v == v else 0.0 for v in values)
        return (self._boot_ms(), M.MAV_FRAME_LOCAL_NED, mask, *clean, yaw, yaw_rate)

    def _heading_cdeg(self) -> int:
        return round(math.degrees(self.autopilot.yaw) * 100.0) % 36000

    def _global_position(self) -> tuple[Any, ...] | None:
        ap = self.autopilot
        if not ap.position_valid():
            if not isinstance(ap, ArduCopterAutopilot):
                return None
            # ArduCopter sends it anyway: zeros before a GPS, then the EKF origin (probe)
            if not ap.gps_found:
                return (self._boot_ms(), 0, 0, 0, 0, 0, 0, 0, self._heading_cdeg())
            lat, lon, alt = self.config.origin
            return (self._boot_ms(), round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), 0, 0, 0, 0,
                    self._heading_cdeg())  # fmt: skip
        n, e, d, vn, ve, vd = ap.reported_kinematics()
        lat, lon, alt = self.local_to_global(n, e, d)
        return (
            self._boot_ms(), round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0),
            round(ap.relative_alt(d) * 1000.0),
            round(vn * 100.0), round(ve * 100.0), round(vd * 100.0), self._heading_cdeg(),
        )  # fmt: skip

    def _vfr_hud(self) -> tuple[Any, ...]:
        v = self.vehicle
        _, _, d, vn, ve, vd = self.autopilot.estimate_local()
        speed = math.hypot(vn, ve)
        alt = self.config.origin[2] - d
        throttle = 0 if not v.armed else min(100, max(0, round(50.0 * (1.0 - v.ad / 9.80665))))
        return (speed, speed, round(math.degrees(self.autopilot.yaw)) % 360, throttle, alt, -vd)

    def _gps_raw(self) -> tuple[Any, ...]:
        ap = self.autopilot
        t_us = int(self.vehicle.t * 1e6)
        if isinstance(ap, ArduCopterAutopilot) and not ap.gps_found:  # no receiver yet (probe)
            return (t_us, M.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        n, e, d, vn, ve, _ = ap.estimate_local()
        lat, lon, alt = self.local_to_global(n, e, d)
        speed = math.hypot(vn, ve)
        cog = round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000 if speed > 0.05 else 0
        prof = ap.estimator.profile
        h_acc, v_acc = round(prof.gps_h_acc_m * 1000.0), round(prof.gps_v_acc_m * 1000.0)
        vel_acc = round(prof.reported_vel_mps * 1000.0)
        if isinstance(ap, ArduCopterAutopilot):  # the SITL's simulated receiver (probe: RTK fixed, 10 sats)
            fix, eph, epv, sats = M.GPS_FIX_TYPE_RTK_FIXED, 121, 200, 10
        else:
            fix, eph, epv, sats = M.GPS_FIX_TYPE_3D_FIX, 50, 80, 14
        return (
            t_us, fix, round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), eph, epv, round(speed * 100.0), cog,
            sats, round(alt * 1000.0), h_acc, v_acc, vel_acc, 0, 0,
        )  # fmt: skip

    def _system_time(self) -> tuple[Any, ...]:
        return (int(time.time() * 1e6), self._boot_ms())

    def _home_position(self) -> tuple[Any, ...] | None:
        ap = self.autopilot
        if not ap.home_set:
            return None  # ArduPilot: no home before the EKF origin (probe)
        hn, he, hd = ap.home
        lat, lon, _ = self.local_to_global(hn, he, hd)
        return (
            round(lat * 1e7), round(lon * 1e7), round(ap.home_alt * 1000.0), hn, he, hd,
            (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(self.vehicle.t * 1e6),
        )  # fmt: skip

    def _battery_status(self) -> tuple[Any, ...]:
        cells = [4050, 4050, 4050, 4050] + [65535] * 6
        return (
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            100 if self.vehicle.armed else 0, -1, -1, 100,
        )  # fmt: skip

    def _autopilot_version(self) -> tuple[Any, ...]:
        ap = self.autopilot
        uid = 0x5349_4D00_0000_0000 | self.config.system_id
        return (ap.capabilities, ap.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18)

    def _estimator_status(self) -> tuple[Any, ...] | None:
        """PX4: ESTIMATOR_STATUS from EKF2 (ESTIMATOR_STATUS.hpp:59-89, facts 5.1): the
        profile's reported accuracy as pos_horiz_accuracy (eph) / pos_vert_accuracy."""
        ap = self.autopilot
        if not ap.position_valid():
            return None
        prof = ap.estimator.profile
        return (int(self.vehicle.t * 1e6), _ESTIMATOR_OK, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, prof.reported_pos_m,
                prof.reported_vert_m)  # fmt: skip

    def _odometry(self) -> tuple[Any, ...] | None:
        """PX4: ODOMETRY from vehicle_odometry (ODOMETRY.hpp:58-144, facts 5.2): local
        NED, variances on the diagonals (eph^2 / 2 per horizontal axis), the EKF's reset
        counter, estimator type AUTOPILOT, quality 0."""
        ap = self.autopilot
        if not ap.position_valid():
            return None
        n, e, d, vn, ve, vd = ap.reported_kinematics()
        prof = ap.estimator.profile
        pv, vv = 0.5 * prof.reported_pos_m**2, 0.5 * prof.reported_vel_mps**2
        pose = [0.0] * 21
        pose[0], pose[6], pose[11] = pv, pv, prof.reported_vert_m**2
        pose[15] = pose[18] = pose[20] = 1e-4
        vel = [0.0] * 21
        vel[0], vel[6], vel[11] = vv, vv, vv
        return (
            int(self.vehicle.t * 1e6), M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED, n, e, d, list(self._quaternion()),
            vn, ve, vd, 0.0, 0.0, self.vehicle.yaw_rate, pose, vel, ap.estimator.reset_count & 0xFF,
            _ODOMETRY_ESTIMATOR, 0,
        )  # fmt: skip

    def _sim_state(self) -> tuple[Any, ...]:
        """ArduPilot SITL: SIM_STATE, the simulator's truth (SITL.cpp:1335-1402; the float
        lat / lon carry degE7 too, std_dev 0; SITL README)."""
        v = self.vehicle
        n, e, d, vn, ve, vd = self.autopilot.truth_local()
        lat, lon, alt = self.local_to_global(n, e, d)
        roll, pitch = v.attitude()
        lat_i, lon_i = round(lat * 1e7), round(lon * 1e7)
        return (*self._quaternion(), roll, pitch, self.autopilot.yaw, v.an, v.ae, v.ad - 9.80665, 0.0, 0.0,
                v.yaw_rate, float(lat_i), float(lon_i), alt, 0.0, 0.0, vn, ve, vd, lat_i, lon_i)  # fmt: skip

    def _hil_state_quaternion(self) -> tuple[Any, ...]:
        """PX4 SIH: HIL_STATE_QUATERNION from the ground-truth topics (SITL README: lat/lon
        degE7, alt mm AMSL, velocity cm/s NED)."""
        v = self.vehicle
        n, e, d, vn, ve, vd = self.autopilot.truth_local()
        lat, lon, alt = self.local_to_global(n, e, d)
        speed = round(math.hypot(vn, ve) * 100.0)
        return (int(v.t * 1e6), list(self._quaternion()), 0.0, 0.0, v.yaw_rate, round(lat * 1e7), round(lon * 1e7),
                round(alt * 1000.0), round(vn * 100.0), round(ve * 100.0), round(vd * 100.0), speed, speed, 0, 0,
                -1000)  # fmt: skip

    def _distance_sensor(self) -> tuple[Any, ...] | None:
        """PX4 SIH's down-facing rangefinder: the height above the ground along the body's
        down axis (cm), UINT16_MAX cm beyond its 100 m (as sih.cpp, after a LightWare LW20)."""
        v = self.vehicle
        roll, pitch = v.attitude()
        tilt = max(math.cos(roll) * math.cos(pitch), 0.1)
        height = max(-v.d, 0.0) / tilt
        cm = 65535 if height > 100.0 else round(height * 100.0)
        return (self._boot_ms(), 0, 10000, cm, 0, 0, 25, 0, 0.0, 0.0, [0.0, 0.0, 0.0, 0.0], 0)

    def _obstacle_distance(self) -> tuple[Any, ...] | None:
        """The lidar's scan at the true pose, once per tick whatever the number of links."""
        lidar = self.lidar
        if lidar is None:
            return None
        t = self.vehicle.t
        if self._lidar_scan[0] != t:
            v = self.vehicle
            self._lidar_scan = (t, lidar.scan(v.n, v.e, v.yaw, t))
        return self._lidar_scan[1]

    def _ekf_status_report(self) -> tuple[Any, ...]:
        ap = self.autopilot
        assert isinstance(ap, ArduCopterAutopilot)
        flags, vel, pos_h, pos_v, compass = ap.ekf_status()
        return (flags, vel, pos_h, pos_v, compass, 0.0, 0.0)

    # ---------------------------------------------------------------- commands
    def _on_command_long(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, ls, msg.command, params, frame=None)

    def _on_command_int(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
        self._command(msg, ls, msg.command, params, frame=msg.frame)

    def _command(self, msg: Any, ls: _LinkState, command: int, p: tuple[float, ...], frame: int | None) -> None:
        self.stats.commands += 1
        ap = self.autopilot
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if not (math.isfinite(p[0]) and round(p[0]) in (0, 1)):
                ap.say(Severity.CRITICAL, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
                self._ack(ls, msg, command, CommandResult.DENIED)
                return
            force = round(p[1]) == FORCE_MAGIC if math.isfinite(p[1]) else False
            self._ack(ls, msg, command, ap.arm(force) if round(p[0]) == 1 else ap.disarm(force))
        elif command == M.MAV_CMD_NAV_TAKEOFF:
            self._ack(ls, msg, command, ap.takeoff(self._takeoff_altitude(p[6], frame)))
        elif command == M.MAV_CMD_NAV_LAND:
            self._ack(ls, msg, command, ap.land())
        elif command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._ack(ls, msg, command, ap.return_to_launch())
        elif command == M.MAV_CMD_DO_SET_MODE:
            for delay, outcome in ap.set_mode_command(p[0], p[1], p[2]):
                self._ack(ls, msg, command, outcome, delay=delay)
        elif command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(ls, msg, command, self._set_message_interval(ls, p[0], p[1], p[2]))
        elif command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if self._can_stream(msg_id):
                interval = ls.interval(msg_id)
                us = -1 if interval is None else round(interval * 1e6)
                self._ack(ls, msg, command, CommandResult.ACCEPTED)
                self._send(ls, ls.encoder.message_interval_encode(msg_id, us))
            else:
                self._ack(ls, msg, command, CommandResult.UNSUPPORTED)
        elif command == M.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if not self._can_stream(msg_id):
                self._ack(ls, msg, command, self._unknown_message(msg_id))
            else:
                self._ack(ls, msg, command, CommandResult.ACCEPTED)
                self._emit(ls, msg_id)
        elif command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(ls, msg, command, CommandResult.ACCEPTED)
            self._emit(ls, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        elif command == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            self._ack(ls, msg, command, self._reboot(p[0]))
        else:
            self._ack(ls, msg, command, CommandResult.UNSUPPORTED)

    def _takeoff_altitude(self, z: float, frame: int | None) -> float | None:
        """Takeoff height above home (m) from param7: AMSL unless a relative frame (PX4);
        ArduCopter forces GLOBAL_RELATIVE_ALT for COMMAND_LONG (GCS_MAVLink_Copter.cpp:643-651)."""
        if not math.isfinite(z):
            return None
        relative = frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if frame is None and isinstance(self.autopilot, ArduCopterAutopilot):
            relative = True
        rel = z if relative else z - self.config.origin[2]
        return rel if rel > 0.05 else None

    def _can_stream(self, msg_id: int) -> bool:
        """Whether this flavour sends ``msg_id`` on request."""
        return msg_id in self._builders and (self._streamable is None or msg_id in self._streamable)

    def _unknown_message(self, msg_id: int) -> CommandResult:
        """PX4: UNSUPPORTED; ArduPilot: DENIED and "No ap_message for mavlink id (N)"
        (probe; GCS_Common.cpp:3167-3214, facts 13.1)."""
        if isinstance(self.autopilot, ArduCopterAutopilot):
            self.autopilot.say(Severity.INFO, f"No ap_message for mavlink id ({msg_id})")
            return CommandResult.DENIED
        return CommandResult.UNSUPPORTED

    def _set_message_interval(
        self, ls: _LinkState, msg_id_f: float, interval_us: float, param3: float = 0.0
    ) -> CommandResult:
        if not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return CommandResult.DENIED
        ap = self.autopilot
        if isinstance(ap, ArduCopterAutopilot) and math.isfinite(param3) and param3 != 0.0:
            return CommandResult.DENIED  # param3 must be 0 (GCS_Common.cpp:3159-3165)
        msg_id = int(msg_id_f)
        if not self._can_stream(msg_id) or msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._unknown_message(msg_id)
        special = ap.message_interval_result(msg_id)
        if special is not None:
            return special
        if interval_us < -0.5:
            hz = 0.0
        elif interval_us < 0.5:
            hz = ap.default_rates_hz.get(msg_id, 0.0)
        else:
            hz = 1e6 / interval_us
        ls.set_rate(msg_id, hz, self.config.rate_hz, self.vehicle.t)
        return CommandResult.ACCEPTED

    def _reboot(self, what: float) -> Outcome:
        if not (math.isfinite(what) and int(what) == 1):
            return Outcome(CommandResult.UNSUPPORTED)
        if self.vehicle.armed:
            return Outcome(CommandResult.DENIED, "Reboot denied: disarm first")
        self.autopilot.reboot()
        self.autopilot.say(Severity.INFO, "Emulator rebooted: vehicle reset to start")
        return Outcome(CommandResult.ACCEPTED)

    def _on_set_mode(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        if not self._for_us(msg.target_system):
            return
        outcome = self.autopilot.set_mode_message(int(msg.base_mode), int(msg.custom_mode))
        self._ack(ls, msg, M.MAV_CMD_DO_SET_MODE, outcome)

    def _on_heartbeat(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        sysid = msg.get_srcSystem()
        if sysid != self.config.system_id:
            self.autopilot.gcs_heartbeat(sysid)

    # ---------------------------------------------------------------- setpoints
    def _on_setpoint_local(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        """Decoded as the flavour does (:meth:`AutopilotBase.setpoint_from_local_ned`)."""
        if not self._for_us(msg.target_system, msg.target_component):
            return
        ap = self.autopilot
        sp = ap.setpoint_from_local_ned(
            msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate,
        )  # fmt: skip
        if isinstance(sp, str):
            self._reject_setpoint(sp)
        elif sp is None:
            self.stats.setpoints_ignored += 1
            ap.unusable_setpoint()
        else:
            self.stats.setpoints += 1
            ap.offboard_setpoint(sp)

    def _on_setpoint_global(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        """As PX4: GLOBAL_INT (AMSL), GLOBAL_RELATIVE_ALT_INT and GLOBAL_TERRAIN_ALT_INT
        (flat ground at the origin altitude); position only with all three set."""
        if not self._for_us(msg.target_system, msg.target_component):
            return
        frame, mask, nan = msg.coordinate_frame, msg.type_mask, math.nan
        pos: tuple[float, float, float] = (nan, nan, nan)
        if not mask & (1 | 2 | 4):
            if frame == M.MAV_FRAME_GLOBAL_INT:
                down = self.config.origin[2] - msg.alt
            elif frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
                down = -msg.alt
            else:
                self._reject_setpoint(f"SET_POSITION_TARGET_GLOBAL_INT invalid coordinate frame {frame}")
                return
            north, east = self.global_to_local(msg.lat_int * 1e-7, msg.lon_int * 1e-7)
            pos = (north, east, down)
        vel = (nan if mask & 8 else msg.vx, nan if mask & 16 else msg.vy, nan if mask & 32 else msg.vz)
        acc = (nan if mask & 64 else msg.afx, nan if mask & 128 else msg.afy, nan if mask & 256 else msg.afz)
        sp = setpoint_or_rejection("SET_POSITION_TARGET_GLOBAL_INT", mask, pos, vel, acc, msg.yaw, msg.yaw_rate)
        if isinstance(sp, str):
            self._reject_setpoint(sp)
        else:
            self.stats.setpoints += 1
            self.autopilot.offboard_setpoint(sp)

    def _reject_setpoint(self, text: str) -> None:
        """Count and report (at most once per simulated second per text) a rejected setpoint."""
        self.stats.setpoints_ignored += 1
        last = self._rejection_texts.get(text, -math.inf)
        if self.vehicle.t - last >= 1.0:
            self._rejection_texts[text] = self.vehicle.t
            self.autopilot.say(Severity.CRITICAL, text)

    # ----------------------------------------------------------------- params
    def _param_value(self, enc: mavlink.MAVLink, name: str, index: int | None = None) -> Any:
        """PARAM_VALUE of ``name`` in the flavour's encoding and type; ``index`` overrides
        param_index (ArduPilot answers a read by name with 65535, probe)."""
        params = self.params
        return enc.param_value_encode(
            name.encode("ascii"),
            params.to_wire(name),
            params.specs[name].param_type,
            len(params),
            params.index(name) if index is None else index,
        )

    def _on_param_request_list(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        for name in self.params.names:
            self._send(ls, self._param_value(ls.encoder, name))

    @staticmethod
    def _param_name(raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", errors="replace")
        return str(raw).split("\x00", 1)[0].strip()

    def _on_param_request_read(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self._send(ls, self._param_value(ls.encoder, self.params.names[msg.param_index]))
            return
        name = self._param_name(msg.param_id)
        if name in self.params:
            cast = self.params.encoding == "cast"
            self._send(ls, self._param_value(ls.encoder, name, 65535 if cast else None))

    def _on_param_set(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = self._param_name(msg.param_id)
        cast = self.params.encoding == "cast"
        if name not in self.params:
            if not cast:  # ArduPilot ignores unknown names silently
                self.autopilot.say(Severity.WARNING, f"Parameter {name} unknown")
            return
        try:
            self.params.set(name, self.params.from_wire(name, float(msg.param_value)), from_wire=True)
        except EmulatorConfigError as exc:
            self.autopilot.say(Severity.WARNING, f"Parameter rejected: {exc}")
        # both echo the (possibly unchanged) value to every link (probe: ArduPilot too)
        self._broadcast(lambda enc: self._param_value(enc, name, 65535 if cast else None))

    # ---------------------------------------------------------------- timesync
    def _on_timesync(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        if msg.tc1 != 0:
            return  # an answer to somebody's request, not a request
        now_ns = int(self.vehicle.t * 1e9)
        self._send(ls, ls.encoder.timesync_encode(now_ns, msg.ts1))

    # --------------------------------------------------------------- in-process
    def set_param(self, name: str, value: float) -> float:
        """Set a parameter from Python (validated as PARAM_SET would be)."""
        with self.lock:
            return self.params.set(name, value)

    def snapshot(self) -> dict[str, Any]:
        """Thread-safe summary: vehicle state, mode, stats (a dict of plain values)."""
        with self.lock:
            return {
                "state": self.vehicle.state(),
                "mode": self.autopilot.mode,
                "failsafe": self.autopilot.failsafe,
                "crash": self.vehicle.crash,
                "stats": EmulatorStats(**self.stats.__dict__),
            }
