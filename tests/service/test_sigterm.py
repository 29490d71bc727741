"""``haptic-cbf run`` as a process: SIGTERM -> zero force, hold, exit 0 within a few seconds."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from companion.service.demo import free_udp_port


def test_sigterm_holds_and_exits_zero(hallway, tmp_path: Path) -> None:
    from sim import Emulator, EmulatorConfig
    from sim.autopilot import MODE_NAMES

    port = free_udp_port()
    config = tmp_path / "config.toml"
    config.write_text(
        f"""
map = "paper_hallway"
[control]
auto_engage = true
[vehicle]
url = "udpout://127.0.0.1:{port}"
connect_timeout_s = 20.0
[device]
backend = "sim"
"""
    )
    emulator = Emulator(EmulatorConfig(map=hallway, fixed_altitude=True, airborne=True), listen=[f"udp://127.0.0.1:{port}"])
    emulator.start()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion.cli", "run", "--config", str(config), "--log-level", "info"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            with emulator.lock:
                mode = MODE_NAMES.get(emulator.autopilot.mode)
            if mode == "Offboard":
                break
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            time.sleep(0.1)
        assert mode == "Offboard", "the service never took the vehicle into offboard"
        time.sleep(1.0)
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=10.0)
        took = time.monotonic() - sent
        output = proc.stdout.read() if proc.stdout else ""
        # 0.3 s later: well before PX4's offboard-loss failsafe (COM_OF_LOSS_T = 1 s after the
        # last setpoint) could act, so Hold here means the service stopped offboard itself
        time.sleep(0.3)
        with emulator.lock:
            mode_after = MODE_NAMES.get(emulator.autopilot.mode)
    finally:
        if proc.poll() is None:
            proc.kill()
        emulator.stop()
        emulator.close()
    print(f"SIGTERM to exit: {took:.2f} s")
    assert code == 0, output
    assert took < 5.0
    assert mode_after == "Hold", output  # the service stopped offboard itself: no failsafe needed
    assert "offboard stopped" in output
