"""``haptic-cbf emulator`` as a process: serves, answers, stops cleanly on SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import M, MavClient, acks, free_udp_port, wait_until

from sim.cli import register


def start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "emulator", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(proc: subprocess.Popen[str], sig: int) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=5)
        raise AssertionError("emulator did not stop on the signal") from None
    return proc.returncode, err


def hello(c: MavClient, timeout: float = 20.0) -> bool:
    """Say HEARTBEAT every 0.5 s until the emulator's heartbeat comes back."""
    for _ in range(round(timeout / 0.5)):
        c.heartbeat()
        if wait_until([c], lambda: bool(c.of_type("HEARTBEAT")), timeout=0.5):
            return True
    return False


def test_subcommand_is_registered() -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["emulator", "--map", "paper_hallway", "--listen", "udp://127.0.0.1:14540"])
    assert args.listen == ["udp://127.0.0.1:14540"] and callable(args.func)


def test_haptic_cbf_exposes_the_emulator_subcommand() -> None:
    try:
        from companion.cli import build_parser

        parser = build_parser()
    except ModuleNotFoundError as exc:  # another package's subcommand module is not there yet
        if exc.name and exc.name.startswith("sim"):
            raise
        pytest.skip(f"companion.cli cannot load {exc.name} (not part of sim)")
    args = parser.parse_args(["emulator", "--map", "paper_hallway", "--connect", "udp://127.0.0.1:14540"])
    assert args.connect == ["udp://127.0.0.1:14540"] and callable(args.func)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_listen_serves_and_stops_on_signal(sig: int, tmp_path: Path) -> None:
    port = free_udp_port()
    record = tmp_path / "truth.csv"
    proc = start("--map", "paper_hallway", "--listen", f"udp://127.0.0.1:{port}", "--record", str(record))
    c = MavClient(("127.0.0.1", port))
    try:
        assert hello(c)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert wait_until([c], lambda: bool(acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)), timeout=5.0)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM) == [0]
    finally:
        code, err = finish(proc, sig)
        c.close()
    assert code == 0, err
    assert "stopped after" in err
    header = record.read_text().splitlines()[0]
    assert header.startswith("t,north,east,down")


def test_connect_sends_to_a_listening_client() -> None:
    c = MavClient(None)
    proc = start("--map", "pillar_room", "--connect", f"udp://127.0.0.1:{c.port}", "--param", "COM_OF_LOSS_T=0.7")
    try:
        assert wait_until([c], lambda: bool(c.of_type("HEARTBEAT")), timeout=20.0)
        c.send(c.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
        assert wait_until([c], lambda: bool(c.of_type("PARAM_VALUE")), timeout=5.0)
        assert c.of_type("PARAM_VALUE")[-1].param_value == pytest.approx(0.7)
    finally:
        code, err = finish(proc, signal.SIGINT)
        c.close()
    assert code == 0, err


def test_bad_arguments_exit_with_an_error() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sim.cli", "emulator", "--map", "paper_hallway"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "--listen or --connect" in proc.stderr
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim.cli",
            "emulator",
            "--listen",
            "udp://127.0.0.1:1",
            "--param",
            "COM_OBL_RC_ACT=9",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "COM_OBL_RC_ACT" in proc.stderr


def test_ardupilot_flavour_from_the_command_line() -> None:
    """``--autopilot ardupilot``: ArduCopter's HEARTBEAT, its parameter names, nothing
    streamed but HEARTBEAT until asked; ``--warmup`` and ``--param`` in its names."""
    c = MavClient(None)
    proc = start("--autopilot", "ardupilot", "--warmup", "1", "--param", "GUID_TIMEOUT=0.5", "--seed", "3",
                 "--boot", "1,1,90", "--connect", f"udp://127.0.0.1:{c.port}")  # fmt: skip
    try:
        assert wait_until([c], lambda: bool(c.of_type("HEARTBEAT")), timeout=20.0)
        hb = c.of_type("HEARTBEAT")[-1]
        assert (hb.autopilot, hb.custom_mode) == (M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
        c.send(c.mav.param_request_read_encode(1, 1, b"GUID_TIMEOUT", -1))
        assert wait_until([c], lambda: bool(c.of_type("PARAM_VALUE")), timeout=5.0)
        pv = c.of_type("PARAM_VALUE")[-1]
        assert (pv.param_value, pv.param_type) == (pytest.approx(0.5), M.MAV_PARAM_TYPE_REAL32)
        assert {m.get_type() for m in c.received} <= {"HEARTBEAT", "STATUSTEXT", "PARAM_VALUE"}
    finally:
        code, err = finish(proc, signal.SIGINT)
        c.close()
    assert code == 0, err
    assert "ardupilot" in err


def test_bad_flavour_arguments_exit_with_an_error() -> None:
    for extra in (["--autopilot", "inav"], ["--estimator", "rtk"], ["--boot", "1"]):
        proc = subprocess.run(
            [sys.executable, "-m", "sim.cli", "emulator", "--listen", "udp://127.0.0.1:1", *extra],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 2, extra
