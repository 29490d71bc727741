"""Feeds the service's servo ticks and events into a :class:`~companion.telemetry.TelemetryHub`.

Called from the servo thread every tick: a float compare when no record is due (the hub
decimates to its rate), a record build (~20 us) and a deque append when one is.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from companion.service.app import Service
    from companion.service.servo import TickRecord
    from companion.telemetry import TelemetryHub

__all__ = ["ServiceTelemetry"]

_EVENT_KINDS = (
    ("device stale", "fault.stale_device"),
    ("invalid device sample", "fault.invalid_sample"),
    ("stylus outside", "fault.workspace"),
    ("link lost", "fault.link_loss"),
    ("servo loop stalled", "fault.stall"),
    ("servo command", "fault.stall"),
    ("vehicle state stale", "fault.stale_state"),
    ("filter fault", "fault.infeasible"),
    ("engaged", "engage"),
    ("landing", "land"),
    ("offboard", "offboard"),
    ("took off", "takeoff"),
)


class ServiceTelemetry:
    """Adapter from service ticks/events to the hub; owns the hub's lifetime."""

    def __init__(self, hub: TelemetryHub) -> None:
        self.hub = hub
        self._map_logged = False
        self._last_contact = False

    def publish_tick(self, record: TickRecord, service: Service) -> None:
        from companion.telemetry import TelemetryRecord

        hub = self.hub
        if not self._map_logged:
            self._map_logged = True
            hub.log_map(service.map, service.controller.filter.names, service.controller.filter.radius_m)
        if record.output is None or record.vehicle is None or not hub.wants(record.t):
            return
        out = record.output
        v_sent = out.velocity_setpoint if record.engaged else np.zeros(2)
        control = service.config.control
        hub.publish(
            TelemetryRecord.from_control(
                record.t, record.vehicle.position, record.vehicle.velocity, record.vehicle.yaw, out,
                v_sent=v_sent, servo_period_s=record.period, link_ok=service.link_status.connected,
                device_ok=record.fault is None or not record.fault.startswith(("device", "invalid", "stylus")),
                engaged=record.engaged, condition=control.condition, mode=control.mode,
                contact=bool(out.filter.barrier_table.shape[0] and out.filter.min_barrier <= 0.0),
            )
        )  # fmt: skip

    def event(self, t: float, level: str, text: str) -> None:
        kind = next((k for prefix, k in _EVENT_KINDS if prefix in text), "info")
        self.hub.event(kind, text, level if level != "critical" else "error", t if math.isfinite(t) else None)

    def close(self) -> None:
        self.hub.close()

    @property
    def stats(self) -> Any:
        return self.hub.stats()
