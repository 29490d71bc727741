"""``serve``: the web viewer page loads in a real headless Chromium and shows the flight.

Needs Debian's ``chromium`` (apt-get install chromium) and Playwright from PyPI, driven
with ``executable_path`` (never ``playwright install``). The 0.41 web viewer runs there
on WebGL2 through SwiftShader. The test polls screenshots for up to 90 s until the
vehicle's marker colour (hub.VEHICLE_COLOR, magenta) and the targets' green appear in the
map view; costs 12-17 s of both cores.
"""

from __future__ import annotations

import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import fly, free_port

from companion.telemetry import TelemetryConfig, TelemetryHub
from companion.telemetry.hub import VEHICLE_COLOR

CHROMIUM = os.environ.get("HAPTIC_CBF_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
POLL_S = 90.0


def _marker_pixels(png: bytes) -> tuple[int, int]:
    """(vehicle-coloured, target-green) pixel counts in the map view (left 60 %, top 75 %)."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    h, w, _ = img.shape
    view = img[: int(0.75 * h), : int(0.6 * w)]
    r, g, b = view[..., 0], view[..., 1], view[..., 2]
    vr, vg, vb = VEHICLE_COLOR
    vehicle = (np.abs(r - vr) < 50) & (np.abs(g - vg) < 70) & (np.abs(b - vb) < 50)
    green = (g > 140) & (r < 110) & (b < 110) & (g - r > 60)
    return int(vehicle.sum()), int(green.sum())


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)")
def test_served_web_viewer_shows_the_flight(tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api")
    cfg = TelemetryConfig(serve=True, serve_grpc_port=free_port(), serve_web_port=free_port(), rate_hz=50.0)
    with TelemetryHub(cfg) as hub:
        assert hub.wait_ready(60.0), hub.stats()
        url = hub.web_viewer_url
        assert url is not None and url.startswith("http://127.0.0.1:")
        fly(hub, seconds=6.0)
        found: tuple[int, int] = (0, 0)
        shot = tmp_path / "web_viewer.png"
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=CHROMIUM,
                headless=True,
                args=[
                    "--no-sandbox",
                    "--enable-unsafe-swiftshader",
                    "--use-angle=swiftshader",
                    "--ignore-gpu-blocklist",
                ],
                timeout=60_000,
            )
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(url, timeout=60_000)
                deadline = time.monotonic() + POLL_S
                while time.monotonic() < deadline:
                    png = page.screenshot(path=str(shot))
                    found = _marker_pixels(png)
                    if found[0] >= 30 and found[1] >= 100:
                        break
                    time.sleep(1.0)
            finally:
                browser.close()
        print(f"screenshot {shot}: vehicle pixels {found[0]}, target pixels {found[1]}")
        assert found[0] >= 30, f"the vehicle marker never appeared in {POLL_S:g} s (see {shot})"
        assert found[1] >= 100, f"the targets never appeared (see {shot})"
        assert hub.stats().dropped == 0
