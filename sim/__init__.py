"""sim: the emulated quadrotor (pure physics + PX4- or ArduCopter-flavoured autopilot) and
its MAVLink shell. Each autopilot's quirks live in its own module: :mod:`sim.px4`,
:mod:`sim.ardupilot` (shared pieces in :mod:`sim.autopilot`); the estimate's error in
:mod:`sim.estimator`.

In-process (lockstep, the user study)::

    from sim import Vehicle, Setpoint
    v = Vehicle.from_map(load_map("paper_hallway"), airborne=True, fixed_altitude=True)
    v.set_setpoint(Setpoint.velocity_ned(1.0, 0.0)); v.step(0.005)

Over MAVLink (MAVSDK connects with ``udpout://127.0.0.1:14540``)::

    from sim import Emulator, EmulatorConfig
    with Emulator(EmulatorConfig(map=load_map("paper_hallway")), listen=["udp://127.0.0.1:14540"]) as emu:
        emu.start()   # real time in a thread; or emu.step() / emu.run_lockstep(s)

``EmulatorConfig(autopilot="ardupilot")`` for ArduCopter; the autopilot boots at local
(0, 0) at the map's start (``emu.local_to_map`` / ``emu.map_to_local``), while
``emu.vehicle`` and its ground truth stay in the map frame.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sim.ardupilot import ArduCopterAutopilot, CopterMode
from sim.autopilot import (
    Autopilot,
    AutopilotBase,
    CommandResult,
    Event,
    FrameTransform,
    Mode,
    Outcome,
    Params,
    Severity,
)
from sim.collision import CollisionMap, Hit
from sim.errors import EmulatorConfigError, EmulatorError, EndpointError
from sim.estimator import PROFILES, EstimatorModel, EstimatorProfile
from sim.px4 import PX4Autopilot
from sim.vehicle import (
    GROUND_TRUTH_FIELDS,
    CrashReport,
    GroundTruth,
    Setpoint,
    Vehicle,
    VehicleParams,
    VehicleState,
)

__all__ = [
    "AUTOPILOTS",
    "DEFAULT_RATES_HZ",
    "GROUND_TRUTH_FIELDS",
    "PROFILES",
    "ArduCopterAutopilot",
    "Autopilot",
    "AutopilotBase",
    "CollisionMap",
    "CommandResult",
    "CopterMode",
    "CrashReport",
    "Emulator",
    "EmulatorConfig",
    "EmulatorConfigError",
    "EmulatorError",
    "EmulatorStats",
    "EndpointError",
    "EstimatorModel",
    "EstimatorProfile",
    "Event",
    "FrameTransform",
    "GroundTruth",
    "Hit",
    "Mode",
    "Outcome",
    "PX4Autopilot",
    "Params",
    "Setpoint",
    "Severity",
    "Vehicle",
    "VehicleParams",
    "VehicleState",
    "load_signing_key",
]

if TYPE_CHECKING:
    from sim.emulator import AUTOPILOTS, DEFAULT_RATES_HZ, Emulator, EmulatorConfig, EmulatorStats, load_signing_key

_LAZY = {"AUTOPILOTS", "DEFAULT_RATES_HZ", "Emulator", "EmulatorConfig", "EmulatorStats", "load_signing_key"}


def __getattr__(name: str) -> Any:
    """The MAVLink shell (and pymavlink) load on first use; the physics does not need them."""
    if name in _LAZY:
        from sim import emulator

        return getattr(emulator, name)
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
