"""``haptic-cbf replay FILE``: a flight log or .rrd sent to a viewer (here: saved to .rrd)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import fly, read_rrd

from companion.cli import main
from companion.telemetry import TelemetryConfig, TelemetryHub, read_flight_log


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("replay")
    rrd, csv = tmp / "flight.rrd", tmp / "flight.csv"
    with TelemetryHub(TelemetryConfig(save=str(rrd)), flight_log=csv) as hub:
        fly(hub, seconds=3.0)
    return rrd, csv


def test_replay_a_flight_log(recorded: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, csv = recorded
    out = tmp_path / "from_csv.rrd"
    assert main(["replay", str(csv), "--rerun", "save", str(out), "--map", "paper_hallway"]) == 0
    assert "replayed" in capsys.readouterr().out
    log = read_flight_log(csv)
    content = read_rrd(out)
    t, positions = content.column("/world/vehicle", "Points3D:positions")
    assert np.allclose(t, log["t_s"] - log["t_s"][0], atol=1e-6)
    pos = np.array([p[0] for p in positions])  # type: ignore[index]
    assert np.allclose(pos, log.position, atol=1e-4)
    _, forces = content.column("/plots/force/world", "Scalars:scalars")
    F = np.array(forces, dtype=float)
    assert np.allclose(F[:, 0], log["force_north_n"]) and np.allclose(F[:, 1], log["force_east_n"])
    _, mins = content.column("/plots/barriers/min", "Scalars:scalars")
    assert len(mins) == np.isfinite(log["min_barrier"]).sum()
    assert {"/world/map/boundary", "/world/map/targets", "/world/map/zero_sets"} <= set(content.static)
    assert content.blueprints >= 1


def test_replay_an_rrd(recorded: tuple[Path, Path], tmp_path: Path) -> None:
    rrd, _ = recorded
    out = tmp_path / "from_rrd.rrd"
    assert main(["replay", str(rrd), "--rerun", "save", str(out)]) == 0
    original, copy = read_rrd(rrd), read_rrd(out)
    assert set(original.temporal) <= set(copy.temporal)
    assert set(original.static) <= set(copy.static)
    t0, p0 = original.column("/world/vehicle", "Points3D:positions")
    t1, p1 = copy.column("/world/vehicle", "Points3D:positions")
    assert np.array_equal(t0, t1) and p0 == p1


def test_replay_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(tmp_path / "missing.csv"), "--rerun", "save", str(tmp_path / "x.rrd")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["replay", str(bad), "--rerun", "save", str(tmp_path / "y.rrd")]) == 2
    assert "not a haptic-cbf flight log" in capsys.readouterr().err
    assert main(["replay", str(bad), "--rerun", "off"]) == 2
    assert main(["replay", str(bad), "--rerun", "bogus"]) == 2
