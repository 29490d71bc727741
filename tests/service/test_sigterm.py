"""``haptic-cbf run`` as a process: SIGTERM or SIGINT -> zero force, the vehicle holding, exit 0."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion.service.demo import free_udp_port

HOLDING = {"px4": {"Hold"}, "ardupilot": {"BRAKE"}}
FLYING = {"px4": "Offboard", "ardupilot": "GUIDED"}


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_leaves_the_vehicle_holding_and_exits_zero(hallway, tmp_path: Path, autopilot: str, sig) -> None:  # type: ignore[no-untyped-def]
    from sim import Emulator, EmulatorConfig

    port = free_udp_port()
    config = tmp_path / "config.toml"
    config.write_text(
        f"""
map = "paper_hallway"
[control]
auto_engage = true
[vehicle]
url = "udpin://127.0.0.1:{port}"
connect_timeout_s = 20.0
estimator_settle_s = 0.2
[placement]
mode = "local"
north_m = -1.0
east_m = -1.0
state_file = "{tmp_path / "placement.json"}"
[device]
backend = "sim"
"""
    )
    warm = {"warmup_s": 0.5} if autopilot == "ardupilot" else {}
    emulator = Emulator(
        EmulatorConfig(map=hallway, fixed_altitude=True, airborne=True, autopilot=autopilot, **warm),
        connect=[f"udp://127.0.0.1:{port}"],
    )
    emulator.start()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "run", "--config", str(config), "--log-level", "info"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True,
    )  # fmt: skip
    lines: list[str] = []
    assert proc.stdout is not None
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
    reader.start()
    try:
        deadline = time.monotonic() + 60.0
        mode = ""
        while time.monotonic() < deadline:
            with emulator.lock:
                mode = emulator.autopilot.mode_name
            # an airborne ArduPilot boots in GUIDED: the service's own word says it has the vehicle
            if mode == FLYING[autopilot] and any("the operator flies" in line for line in lines):
                break
            assert proc.poll() is None, "".join(lines)
            time.sleep(0.1)
        assert mode == FLYING[autopilot], "the service never took the vehicle into offboard:\n" + "".join(lines)
        time.sleep(1.0)
        sent = time.monotonic()
        proc.send_signal(sig)
        held_after = None
        while time.monotonic() - sent < 5.0 and held_after is None:
            with emulator.lock:
                if emulator.autopilot.mode_name in HOLDING[autopilot]:
                    held_after = time.monotonic() - sent
            time.sleep(0.01)
        try:
            code = proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGQUIT)  # the service dumps every thread's stack
            time.sleep(1.0)
            proc.kill()
            reader.join(2.0)
            pytest.fail("the service did not exit within 10 s of the signal:\n" + "".join(lines))
        took = time.monotonic() - sent
        reader.join(5.0)
        output = "".join(lines)
        with emulator.lock:
            mode_after = emulator.autopilot.mode_name
    finally:
        if proc.poll() is None:
            proc.kill()
        emulator.stop()
        emulator.close()
    print(f"{sig.name} to holding: {held_after} s, to exit: {took:.2f} s")
    assert code == 0, output
    assert took < 8.0
    # holding well before the offboard-loss failsafe (COM_OF_LOSS_T / GUID_TIMEOUT after the
    # last setpoint) could act: the service left offboard itself
    assert held_after is not None and held_after < 2.0, output
    assert mode_after in HOLDING[autopilot], output
    assert "stopping: vehicle" in output
