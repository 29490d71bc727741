"""A simulated flight saved to .rrd (and the flight log) is read back with Rerun's own
reader and holds every entity with plausible values."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from conftest import DT, Flight, RrdContent, fly, read_rrd

from companion.cbf import CBFFilter
from companion.telemetry import TelemetryConfig, TelemetryHub, TelemetryStats, read_flight_log
from companion.telemetry.hub import SERIES, _part


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[Flight, TelemetryStats, RrdContent, Path]:
    tmp = tmp_path_factory.mktemp("rrd")
    rrd, csv = tmp / "flight.rrd", tmp / "flight.csv"
    with TelemetryHub(TelemetryConfig(save=str(rrd)), flight_log=csv) as hub:
        flight = fly(hub)
    return flight, hub.stats(), read_rrd(rrd), csv


def test_telemetry_changes_nothing_in_the_flight(saved, hallway_flight: Flight) -> None:
    flight, stats, _, _ = saved
    assert np.array_equal(flight.position, hallway_flight.position)
    assert np.array_equal(flight.force, hallway_flight.force)
    assert stats.dropped == 0 and stats.errors == 0 and stats.rerun_lost == 0
    assert stats.sink_errors == ()


def test_every_entity_is_there(saved) -> None:
    flight, _, content, _ = saved
    static = {
        "/world",
        "/world/map/boundary",
        "/world/map/rectangles",
        "/world/map/zero_sets",
        "/world/map/targets",
        "/world/map/start",
        "/world/map/info",
        "/world/vehicle",
        "/world/vehicle/arrows",
    }
    temporal = {
        "/world/vehicle",
        "/world/vehicle/arrows",
        "/world/trail",
        "/world/map/active",
        "/status",
        "/events",
        *(f"/{path}" for path in SERIES),
        *(f"/plots/barriers/{_part(n)}" for n in flight.names),
        *(f"/plots/active/{_part(n)}" for n in flight.names),
    }
    assert static <= set(content.static), static - set(content.static)
    assert temporal <= set(content.temporal), temporal - set(content.temporal)
    assert content.blueprints >= 1
    targets = content.static["/world/map/targets"]
    assert targets["Points3D:labels"][0] == ["1", "2", "3", "4", "5"]
    assert len(content.static["/world/map/rectangles"]["LineStrips3D:strips"][0]) == 3
    # one zero set per barrier: 4 boundary walls + 3 super-ellipses
    assert len(content.static["/world/map/zero_sets"]["LineStrips3D:strips"][0]) == len(flight.names) == 7


def test_vehicle_path_is_the_flown_path_at_50_hz_and_inside_the_map(saved) -> None:
    flight, stats, content, _ = saved
    t, positions = content.column("/world/vehicle", "Points3D:positions")
    assert len(t) == stats.rerun_rows == int(flight.t[-1] // 0.02) + 1
    assert np.allclose(np.diff(t), 0.02, atol=DT / 2)
    pos = np.array([p[0] for p in positions])  # type: ignore[index]
    ticks = np.round(t / DT).astype(int)
    assert np.allclose(pos[:, :2], flight.position[ticks], atol=1e-4)
    assert np.allclose(pos[:, 2], -flight.map.altitude_m)
    b = flight.map.boundary
    assert b is not None
    r = flight.map.vehicle_radius_m
    assert np.all((pos[:, 0] >= b.north_min + r - 1e-3) & (pos[:, 0] <= b.north_max - r + 1e-3))
    assert np.all((pos[:, 1] >= b.east_min + r - 1e-3) & (pos[:, 1] <= b.east_max - r + 1e-3))
    assert min(flight.map.clearance(p) for p in pos[:, :2]) >= r - 1e-3
    assert np.ptp(pos[:, 0]) > 5.0 and np.ptp(pos[:, 1]) > 2.0  # it really flew


def test_force_is_zero_where_the_command_was_safe(saved) -> None:
    _, _, content, _ = saved
    tf, forces = content.column("/plots/force/world", "Scalars:scalars")
    tu, accel = content.column("/plots/accel/u", "Scalars:scalars")
    assert np.array_equal(tf, tu)
    F = np.array(forces, dtype=float)
    u = np.array(accel, dtype=float)  # u_ref north, east, u_safe north, east
    safe = np.all(np.isclose(u[:, :2], u[:, 2:], atol=1e-9), axis=1)
    assert safe.sum() > 50 and (~safe).sum() > 50
    assert np.all(F[safe] == 0.0)
    assert np.all(F[~safe, 2] > 0.0)
    assert np.allclose(F[:, 2], np.hypot(F[:, 0], F[:, 1]))
    assert np.all(F[:, 2] <= 3.3 + 1e-9)  # the device maximum
    # F = K_f (u_safe - u_ref) below saturation
    unsat = (~safe) & (F[:, 2] < 3.2)
    assert np.allclose(F[unsat, :2], 1.5 * (u[unsat, 2:] - u[unsat, :2]), atol=1e-9)


def test_barrier_values_are_the_filters(saved) -> None:
    flight, _, content, _ = saved
    f = CBFFilter(flight.map)
    for bid, name in enumerate(flight.names):
        t, values = content.column(f"/plots/barriers/{_part(name)}", "Scalars:scalars")
        ticks = np.round(t / DT).astype(int)
        for k in (0, len(t) // 2, len(t) - 1):
            expected = f.barrier_values(flight.position[ticks[k]])[bid]
            assert values[k] == pytest.approx([expected], rel=1e-9, abs=1e-9)
        _, flags = content.column(f"/plots/active/{_part(name)}", "Scalars:scalars")
        assert {v[0] for v in flags} <= {0.0, 1.0}  # type: ignore[index]
    _, mins = content.column("/plots/barriers/min", "Scalars:scalars")
    assert min(v[0] for v in mins) >= -1e-6  # type: ignore[index]
    active_any = sum(
        v[0]  # type: ignore[index]
        for name in flight.names
        for v in content.column(f"/plots/active/{_part(name)}", "Scalars:scalars")[1]
    )
    assert active_any > 0


def test_events_status_and_state(saved) -> None:
    _, _, content, _ = saved
    _, texts = content.column("/events", "TextLog:text")
    _, levels = content.column("/events", "TextLog:level")
    texts = [str(s[0]) for s in texts]  # type: ignore[index]
    assert any(s.startswith("[engage]") for s in texts)
    assert "[target_reached] target 1" in texts
    assert {lv[0] for lv in levels} <= {"DEBUG", "INFO", "WARN", "ERROR", "CRITICAL"}  # type: ignore[index]
    _, status = content.column("/status", "TextDocument:text")
    assert "condition **CBF**" in str(status[-1]) and "mode **both**" in str(status[-1])
    _, flags = content.column("/plots/state/flags", "Scalars:scalars")
    last = flags[-1]
    assert last == [1.0, 1.0, 1.0, 0.0]  # link ok, device ok, engaged, no contact
    _, qp = content.column("/plots/qp/status_code", "Scalars:scalars")
    assert {v[0] for v in qp} <= {0.0, 1.0} and {v[0] for v in qp} == {0.0, 1.0}  # type: ignore[index]


def test_flight_log_holds_the_papers_quantities_at_20_hz(saved) -> None:
    flight, stats, _, csv = saved
    log = read_flight_log(csv)
    assert len(log) == stats.log_rows == int(flight.t[-1] // 0.05) + 1
    assert np.allclose(np.diff(log["t_s"]), 0.05, atol=DT / 2)
    ticks = np.round(log["t_s"] / DT).astype(int)
    assert np.allclose(log.position[:, :2], flight.position[ticks], atol=1e-5)
    force = np.column_stack((log["force_north_n"], log["force_east_n"]))
    assert np.allclose(force, flight.force[ticks], atol=1e-5)
    safe = flight.safe[ticks]
    assert np.all(force[safe] == 0.0) and np.any(force[~safe] != 0.0)
    assert set(log.labels["condition"]) == {"CBF"} and set(log.labels["mode"]) == {"both"}
    assert np.all(log["min_barrier"] >= -1e-6)
    assert set(np.unique(log["contact"])) <= {0.0, 1.0}


def test_a_range_scan_is_drawn_on_the_map_view(tmp_path: Path) -> None:
    """Issue 13: the scan's returns and its barrier discs (virtual ones apart) in the .rrd."""
    from companion.maps import load_map

    rrd = tmp_path / "scan.rrd"
    hallway = load_map("paper_hallway")
    returns = np.array([[2.0, 1.0], [2.0, 1.2], [2.1, 1.4]])
    discs = np.array([[2.0, 1.0, 0.05], [2.0, 1.2, 0.05], [3.0, 1.0, 0.04]])  # the last one virtual
    with TelemetryHub(TelemetryConfig(save=str(rrd))) as hub:
        hub.log_map(hallway, [])
        for k in range(3):
            hub.log_scan(10.0 + 0.1 * k, returns + 0.01 * k, discs, 1)
            hub.wait_ready()
            time.sleep(0.2)  # one scan per writer step (the hub keeps the latest only)
    assert hub.scans_logged == 3
    content = read_rrd(rrd)
    t, points = content.column("/world/scan/returns", "Points3D:positions")
    assert len(t) == 3 and np.all(np.diff(t) > 0)
    last = np.asarray(points[-1]).reshape(-1, 3)
    np.testing.assert_allclose(last[:, :2], returns + 0.02, atol=1e-6)
    np.testing.assert_allclose(last[:, 2], -hallway.altitude_m)
    _, strips = content.column("/world/scan/barriers", "LineStrips3D:strips")
    assert len(strips[-1]) == 2  # the two real discs
    _, unknown = content.column("/world/scan/unknown", "LineStrips3D:strips")
    assert len(unknown[-1]) == 1


