"""The shape of an autopilot's quirks (see the package docstring)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from companion.vehicle_model import VelocityResponse

__all__ = ["AutopilotQuirks", "FailsafeParam", "Stream"]


@dataclass(frozen=True)
class Stream:
    """A MAVLink message the service reads: name, id, rate (Hz; 0: the telemetry rate of the
    config), and whether the service can fly without it."""

    name: str
    msg_id: int
    rate_hz: float
    required: bool = True
    why: str = ""


@dataclass(frozen=True)
class FailsafeParam:
    """An autopilot parameter the service relies on: ``ok(value)`` says whether its value
    is safe for this service, ``wanted(loss_timeout_s)`` is what the service sets."""

    name: str
    is_float: bool
    ok: Callable[[float, float], bool]  #: (value, loss_timeout_s) -> safe?
    wanted: Callable[[float], float]  #: loss_timeout_s -> the value to set
    meaning: str


@dataclass(frozen=True)
class AutopilotQuirks:
    """What the service must know of one autopilot family."""

    name: str
    #: the autopilot's mode name while the service flies (MAVSDK offboard)
    offboard_mode: str
    #: the mode the service commands to hold
    hold_mode: str
    #: modes that count as holding position (where every way out must end)
    hold_modes: frozenset[str]
    #: modes in which the vehicle is on its way down (an autopilot failsafe the service leaves alone)
    landing_modes: frozenset[str]
    #: the closed velocity loop identified on the SITL (companion.vehicle_model)
    velocity: VelocityResponse
    #: default time to let the estimator settle after it reports healthy (s)
    settle_s: float
    streams: tuple[Stream, ...]
    failsafe_params: tuple[FailsafeParam, ...]
    #: HEARTBEAT (base_mode, custom_mode) -> this autopilot's mode name
    mode_name: Callable[[int, int], str]
    #: mode name -> DO_SET_MODE (param1, param2, param3); armed selects the armed flag
    mode_command: Callable[[str, bool], tuple[float, float, float]]
    #: where the estimator's accuracy (or its health) comes from: a Stream name
    accuracy_stream: str = ""
    #: 1-sigma (position m, velocity m/s) assumed when the autopilot reports no metric
    #: accuracy (None: it must report one)
    assumed_sigma: tuple[float, float] | None = None
    #: text for messages
    display_name: str = ""

    def is_offboard(self, mode: str) -> bool:
        return mode == self.offboard_mode

    def is_holding(self, mode: str) -> bool:
        return mode in self.hold_modes
