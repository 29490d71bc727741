"""The telemetry hub: a non-blocking hand-off from the 1 kHz servo thread to Rerun and the
flight log.

Threading and processes:

- :meth:`TelemetryHub.publish` and :meth:`TelemetryHub.wants` are for the servo thread:
  a float compare on ticks that are not due; on due ticks (``rate_hz`` plus the flight
  log's rate) one ``deque.append``. A full queue drops the record and counts it. They never
  block, never raise for a broken viewer and never touch Rerun.
- :meth:`TelemetryHub.event` may be called from any thread (bounded queue, drop-counted).
- Construction, :meth:`TelemetryHub.log_map` and :meth:`TelemetryHub.close` are for
  start-up and shut-down.
- A writer thread (20 ms poll) drains the queue, writes the flight log (CSV, in this
  process, independent of Rerun) and every ``_BATCH_S`` pickles the Rerun rows to a
  **separate writer process** (``python -c ...hub._child_main``, niced by ``writer_nice``,
  optionally pinned to ``writer_cpus``) through a bounded
  queue and a sender thread. All Rerun work (sinks, archetypes, encoding, gRPC, the web
  viewer) runs there, so neither its CPU nor the GIL is shared with the servo loop. If it
  is slow, hangs or dies, batches are dropped and counted (``stats().rerun_lost``).
  An unreachable viewer costs nothing here: Rerun's gRPC client buffers and retries in
  that process; ``close()`` then waits at most ``flush_timeout_s`` (+ ~5 s Rerun's own
  disconnect grace) before giving up on it.

``serve``: the gRPC server binds ``serve_bind`` (default 127.0.0.1); Rerun's web-viewer
HTTP server (static app files only, no data) always binds all interfaces (0.41 has no
option). Both live as long as the hub: ``close()`` ends them.

Entities (world frame NED, ``world`` declared right-handed z-down)::

    world/map/{boundary,walls,rectangles,circles,zero_sets,targets,start,info}   static
    world/map/active             zero sets of the binding constraints (latest batch)
    world/vehicle                the vehicle disk, VEHICLE_COLOR
    world/vehicle/arrows         heading, v_command, v_sent, u_ref, u_safe, force (ARROWS)
    world/trail                  the last ``trail_points`` positions
    plots/barriers/<name>, plots/barriers/min, plots/active/<name> (0/1 binding)
    plots/force/{world,device}, plots/command/velocity, plots/accel/u,
    plots/loop/timing_ms, plots/qp/status_code, plots/state/flags, plots/telemetry/dropped
    status                       markdown: condition, mode, link, device, QP, active set
    events                       text log with levels

Arrow scales: velocities 1 m per m/s, accelerations ``ACCEL_SCALE`` m per m/s^2, forces
``FORCE_SCALE`` m per N. The timeline ``flight_time`` counts from the first record.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import pickle
import queue
import re
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, BinaryIO
from urllib.parse import quote

import numpy as np

from companion.maps import Map
from companion.telemetry.config import TelemetryConfig, expand_path
from companion.telemetry.flightlog import FlightLogWriter
from companion.telemetry.record import QP_STATUS_CODES, Event, EventLevel, TelemetryRecord

__all__ = ["ACCEL_SCALE", "FORCE_SCALE", "VEHICLE_COLOR", "RerunWriter", "TelemetryHub", "TelemetryStats"]

_log = logging.getLogger(__name__)

#: The vehicle's colour (RGB); nothing else in the scene uses it.
VEHICLE_COLOR = (255, 0, 255)
#: Arrow length per m/s^2 (m).
ACCEL_SCALE = 0.25
#: Arrow length per N (m).
FORCE_SCALE = 0.5
_BATCH_S = 0.2  #: s, Rerun's own default flush tick
_POLL_S = 0.02
#: s; a record this close before a decimation slot counts as on it (float round-off)
_SLOT_EPS_S = 1e-7
_EVENT_QUEUE = 1024
TIMELINE = "flight_time"

#: Arrows drawn at the vehicle (``world/vehicle/arrows``, in this order): colour, label.
ARROWS: dict[str, tuple[tuple[int, int, int], str]] = {
    "heading": ((40, 40, 40), "heading"),
    "v_command": ((30, 120, 255), "v_command (1 m per m/s)"),
    "v_sent": ((0, 190, 255), "v_sent (1 m per m/s)"),
    "u_ref": ((255, 170, 0), "u_ref"),
    "u_safe": ((0, 170, 60), "u_safe"),
    "force": ((220, 20, 20), "force"),
}
#: Time-series entities and the names of their series.
SERIES: dict[str, list[str]] = {
    "plots/force/world": ["F north", "F east", "|F|"],
    "plots/force/device": ["F x right", "F y up", "F z operator"],
    "plots/command/velocity": ["command north", "command east", "sent north", "sent east"],
    "plots/accel/u": ["u_ref north", "u_ref east", "u_safe north", "u_safe east"],
    "plots/loop/timing_ms": ["servo period (ms)", "QP solve (ms)"],
    "plots/qp/status_code": ["QP status (0 unconstrained, 1 optimal, 2 relaxed, 3 fallback)"],
    "plots/state/flags": ["link ok", "device ok", "engaged", "contact"],
    "plots/barriers/min": ["min barrier"],
    "plots/telemetry/dropped": ["dropped records"],
}


@dataclass(frozen=True)
class TelemetryStats:
    """Counters of one hub (records unless noted)."""

    published: int  #: accepted into the queue
    decimated: int  #: not due at the configured rates (not an error)
    dropped: int  #: lost because the queue was full
    events: int  #: events accepted
    events_dropped: int  #: events lost because the event queue was full
    rerun_rows: int  #: rows the Rerun writer process has logged
    rerun_lost: int  #: records that never reached the writer process (busy or gone)
    log_rows: int  #: rows written to the flight log
    errors: int  #: exceptions caught in the writer thread and process
    sink_errors: tuple[str, ...]  #: sinks that could not be set up, and why
    rerun_alive: bool  #: the Rerun writer process is running


def _part(name: str) -> str:
    """An entity-path-safe version of a barrier name."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "unnamed"


