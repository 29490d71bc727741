"""Thread-safe hand-offs between the servo thread and the asyncio I/O tasks.

Each box holds the latest value and the monotonic time it was written; readers copy it
out under a lock held for a few attribute assignments only, so the 1 kHz loop never
waits on I/O.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CommandBox", "LinkStatus", "SetpointCommand", "VehicleBox", "VehicleTelemetry"]


@dataclass(frozen=True, slots=True)
class VehicleTelemetry:
    """The latest vehicle state from the autopilot (NED m, m/s, rad) and when it arrived."""

    position: np.ndarray  #: (3,) m
    velocity: np.ndarray  #: (3,) m/s
    yaw: float  #: rad
    received: float  #: monotonic s
    flight_mode: str = ""
    armed: bool = False
    in_air: bool = False

    def predicted(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Position extrapolated at constant velocity to ``now`` (m), and the velocity (m/s)."""
        age = max(0.0, now - self.received)
        return self.position + self.velocity * age, self.velocity


class VehicleBox:
    """Latest vehicle telemetry (written by the link task, read by the servo thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._position = np.full(3, math.nan)
        self._velocity = np.zeros(3)
        self._yaw = 0.0
        self._pv_time = -math.inf
        self._flight_mode = ""
        self._armed = False
        self._in_air = False
        self.last_message = -math.inf  #: monotonic s of the newest telemetry of any kind

    def update_position_velocity(self, position: np.ndarray, velocity: np.ndarray, now: float | None = None) -> None:
        t = time.monotonic() if now is None else now
        with self._lock:
            self._position = np.asarray(position, dtype=float)
            self._velocity = np.asarray(velocity, dtype=float)
            self._pv_time = t
            self.last_message = t

    def update_yaw(self, yaw: float, now: float | None = None) -> None:
        with self._lock:
            self._yaw = float(yaw)
            self.last_message = time.monotonic() if now is None else now

    def update_status(
        self, *, flight_mode: str | None = None, armed: bool | None = None, in_air: bool | None = None
    ) -> None:
        with self._lock:
            if flight_mode is not None:
                self._flight_mode = flight_mode
            if armed is not None:
                self._armed = armed
            if in_air is not None:
                self._in_air = in_air
            self.last_message = time.monotonic()

    def snapshot(self) -> VehicleTelemetry:
        with self._lock:
            return VehicleTelemetry(
                self._position.copy(), self._velocity.copy(), self._yaw, self._pv_time,
                self._flight_mode, self._armed, self._in_air,
            )  # fmt: skip


@dataclass(frozen=True, slots=True)
class SetpointCommand:
    """What the servo loop wants flown: horizontal velocity (m/s, NED), yaw rate (rad/s),
    whether operator commands are engaged, and the monotonic time it was decided."""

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
    events: list[str] = field(default_factory=list)
