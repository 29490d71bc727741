"""One study trial through the full MAVLink path: emulator + real service + simulated Touch.

The in-process study (:func:`sim.study.run_trial`) and this path share the pilot model,
its parameters and seed, and the control law (:class:`companion.controller.TeleopController`
runs inside the service's servo thread). What differs is everything a real deployment
adds: MAVSDK, UDP, the 50 Hz setpoint stream, telemetry latency, the real-time clock and
the engagement sequence (connect, take off, prime, offboard). :func:`compare_paths` puts a
number on how far the two flights drift apart.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from companion.service.config import ControlConfig, ServiceConfig, VehicleConfig
from drivers.sim import HandAction, PaperSprings, StylusState
from sim.pilot import Observation, Pilot
from sim.study import TrialSpec, _context

__all__ = ["LiveTrial", "PathComparison", "compare_paths", "run_live_trial"]


class _LivePilot:
    """The study's pilot on a real-time link: it waits, stylus centred, until the service
    shows hand control (as the interlock asks), then flies; ``done`` after the last target."""

    def __init__(self, pilot: Pilot, n_targets: int) -> None:
        self.pilot = pilot
        self.n_targets = n_targets
        self.next_target = 0
        self.flying = False
        self.reached: list[int] = []
        self.started_at: float | None = None

    @property
    def done(self) -> bool:
        return self.next_target >= self.n_targets

    def reset(self) -> None:
        self.pilot.reset()

    def act(self, state: StylusState) -> HandAction:
        if not self.flying:
            # the hand rests on the centred stylus until the status display says "flying"
            return HandAction(force=(-150.0 * state.position[0], 0.0, -150.0 * state.position[2]))
        if self.started_at is None:
            # the pilot's clock starts now, as the lockstep trial's starts at engagement
            # (else it would replay every decision since the device opened in one tick)
            self.started_at = state.t
            self.pilot.next_update = state.t
        return self.pilot.act(state)


@dataclass
class LiveTrial:
    """The live flight: emulator-side positions (m) at 50 Hz from the first non-zero
    command to the last target (the whole record if it was not reached), targets
    reached, crash, and the service's report."""

    positions: np.ndarray
    times: np.ndarray
    reached: int
    crashed: bool
    report: Any


@dataclass(frozen=True)
class PathComparison:
    """Distance (m) from each point of one path to the other path (both ways): mean, max."""

    mean_m: float
    max_m: float
    length_in_process_m: float
    length_live_m: float


