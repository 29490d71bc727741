"""Simulated flights for the telemetry tests: the real TeleopController at 1 kHz of
simulated time, a scripted stylus path and a first-order-velocity double integrator."""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from companion.controller import CommandMode, Engagement, TeleopController, VehicleSample
from companion.feedback import Condition
from companion.maps import Map, load_map
from companion.telemetry import EventLevel, TelemetryHub, TelemetryRecord

DT = 1e-3  # s, the service's servo period
TAU = 0.5  # s, the vehicle's velocity time constant (equal to the teleop horizon)
A_MAX = 8.0  # m/s^2, the vehicle's acceleration limit


@dataclass
class Flight:
    """What one simulated flight did (arrays per tick)."""

    map: Map
    t: np.ndarray  # s, simulated
    position: np.ndarray  # (n, 2) m
    force: np.ndarray  # (n, 2) N, world
    safe: np.ndarray  # (n,) bool: the operator's command needed no correction (u_safe == u_ref)
    contact: np.ndarray  # (n,) bool
    tick_s: np.ndarray  # (n,) s, wall time of each loop body (controller + telemetry)
    publish_s: np.ndarray  # (n,) s, wall time of each publish call (0 without a hub)
    names: list[str] = field(default_factory=list)


def stylus_script(t: float) -> np.ndarray:
    """Device-frame stylus position (m): centre, forward (north) 4 cm, then forward-right
    into the north-east (pushing into the north wall), then right (east), then centre."""
    if t < 0.3:
        return np.zeros(3)
    if t < 5.0:
        return np.array([0.0, 0.0, -0.04])  # forward: 1.5 m/s north
    if t < 7.0:
        return np.array([0.03, 0.0, -0.03])  # forward-right, into the north wall
    if t < 10.0:
        return np.array([0.04, 0.0, 0.0])  # right: east along the north lane
    return np.zeros(3)


def fly(
    hub: TelemetryHub | None,
    *,
    seconds: float = 11.0,
    condition: Condition = Condition.CBF,
    mode: CommandMode = CommandMode.BOTH,
    realtime: bool = False,
    on_tick: Callable[[int, float], None] | None = None,
    map_name: str = "paper_hallway",
) -> Flight:
    """Fly the scripted path; publish every tick to ``hub`` (if any). ``realtime`` paces
    the loop at 1 kHz of wall time (bounded: ``seconds`` of simulated time)."""
    m = load_map(map_name)
    ctrl = TeleopController(m, condition=condition, mode=mode)
    if hub is not None:
        hub.log_map(m, ctrl.filter.names)
    engagement = Engagement()
    pos = np.array([m.start.north, m.start.east])
    vel = np.zeros(2)
    yaw = m.start.yaw
    z = -m.altitude_m
    n = round(seconds / DT)
    out_pos = np.empty((n, 2))
    out_force = np.empty((n, 2))
    out_safe = np.empty(n, dtype=bool)
    out_contact = np.empty(n, dtype=bool)
    tick_s = np.empty(n)
    publish_s = np.zeros(n)
    reached = 0
    was_engaged = False
    in_contact = False
    t_wall0 = time.perf_counter()
    prev = t_wall0
    for k in range(n):
        t = k * DT
        if realtime:  # sleep (releasing the CPU and the GIL) until 0.3 ms before, then spin
            target = t_wall0 + t
            slack = target - time.perf_counter() - 3e-4
            if slack > 0:
                time.sleep(slack)
            while time.perf_counter() < target:
                pass
        start = time.perf_counter()
        stylus = stylus_script(t)
        out = ctrl.step(stylus, False, False, VehicleSample(pos, vel, yaw))
        engaged = engagement.update(None, out.in_dead_zone)
        setpoint = out.velocity_setpoint if engaged else np.zeros(2)
        radius = m.vehicle_radius_m
        contact = m.clearance(pos) < radius - 1e-9
        if hub is not None:
            p0 = time.perf_counter()
            record = TelemetryRecord.from_control(
                t, np.array([pos[0], pos[1], z]), np.array([vel[0], vel[1], 0.0]), yaw, out,
                v_sent=setpoint, servo_period_s=start - prev, engaged=engaged,
                condition=condition, mode=mode, contact=contact,
            )  # fmt: skip
            hub.publish(record)
            if engaged and not was_engaged:
                hub.event("engage", "operator engaged", EventLevel.INFO, t)
            if contact and not in_contact:
                hub.event("contact", f"contact at ({pos[0]:.2f}, {pos[1]:.2f})", EventLevel.WARN, t)
            if reached < len(m.targets):
                target_pos = np.array(m.targets[reached].position)
                if np.linalg.norm(pos - target_pos) <= m.targets[reached].radius:
                    hub.event("target_reached", f"target {reached + 1}", EventLevel.INFO, t)
                    reached += 1
            publish_s[k] = time.perf_counter() - p0
        was_engaged = engaged
        in_contact = contact
        out_pos[k] = pos
        out_force[k] = out.force.vector
        out_safe[k] = bool(np.allclose(out.u_safe, out.u_ref, atol=1e-9))
        out_contact[k] = contact
        # vehicle: first-order velocity tracking, acceleration-limited, integrated at DT
        acc = (setpoint - vel) / TAU
        norm = math.hypot(acc[0], acc[1])
        if norm > A_MAX:
            acc *= A_MAX / norm
        vel = vel + acc * DT
        pos = pos + vel * DT
        if on_tick is not None:
            on_tick(k, t)
        end = time.perf_counter()
        tick_s[k] = end - start
        prev = start
    return Flight(m, np.arange(n) * DT, out_pos, out_force, out_safe, out_contact, tick_s, publish_s, ctrl.filter.names)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def hallway_flight() -> Flight:
    """The scripted flight without telemetry (the reference)."""
    return fly(None)


@dataclass
class RrdContent:
    """An .rrd read back with Rerun's own reader: per entity, static and temporal columns."""

    static: dict[str, dict[str, list[object]]]
    temporal: dict[str, dict[str, list[object]]]  # includes "flight_time" (s)
    blueprints: int

    def column(self, entity: str, component: str) -> tuple[np.ndarray, list[object]]:
        """(times in s, values) of one temporal component, time-ordered."""
        cols = self.temporal[entity]
        t = np.array(cols["flight_time"], dtype=float)
        order = np.argsort(t, kind="stable")
        values = cols[component]
        return t[order], [values[i] for i in order]


def read_rrd(path: object) -> RrdContent:
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # files from a killed writer have no footer: fine for stream()
        reader = RrdReader(str(path))
    static: dict[str, dict[str, list[object]]] = {}
    temporal: dict[str, dict[str, list[object]]] = {}
    for chunk in reader.stream().to_chunks():
        batch = chunk.to_record_batch()
        target = static if chunk.is_static else temporal
        cols = target.setdefault(chunk.entity_path, {})
        names = [n for n in batch.schema.names if ":" in n or n == "flight_time"]
        if not chunk.is_static and "flight_time" not in names:
            continue  # rows without our timeline (none expected)
        for name in names:
            col = batch.column(name)
            if name == "flight_time":
                values: list[object] = [v / 1e9 for v in col.cast("int64").to_pylist()]
            else:
                values = col.to_pylist()
            if chunk.is_static:
                cols[name] = values  # latest static write wins
            else:
                cols.setdefault(name, []).extend(values)
        if not chunk.is_static:
            n = max(len(v) for v in cols.values())
            for name in list(cols):  # pad components missing from this chunk
                cols[name].extend([None] * (n - len(cols[name])))
    return RrdContent(static, temporal, len(reader.blueprints()))
