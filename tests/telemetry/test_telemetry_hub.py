"""TelemetryHub: decimation, drop counting, events, and a Rerun writer that dies."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
from conftest import DT, Flight, fly, read_rrd

from companion.telemetry import EventLevel, TelemetryConfig, TelemetryHub, TelemetryRecord, read_flight_log


def _record(t: float) -> TelemetryRecord:
    z2, z3 = np.zeros(2), np.zeros(3)
    return TelemetryRecord(t, np.array([1.0, 1.0, -1.5]), z3, 0.0, z2, z2, z2, z2, z2, z3)


def test_full_queue_drops_and_counts(tmp_path: Path) -> None:
    rrd, csv = tmp_path / "d.rrd", tmp_path / "d.csv"
    hub = TelemetryHub(TelemetryConfig(save=str(rrd), queue_size=5), flight_log=csv, autostart=False)
    accepted = [hub.publish(_record(float(k))) for k in range(20)]  # 1 s apart: every one is due
    assert accepted == [True] * 5 + [False] * 15
    assert hub.dropped == 15
    hub.close()
    s = hub.stats()
    assert (s.published, s.dropped, s.decimated) == (5, 15, 0)
    assert s.rerun_rows == 5 and s.log_rows == 5 and s.errors == 0
    content = read_rrd(rrd)
    t, _ = content.column("/world/vehicle", "Points3D:positions")
    assert list(t) == [0.0, 1.0, 2.0, 3.0, 4.0]
    _, dropped = content.column("/plots/telemetry/dropped", "Scalars:scalars")
    assert dropped[-1] == [15.0]
    assert len(read_flight_log(csv)) == 5
    assert not hub.publish(_record(100.0)) and hub.dropped == 16  # closed: dropped, not raised


def test_decimation_to_the_configured_rates(tmp_path: Path) -> None:
    csv = tmp_path / "r.csv"
    with TelemetryHub(TelemetryConfig(save=str(tmp_path / "r.rrd"), rate_hz=25.0), flight_log=csv) as hub:
        wanted = 0
        for k in range(2000):  # 2 s at 1 kHz
            wanted += hub.wants(k * DT)
            hub.publish(_record(k * DT))
    s = hub.stats()
    assert s.rerun_rows == 50 and s.log_rows == 40  # 25 Hz and 20 Hz over 2 s
    assert s.published == wanted and s.published + s.decimated == 2000
    assert s.published == len({round(k * 0.04, 6) for k in range(50)} | {round(k * 0.05, 6) for k in range(40)})
    log = read_flight_log(csv)
    assert np.allclose(np.diff(log["t_s"]), 0.05)


def test_events_are_bounded_and_counted(tmp_path: Path) -> None:
    hub = TelemetryHub(TelemetryConfig(save=str(tmp_path / "e.rrd")), autostart=False)
    accepted = sum(hub.event("fault.stale_device", f"sample {i}", "warn", float(i)) for i in range(1500))
    assert accepted == 1024 and hub.stats().events_dropped == 476
    hub.close()
    assert not hub.event("crash", "after close", EventLevel.CRITICAL)
    _, texts = read_rrd(tmp_path / "e.rrd").column("/events", "TextLog:text")
    assert len(texts) == 1024


def test_no_sinks_means_nothing_runs() -> None:
    with TelemetryHub(TelemetryConfig()) as hub:
        assert not hub.wants(0.0)
        assert not hub.publish(_record(0.0))
        assert hub.writer_pid is None and hub.web_viewer_url is None
    assert hub.stats().published == 0 and hub.stats().decimated == 1


def test_a_dead_rerun_writer_changes_nothing_in_the_flight_or_the_log(tmp_path: Path, hallway_flight: Flight) -> None:
    """SIGKILL the Rerun writer process mid-flight: the flight and its flight log go on."""
    csv = tmp_path / "k.csv"
    hub = TelemetryHub(TelemetryConfig(save=str(tmp_path / "k.rrd")), flight_log=csv)
    assert hub.wait_ready(60.0)
    pid = hub.writer_pid
    assert pid is not None

    def kill_at_half(k: int, t: float) -> None:
        if k == 5000:
            os.kill(pid, signal.SIGKILL)

    flight = fly(hub, on_tick=kill_at_half)
    hub.close()
    s = hub.stats()
    assert np.array_equal(flight.position, hallway_flight.position)
    assert not s.rerun_alive
    assert s.dropped == 0 and s.log_rows == int(flight.t[-1] // 0.05) + 1
    assert s.rerun_lost > 0  # what was sent after the kill is counted, not silently lost
    log = read_flight_log(csv)
    ticks = np.round(log["t_s"] / DT).astype(int)
    assert np.allclose(log.position[:, :2], flight.position[ticks], atol=1e-5)


def test_a_sink_that_cannot_start_is_reported_and_the_others_work(tmp_path: Path, monkeypatch) -> None:
    """``spawn`` on a machine without a display: reported in sink_errors; ``save`` still works."""
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    rrd = tmp_path / "s.rrd"
    with TelemetryHub(TelemetryConfig(spawn=True, save=str(rrd))) as hub:
        assert hub.wait_ready(60.0)
        for k in range(100):
            hub.publish(_record(k * DT))
    errors = hub.stats().sink_errors
    assert len(errors) == 1 and errors[0].startswith("spawn: no display")
    t, _ = read_rrd(rrd).column("/world/vehicle", "Points3D:positions")
    assert len(t) == 5  # 0.1 s at 50 Hz


def test_record_from_control_copies_and_round_trips() -> None:
    """Records own their arrays (the QP solver reuses its solution buffer) and survive the
    trip to the writer process unchanged."""
    from dataclasses import fields

    from companion.controller import TeleopController, VehicleSample
    from companion.maps import load_map

    m = load_map("paper_hallway")
    ctrl = TeleopController(m)
    pos, vel = np.array([1.0, 9.4, -1.5]), np.array([0.0, 1.0, 0.0])
    out = ctrl.step(np.array([0.0, 0.0, -0.04]), False, False, VehicleSample(pos, vel, 0.0))
    rec = TelemetryRecord.from_control(0.5, pos, vel, 0.0, out, engaged=True)
    assert rec.qp_status == "optimal" and rec.active.size >= 1
    assert np.array_equal(rec.active, out.filter.active)
    assert np.array_equal(rec.barrier_ids, out.filter.barrier_ids)
    u_safe = rec.u_safe.copy()
    ctrl.step(np.array([0.04, 0.0, 0.0]), False, False, VehicleSample(np.array([5.0, 1.0]), np.zeros(2), 0.0))
    assert np.array_equal(rec.u_safe, u_safe)  # a later solve did not change it
    pos[0] = 99.0
    assert rec.position[0] == 1.0
    back = TelemetryRecord.from_tuple(rec.to_tuple())
    for f in fields(TelemetryRecord):
        a, b = getattr(rec, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), f.name
        else:
            assert a == b, f.name


def test_several_sinks_at_once(tmp_path: Path) -> None:
    """save + serve (gRPC and web viewer) + connect (to the served gRPC server) together."""
    import socket
    import urllib.request

    from conftest import free_port

    grpc, web = free_port(), free_port()
    rrd = tmp_path / "multi.rrd"
    cfg = TelemetryConfig(
        save=str(rrd), serve=True, serve_grpc_port=grpc, serve_web_port=web,
        connect=(f"rerun+http://127.0.0.1:{grpc}/proxy",),
    )  # fmt: skip
    with TelemetryHub(cfg) as hub:
        assert hub.wait_ready(60.0)
        assert hub.grpc_url == f"rerun+http://127.0.0.1:{grpc}/proxy"
        assert hub.web_viewer_url is not None and hub.web_viewer_url.startswith(f"http://127.0.0.1:{web}/?url=")
        with socket.create_connection(("127.0.0.1", grpc), timeout=10.0):
            pass
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=20.0) as page:  # the viewer app
            assert page.status == 200 and b"<html" in page.read().lower()
        for k in range(200):
            hub.publish(_record(k * DT))
    s = hub.stats()
    assert s.sink_errors == () and s.rerun_rows == 10
    t, _ = read_rrd(rrd).column("/world/vehicle", "Points3D:positions")
    assert len(t) == 10