def _rerun_executable() -> str | None:
    found = shutil.which("rerun")
    if found:
        return found
    candidate = Path(sys.executable).parent / "rerun"
    return str(candidate) if candidate.exists() else None


class RerunWriter:
    """All Rerun work for one recording: sinks, blueprint, map, record batches, events.

    Not thread-safe; owned by the hub's writer thread (or used directly by ``replay``).
    """

    def __init__(self, config: TelemetryConfig, *, recording_id: str | None = None) -> None:
        import rerun as rr

        self._rr = rr
        self.config = config
        self.rec = rr.RecordingStream(config.application_id, recording_id=recording_id or uuid.uuid4().hex)
        self.sink_errors: list[str] = []
        self.grpc_url: str | None = None
        self.web_url: str | None = None
        self.save_path: Path | None = None
        self._names: list[str] = []
        self._parts: dict[int, str] = {}
        self._named: set[int] = set()
        self._outlines: dict[int, np.ndarray] = {}
        self._altitude = 0.0
        self._trail: deque[np.ndarray] = deque(maxlen=max(config.trail_points, 1))
        self.t0: float | None = None
        self.rows = 0
        self._setup_sinks()
        self._log_static_styles()

    # --------------------------------------------------------------------- sinks
    def _setup_sinks(self) -> None:
        rr, cfg = self._rr, self.config
        sinks: list[Any] = []
        if cfg.spawn:
            try:
                exe = _rerun_executable()
                if sys.platform.startswith("linux") and not (
                    os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("WAYLAND_SOCKET")
                ):
                    raise RuntimeError("no display (DISPLAY/WAYLAND_DISPLAY unset); use serve or connect instead")
                if exe is None:
                    raise FileNotFoundError("no 'rerun' executable on PATH or next to the Python interpreter")
                rr.spawn(
                    port=cfg.spawn_port,
                    connect=False,
                    memory_limit=cfg.viewer_memory_limit,
                    server_memory_limit=cfg.server_memory_limit,
                    executable_path=exe,
                    recording=self.rec,
                )
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{cfg.spawn_port}/proxy"))
            except Exception as exc:  # a missing display or binary must not stop the service
                self.sink_errors.append(f"spawn: {exc}")
        for url in cfg.connect:
            try:
                sinks.append(rr.GrpcSink(url))
            except Exception as exc:
                self.sink_errors.append(f"connect {url}: {exc}")
        server: Any = None
        if cfg.serve:
            try:
                server = rr.GrpcServerSink(
                    cfg.serve_bind, cfg.serve_grpc_port, server_memory_limit=cfg.server_memory_limit
                )
                sinks.append(server)
            except Exception as exc:
                self.sink_errors.append(f"serve (gRPC :{cfg.serve_grpc_port}): {exc}")
        if cfg.save:
            try:
                self.save_path = expand_path(cfg.save)
                self.save_path.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(self.save_path))
            except Exception as exc:
                self.sink_errors.append(f"save {cfg.save}: {exc}")
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=self.blueprint(None))
        if server is not None:
            host = cfg.serve_host or (cfg.serve_bind if cfg.serve_bind not in ("0.0.0.0", "::") else "127.0.0.1")
            self.grpc_url = f"rerun+http://{host}:{cfg.serve_grpc_port}/proxy"
            try:
                rr.serve_web_viewer(web_port=cfg.serve_web_port, open_browser=False, connect_to=self.grpc_url)
                self.web_url = f"http://{host}:{cfg.serve_web_port}/?url={quote(self.grpc_url, safe='')}"
            except Exception as exc:
                self.sink_errors.append(f"serve (web viewer :{cfg.serve_web_port}): {exc}")
        for err in self.sink_errors:
            _log.warning("telemetry sink unavailable: %s", err)

    # ----------------------------------------------------------------- blueprint
    def blueprint(self, m: Map | None) -> Any:
        """The dashboard: top view of map and vehicle, events and status; barrier, force,
        command, loop and state time series."""
        import rerun.blueprint as rrb

        eye = None
        if m is not None and m.boundary is not None:
            b = m.boundary
            cx, cy = (b.north_min + b.north_max) / 2, (b.east_min + b.east_max) / 2
            extent = max(b.north_max - b.north_min, b.east_max - b.east_min)
            eye = rrb.EyeControls3D(
                position=[cx, cy, -m.altitude_m - 1.3 * extent],
                look_target=[cx, cy, -m.altitude_m],
                eye_up=[1.0, 0.0, 0.0],
            )
        window = rrb.VisibleTimeRange(
            TIMELINE,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-30.0),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )

        def series(name: str, origin: str, y_range: tuple[float, float] | None = None) -> Any:
            axis = rrb.ScalarAxis(range=y_range) if y_range is not None else None
            return rrb.TimeSeriesView(name=name, origin=origin, time_ranges=window, axis_y=axis)

        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial3DView(name="Map and vehicle (top view, north up)", origin="world", eye_controls=eye),
                    rrb.Horizontal(
                        rrb.TextLogView(name="Events", origin="events"),
                        rrb.TextDocumentView(name="Status", origin="status"),
                    ),
                    row_shares=[3, 1],
                ),
                rrb.Vertical(
                    # super-ellipse barriers grow like distance^n far away: show the near range
                    series("Barrier values (near range)", "plots/barriers", (-0.2, 5.0)),
                    series("Haptic force (N)", "plots/force"),
                    rrb.Tabs(
                        series("Commands (m/s)", "plots/command"),
                        series("u_ref / u_safe (m/s^2)", "plots/accel"),
                        series("Active constraints", "plots/active"),
                        series("Servo period / QP time (ms)", "plots/loop"),
                        series("QP status", "plots/qp"),
                        series("Link / device / engaged / contact", "plots/state"),
                        series("Telemetry drops", "plots/telemetry"),
                    ),
                ),
                column_shares=[3, 2],
            ),
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(state="collapsed"),
        )

    def _log_static_styles(self) -> None:
        rr, rec = self._rr, self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
        rec.log("world/vehicle", rr.Points3D.from_fields(radii=0.25, colors=[VEHICLE_COLOR]), static=True)
        rec.log(
            "world/vehicle/arrows",
            rr.Arrows3D.from_fields(
                colors=[c for c, _ in ARROWS.values()],
                labels=[label for _, label in ARROWS.values()],
                show_labels=False,
                radii=0.03,
            ),
            static=True,
        )
        rec.log("world/trail", rr.LineStrips3D.from_fields(colors=[(160, 60, 200)], radii=0.02), static=True)
        for path, names in SERIES.items():
            rec.log(path, rr.SeriesLines(names=names), static=True)

    # ----------------------------------------------------------------------- map
    def log_map(
        self, m: Map, names: Sequence[str] = (), vehicle_radius_m: float | None = None,
        rectangle_barrier: str = "super_ellipse",
    ) -> None:
        """Static map geometry (true outlines and barrier zero sets), barrier names by id
        (``CBFFilter.names``) and a blueprint whose top view frames the map.
        ``rectangle_barrier``: the boxes' barrier form (``CBFParams.rectangle_barrier``),
        whose zero set is drawn."""
        rr, rec = self._rr, self.rec
        r = float(vehicle_radius_m if vehicle_radius_m is not None else m.vehicle_radius_m)
        z = -float(m.altitude_m)
        self._altitude = float(m.altitude_m)
        self._names = list(names)
        self._parts = {}
        used: set[str] = set()
        for i, n in enumerate(self._names):
            part = _part(n)
            if part in used:  # two names that sanitise alike: keep both series apart
                part = f"{part}_{i}"
            used.add(part)
            self._parts[i] = part
        self._named = set()
        grey, red = (90, 90, 90), (230, 60, 60)
        outlines: dict[int, np.ndarray] = {}
        next_id = 0
        if m.boundary is not None:
            b = m.boundary
            box = _rect_strip(b.north_min, b.north_max, b.east_min, b.east_max, z)
            rec.log("world/map/boundary", rr.LineStrips3D([box], colors=[(20, 20, 20)], radii=0.04), static=True)
            for k, wall in enumerate(b.walls()):
                outlines[k] = _wall_segment(wall.normal, wall.offset + r, b, z)
            next_id = 4
        extra = []
        for wall in m.walls:
            if m.boundary is not None:
                seg = _wall_segment(wall.normal, wall.offset, m.boundary, z)
                extra.append(seg)
                outlines[next_id] = _wall_segment(wall.normal, wall.offset + r, m.boundary, z)
            next_id += 1
        if extra:
            rec.log("world/map/walls", rr.LineStrips3D(extra, colors=[(20, 20, 20)], radii=0.04), static=True)
        many = m.obstacle_count > 500
        rects = []
        for j, rect in enumerate(m.rectangles):
            rects.append(_box_strip(rect.center, rect.size, rect.yaw, z))
            if not many:
                outlines[next_id + j] = _box_zero_set_strip(rect.center, rect.size, rect.yaw, r, z, rectangle_barrier)
        next_id += len(m.rectangles)
        circles = []
        for j, c in enumerate(m.circles):
            circles.append(_circle_strip(c.center, c.radius, z))
            if not many:
                outlines[next_id + j] = _circle_strip(c.center, c.radius + r, z)
        if rects:
            labels = [rect.name for rect in m.rectangles] if not many else None
            rec.log(
                "world/map/rectangles",
                rr.LineStrips3D(rects, colors=[grey], radii=0.03, labels=labels, show_labels=False),
                static=True,
            )
        if circles:
            rec.log("world/map/circles", rr.LineStrips3D(circles, colors=[grey], radii=0.03), static=True)
        if outlines:
            rec.log(
                "world/map/zero_sets",
                rr.LineStrips3D(list(outlines.values()), colors=[(240, 150, 150)], radii=0.012),
                static=True,
            )
        self._outlines = outlines
        if m.targets:
            pts = np.array([[t.position[0], t.position[1], z] for t in m.targets])
            rec.log(
                "world/map/targets",
                rr.Points3D(
                    pts,
                    radii=[t.radius for t in m.targets],
                    colors=[(40, 180, 60)],
                    labels=[str(i + 1) for i in range(len(m.targets))],
                ),
                static=True,
            )
        st = m.start
        rec.log("world/map/start", rr.Points3D([[st.north, st.east, z]], radii=r, colors=[(60, 110, 230)]), static=True)
        rec.log(
            "world/map/start/heading",
            rr.Arrows3D(origins=[[st.north, st.east, z]], vectors=[[0.6 * math.cos(st.yaw), 0.6 * math.sin(st.yaw), 0]],
                        colors=[(60, 110, 230)]),
            static=True,
        )  # fmt: skip
        rec.log("world/map/active", rr.LineStrips3D.from_fields(colors=[red], radii=0.05), static=True)
        rec.log("world/vehicle", rr.Points3D.from_fields(radii=r, colors=[VEHICLE_COLOR]), static=True)
        desc = f"**{m.name}** — {m.description}\n\n{len(self._names)} barriers, vehicle radius {r:g} m"
        rec.log("world/map/info", rr.TextDocument(desc, media_type=rr.MediaType.MARKDOWN), static=True)
        rec.send_blueprint(self.blueprint(m), make_active=True, make_default=True)

    # ------------------------------------------------------------------- records
    def _time(self, t: float) -> float:
        if self.t0 is None:
            self.t0 = t
        return t - self.t0

    def write_records(self, batch: Sequence[TelemetryRecord], dropped: int = 0) -> None:
        """Send ``batch`` (time-ordered) as one column batch per entity."""
        if not batch:
            return
        rr, rec = self._rr, self.rec
        n = len(batch)
        t = np.array([self._time(r.t) for r in batch])
        times = [rr.TimeColumn(TIMELINE, duration=t)]
        pos = np.array([r.position for r in batch], dtype=float)
        yaw = np.array([r.yaw for r in batch])
        vc = np.array([r.v_command[:2] for r in batch], dtype=float)
        vs = np.array([r.v_sent[:2] for r in batch], dtype=float)
        ur = np.array([r.u_ref[:2] for r in batch], dtype=float)
        us = np.array([r.u_safe[:2] for r in batch], dtype=float)
        fw = np.array([r.force_world[:2] for r in batch], dtype=float)
        fd = np.array([r.force_device for r in batch], dtype=float)

        def scalars(path: str, values: np.ndarray, idx: Any = times) -> None:
            v = np.asarray(values, dtype=float)
            if v.ndim == 1:
                cols = rr.Scalars.columns(scalars=v)
            else:
                cols = rr.Scalars.columns(scalars=v.reshape(-1)).partition([v.shape[1]] * v.shape[0])
            rec.send_columns(path, indexes=idx, columns=cols)

        # arrows at the vehicle, in ARROWS order: heading, v_command, v_sent, u_ref, u_safe, force
        k = len(ARROWS)
        vectors = np.zeros((n, k, 3))
        vectors[:, 0, 0], vectors[:, 0, 1] = 0.6 * np.cos(yaw), 0.6 * np.sin(yaw)
        vectors[:, 1, :2], vectors[:, 2, :2] = vc, vs
        vectors[:, 3, :2], vectors[:, 4, :2] = ur * ACCEL_SCALE, us * ACCEL_SCALE
        vectors[:, 5, :2] = fw * FORCE_SCALE
        origins = np.repeat(pos, k, axis=0)
        rec.send_columns("world/vehicle", indexes=times, columns=rr.Points3D.columns(positions=pos))
        arrows = rr.Arrows3D.columns(origins=origins, vectors=vectors.reshape(-1, 3)).partition([k] * n)
        rec.send_columns("world/vehicle/arrows", indexes=times, columns=arrows)
        scalars("plots/force/world", np.column_stack((fw, np.hypot(fw[:, 0], fw[:, 1]))))
        scalars("plots/force/device", fd)
        scalars("plots/command/velocity", np.column_stack((vc, vs)))
        scalars("plots/accel/u", np.column_stack((ur, us)))
        scalars(
            "plots/loop/timing_ms",
            np.array([(r.servo_period_s * 1e3, r.qp_solve_time_s * 1e3) for r in batch]),
        )
        scalars("plots/qp/status_code", np.array([QP_STATUS_CODES.get(r.qp_status, -1) for r in batch]))
        scalars(
            "plots/state/flags",
            np.array([(r.link_ok, r.device_ok, r.engaged, r.contact) for r in batch], dtype=float),
        )
        mins = np.array([r.min_barrier for r in batch])
        finite = np.isfinite(mins)
        if finite.any():
            scalars("plots/barriers/min", mins[finite], [rr.TimeColumn(TIMELINE, duration=t[finite])])
        # every barrier value in the QP, and whether its constraint binds, by barrier id
        by_id: dict[int, tuple[list[float], list[float], list[float]]] = {}
        for j, r in enumerate(batch):
            active = set(r.active.tolist())
            tj = float(t[j])
            for bid, value in zip(r.barrier_ids.tolist(), r.barriers.tolist(), strict=True):
                if bid < 0:  # replayed flight logs carry only the minimum, as id -1
                    continue
                entry = by_id.get(bid)
                if entry is None:
                    entry = by_id[bid] = ([], [], [])
                entry[0].append(tj)
                entry[1].append(value)
                entry[2].append(1.0 if bid in active else 0.0)
        for bid, (bt, values, flags) in by_id.items():
            part = self._parts.get(bid) or f"barrier_{bid}"
            if bid not in self._named:
                label = self._names[bid] if bid < len(self._names) else part
                rec.log(f"plots/barriers/{part}", rr.SeriesLines(names=[label]), static=True)
                rec.log(f"plots/active/{part}", rr.SeriesLines(names=[label]), static=True)
                self._named.add(bid)
            idx = [rr.TimeColumn(TIMELINE, duration=np.array(bt))]
            scalars(f"plots/barriers/{part}", np.array(values), idx)
            scalars(f"plots/active/{part}", np.array(flags), idx)
        # latest-state entities, once per batch
        last = batch[-1]
        rec.set_time(TIMELINE, duration=float(t[-1]))
        rec.log("plots/telemetry/dropped", rr.Scalars([float(dropped)]))
        self._trail.extend(pos)
        if self.config.trail_points > 0:
            rec.log("world/trail", rr.LineStrips3D([np.array(self._trail)]))
        active_strips = [self._outlines[i] for i in last.active.tolist() if i in self._outlines]
        if active_strips:
            rec.log("world/map/active", rr.LineStrips3D(active_strips))
        else:
            rec.log("world/map/active", rr.Clear(recursive=False))
        active_names = ", ".join(self._names[i] if i < len(self._names) else str(i) for i in last.active.tolist())
        status = (
            f"condition **{last.condition}** · mode **{last.mode}** · "
            f"{'ENGAGED' if last.engaged else 'not engaged'}\n\n"
            f"link {'ok' if last.link_ok else '**LOST**'} · device {'ok' if last.device_ok else '**FAULT**'} · "
            f"QP {last.qp_status} ({last.qp_solve_time_s * 1e6:.0f} µs) · active: {active_names or 'none'}\n\n"
            f"|F| {math.hypot(last.force_world[0], last.force_world[1]):.2f} N · min barrier {last.min_barrier:.3f} · "
            f"servo period {last.servo_period_s * 1e3:.2f} ms · telemetry drops {dropped}"
        )
        rec.log("status", rr.TextDocument(status, media_type=rr.MediaType.MARKDOWN))
        self.rows += n

    def write_scan(self, t: float, returns: np.ndarray, discs: np.ndarray, virtual: int) -> None:
        """A range scan on the map view (map frame, m): its returns as points, and the sensor
        barriers as circles (the virtual ones, for unknown bearings, in grey)."""
        rr, rec = self._rr, self.rec
        rec.set_time(TIMELINE, duration=self._time(t))
        z = -self._altitude
        pts = np.asarray(returns, dtype=float).reshape(-1, 2)
        rec.log("world/scan/returns", rr.Points3D(np.column_stack((pts, np.full(len(pts), z))), radii=0.02,
                                                  colors=(255, 140, 0)))  # fmt: skip
        arr = np.asarray(discs, dtype=float).reshape(-1, 3)
        real = arr[: len(arr) - virtual]
        rec.log("world/scan/barriers", rr.LineStrips3D([_circle_strip((d[0], d[1]), d[2], z, 16) for d in real],
                                                       colors=(255, 190, 60), radii=0.005))  # fmt: skip
        rec.log("world/scan/unknown", rr.LineStrips3D(
            [_circle_strip((d[0], d[1]), d[2], z, 12) for d in arr[len(arr) - virtual :]], colors=(150, 150, 150),
            radii=0.005,
        ))  # fmt: skip

    def write_events(self, events: Sequence[Event]) -> None:
        """Events as a text log with levels."""
        rr, rec = self._rr, self.rec
        for e in events:
            rec.set_time(TIMELINE, duration=self._time(e.t))
            text = f"[{e.kind}] {e.text}" if e.text else f"[{e.kind}]"
            rec.log("events", rr.TextLog(text, level=e.level.value))

    def close(self, timeout_s: float) -> None:
        """Flush (waiting at most ``timeout_s``) and disconnect every sink."""
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as exc:  # an unreachable viewer: the data for it is lost, not the flight
            _log.warning("telemetry: flush incomplete: %s", exc)
        try:
            self.rec.disconnect()
        except Exception as exc:
            _log.warning("telemetry: disconnect failed: %s", exc)


