"""``haptic-cbf identify``: fly velocity steps and identify the autopilot's velocity loop.

The CBF's prediction and its safe command need the closed velocity loop as the service
sees it through MAVLink (:mod:`companion.vehicle_model`): a first-order lag ``tau`` behind
a dead time ``delay``. This flies the step programme :data:`STEPS` through the real
service (take-off, offboard, the same setpoint path, every fail-safe) in the open-field map,
with a scripted hand that holds the stylus exactly where each step's velocity is
commanded (condition N, feedback mode: the setpoints are the commands), records every
telemetry sample and every setpoint sent, fits each axis
(:func:`~companion.vehicle_model.fit_velocity_response`) and prints the model for
``[vehicle] velocity_tau_s`` / ``velocity_delay_s``.

It needs open space: the steps fly up to 8 m from where the vehicle is engaged. ``--csv``
fits a recorded flight instead (columns t, sp_n, sp_e, vn, ve, as this tool writes them).
"""

from __future__ import annotations

import asyncio
import csv
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.controller import CommandMode
from companion.feedback import Condition
from companion.maps import load_map
from companion.service.config import ServiceConfig
from companion.vehicle_model import VelocityFit, fit_velocity_response

__all__ = ["STEPS", "IdentifyResult", "StepHand", "fit_recording", "run_identify"]

#: (seconds, north m/s, east m/s) in the map frame (the vehicle's heading at engagement is
#: north). The 2 m/s steps are sideways: a Touch's forward travel (~35 mm) allows ~1.25 m/s.
STEPS: tuple[tuple[float, float, float], ...] = (
    (3.0, 0.0, 0.0), (4.0, 1.0, 0.0), (4.0, 0.0, 0.0), (4.0, -1.0, 0.0), (4.0, 0.0, 0.0),
    (4.0, 0.0, 1.0), (4.0, 0.0, 0.0), (4.0, 0.0, -1.0), (4.0, 0.0, 0.0),
    (3.0, 0.0, 2.0), (4.0, 0.0, 0.0), (3.0, 0.0, -2.0), (4.0, 0.0, 0.0),
)  # fmt: skip


class StepHand:
    """A hand that puts the stylus exactly (kinematically) where the current step's velocity
    is commanded by the rate-control mapping; centred until the service flies."""

    def __init__(
        self, steps: tuple[tuple[float, float, float], ...], dead_zone_m: float, gain_m_per_mps: float
    ) -> None:
        self.steps = steps
        self.dead_zone_m = dead_zone_m
        self.gain = gain_m_per_mps
        self.started: float | None = None  #: device time (s) the programme started
        self.flying = False

    def reset(self) -> None:
        self.started = None

    def command_at(self, t: float) -> tuple[float, float]:
        """The (north, east) m/s commanded ``t`` s into the programme ((0, 0) after it)."""
        for duration, north, east in self.steps:
            if t < duration:
                return north, east
            t -= duration
        return 0.0, 0.0

    @property
    def duration_s(self) -> float:
        return sum(d for d, _, _ in self.steps)

    def act(self, state: Any) -> Any:
        from drivers.sim import HandAction

        if not self.flying:
            self.started = None
            return HandAction(position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0))
        if self.started is None:
            self.started = state.t
        north, east = self.command_at(state.t - self.started)
        speed = math.hypot(north, east)
        if speed == 0.0:
            return HandAction(position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0))
        travel = self.dead_zone_m + self.gain * speed
        # device frame: x right (east when facing north), z towards the operator (-forward)
        return HandAction(position=(travel * east / speed, 0.0, -travel * north / speed), velocity=(0.0, 0.0, 0.0))


