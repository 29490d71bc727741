"""Telemetry: a Rerun live dashboard and per-flight CSV logs (issue 6).

The service builds one :class:`TelemetryHub` per flight from a :class:`TelemetryConfig`
(the ``[telemetry]`` TOML table, plus ``--rerun`` options), calls :meth:`TelemetryHub.log_map`
once, then every servo tick ``hub.publish(TelemetryRecord.from_control(...))`` (non-blocking,
servo-thread safe; ``hub.wants(t)`` first lets it skip building records that are not due),
``hub.event(...)`` for engage/faults/contacts/crash/targets, and ``hub.close()`` at the end.
"""

from __future__ import annotations

from companion.telemetry.config import TelemetryConfig
from companion.telemetry.flightlog import FlightLog, FlightLogWriter, read_flight_log
from companion.telemetry.hub import TelemetryHub, TelemetryStats
from companion.telemetry.record import Event, EventLevel, TelemetryRecord

__all__ = [
    "Event",
    "EventLevel",
    "FlightLog",
    "FlightLogWriter",
    "TelemetryConfig",
    "TelemetryHub",
    "TelemetryRecord",
    "TelemetryStats",
    "read_flight_log",
]