# ------------------------------------------------------------------------ geometry
def _rect_strip(n0: float, n1: float, e0: float, e1: float, z: float) -> np.ndarray:
    return np.array([[n0, e0, z], [n1, e0, z], [n1, e1, z], [n0, e1, z], [n0, e0, z]])


def _box_strip(center: tuple[float, float], size: tuple[float, float], yaw: float, z: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = size[0] / 2, size[1] / 2
    local = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw), (hl, hw)]
    return np.array([[center[0] + c * x - s * y, center[1] + s * x + c * y, z] for x, y in local])


def _circle_strip(center: tuple[float, float], radius: float, z: float, k: int = 64) -> np.ndarray:
    a = np.linspace(0.0, 2 * math.pi, k + 1)
    return np.column_stack((center[0] + radius * np.cos(a), center[1] + radius * np.sin(a), np.full(k + 1, z)))


def _box_zero_set_strip(
    center: tuple[float, float], size: tuple[float, float], yaw: float, r: float, z: float, form: str,
    rays: int = 120,
) -> np.ndarray:
    """Zero level set of a rectangle's barrier (``form``: "super_ellipse", the default, or
    "distance") at height ``z`` (``haptic-cbf maps show`` draws the default form)."""
    from companion.barriers import rectangle_zero_set

    points = rectangle_zero_set(center, size, yaw, r, rays, form=form)
    return np.column_stack((points, np.full(len(points), z)))


