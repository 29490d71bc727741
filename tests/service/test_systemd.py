"""The systemd units verify, and the service's exposure score stays at or under 2.0."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parents[2] / "systemd"

pytestmark = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")


def localised(unit: str, tmp_path: Path) -> Path:
    """The unit with ExecStart pointing at this environment's haptic-cbf script."""
    script = Path(sys.executable).with_name("haptic-cbf")
    text = (UNITS / unit).read_text().replace("/usr/local/bin/haptic-cbf", str(script))
    path = tmp_path / unit
    path.write_text(text)
    return path


@pytest.mark.parametrize("unit", ["haptic-cbf.service", "haptic-cbf-emulator.service"])
def test_unit_verifies(unit: str, tmp_path: Path) -> None:
    path = localised(unit, tmp_path)
    done = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(path)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip() == "", done.stderr


@pytest.mark.parametrize(("unit", "limit"), [("haptic-cbf.service", 2.0), ("haptic-cbf-emulator.service", 2.0)])
def test_exposure_score(unit: str, limit: float, tmp_path: Path) -> None:
    path = localised(unit, tmp_path)
    done = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(path)], capture_output=True, text=True, timeout=60
    )
    match = re.search(r"Overall exposure level for \S+: ([0-9.]+)", done.stdout)
    assert match, done.stdout + done.stderr
    score = float(match.group(1))
    print(f"systemd-analyze security {unit}: {score}")
    assert score <= limit


def test_service_unit_has_the_required_directives() -> None:
    text = (UNITS / "haptic-cbf.service").read_text()
    for directive in (
        "Type=notify", "WatchdogSec=", "Restart=on-failure", "StartLimitBurst=", "DynamicUser=yes",
        "ProtectSystem=strict", "NoNewPrivileges=yes", "AF_CAN", "DeviceAllow=", "StateDirectory=",
        "ConfigurationDirectory=",
    ):  # fmt: skip
        assert directive in text, directive
