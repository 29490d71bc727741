"""The MAVLink 2 shell around :class:`sim.autopilot.Autopilot`: a PX4-flavoured vehicle
that MAVSDK and ground stations accept.

One loop (a thread, or the caller in lockstep) does, per physics tick of ``1 / rate_hz``:
read what the links have (bounded), handle it, step the autopilot and physics once,
send STATUSTEXT for new events, due delayed ACKs and due telemetry. All protocol timing
(rates, the offboard timeout, the DO_SET_MODE second ACK) runs on simulated time, so
lockstep and real time behave alike; real-time mode only adds sleeping to the wall clock.

Behaviour copied from PX4 v1.17 SITL (what MAVSDK is written against):

* HEARTBEAT type 2 (quadrotor) / autopilot 12 (PX4), 1 Hz, ``custom_mode = main << 16 |
  sub << 24``, base_mode with CUSTOM_MODE_ENABLED and SAFETY_ARMED; system_status
  STANDBY / ACTIVE / CRITICAL (failsafe) / EMERGENCY (crashed).
* Default rates per link: ATTITUDE 100 Hz, GLOBAL_POSITION_INT 50 Hz, LOCAL_POSITION_NED
  30 Hz, SYS_STATUS and EXTENDED_SYS_STATE 5 Hz, VFR_HUD 4 Hz, GPS_RAW_INT / SYSTEM_TIME
  1 Hz, HOME_POSITION / BATTERY_STATUS 0.5 Hz; SET_MESSAGE_INTERVAL changes them per link
  (capped at the physics rate), REQUEST_MESSAGE sends one.
* Every COMMAND_LONG / COMMAND_INT addressed to us gets a COMMAND_ACK (unknown ones
  MAV_RESULT_UNSUPPORTED); DO_SET_MODE gets two: ACCEPTED at once, then the mode
  switch's own verdict 10 ms later.
* Parameters (:data:`sim.autopilot.PARAM_SPECS`) over the parameter protocol, integers
  bytewise-encoded as PX4 does (advertised in AUTOPILOT_VERSION).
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim.autopilot import (
    FORCE_MAGIC,
    Autopilot,
    CommandResult,
    Event,
    Mode,
    Outcome,
    Params,
    Severity,
    params_from_vehicle,
)
from sim.errors import EmulatorConfigError
from sim.links import Link, PeerKey, open_link, parse_endpoint
from sim.mavframe import FrameSpec, FrameWriter, decode_frame
from sim.vehicle import Setpoint, Vehicle, VehicleParams, wrap_pi

if TYPE_CHECKING:
    from companion.maps import Map

__all__ = [
    "DEFAULT_RATES_HZ",
    "Emulator",
    "EmulatorConfig",
    "EmulatorStats",
    "load_signing_key",
]

EARTH_RADIUS_M = 6_371_000.0
#: PX4 v1.17.0 release as AUTOPILOT_VERSION.flight_sw_version (major, minor, patch, type 255).
FLIGHT_SW_VERSION = (1 << 24) | (17 << 16) | (0 << 8) | 255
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
#: Default telemetry rates on every link (Hz), PX4's onboard/offboard link profile.
DEFAULT_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
}

_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)  # fmt: skip
_CONTROL = (
    M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)  # fmt: skip
_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)  # fmt: skip


def _finite_or_nan(xs: tuple[float, float, float]) -> tuple[float, float, float]:
    """The three components as floats, NaN where not finite (NaN = "not set")."""
    a, b, c = xs
    isfinite = math.isfinite
    return (
        float(a) if isfinite(a) else math.nan,
        float(b) if isfinite(b) else math.nan,
        float(c) if isfinite(c) else math.nan,
    )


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
    ``rate_hz``: physics rate (>= 200 recommended); ``origin``: geodetic (lat deg, lon deg,
    alt m AMSL) of the local NED origin, from which GLOBAL_POSITION_INT / HOME_POSITION are
    computed (default: PX4 SITL's Zurich home); ``params``: PX4 parameter overrides;
    ``fixed_altitude``: pin the flight height to the map altitude; ``airborne``: start
    armed and hovering; ``signing_key``: 32-byte key enabling MAVLink 2 signing.
    """

    map: Map | None = None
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

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 20.0 <= self.rate_hz <= 2000.0):
            raise EmulatorConfigError(f"rate_hz must be in [20, 2000] Hz, got {self.rate_hz!r}")
        if not (1 <= self.system_id <= 255 and 1 <= self.component_id <= 255):
            raise EmulatorConfigError("system_id and component_id must be in 1..255")
        lat, lon, _alt = self.origin
        if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0):
            raise EmulatorConfigError(f"origin latitude/longitude out of range: {self.origin!r}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise EmulatorConfigError("signing_key must be 32 bytes")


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
        for msg_id, hz in DEFAULT_RATES_HZ.items():
            self.set_rate(msg_id, hz, emu.config.rate_hz, 0.0)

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
        self, msg_id: int, interval: float, build: Callable[[], tuple[Any, ...]], spec: FrameSpec | None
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
        if cfg.map is not None:
            self.vehicle = Vehicle.from_map(
                cfg.map,
                params=cfg.vehicle_params,
                airborne=cfg.airborne,
                fixed_altitude=cfg.fixed_altitude,
                record_interval=cfg.record_interval,
            )
        else:
            self.vehicle = Vehicle(
                None, 0.25, params=cfg.vehicle_params, airborne=cfg.airborne, record_interval=cfg.record_interval
            )
        overrides = params_from_vehicle(cfg.vehicle_params) if cfg.vehicle_params is not None else {}
        if cfg.map is not None:
            overrides["MIS_TAKEOFF_ALT"] = cfg.map.altitude_m
        overrides.update(cfg.params)
        self.params = Params(overrides)
        self.autopilot = Autopilot(self.vehicle, self.params)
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
        }
        #: telemetry: message id -> its field values (pymavlink's ``*_encode`` argument order)
        self._builders: dict[int, Callable[[], tuple[Any, ...]]] = {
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
        }
        #: input types decoded without pymavlink's byte-wise parser (see mavframe.decode_frame)
        self._rx_specs: dict[int, FrameSpec | None] = {
            msg_id: FrameSpec.of(mavlink.mavlink_map[msg_id])
            for msg_id in (*self._handlers, M.MAVLINK_MSG_ID_HEARTBEAT)
        }
        self._encoders = {msg_id: f"{mavlink.mavlink_map[msg_id].msgname.lower()}_encode" for msg_id in self._builders}
        self._specs: dict[int, FrameSpec | None] = {
            msg_id: FrameSpec.of(mavlink.mavlink_map[msg_id]) for msg_id in self._builders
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

    # ------------------------------------------------------------------ lifecycle
    def add_link(self, link: Link) -> Link:
        """Serve an already opened transport as well."""
        with self.lock:
            ls = _LinkState(link, len(self._links), self)
            self._links.append(ls)
            if ls.fd is not None:
                self._poller.register(ls.fd, select.POLLIN)
            else:
                self._fd_less = True
        return link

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
        spec = self._specs[msg_id]
        if spec is None or ls.signed:
            self._send(ls, getattr(ls.encoder, self._encoders[msg_id])(*values))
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
            spec = stream.spec
            if spec is None or ls.signed:
                self._send(ls, getattr(ls.encoder, self._encoders[stream.msg_id])(*stream.build()))
            else:
                self._queue(ls, writer.frame(spec, stream.build()))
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

    # ------------------------------------------------------------------ telemetry
    def _boot_ms(self) -> int:
        return int(self.vehicle.t * 1000.0) & 0xFFFFFFFF

    def base_mode(self) -> int:
        """HEARTBEAT.base_mode as PX4 fills it."""
        ap = self.autopilot
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.vehicle.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if ap.mode.main == 4:
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif ap.mode == Mode.OFFBOARD:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        return base

    def system_status(self) -> int:
        """MAV_STATE: EMERGENCY when crashed, CRITICAL in failsafe, ACTIVE armed, STANDBY."""
        if self.vehicle.crashed:
            return M.MAV_STATE_EMERGENCY
        if self.autopilot.failsafe and self.vehicle.armed:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if self.vehicle.armed else M.MAV_STATE_STANDBY

    def _heartbeat(self) -> tuple[Any, ...]:
        return (
            M.MAV_TYPE_QUADROTOR,
            M.MAV_AUTOPILOT_PX4,
            self.base_mode(),
            int(self.autopilot.mode),
            self.system_status(),
        )

    def _sys_status(self) -> tuple[Any, ...]:
        v = self.vehicle
        present = _SENSORS | _CONTROL | M.MAV_SYS_STATUS_PREARM_CHECK
        enabled = _SENSORS | (_CONTROL if v.armed else 0) | M.MAV_SYS_STATUS_PREARM_CHECK
        health = present
        if v.crashed:
            health &= ~(M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_PREARM_CHECK)
        return (present, enabled, health, 250, 16200, 100 if v.armed else 0, 100, 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self) -> tuple[Any, ...]:
        return (M.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state())

    def _attitude(self) -> tuple[Any, ...]:
        v = self.vehicle
        roll, pitch = v.attitude()
        return (self._boot_ms(), roll, pitch, v.yaw, 0.0, 0.0, v.yaw_rate)

    def _attitude_quaternion(self) -> tuple[Any, ...]:
        v = self.vehicle
        roll, pitch = v.attitude()
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(v.yaw / 2), math.sin(v.yaw / 2)
        q = (
            cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
        )  # fmt: skip
        return (self._boot_ms(), *q, 0.0, 0.0, v.yaw_rate)

    def _local_position(self) -> tuple[Any, ...]:
        return (self._boot_ms(), *self.vehicle.kinematics())

    def _heading_cdeg(self) -> int:
        return round(math.degrees(self.vehicle.yaw) * 100.0) % 36000

    def _global_position(self) -> tuple[Any, ...]:
        n, e, d, vn, ve, vd = self.vehicle.kinematics()
        lat, lon, alt = self.local_to_global(n, e, d)
        return (
            self._boot_ms(), round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), round(-d * 1000.0),
            round(vn * 100.0), round(ve * 100.0), round(vd * 100.0), self._heading_cdeg(),
        )  # fmt: skip

    def _vfr_hud(self) -> tuple[Any, ...]:
        v = self.vehicle
        speed = math.hypot(v.vn, v.ve)
        alt = self.config.origin[2] - v.d
        throttle = 0 if not v.armed else min(100, max(0, round(50.0 * (1.0 - v.ad / 9.80665))))
        return (speed, speed, round(math.degrees(v.yaw)) % 360, throttle, alt, -v.vd)

    def _gps_raw(self) -> tuple[Any, ...]:
        v = self.vehicle
        lat, lon, alt = self.local_to_global(v.n, v.e, v.d)
        speed = math.hypot(v.vn, v.ve)
        cog = round(math.degrees(math.atan2(v.ve, v.vn)) * 100.0) % 36000 if speed > 0.05 else 0
        return (
            int(v.t * 1e6), M.GPS_FIX_TYPE_3D_FIX, round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0),
            50, 80, round(speed * 100.0), cog, 14,
        )  # fmt: skip

    def _system_time(self) -> tuple[Any, ...]:
        return (int(time.time() * 1e6), self._boot_ms())

    def _home_position(self) -> tuple[Any, ...]:
        hn, he, hd = self.autopilot.home
        lat, lon, alt = self.local_to_global(hn, he, hd)
        return (
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), hn, he, hd,
            (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(self.vehicle.t * 1e6),
        )  # fmt: skip

    def _battery_status(self) -> tuple[Any, ...]:
        cells = [4050, 4050, 4050, 4050] + [65535] * 6
        return (
            0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            100 if self.vehicle.armed else 0, -1, -1, 100,
        )  # fmt: skip

    def _autopilot_version(self) -> tuple[Any, ...]:
        uid = 0x5349_4D00_0000_0000 | self.config.system_id
        return (_CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18)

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
            self._ack(ls, msg, command, CommandResult.ACCEPTED)
            self._ack(ls, msg, command, self._set_mode_from(p[0], p[1], p[2]), delay=0.010)
        elif command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(ls, msg, command, self._set_message_interval(ls, p[0], p[1]))
        elif command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if msg_id in self._builders:
                interval = ls.interval(msg_id)
                us = -1 if interval is None else round(interval * 1e6)
                self._ack(ls, msg, command, CommandResult.ACCEPTED)
                self._send(ls, ls.encoder.message_interval_encode(msg_id, us))
            else:
                self._ack(ls, msg, command, CommandResult.UNSUPPORTED)
        elif command == M.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            builder = self._builders.get(msg_id)
            if builder is None:
                self._ack(ls, msg, command, CommandResult.UNSUPPORTED)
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
        """Takeoff height above home (m) from param7 (AMSL unless a relative frame)."""
        if not math.isfinite(z):
            return None
        if frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            rel = z
        else:
            rel = z - self.config.origin[2]
        return rel if rel > 0.05 else None

    def _set_mode_from(self, base: float, main: float, sub: float) -> Outcome:
        if not (math.isfinite(base) and math.isfinite(main)):
            return Outcome(CommandResult.DENIED, "bad mode")
        if not int(base) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Outcome(CommandResult.UNSUPPORTED, "only PX4 custom modes")
        mode = Mode.from_main_sub(int(main), int(sub) if math.isfinite(sub) else 0)
        if mode is None:
            return Outcome(CommandResult.UNSUPPORTED, "unknown mode")
        return self.autopilot.set_mode(mode)

    def _set_message_interval(self, ls: _LinkState, msg_id_f: float, interval_us: float) -> CommandResult:
        if not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return CommandResult.DENIED
        msg_id = int(msg_id_f)
        if msg_id not in self._builders or msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return CommandResult.UNSUPPORTED
        if interval_us < -0.5:
            hz = 0.0
        elif interval_us < 0.5:
            hz = DEFAULT_RATES_HZ.get(msg_id, 0.0)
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
        custom = int(msg.custom_mode)
        outcome = self._set_mode_from(float(msg.base_mode), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF))
        self._ack(ls, msg, M.MAV_CMD_DO_SET_MODE, outcome)

    # ---------------------------------------------------------------- setpoints
    def _on_setpoint_local(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        """As PX4 v1.17's receiver: LOCAL_NED as given; BODY_NED velocity (all three or
        none) and acceleration rotated by the heading, position ignored; other frames,
        FORCE and empty setpoints rejected with a STATUSTEXT and not counted as signal."""
        if not self._for_us(msg.target_system, msg.target_component):
            return
        frame, mask, nan = msg.coordinate_frame, msg.type_mask, math.nan
        if frame == M.MAV_FRAME_LOCAL_NED:  # (written out: this runs for every setpoint)
            pos = (nan if mask & 1 else msg.x, nan if mask & 2 else msg.y, nan if mask & 4 else msg.z)
            vel = (nan if mask & 8 else msg.vx, nan if mask & 16 else msg.vy, nan if mask & 32 else msg.vz)
            acc = (nan if mask & 64 else msg.afx, nan if mask & 128 else msg.afy, nan if mask & 256 else msg.afz)
        elif frame == M.MAV_FRAME_BODY_NED:
            c, s = math.cos(self.vehicle.yaw), math.sin(self.vehicle.yaw)
            pos = (nan, nan, nan)
            if mask & (8 | 16 | 32):
                vel = (nan, nan, nan)
            else:
                vel = (c * msg.vx - s * msg.vy, s * msg.vx + c * msg.vy, msg.vz)
            if mask & (64 | 128 | 256):
                acc = (nan, nan, nan)
            else:
                acc = (c * msg.afx - s * msg.afy, s * msg.afx + c * msg.afy, msg.afz)
        else:
            self._reject_setpoint(f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported")
            return
        self._accept_setpoint("SET_POSITION_TARGET_LOCAL_NED", mask, pos, vel, acc, msg.yaw, msg.yaw_rate)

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
        self._accept_setpoint("SET_POSITION_TARGET_GLOBAL_INT", mask, pos, vel, acc, msg.yaw, msg.yaw_rate)

    def _reject_setpoint(self, text: str) -> None:
        """Count and report (at most once per simulated second per text) a rejected setpoint."""
        self.stats.setpoints_ignored += 1
        last = self._rejection_texts.get(text, -math.inf)
        if self.vehicle.t - last >= 1.0:
            self._rejection_texts[text] = self.vehicle.t
            self.autopilot.say(Severity.CRITICAL, text)

    def _accept_setpoint(
        self,
        name: str,
        mask: int,
        pos: tuple[float, float, float],
        vel: tuple[float, float, float],
        acc: tuple[float, float, float],
        yaw: float,
        yaw_rate: float,
    ) -> None:
        p, v, a = _finite_or_nan(pos), _finite_or_nan(vel), _finite_or_nan(acc)
        has_acc = a[0] == a[0] or a[1] == a[1] or a[2] == a[2]
        if has_acc and mask & 512:
            self._reject_setpoint(f"{name} force not supported")
            return
        if not (
            has_acc or p[0] == p[0] or p[1] == p[1] or p[2] == p[2] or v[0] == v[0] or v[1] == v[1] or v[2] == v[2]
        ):
            self._reject_setpoint(f"{name} invalid")
            return
        yaw = math.nan if mask & 1024 or not math.isfinite(yaw) else wrap_pi(yaw)
        yaw_rate = math.nan if mask & 2048 or not math.isfinite(yaw_rate) else float(yaw_rate)
        self.stats.setpoints += 1
        self.autopilot.offboard_setpoint(Setpoint(p, v, a, yaw, yaw_rate))

    # ----------------------------------------------------------------- params
    def _param_value(self, enc: mavlink.MAVLink, name: str) -> Any:
        spec = self.params.specs[name]
        ptype = M.MAV_PARAM_TYPE_INT32 if spec.is_int else M.MAV_PARAM_TYPE_REAL32
        return enc.param_value_encode(
            name.encode("ascii"),
            Params.encode_wire(spec, self.params[name]),
            ptype,
            len(self.params),
            self.params.names.index(name),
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
            self._send(ls, self._param_value(ls.encoder, name))

    def _on_param_set(self, msg: Any, ls: _LinkState, peer: PeerKey) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = self._param_name(msg.param_id)
        if name not in self.params:
            self.autopilot.say(Severity.WARNING, f"Parameter {name} unknown")
            return
        spec = self.params.specs[name]
        try:
            self.params.set(name, Params.decode_wire(spec, float(msg.param_value)))
        except EmulatorConfigError as exc:
            self.autopilot.say(Severity.WARNING, f"Parameter rejected: {exc}")
        # PX4 echoes the (possibly unchanged) value to every link
        self._broadcast(lambda enc: self._param_value(enc, name))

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