def test_the_drawn_box_zero_set_follows_the_configured_barrier(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """With ``rectangle_barrier = "distance"`` the map shows that barrier's zero set (the box
    grown by r, corners rounded), not the paper's super-ellipse."""
    from companion.barriers import rectangle_zero_set
    from companion.maps import load_map
    from companion.params import CBFParams, CoreParams
    from companion.telemetry.hub import RerunWriter

    m = load_map("long_box")
    box = m.rectangles[0]
    r = m.vehicle_radius_m
    drawn = {}
    for form in ("super_ellipse", "distance"):
        names = CBFFilter(m, CoreParams(cbf=CBFParams(rectangle_barrier=form))).names
        writer = RerunWriter(TelemetryConfig(save=str(tmp_path / f"{form}.rrd")))
        try:
            writer.log_map(m, names, rectangle_barrier=form)
            strips = list(writer._outlines.values())
        finally:
            writer.close(2.0)
        assert len(strips) == len(names) == 5  # 4 boundary walls + the box
        drawn[form] = strips[-1]
        want = rectangle_zero_set(box.center, box.size, box.yaw, r, 120, form=form)
        assert np.allclose(drawn[form][:, :2], want)
    # the end of the box, on its axis: both reach the grown face (b = 0 in the middle of a side)
    south = box.center[0] - box.size[0] / 2 - r
    for form in drawn:
        assert drawn[form][:, 0].min() == pytest.approx(south, abs=0.01)
    # towards a corner they part: the super-ellipse cuts inside the rounded corner
    corner = np.array((box.center[0] - box.size[0] / 2, box.center[1] - box.size[1] / 2))
    gap = {f: np.min(np.hypot(*(drawn[f][:, :2] - corner).T)) for f in drawn}
    assert gap["distance"] == pytest.approx(r, abs=0.01)
    assert gap["super_ellipse"] < r - 0.01