def _wall_segment(normal: tuple[float, float], offset: float, b: Any, z: float) -> np.ndarray:
    """The line normal . p = offset clipped to the boundary's extent."""
    n = np.array(normal, dtype=float)
    p0 = n * offset
    d = np.array((-n[1], n[0]))
    span = math.hypot(b.north_max - b.north_min, b.east_max - b.east_min)
    mid = np.array(((b.north_min + b.north_max) / 2, (b.east_min + b.east_max) / 2))
    p0 = p0 + d * float(np.dot(mid - p0, d))
    pts = []
    for tt in np.linspace(-span / 2, span / 2, 2):
        q = p0 + d * tt
        q = np.clip(q, (b.north_min, b.east_min), (b.north_max, b.east_max))
        pts.append((q[0], q[1], z))
    return np.array(pts)


# ------------------------------------------------------------------ writer process
def _frame(obj: object) -> bytes:
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return struct.pack("<I", len(payload)) + payload


def _read_frame(stream: BinaryIO) -> Any:
    head = stream.read(4)
    if len(head) < 4:
        return None
    (size,) = struct.unpack("<I", head)
    payload = stream.read(size)
    if len(payload) < size:
        return None
    return pickle.loads(payload)  # our own parent, over a private pipe


def _child_main() -> int:
    """Entry point of the Rerun writer process: frames on stdin, JSON status lines on the
    original stdout (anything else printing to stdout goes to stderr)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    status = os.fdopen(os.dup(1), "w", buffering=1, encoding="utf-8")
    os.dup2(2, 1)
    inp = sys.stdin.buffer

    def emit(**fields: Any) -> None:
        with contextlib.suppress(OSError):
            status.write(json.dumps(fields) + "\n")

    config = _read_frame(inp)
    if not isinstance(config, TelemetryConfig):
        return 2
    # before Rerun starts its threads, which inherit both: the servo process wins the CPU
    with contextlib.suppress(OSError):
        os.nice(config.writer_nice)
    if config.writer_cpus and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, set(config.writer_cpus))
        except OSError as exc:
            _log.warning("telemetry: writer_cpus %s not applied: %s", config.writer_cpus, exc)
    writer = RerunWriter(config)
    emit(
        kind="ready",
        sink_errors=writer.sink_errors,
        grpc_url=writer.grpc_url,
        web_url=writer.web_url,
        save_path=str(writer.save_path) if writer.save_path else None,
    )
    errors = 0
    while True:
        msg = _read_frame(inp)
        if msg is None or msg[0] == "close":
            break
        try:
            if msg[0] == "records":
                writer.write_records([TelemetryRecord.from_tuple(v) for v in msg[1]], msg[2])
            elif msg[0] == "events":
                writer.write_events(msg[1])
            elif msg[0] == "map":
                writer.log_map(msg[1], msg[2], msg[3], msg[4])
            elif msg[0] == "scan":
                writer.write_scan(msg[1], msg[2], msg[3], msg[4])
        except Exception:
            errors += 1
            _log.exception("telemetry writer process: %s failed", msg[0])
        emit(kind="rows", rows=writer.rows, errors=errors)
    writer.close(config.flush_timeout_s)
    emit(kind="closed", rows=writer.rows, errors=errors)
    return 0


class _WriterProcess:
    """The Rerun writer process and the thread that feeds it frames (bounded, drop-counted)."""

    def __init__(self, config: TelemetryConfig) -> None:
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        code = "from companion.telemetry.hub import _child_main; raise SystemExit(_child_main())"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env
        )
        self.status: dict[str, Any] = {"rows": 0, "errors": 0, "sink_errors": []}
        self.ready = threading.Event()
        self.closed = threading.Event()
        self.alive = True
        self.lost = 0  #: records that never reached the writer process
        self._queue: queue.Queue[tuple[bytes, int] | None] = queue.Queue(maxsize=_SEND_QUEUE)
        self._sender = threading.Thread(target=self._send_loop, name="telemetry-sender", daemon=True)
        self._reader = threading.Thread(target=self._read_loop, name="telemetry-status", daemon=True)
        self._reader.start()
        self._sender.start()
        self.send(config, 0)

    def send(self, obj: object, records: int) -> bool:
        """Queue one message (never blocks); False (and ``records`` counted lost) if full or dead."""
        if not self.alive:
            self.lost += records
            return False
        try:
            self._queue.put_nowait((_frame(obj), records))
            return True
        except queue.Full:
            self.lost += records
            return False

    def _send_loop(self) -> None:
        stdin = self.proc.stdin
        assert stdin is not None
        while True:
            item = self._queue.get()
            if item is None:
                break
            data, records = item
            if not self.alive:
                self.lost += records
                continue
            try:
                stdin.write(data)
                stdin.flush()
            except (OSError, ValueError):  # the writer process is gone
                self.alive = False
                self.lost += records
        with contextlib.suppress(OSError, ValueError):
            stdin.close()

    def _read_loop(self) -> None:
        stdout = self.proc.stdout
        assert stdout is not None
        for line in stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            self.status.update(msg)
            if msg.get("kind") == "ready":
                self.ready.set()
            elif msg.get("kind") == "closed":
                self.closed.set()
        self.alive = False
        self.ready.set()

    def close(self, timeout_s: float) -> None:
        """Send ``close``, wait for the process to flush and exit (killed after ``timeout_s``)."""
        with contextlib.suppress(queue.Full):
            self._queue.put(_CLOSE, timeout=timeout_s)
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=timeout_s)
        self._sender.join(timeout=timeout_s)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5.0)
        self._reader.join(timeout=5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


_SEND_QUEUE = 64
_LEVELS = {lv.value: lv for lv in EventLevel} | {"WARNING": EventLevel.WARN, "FATAL": EventLevel.CRITICAL}
_CLOSE = (_frame(("close",)), 0)


# --------------------------------------------------------------------------- hub
class TelemetryHub:
    """Telemetry for one flight: Rerun sinks (in a writer process) and the flight log (on a
    writer thread) behind a bounded, drop-counting queue.

    ``TelemetryHub(config)`` starts the writer process (Rerun sinks are set up there; a
    sink that cannot be set up is reported in ``stats().sink_errors``, the others work) and
    the writer thread. Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self, config: TelemetryConfig | None = None, *, flight_log: str | Path | None = None, autostart: bool = True
    ) -> None:
        """``flight_log`` overrides ``config.flight_log``; ``autostart=False`` defers the
        writer thread to :meth:`start` (records published before then queue up to
        ``queue_size``)."""
        cfg = config or TelemetryConfig()
        self.config = cfg
        self._cap = cfg.queue_size
        self._queue: deque[tuple[TelemetryRecord, bool, bool]] = deque()
        self._events: deque[Event] = deque()
        self._published = 0
        self._decimated = 0
        self._dropped = 0
        self._events_ok = 0
        self._events_dropped = 0
        self._errors = 0
        self._log_rows = 0
        self._sent_rows = 0
        self._closed = False
        self._lock = threading.Lock()
        self._pending_map: tuple[str, Map, list[str], float | None, str] | None = None
        self._pending_scan: tuple[str, float, np.ndarray, np.ndarray, int] | None = None
        self.scans_logged = 0  #: range scans handed to the writer
        log_path = flight_log if flight_log is not None else (expand_path(cfg.flight_log) if cfg.flight_log else None)
        self._flight_log = FlightLogWriter(log_path, cfg.flight_log_rate_hz) if log_path is not None else None
        self._process = _WriterProcess(cfg) if cfg.rerun_enabled else None
        self._rr_period = 1.0 / cfg.rate_hz
        self._log_period = 1.0 / cfg.flight_log_rate_hz
        self._next_rr = -math.inf if self._process is not None else math.inf
        self._next_log = -math.inf if self._flight_log is not None else math.inf
        self._next_due = min(self._next_rr, self._next_log) - _SLOT_EPS_S
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if autostart:
            self.start()

    def start(self) -> None:
        """Start the writer thread (idempotent; a no-op when no sink is configured)."""
        if self._thread is None and not self._closed and (self._process is not None or self._flight_log is not None):
            self._thread = threading.Thread(target=self._run, name="telemetry-writer", daemon=True)
            self._thread.start()

    @property
    def record_period_s(self) -> float | None:
        """The shortest period (s) at which records are kept (None: no sink wants any)."""
        periods = [p for p, on in ((self._rr_period, self._process is not None),
                                   (self._log_period, self._flight_log is not None)) if on]  # fmt: skip
        return min(periods) if periods else None

    # ------------------------------------------------------------- servo thread
    def wants(self, t: float) -> bool:
        """True if a record at ``t`` (s) would be kept; lets the caller skip building one."""
        return t >= self._next_due

    def publish(self, record: TelemetryRecord) -> bool:
        """Hand one tick to telemetry; True if queued. Non-blocking, O(1), servo-thread safe.

        Records not due at the configured rates are skipped (``decimated``); a full queue
        drops the record (``dropped``). Call from one thread only (the servo thread).
        """
        t = record.t
        if t < self._next_due:
            self._decimated += 1
            return False
        to_rr = t >= self._next_rr - _SLOT_EPS_S
        if to_rr:
            self._next_rr = _advance(self._next_rr, t, self._rr_period)
        to_log = t >= self._next_log - _SLOT_EPS_S
        if to_log:
            self._next_log = _advance(self._next_log, t, self._log_period)
        self._next_due = (self._next_rr if self._next_rr < self._next_log else self._next_log) - _SLOT_EPS_S
        if len(self._queue) >= self._cap or self._closed:
            self._dropped += 1
            return False
        self._queue.append((record, to_rr, to_log))
        self._published += 1
        return True

    # ---------------------------------------------------------------- any thread
    def event(
        self, kind: str, text: str = "", level: EventLevel | str = EventLevel.INFO, t: float | None = None
    ) -> bool:
        """Log an event (``t`` in s, monotonic; default now; ``level`` an EventLevel or its
        name, unknown names count as INFO). Non-blocking, never raises; True if queued."""
        lvl = level if isinstance(level, EventLevel) else _LEVELS.get(str(level).upper(), EventLevel.INFO)
        if len(self._events) >= _EVENT_QUEUE or self._closed:
            self._events_dropped += 1
            return False
        self._events.append(Event(time.monotonic() if t is None else float(t), lvl, kind, text))
        self._events_ok += 1
        return True

    def stats(self) -> TelemetryStats:
        """A snapshot of the counters."""
        proc = self._process
        status = proc.status if proc is not None else {}
        return TelemetryStats(
            published=self._published,
            decimated=self._decimated,
            dropped=self._dropped,
            events=self._events_ok,
            events_dropped=self._events_dropped,
            rerun_rows=int(status.get("rows", 0)),
            rerun_lost=proc.lost if proc is not None else 0,
            log_rows=self._log_rows,
            errors=self._errors + int(status.get("errors", 0)),
            sink_errors=tuple(status.get("sink_errors", ())),
            rerun_alive=bool(proc is not None and proc.alive),
        )

    @property
    def dropped(self) -> int:
        """Records lost because the queue was full."""
        return self._dropped

    def wait_ready(self, timeout_s: float = 30.0) -> bool:
        """Wait until the Rerun sinks are set up (True), the writer process died or there is
        none (False), or ``timeout_s`` passed (False). Start-up only."""
        proc = self._process
        if proc is None:
            return False
        return proc.ready.wait(timeout_s) and proc.status.get("kind") is not None and proc.alive

    @property
    def writer_pid(self) -> int | None:
        """Process id of the Rerun writer process (None without Rerun sinks)."""
        return self._process.proc.pid if self._process is not None else None

    @property
    def web_viewer_url(self) -> str | None:
        """The served web viewer's URL (``serve``), pointing at the gRPC server; known after
        :meth:`wait_ready`."""
        return self._process.status.get("web_url") if self._process is not None else None

    @property
    def grpc_url(self) -> str | None:
        """The served gRPC URL (``serve``) for ``rerun URL`` elsewhere; known after :meth:`wait_ready`."""
        return self._process.status.get("grpc_url") if self._process is not None else None

    @property
    def flight_log_path(self) -> Path | None:
        """The flight log CSV being written."""
        return self._flight_log.path if self._flight_log is not None else None

    # ------------------------------------------------------- start-up, shut-down
    def log_map(
        self, m: Map, names: Sequence[str] = (), vehicle_radius_m: float | None = None,
        rectangle_barrier: str = "super_ellipse",
    ) -> None:
        """Log the map (static) and barrier names by id (``CBFFilter.names``), with the
        boxes' barrier form (``CBFParams.rectangle_barrier``). Start-up only."""
        if self._process is None:
            return
        light = replace(m, _cache={})  # the geometry cache is rebuilt where needed
        with self._lock:
            self._pending_map = ("map", light, list(names), vehicle_radius_m, rectangle_barrier)

    def log_scan(self, t: float, returns: np.ndarray, discs: np.ndarray, virtual: int) -> None:
        """The latest range scan for the map view (map frame, m; ``t`` monotonic s): its returns
        (k, 2) and barrier discs (j, 3), the last ``virtual`` for unknown bearings. Latest
        value: a scan not yet sent when the next comes is replaced. Non-blocking."""
        if self._process is None:
            return
        with self._lock:
            self._pending_scan = ("scan", float(t), np.asarray(returns), np.asarray(discs), int(virtual))

    def close(self) -> None:
        """Drain the queue, flush and close the flight log, let the writer process flush
        (at most ``flush_timeout_s`` per step for an unreachable viewer) and exit. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
        elif self._process is not None or self._flight_log is not None:
            self._run()  # never started: drain what was queued, on this thread
        if self._flight_log is not None:
            self._flight_log.close()
        if self._process is not None:
            self._process.close(self.config.flush_timeout_s + 5.0)

    def __enter__(self) -> TelemetryHub:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------- writer thread
    def _run(self) -> None:
        batch: list[TelemetryRecord] = []
        last_send = time.monotonic()
        while True:
            stopping = self._stop.wait(_POLL_S)
            try:
                self._step(batch)
                now = time.monotonic()
                if self._process is not None and batch and (stopping or now - last_send >= _BATCH_S):
                    packed = [r.to_tuple() for r in batch]  # pickling records costs 20x more GIL time
                    self._process.send(("records", packed, self._dropped), len(batch))
                    batch.clear()
                    last_send = now
            except Exception:
                self._errors += 1
                batch.clear()
                _log.exception("telemetry writer error")
            if stopping and not self._queue:
                break

    def _step(self, batch: list[TelemetryRecord]) -> None:
        proc = self._process
        with self._lock:
            pending, self._pending_map = self._pending_map, None
            scan, self._pending_scan = self._pending_scan, None
        if pending is not None and proc is not None:
            proc.send(pending, 0)
        if scan is not None and proc is not None and proc.send(scan, 0):
            self.scans_logged += 1
        if self._events:
            events = []
            while self._events:
                events.append(self._events.popleft())
            if proc is not None:
                proc.send(("events", events), 0)
        q = self._queue
        fl = self._flight_log
        while q:
            record, to_rr, to_log = q.popleft()
            if to_log and fl is not None and fl.write(record, force=True):
                self._log_rows += 1
            if to_rr and proc is not None:
                batch.append(record)


def _advance(next_t: float, t: float, period: float) -> float:
    """The next slot after ``t`` on the grid ``next_t + k period`` (phase set by the first
    record; ``t`` within ``_SLOT_EPS_S`` of a slot counts as on it)."""
    if next_t == -math.inf:
        return t + period
    return next_t + period * (math.floor((t - next_t + _SLOT_EPS_S) / period) + 1)
