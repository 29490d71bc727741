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
    from companion.service.config import ControlConfig
    from companion.service.servo import TickRecord
    from companion.telemetry import TelemetryHub, TelemetryRecord

__all__ = ["ServiceTelemetry", "tick_record"]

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

    def _log_map_once(self, service: Service) -> None:
        if not self._map_logged:
            self._map_logged = True
            f = service.controller.filter
            self.hub.log_map(service.map, f.names, f.radius_m, f.params.rectangle_barrier)

    def publish_tick(self, record: TickRecord, service: Service) -> None:
        """One tick of the servo thread (decimated by the hub)."""
        self._log_map_once(service)
        if not self.hub.wants(record.t):
            return
        row = tick_record(record, service.config.control, service.link_status.connected)
        if row is not None:
            self.hub.publish(row)

    def publish_row(self, row: tuple[Any, ...], service: Service) -> None:
        """One row from the servo process (:meth:`TelemetryRecord.to_tuple`), already decimated."""
        from companion.telemetry import TelemetryRecord

        self._log_map_once(service)
        if self.hub.wants(row[0]):
            self.hub.publish(TelemetryRecord.from_tuple(row))

    def publish_scan(self, obstacles: Any, placement: Any) -> None:
        """A :class:`~companion.service.sensors.SensorObstacles` on the map view (map frame)."""
        from companion.service.sensors import discs_to_map

        returns = obstacles.returns
        if len(returns):
            as_discs = np.column_stack((returns, np.zeros(len(returns))))
            returns = discs_to_map(as_discs, placement)[:, :2]
        self.hub.log_scan(obstacles.received, returns, discs_to_map(obstacles.discs, placement), obstacles.virtual)

    def event(self, t: float, level: str, text: str) -> None:
        kind = next((k for prefix, k in _EVENT_KINDS if prefix in text), "info")
        self.hub.event(kind, text, level if level != "critical" else "error", t if math.isfinite(t) else None)

    def close(self) -> None:
        self.hub.close()

    @property
    def stats(self) -> Any:
        return self.hub.stats()


def tick_record(record: TickRecord, control: ControlConfig, link_ok: bool) -> TelemetryRecord | None:
    """The telemetry record of one servo tick (None before the controller has run)."""
    from companion.telemetry import TelemetryRecord

    if record.output is None or record.vehicle is None:
        return None
    out = record.output
    v_sent = out.velocity_setpoint if record.engaged else np.zeros(2)
    return TelemetryRecord.from_control(
        record.t, record.vehicle.position, record.vehicle.velocity, record.vehicle.yaw, out,
        v_sent=v_sent, servo_period_s=record.period, link_ok=link_ok,
        device_ok=record.fault is None or not record.fault.startswith(("device", "invalid", "stylus")),
        engaged=record.engaged, condition=control.condition, mode=control.mode,
        contact=bool(out.filter.barrier_table.shape[0] and out.filter.min_barrier <= 0.0),
    )  # fmt: skip