def run_live_trial(spec: TrialSpec, *, timeout_s: float = 200.0) -> LiveTrial:
    """Fly ``spec`` through emulator + service on loopback (real time: takes T_trial + ~10 s)."""
    from companion.service.demo import run_demo
    from sim.emulator import EmulatorConfig

    ctx = _context(spec.map_name)
    m = ctx.map
    rng = np.random.default_rng(list(spec.seed))
    springs = PaperSprings()
    service_ref: list[Any] = []
    live: _LivePilot | None = None

    def observe() -> Observation:
        assert live is not None
        if not service_ref:
            return Observation(np.array((m.start.north, m.start.east)), np.zeros(2), m.start.yaw, 0)
        service = service_ref[0]
        snap = service.vehicle_box.snapshot()
        placement = service.placement_box.get()
        if placement is None or not math.isfinite(snap.position[0]):
            position, velocity, yaw = np.array((m.start.north, m.start.east)), np.zeros(2), m.start.yaw
        else:  # the pilot sees the map, not the autopilot's local frame
            position = np.array(placement.to_map(float(snap.position[0]), float(snap.position[1])))
            velocity = np.array(placement.vector_to_map(float(snap.velocity[0]), float(snap.velocity[1])))
            yaw = placement.yaw_to_map(snap.yaw)
        live.flying = service.flying
        # the display's target counter
        while live.next_target < len(m.targets):
            target = m.targets[live.next_target]
            if math.hypot(position[0] - target.position[0], position[1] - target.position[1]) > target.radius:
                break
            live.reached.append(live.next_target)
            live.next_target += 1
        return Observation(position, velocity, yaw, live.next_target)

    pilot = Pilot(spec.pilot, ctx.route, ctx.scene, observe, rng, teleop=spec.params.teleop, springs=springs)
    live = _LivePilot(pilot, len(m.targets))

    class _Watch:
        """Gives run_demo the service as soon as it exists (the observe() closure needs it)."""

        def __init__(self) -> None:
            self.stats = None

        def publish_tick(self, record: Any, service: Any) -> None:
            if not service_ref:
                service_ref.append(service)
            observe()

        def event(self, t: float, level: str, text: str) -> None:
            return None

        def close(self) -> None:
            return None

    from sim.vehicle import VehicleParams

    ideal = VehicleParams()
    config = ServiceConfig(
        map=spec.map_name,
        control=ControlConfig(condition=spec.condition, auto_engage=True),
        params=spec.params,
        # the service's velocity-loop model is the ideal emulator's (first order, no dead
        # time), not PX4's identified one: the prediction must not invent a lag
        vehicle=VehicleConfig(velocity_tau_s=ideal.vel_tau_xy, velocity_delay_s=0.0),
    )
    result = asyncio.run(
        run_demo(
            replace(config),
            map=m,
            operator=live,
            timeout_s=timeout_s,
            telemetry=_Watch(),
            device_options={"mass": Pilot.device_mass(spec.pilot), "springs": springs},
            # the in-process trial flies the study's ideal vehicle: compare like with like
            emulator_config=EmulatorConfig(fixed_altitude=True, realistic_loop=False, estimator="ideal"),
        )
    )
    truth = result.ground_truth
    from sim import GROUND_TRUTH_FIELDS

    cols = {name: i for i, name in enumerate(GROUND_TRUTH_FIELDS)}
    assert truth is not None
    speed_cmd = np.hypot(truth[:, cols["sp_v_north"]], truth[:, cols["sp_v_east"]])
    moving = np.nonzero(speed_cmd > 1e-3)[0]
    start = int(moving[0]) if moving.size else 0
    positions = truth[start:, [cols["north"], cols["east"]]]
    # the in-process trial ends over the last target; the live flight goes on braking and
    # holding after it: compare the same stretch (the targets in order, as the display counts)
    end = _last_target_index(positions, [(t.position, t.radius) for t in m.targets])
    stop = len(positions) if end is None else end + 1
    return LiveTrial(
        positions[:stop], truth[start : start + stop, cols["t"]], len(live.reached), result.crashed, result.report
    )


def _last_target_index(positions: np.ndarray, targets: list[tuple[tuple[float, float], float]]) -> int | None:
    """Index of the sample (m, map frame) at which the last of ``targets`` (centre m, radius m)
    is reached, visiting them in order; None if the path does not reach them all."""
    i = 0
    for centre, radius in targets:
        inside = np.nonzero(np.hypot(positions[i:, 0] - centre[0], positions[i:, 1] - centre[1]) <= radius)[0]
        if not inside.size:
            return None
        i += int(inside[0])
    return i


def _path_length(p: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


def _distances(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance from each point to the polyline ``path`` (m)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    out = np.empty(len(points))
    for i, q in enumerate(points):
        t = np.clip(np.einsum("ij,ij->i", q - a, ab) / denom, 0.0, 1.0)
        closest = a + t[:, None] * ab
        out[i] = float(np.min(np.linalg.norm(closest - q, axis=1)))
    return out


def compare_paths(in_process: np.ndarray, live: np.ndarray) -> PathComparison:
    """How far apart two flown paths are, independent of timing (symmetric point-to-path)."""
    d1 = _distances(in_process, live)
    d2 = _distances(live, in_process)
    both = np.concatenate((d1, d2))
    return PathComparison(float(both.mean()), float(both.max()), _path_length(in_process), _path_length(live))
