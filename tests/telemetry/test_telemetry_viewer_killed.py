"""A viewer killed in the middle of a flight changes nothing in the flight."""

from __future__ import annotations

import importlib.util
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import DT, fly, free_port, read_rrd

from companion.maps import load_map
from companion.telemetry import TelemetryConfig, TelemetryHub, read_flight_log

SECONDS = 4.0
KILL_TICK = 2500


def _rerun_binary() -> Path:
    """The real viewer binary (``.venv/bin/rerun`` is a Python wrapper that forks it)."""
    spec = importlib.util.find_spec("rerun_cli")
    assert spec is not None and spec.origin is not None
    return Path(spec.origin).parent / "rerun"


def _wait_for_port(port: int, proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, "viewer exited early"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    pytest.fail(f"viewer did not listen on {port} within {timeout_s} s")


def _stats(x: np.ndarray) -> str:
    p50, p99 = np.percentile(x, 50) * 1e6, np.percentile(x, 99) * 1e6
    return f"p50 {p50:.0f} us, p99 {p99:.0f} us, max {x.max() * 1e6:.0f} us"


def _static_entities(path: Path) -> set[str]:
    if not path.exists() or path.stat().st_size == 0:
        return set()
    try:
        return set(read_rrd(path).static)
    except Exception:  # a partly written file
        return set()


def test_killing_the_viewer_mid_flight_changes_nothing(tmp_path: Path, record_property) -> None:
    reference = fly(None, seconds=SECONDS, realtime=True)

    port = free_port()
    received = tmp_path / "viewer_side.rrd"
    viewer = subprocess.Popen(
        [str(_rerun_binary()), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
         "--server-memory-limit", "64MiB", "--save", str(received)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        _wait_for_port(port, viewer)
        cfg = TelemetryConfig(connect=(f"rerun+http://127.0.0.1:{port}/proxy",), flush_timeout_s=2.0)
        hub = TelemetryHub(cfg, flight_log=tmp_path / "flight.csv")
        assert hub.wait_ready(60.0)
        # pre-flight: the viewer has the map (as an operator would check before take-off)
        hub.log_map(load_map("paper_hallway"))
        deadline = time.monotonic() + 60.0
        while "/world/map/boundary" not in _static_entities(received) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert "/world/map/boundary" in _static_entities(received), "the viewer never received the map"
        killed_at: list[float] = []

        def kill_viewer(k: int, t: float) -> None:
            if k == KILL_TICK:
                viewer.kill()
                viewer.wait(timeout=10.0)
                killed_at.append(t)

        flight = fly(hub, seconds=SECONDS, realtime=True, on_tick=kill_viewer)
        hub.close()
    finally:
        if viewer.poll() is None:
            viewer.kill()
            viewer.wait(timeout=10.0)
    assert killed_at == [KILL_TICK * DT]
    # the flight: same path, same ticks, every publish returned
    assert len(flight.t) == len(reference.t) == round(SECONDS / DT)
    assert np.array_equal(flight.position, reference.position)
    assert np.array_equal(flight.force, reference.force)
    s = hub.stats()
    assert s.dropped == 0 and s.errors == 0
    assert s.published + s.decimated == len(flight.t)
    # the flight log is complete, independent of the viewer
    assert len(read_flight_log(tmp_path / "flight.csv")) == s.log_rows == int(flight.t[-1] // 0.05) + 1
    # the viewer was connected (it had the map before take-off, asserted above); whatever
    # flight data reached it predates the kill (how much depends on the machine's load:
    # the writer process is niced and yields to the servo loop)
    content = read_rrd(received)
    rows = 0
    if "/world/vehicle" in content.temporal:
        t, _ = content.column("/world/vehicle", "Points3D:positions")
        rows = len(t)
        assert t[-1] < KILL_TICK * DT
    record_property("rows received before the kill", rows)
    print(f"viewer received {rows} vehicle rows before the kill")
    # loop timing, reported (speed is measured by benchmarks/bench_telemetry.py, not asserted)
    for name, f in (("without telemetry", reference), ("viewer killed", flight)):
        line = f"tick {_stats(f.tick_s)}; publish {_stats(f.publish_s)}"
        record_property(name, line)
        print(f"{name}: {line}")
