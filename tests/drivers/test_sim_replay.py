"""The ``sim`` backend's physics and operators, and replay of a recorded device log."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

from drivers.base import ZERO, DeviceState
from drivers.devicelog import DeviceLogWriter, read_device_log
from drivers.errors import DeviceConfigError
from drivers.sim import (
    HandAction,
    IdleOperator,
    Operator,
    PaperSprings,
    ReplayOperator,
    ScriptedOperator,
    ScriptStep,
    SimDevice,
    StylusState,
)

FAST = {"ramp_time": 0.0, "max_force_rate": 1e6, "watchdog_timeout": 10.0}

SCRIPT = [
    ScriptStep(0.15, target=(0.03, 0.0, -0.02)),
    ScriptStep(0.10, target=(0.03, 0.0, -0.02), buttons=1),
    ScriptStep(0.15, force=(0.0, 0.5, 0.0), buttons=2),
    ScriptStep(0.10),
]


def _record(path: Path, n: int) -> list[DeviceState]:
    op = ScriptedOperator(SCRIPT)
    dev = SimDevice(realtime=False, operator=op, safety=FAST)
    with DeviceLogWriter(path, backend="sim") as log, dev:
        dev.recorder = log
        states = []
        for i in range(n):
            dev.command_force((0.0, 0.0, -0.3) if i > 200 else ZERO)
            states.append(dev.read())
    return states


def test_operators_implement_the_protocol() -> None:
    for op in (IdleOperator(), ScriptedOperator(SCRIPT)):
        assert isinstance(op, Operator)
    with pytest.raises(DeviceConfigError):
        SimDevice(realtime=False, operator=object())  # type: ignore[arg-type]


def test_centring_spring_returns_the_stylus() -> None:
    with SimDevice(realtime=False, start_position=(0.05, 0.0, -0.03)) as dev:
        for _ in range(3000):
            s = dev.read()
        assert abs(s.position[0]) < 0.005 and abs(s.position[2]) < 0.005


def test_plane_spring_holds_the_horizontal_plane_against_the_hand() -> None:
    springs = PaperSprings(plane_stiffness=300.0, plane_height=0.0)
    op = ScriptedOperator([ScriptStep(5.0, force=(0.0, 1.5, 0.0))])
    with SimDevice(realtime=False, operator=op, springs=springs) as dev:
        for _ in range(2000):
            s = dev.read()
        # 1.5 N up against 300 N/m: y settles at 5 mm, far less than with the centring spring
        assert s.position[1] == pytest.approx(1.5 / 300.0, rel=0.05)
    with SimDevice(realtime=False, operator=ScriptedOperator([ScriptStep(5.0, force=(0.0, 1.5, 0.0))]),
                   springs=None) as free:
        for _ in range(2000):
            s = free.read()
        assert s.position[1] == pytest.approx(0.06)  # nothing holds it: the workspace stop


def test_rendered_force_pushes_against_the_hand() -> None:
    hand = ScriptedOperator([ScriptStep(10.0, target=(0.04, 0.0, 0.0))])
    with SimDevice(realtime=False, operator=hand, springs=None, safety=FAST) as dev:
        for _ in range(1500):
            dev.command_force(ZERO)
            free = dev.read().position[0]
        for _ in range(1500):
            dev.command_force((-1.6, 0.0, 0.0))
            pushed = dev.read().position[0]
    # hand stiffness 80 N/m: 1.6 N of feedback moves the settled stylus back by 2 cm
    assert free == pytest.approx(0.04, abs=1e-3)
    assert free - pushed == pytest.approx(1.6 / 80.0, abs=1e-3)


def test_buttons_come_from_the_operator() -> None:
    with SimDevice(realtime=False, operator=ScriptedOperator(SCRIPT)) as dev:
        buttons = {dev.read().buttons for _ in range(500)}
    assert buttons == {0, 1, 2}


def test_recorded_log_reads_back_identically(tmp_path: Path) -> None:
    path = tmp_path / "session.jsonl"
    states = _record(path, 400)
    log = read_device_log(path)
    assert log.backend == "sim"
    assert log.states == states
    assert len(log.commands) == 400
    assert log.commands[300].command == (0.0, 0.0, -0.3)


def test_replay_of_a_recorded_log_gives_the_same_states(tmp_path: Path) -> None:
    path = tmp_path / "session.jsonl"
    recorded = _record(path, 500)
    assert len({s.position for s in recorded}) > 100  # the script really moved the stylus
    with SimDevice(realtime=False, replay=path) as dev:
        replayed = [dev.read() for _ in recorded]
    for a, b in zip(recorded, replayed, strict=True):
        assert (a.position, a.velocity, a.buttons, a.seq) == (b.position, b.velocity,
                                                              b.buttons, b.seq)
        assert a.timestamp == pytest.approx(b.timestamp)
    op = ReplayOperator(path)
    assert not op.finished


def test_replay_operator_reset_restarts(tmp_path: Path) -> None:
    path = tmp_path / "s.jsonl"
    recorded = _record(path, 20)
    op = ReplayOperator(path)
    st = StylusState(0.0, ZERO, ZERO, ZERO)
    first = [op.act(st) for _ in range(20)]
    assert op.finished
    op.reset()
    assert op.act(st) == first[0] == HandAction(buttons=recorded[0].buttons,
                                                position=recorded[0].position,
                                                velocity=recorded[0].velocity)


def test_bad_logs_are_config_errors_naming_the_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps({"format": "haptic-cbf-device-log", "version": 1}) + "\n"
                    + json.dumps({"kind": "state", "t": 0.0}) + "\n")
    with pytest.raises(DeviceConfigError, match=r"bad\.jsonl:2"):
        read_device_log(path)
    other = tmp_path / "other.jsonl"
    other.write_text('{"format": "something-else"}\n')
    with pytest.raises(DeviceConfigError, match="not a haptic-cbf-device-log"):
        read_device_log(other)
    with pytest.raises(DeviceConfigError, match="no states"):
        ReplayOperator(read_device_log(_empty(tmp_path)))


def _empty(tmp_path: Path) -> Path:
    p = tmp_path / "empty.jsonl"
    DeviceLogWriter(p).close()
    return p


def test_realtime_mode_follows_the_wall_clock() -> None:
    """Real time is the default (the service and the demo)."""
    with SimDevice(rate_hz=500.0) as dev:
        states = [dev.read(timeout=1.0) for _ in range(20)]
    gaps = [b.timestamp - a.timestamp for a, b in itertools.pairwise(states)]
    assert all(g >= 1.0 / 500.0 - 1e-9 for g in gaps)  # never faster than the device rate