@dataclass
class IdentifyResult:
    """The fits per axis and the recording (columns t, sp_n, sp_e, vn, ve; map frame)."""

    north: VelocityFit
    east: VelocityFit
    recording: np.ndarray
    report: Any = None

    def summary(self) -> str:
        lines = []
        for name, fit in (("north", self.north), ("east", self.east)):
            r = fit.response
            lines.append(
                f"{name:5s}  tau {r.tau_s:.2f} s, dead time {r.delay_s:.2f} s, gain {fit.gain:.2f} "
                f"(rms {fit.rms:.3f} m/s over {fit.steps} steps, overshoot {fit.overshoot:.0%})"
            )
        tau = 0.5 * (self.north.response.tau_s + self.east.response.tau_s)
        delay = 0.5 * (self.north.response.delay_s + self.east.response.delay_s)
        lines += ["", "[vehicle]", f"velocity_tau_s = {tau:.2f}", f"velocity_delay_s = {delay:.2f}"]
        return "\n".join(lines)


def fit_recording(rows: np.ndarray) -> tuple[VelocityFit, VelocityFit]:
    """Fit north and east of a recording (columns t, sp_n, sp_e, vn, ve)."""
    t = rows[:, 0]
    return fit_velocity_response(t, rows[:, 1], rows[:, 3]), fit_velocity_response(t, rows[:, 2], rows[:, 4])


def write_recording(path: Path, rows: np.ndarray) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["t", "sp_n", "sp_e", "vn", "ve"])
        writer.writerows(rows.tolist())


def read_recording(path: Path) -> np.ndarray:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return np.column_stack([data[k] for k in ("t", "sp_n", "sp_e", "vn", "ve")])


async def run_identify(
    config: ServiceConfig, *, url: str, steps: tuple[tuple[float, float, float], ...] = STEPS, timeout_s: float = 300.0
) -> IdentifyResult:
    """Fly ``steps`` at the autopilot on ``url`` through the service and fit its velocity loop."""
    from companion.service.app import Service
    from drivers import create_device

    m = load_map("open_field")
    teleop = config.params.teleop
    hand = StepHand(steps, teleop.dead_zone_m, teleop.gain_m_per_mps)
    cfg = replace(
        config,
        map="open_field",
        vehicle=replace(config.vehicle, url=url),
        control=replace(config.control, condition=Condition.N, mode=CommandMode.FEEDBACK, auto_engage=True),
    )
    device = create_device("sim", operator=hand, realtime=True)
    device.open()
    service = Service(cfg, device=device, map=m)
    stop = asyncio.Event()
    samples: list[tuple[float, float, float]] = []  # monotonic s, local vn, ve
    sent: list[tuple[float, float, float]] = []  # monotonic s, local north, east

    async def script() -> None:
        deadline = time.monotonic() + timeout_s
        while not service.flying:
            if time.monotonic() > deadline or service.report.refusals:
                stop.set()
                return
            await asyncio.sleep(0.05)
        hand.flying = True
        last = last_sent = -math.inf
        start = time.monotonic()
        while time.monotonic() - start < hand.duration_s + 1.0 and service.flying:
            snap = service.vehicle_box.snapshot()
            if snap.received != last:
                last = snap.received
                samples.append((snap.received, float(snap.velocity[0]), float(snap.velocity[1])))
            for entry in service.recent_setpoints():
                if entry[0] > last_sent:
                    sent.append(entry)
                    last_sent = entry[0]
            await asyncio.sleep(0.005)
        hand.flying = False
        stop.set()

    runner = asyncio.create_task(script())
    try:
        report = await service.run(stop=stop)
    finally:
        runner.cancel()
        device.close()
    if len(samples) < 50:
        raise RuntimeError(f"identification did not fly: {report.refusals or report.reason}")
    placement = service.placement_box.get()
    assert placement is not None
    setpoints = np.array(sent, dtype=float).reshape(-1, 3)
    rows = []
    for t, vn, ve in samples:
        k = int(np.searchsorted(setpoints[:, 0], t, side="right")) - 1
        spn, spe = (setpoints[k, 1], setpoints[k, 2]) if k >= 0 else (0.0, 0.0)
        mvn, mve = placement.vector_to_map(vn, ve)
        msn, mse = placement.vector_to_map(spn, spe)
        rows.append((t - samples[0][0], msn, mse, mvn, mve))
    recording = np.array(rows)
    north, east = fit_recording(recording)
    return IdentifyResult(north, east, recording, report)
