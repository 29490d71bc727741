"""Thread-safe hand-offs between the MAVSDK callback thread, the servo thread and the
asyncio tasks.

Each box holds the latest values and the monotonic time they were written; readers copy
them out under a lock held for a few attribute assignments only, so the 1 kHz loop never
waits on I/O. Everything the vehicle reports is in its *local* frame (NED m, m/s, rad);
the map frame appears only through a :class:`~companion.placement.MapPlacement`.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from companion.placement import MapPlacement

__all__ = [
    "Accuracy",
    "CommandBox",
    "LandedState",
    "LinkStatus",
    "PlacementBox",
    "SetpointCommand",
    "VehicleBox",
    "VehicleTelemetry",
]


class LandedState:
    """MAV_LANDED_STATE values (EXTENDED_SYS_STATE.landed_state)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True)
class Accuracy:
    """The estimator's reported 1-sigma horizontal accuracy: position (m), velocity (m/s;
    NaN: not reported), whether the autopilot calls its solution healthy (with why not),
    which message it came from, and when (monotonic s; -inf: never)."""

    position_sigma_m: float = math.nan
    velocity_sigma_mps: float = math.nan
    source: str = ""
    received: float = -math.inf
    healthy: bool = True
    problem: str = ""


@dataclass(frozen=True, slots=True)
class VehicleTelemetry:
    """The latest vehicle state from the autopilot (local NED m, m/s, rad) and when it arrived."""

    position: np.ndarray  #: (3,) m
    velocity: np.ndarray  #: (3,) m/s
    yaw: float  #: rad
    received: float  #: monotonic s of the position/velocity
    mode: str = ""  #: the autopilot's own mode name (PX4 "OFFBOARD", "HOLD", ...; ArduPilot "GUIDED", ...)
    mode_received: float = -math.inf
    armed: bool = False
    landed_state: int = LandedState.UNDEFINED
    accuracy: Accuracy = field(default_factory=Accuracy)
    home: tuple[float, float, float, float, float, float] | None = None  #: lat, lon (deg), alt (m), N, E, D (m)
    resets: int = 0  #: estimator position resets seen (jumps of the reported position)

    @property
    def in_air(self) -> bool:
        """True if the autopilot says so (landed state), or, with no landed state, armed and
        more than 0.3 m up."""
        if self.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING):
            return True
        if self.landed_state == LandedState.ON_GROUND:
            return False
        return self.armed and math.isfinite(self.position[2]) and self.position[2] < -0.3

    def predicted(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Position extrapolated at constant velocity to ``now`` (m), and the velocity (m/s)."""
        age = max(0.0, now - self.received)
        return self.position + self.velocity * age, self.velocity


#: A reported position that moves this much farther than its velocity explains between
#: two samples counts as an estimator reset (m).
_RESET_JUMP_M = 0.25


class VehicleBox:
    """Latest vehicle telemetry (written by the link's callback thread, read everywhere).

    ``seen[name]`` is the monotonic time each MAVLink message the service reads last
    arrived (so a missing stream can be named)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._position = np.full(3, math.nan)
        self._velocity = np.zeros(3)
        self._yaw = 0.0
        self._pv_time = -math.inf
        self._mode = ""
        self._mode_time = -math.inf
        self._armed = False
        self._landed = LandedState.UNDEFINED
        self._accuracy = Accuracy()
        self._home: tuple[float, float, float, float, float, float] | None = None
        self._resets = 0
        self._target = (math.nan, math.nan, -math.inf)
        self.seen: dict[str, float] = {}
        self.texts: list[tuple[float, int, str]] = []  #: STATUSTEXT (monotonic s, severity, text), last 200
        self.last_message = -math.inf  #: monotonic s of the newest telemetry of any kind

    def _touch(self, name: str, t: float) -> None:
        self.seen[name] = t
        self.last_message = t

    def update_position_velocity(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        now: float | None = None,
        *,
        source: str = "LOCAL_POSITION_NED",
    ) -> None:
        t = time.monotonic() if now is None else now
        p = np.asarray(position, dtype=float)
        v = np.asarray(velocity, dtype=float)
        with self._lock:
            if math.isfinite(self._position[0]) and math.isfinite(p[0]):
                dt = max(t - self._pv_time, 0.0)
                expected = self._position[:2] + 0.5 * (self._velocity[:2] + v[:2]) * dt
                if float(np.hypot(*(p[:2] - expected))) > _RESET_JUMP_M + 0.5 * dt:
                    self._resets += 1
            self._position = p
            self._velocity = v
            self._pv_time = t
            self._touch(source, t)

    def update_yaw(self, yaw: float, now: float | None = None) -> None:
        t = time.monotonic() if now is None else now
        with self._lock:
            self._yaw = float(yaw)
            self._touch("ATTITUDE", t)

    def update_mode(self, mode: str, armed: bool, now: float | None = None, *, source: str = "HEARTBEAT") -> None:
        t = time.monotonic() if now is None else now
        with self._lock:
            self._mode = mode
            self._armed = bool(armed)
            self._mode_time = t
            self._touch(source, t)

    def update_landed_state(self, landed_state: int, now: float | None = None) -> None:
        t = time.monotonic() if now is None else now
        with self._lock:
            self._landed = int(landed_state)
            self._touch("EXTENDED_SYS_STATE", t)

    def update_accuracy(
        self,
        position_sigma_m: float,
        velocity_sigma_mps: float,
        source: str,
        now: float | None = None,
        *,
        healthy: bool = True,
        problem: str = "",
    ) -> None:
        t = time.monotonic() if now is None else now
        with self._lock:
            self._accuracy = Accuracy(float(position_sigma_m), float(velocity_sigma_mps), source, t, healthy, problem)
            self._touch(source, t)

    def update_home(
        self, lat: float, lon: float, alt: float, north: float, east: float, down: float, now: float | None = None
    ) -> None:
        t = time.monotonic() if now is None else now
        with self._lock:
            self._home = (lat, lon, alt, north, east, down)
            self._touch("HOME_POSITION", t)

    def update_target(self, vn: float, ve: float, now: float | None = None) -> None:
        """The horizontal velocity target the autopilot reports flying (m/s, POSITION_TARGET_LOCAL_NED)."""
        t = time.monotonic() if now is None else now
        with self._lock:
            self._target = (float(vn), float(ve), t)
            self._touch("POSITION_TARGET_LOCAL_NED", t)

    def target(self) -> tuple[float, float, float]:
        """(vn, ve, monotonic s) of the last reported velocity target (NaN, NaN, -inf: none)."""
        with self._lock:
            return self._target

    def note(self, name: str, now: float | None = None) -> None:
        """A message the service reads arrived (for streams whose content lives elsewhere)."""
        t = time.monotonic() if now is None else now
        with self._lock:
            self._touch(name, t)

    def add_text(self, severity: int, text: str, now: float | None = None) -> None:
        t = time.monotonic() if now is None else now
        with self._lock:
            self.texts.append((t, int(severity), text))
            if len(self.texts) > 200:
                del self.texts[:100]
            self.last_message = t

    def texts_since(self, t: float) -> list[tuple[float, int, str]]:
        with self._lock:
            return [x for x in self.texts if x[0] >= t]

    def snapshot(self) -> VehicleTelemetry:
        with self._lock:
            return VehicleTelemetry(
                self._position.copy(), self._velocity.copy(), self._yaw, self._pv_time,
                self._mode, self._mode_time, self._armed, self._landed, self._accuracy, self._home, self._resets,
            )  # fmt: skip


class PlacementBox:
    """The map placement in force (set by the flight task, read by the servo thread); None
    until the map has been placed."""

    def __init__(self) -> None:
        self._placement: MapPlacement | None = None

    def set(self, placement: MapPlacement | None) -> None:
        self._placement = placement  # one reference assignment: atomic

    def get(self) -> MapPlacement | None:
        return self._placement


@dataclass(frozen=True, slots=True)
class SetpointCommand:
    """What the servo loop wants flown: horizontal velocity (m/s, *local* NED), yaw rate
    (rad/s), whether operator commands are engaged, and the monotonic time it was decided."""

    north: float
    east: float
    yaw_rate: float
    engaged: bool
    decided: float
    sample_time: float = -math.inf  #: monotonic s of the stylus sample it came from


class CommandBox:
    """Latest servo-loop command (written at the servo rate, read by the setpoint sender)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._command = SetpointCommand(0.0, 0.0, 0.0, False, -math.inf)

    def put(self, command: SetpointCommand) -> None:
        with self._lock:
            self._command = command

    def get(self) -> SetpointCommand:
        with self._lock:
            return self._command


@dataclass(slots=True)
class LinkStatus:
    """Link-level facts shared with the servo loop (plain attributes; bool/float writes are atomic)."""

    connected: bool = False
    ever_connected: bool = False
    offboard: bool = False
    autopilot: str = ""
    setpoints_sent: int = 0
    zero_setpoints_sent: int = 0
    sender_alive: float = -math.inf  #: monotonic s of the sender's last iteration
    loop_alive: float = -math.inf  #: monotonic s of the event loop's last heartbeat
    events: list[str] = field(default_factory=list)
