"""A second real client nobody here wrote — MAVProxy from PyPI — connects, lists the
parameters and reads telemetry, while the emulator runs in real time."""

from __future__ import annotations

import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import free_udp_port

from companion.maps import Map
from sim.emulator import Emulator, EmulatorConfig


def _mavproxy() -> str:
    exe = Path(sys.executable).with_name("mavproxy.py")
    if exe.exists():
        return str(exe)
    found = shutil.which("mavproxy.py")
    if found is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    return found


class Console:
    """A tool's console over pipes; lines collected by a reader thread."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            args,
            cwd=cwd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def expect(self, needle: str, timeout: float = 20.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                continue
            self.seen.append(line)
            if needle in line:
                return line
        raise AssertionError(f"{self.proc.args!r} never printed {needle!r}; output:\n" + "\n".join(self.seen[-40:]))

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)


def test_mavproxy_lists_parameters_and_reads_telemetry(hallway: Map, tmp_path: Path) -> None:
    port = free_udp_port()
    emu = Emulator(EmulatorConfig(map=hallway), listen=[f"udp://127.0.0.1:{port}"])
    emu.start()
    console = Console([_mavproxy(), f"--master=udpout:127.0.0.1:{port}", "--nowait", "--cmd=set param_ftp 0"], tmp_path)
    try:
        console.expect("Detected vehicle 1:1")
        console.send("param fetch")
        console.expect(f"Received {len(emu.params)} parameters", timeout=30.0)
        console.send("param show COM_OF_LOSS_T")
        assert "1.0" in console.expect("COM_OF_LOSS_T")
        console.send("param set COM_OF_LOSS_T 0.8")
        deadline = time.monotonic() + 10.0
        while emu.params["COM_OF_LOSS_T"] != pytest.approx(0.8) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert emu.params["COM_OF_LOSS_T"] == pytest.approx(0.8)
        console.send("status GLOBAL_POSITION_INT")
        line = console.expect("GLOBAL_POSITION_INT {")
        assert f"lat : {round((emu.config.origin[0] + 1.0 / 111194.93) * 1e7)}" in line
        assert "relative_alt : 0" in line
        console.send("status HEARTBEAT")
        line = console.expect("HEARTBEAT {")
        assert "type : 2" in line and "autopilot : 12" in line and "custom_mode : 50593792" in line
    finally:
        console.close()
        emu.close()
    assert emu.stats.rx_messages > 0


def test_pymavlink_mavlogdump_reads_live_telemetry(hallway: Map, tmp_path: Path) -> None:
    """pymavlink's own mavlogdump.py (no extra dependency) listening as PX4's udpin peers do."""
    tool = Path(sys.executable).with_name("mavlogdump.py")
    if not tool.exists():
        pytest.skip("pymavlink's mavlogdump.py is not installed next to the interpreter")
    port = free_udp_port()
    console = Console(
        [sys.executable, str(tool), "--follow", "--types", "HEARTBEAT,GLOBAL_POSITION_INT", f"udpin:127.0.0.1:{port}"],
        tmp_path,
    )
    emu = Emulator(EmulatorConfig(map=hallway), connect=[f"udp://127.0.0.1:{port}"])
    emu.start()
    try:
        hb = console.expect("HEARTBEAT {")
        assert "type : 2" in hb and "autopilot : 12" in hb
        gp = console.expect("GLOBAL_POSITION_INT {")
        rel = re.search(r"relative_alt : (-?\d+)", gp)
        assert rel is not None and abs(int(rel.group(1))) < 100  # on the ground (mm, the estimate's noise)
    finally:
        emu.close()
        console.close()
