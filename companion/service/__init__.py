"""The companion-computer service: haptic device -> CBF servo loop -> MAVSDK offboard.

Public API: :class:`Service`, :class:`ServiceConfig` / :func:`load_config`,
:class:`VehicleLink` (the seam to inject a link) and :class:`MavsdkLink`, and
:func:`run_demo` (emulator + simulated pilot + service on loopback).
"""

from companion.service.app import FlightPhase, Service, ServiceReport
from companion.service.config import ServiceConfig, load_config
from companion.service.demo import DemoResult, run_demo
from companion.service.link import MavsdkLink, VehicleLink

__all__ = [
    "DemoResult",
    "FlightPhase",
    "MavsdkLink",
    "Service",
    "ServiceConfig",
    "ServiceReport",
    "VehicleLink",
    "load_config",
    "run_demo",
]
