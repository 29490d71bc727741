"""The paper's user study (Sec. IV) with simulated pilots, on the service's control core.

Protocol: ``subjects`` pilots (default 12, drawn from :class:`sim.pilot.Population` with
the seed), each flies a block of ``trials`` (8) with every condition (N, PRF, CBF) in a
counterbalanced order (Williams Latin square); a trial starts at the first non-zero
velocity command and ends over the last target or at a crash (``max_trial_s`` bounds it:
outcome "timeout", not a failure). A subject flies its n-th trial of the session with the
practice it has by then (:func:`sim.pilot.practised`); ``fly_only`` flies some of the
conditions, each block still at its place in the orders (the calibration's runs).

One trial in lockstep (the control law at ``servo_hz``: 100 Hz by default, the rate the
pilot model was calibrated at; the service runs 1 kHz)::

    SimDevice.read()        -> the pilot's hand acts, the stylus integrates one period
    TeleopController.step() -> velocity setpoint + force (the service's per-tick law)
    Engagement.update()     -> the operator interlock (commands flow once centred)
    SimDevice.command_force(force)   the rendered force moves the stylus next period
    Vehicle.set_setpoint(); Vehicle.step(dt)   the emulator's physics

Below ``min_physics_hz`` (200 Hz by default) the physics (stylus, hand, vehicle) is
sub-stepped with the force and setpoint held between servo ticks: the hand-stylus
mass-spring-damper is unstable under semi-implicit Euler at 25 Hz. The pilot decides at
its own fixed 25 Hz and draws its noise on that clock, so a trial's random stream is the
same at every servo rate and rates can be compared trial by trial
(``benchmarks/bench_study.py``, the full study) against 1 kHz, the faithful rate (the
service's and the Touch's servo rate).

The force laws are rendered as the paper's device did, without the port's passivity
controller (:func:`study_params`; the coupling damper and latency scaling of the CBF
force stay). The controller made the study's results depend on the servo rate: with the
pilots of the 200 Hz calibration (compliance 1.0, distraction 1.25), PRF failed 23 times
at 100 Hz / 200 Hz, 27 at 100 Hz / 1 kHz physics and 30 at 1 kHz (1 kHz - 100 Hz: +7, CI
+2..+12); without it 14 at 100 Hz and 12 at 1 kHz. Without it, against 1 kHz with the
same pilots:

- 100 Hz / 100 Hz: 277 of 288 trials end the same way; 3 of 18 differences (failures,
  log rate ratios, condition means; 95 % CIs from a bootstrap over subjects) exclude 0,
  all in PRF (D_total +0.51 m, T_trial +0.55 s).
- 100 Hz / 200 Hz: 281 of 288 the same; 2 of 18 exclude 0, both in PRF and small
  (D_total +0.18 m of ~36 m, T_collision +0.017 s); failures N -1, PRF -2, CBF +2.
- 200 Hz / 200 Hz: 282 of 288 the same; none of the 18 excludes 0.

Earlier (with the passivity controller, pilots without compliance) 25 Hz moved N's
failures by -5 (its 40 ms setpoint hold) and 50 Hz physics shortened D_total in every
condition. The default is 100 Hz / 200 Hz, where the model is calibrated (compliance
0.75, distraction 3.0). There, against 1 kHz, 272 of 288 trials end the same way and none
of the 18 differences excludes 0; two verdicts differ on a p near 0.05 (CBF/PRF 0.041
against 0.2; T_trial). ``bench_study.py`` reruns the comparison (see the README's study
section).

Trials run in parallel through a pluggable :class:`TrialExecutor`: local processes by
default (:class:`LocalExecutor`), :class:`SerialExecutor`, or :class:`RayExecutor`
(optional ``ray`` extra). Each trial's seed is derived from (seed, subject, condition,
trial), so results do not depend on the executor or the number of workers. When the
pilots carry trust from trial to trial (``trust_carryover`` > 0), the unit of work is a
subject's block of one condition (:func:`run_block`), its trials flown in order.
"""

from __future__ import annotations

import csv
import gc
import math
import os
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from companion.controller import Engagement, TeleopController, VehicleSample
from companion.feedback import Condition
from companion.maps import Map, load_map
from companion.params import CoreParams
from drivers.sim import PaperSprings, SimDevice
from sim.metrics import Trajectory, compute_metrics
from sim.pilot import Observation, Pilot, PilotParams, Population, Route, Scene, draw_subjects, practised
from sim.vehicle import Setpoint, Vehicle

__all__ = [
    "CALIBRATED_PHYSICS_HZ",
    "CALIBRATED_SERVO_HZ",
    "PRE_CRASH_WINDOW_S",
    "LocalExecutor",
    "RayExecutor",
    "SerialExecutor",
    "StudyConfig",
    "StudyResult",
    "TrialExecutor",
    "TrialResult",
    "TrialSpec",
    "latin_square",
    "make_executor",
    "physics_substeps",
    "run_block",
    "run_study",
    "run_trial",
    "study_params",
    "trial_specs",
]

CONDITION_CODES = {c: i for i, c in enumerate(Condition)}

#: The window (s) before a crash over which a trial's row records the largest force
#: commanded to the device (``pre_crash_force_n``; ``impact_force_n`` is the force of the
#: last tick): a pilot's voluntary response to a force starts 0.10-0.15 s after it and the
#: vehicle's velocity loop needs more to stop, so a crash with no force in its last 0.5 s
#: is one no response to force could have prevented at the end.
PRE_CRASH_WINDOW_S = 0.5

#: Lowest rate (Hz) at which the stylus-hand mass-spring-damper and the vehicle are
#: integrated when a config does not say: semi-implicit Euler of the hand (k ~ 120 N/m +
#: the CBF loop's ~150 N/m, c ~ 9 N s/m, m ~ 0.3 kg) is unstable at 25 Hz.
MIN_PHYSICS_HZ = 100.0

#: The rates the pilot model was calibrated at (``sim/calibrate.py``), the study's default:
#: servo 100 Hz, physics 200 Hz. ``benchmarks/bench_study.py`` runs the full study at these
#: and at the service's 1 kHz side by side (see the module docstring).
CALIBRATED_SERVO_HZ = 100.0
CALIBRATED_PHYSICS_HZ = 200.0


def study_params() -> CoreParams:
    """The core parameters the study is calibrated with: the service's defaults with the
    port's time-domain passivity controller off, as the paper's device rendered its force
    laws. The controller's action depends on the servo rate (PRF's failures 23 at 100 Hz
    against 30 at 1 kHz with it, 14 against 12 without; see the module docstring), so a
    study at any rate but 1 kHz would misjudge it. ``haptic-cbf study --passivity on``
    flies the service's own rendering."""
    return CoreParams().with_updates(force={"passivity": False})


# ------------------------------------------------------------------------ protocol
def latin_square(k: int) -> list[list[int]]:
    """Williams design for ``k`` conditions: k rows (k even) or 2k rows (k odd), each a
    condition order, balanced for first-order carry-over."""
    if k < 1:
        raise ValueError("need at least one condition")
    first = [0]
    lo, hi = 1, k - 1
    take_lo = True
    while len(first) < k:
        first.append(lo if take_lo else hi)
        if take_lo:
            lo += 1
        else:
            hi -= 1
        take_lo = not take_lo
    rows = [[(c + i) % k for c in first] for i in range(k)]
    if k % 2 == 1 and k > 1:
        rows += [list(reversed(r)) for r in rows]
    return rows


@dataclass(frozen=True)
class StudyConfig:
    """A study: protocol sizes, conditions, map, core parameters, servo rate (Hz), seed,
    pilot population, trial time limit (s), recording rate (Hz, the paper's 20 Hz)."""

    subjects: int = 12
    trials: int = 8
    conditions: tuple[Condition, ...] = (Condition.N, Condition.PRF, Condition.CBF)
    map_name: str = "paper_hallway"
    params: CoreParams = field(default_factory=study_params)
    servo_hz: float = CALIBRATED_SERVO_HZ
    seed: int = 0
    population: Population = field(default_factory=Population)
    max_trial_s: float = 150.0
    record_hz: float = 20.0
    keep_trajectories: bool = False
    min_physics_hz: float = CALIBRATED_PHYSICS_HZ
    #: fly only these of ``conditions``, each block at its place in the subjects' orders (so
    #: at the practice it has there): the calibration's runs of N or PRF alone. None: all.
    fly_only: tuple[Condition, ...] | None = None

    def __post_init__(self) -> None:
        if self.subjects < 1 or self.trials < 1 or not self.conditions:
            raise ValueError("need >= 1 subject, trial and condition")
        if self.fly_only is not None and (not self.fly_only or not set(self.fly_only) <= set(self.conditions)):
            raise ValueError(
                f"fly_only must be a non-empty subset of conditions {self.conditions}, got {self.fly_only}"
            )
        if not (10.0 <= self.servo_hz <= 5000.0):
            raise ValueError(f"servo_hz must be in [10, 5000], got {self.servo_hz}")
        if not (10.0 <= self.min_physics_hz <= 5000.0):
            raise ValueError(f"min_physics_hz must be in [10, 5000], got {self.min_physics_hz}")
        if not (0.0 < self.max_trial_s <= 3600.0):
            raise ValueError("max_trial_s must be in (0, 3600]")


@dataclass(frozen=True)
class TrialSpec:
    """Everything one trial needs (picklable): who, what, where, with which seed."""

    subject: int
    condition: Condition
    block: int  # position of the condition in the subject's order (0-based)
    trial: int
    pilot: PilotParams
    seed: tuple[int, ...]
    map_name: str
    params: CoreParams
    servo_hz: float
    max_trial_s: float
    record_hz: float
    keep_trajectory: bool = False
    min_physics_hz: float = MIN_PHYSICS_HZ


@dataclass
class TrialResult:
    """One row of the table (``row``) and optionally the recorded :class:`Trajectory`."""

    row: dict[str, Any]
    trajectory: Trajectory | None = None


def trial_specs(config: StudyConfig, subjects: Sequence[PilotParams] | None = None) -> list[TrialSpec]:
    """All trials of the study in protocol order (subject, block, trial)."""
    pilots = list(subjects) if subjects is not None else draw_subjects(config.subjects, config.seed, config.population)
    orders = latin_square(len(config.conditions))
    session_trials = len(config.conditions) * config.trials
    flown = set(config.fly_only if config.fly_only is not None else config.conditions)
    specs: list[TrialSpec] = []
    for s, pilot in enumerate(pilots):
        order = orders[s % len(orders)]
        for block, ci in enumerate(order):
            cond = config.conditions[ci]
            if cond not in flown:
                continue
            for k in range(config.trials):
                specs.append(
                    TrialSpec(
                        subject=s, condition=cond, block=block, trial=k,
                        pilot=practised(pilot, block * config.trials + k + 1, session_trials),
                        seed=(config.seed, s, CONDITION_CODES[cond], k), map_name=config.map_name,
                        params=config.params, servo_hz=config.servo_hz, max_trial_s=config.max_trial_s,
                        record_hz=config.record_hz, keep_trajectory=config.keep_trajectories,
                        min_physics_hz=config.min_physics_hz,
                    )
                )  # fmt: skip
    return specs


# ------------------------------------------------------------------------ one trial
@dataclass
class _Context:
    map: Map
    route: Route
    scene: Scene


_CONTEXTS: dict[str, _Context] = {}


def _context(map_name: str) -> _Context:
    """Per-process cache of the map, the pilots' route and the scene (built once)."""
    ctx = _CONTEXTS.get(map_name)
    if ctx is None:
        m = load_map(map_name)
        ctx = _Context(m, Route.plan(m), Scene(m))
        _CONTEXTS[map_name] = ctx
    return ctx


def physics_substeps(servo_hz: float, min_physics_hz: float = MIN_PHYSICS_HZ) -> int:
    """Physics (stylus, hand, vehicle) steps per servo tick: the physics runs at
    ``servo_hz * substeps >= min_physics_hz`` with the force and setpoint held in between
    (a zero-order hold, as a device holds its last command). At 1 kHz this is 1."""
    return max(1, math.ceil(min_physics_hz / servo_hz - 1e-9))


_T = TypeVar("_T")
_R = TypeVar("_R")

#: the setpoint while disengaged (Setpoint is frozen: one object serves every trial)
_HOVER = Setpoint.velocity_ned(0.0, 0.0, 0.0, 0.0)


class _VehicleView:
    """The observation the pilot's eyes get: the emulated vehicle's true state (read when
    the pilot looks, i.e. at its visual updates) and the next target the display shows."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.next_target = 0

    def __call__(self) -> Observation:
        v = self.vehicle
        return Observation(np.array((v.n, v.e)), np.array((v.vn, v.ve)), v.yaw, self.next_target)


def run_trial(spec: TrialSpec) -> TrialResult:
    """Fly one trial in lockstep and measure it (see the module docstring)."""
    ctx = _context(spec.map_name)
    m = ctx.map
    substeps = physics_substeps(spec.servo_hz, spec.min_physics_hz)
    dt_phys = 1.0 / (spec.servo_hz * substeps)
    rng = np.random.default_rng(list(spec.seed))
    springs = PaperSprings()
    vehicle = Vehicle.from_map(m, airborne=True, fixed_altitude=True, record_interval=0.05)
    view = _VehicleView(vehicle)
    pilot = Pilot(spec.pilot, ctx.route, ctx.scene, view, rng, teleop=spec.params.teleop, springs=springs)
    device = SimDevice(
        operator=pilot, rate_hz=spec.servo_hz * substeps, realtime=False, mass=Pilot.device_mass(spec.pilot),
        springs=springs, safety={"watchdog_timeout": max(0.05, 2.5 / spec.servo_hz)},
    )  # fmt: skip
    controller = TeleopController(m, spec.params, spec.condition)
    engagement = Engagement()
    targets = [(float(t.position[0]), float(t.position[1]), float(t.radius)) for t in m.targets]
    n_targets = len(targets)
    record_dt = 1.0 / spec.record_hz
    rec_t: list[float] = []
    rec_p: list[tuple[float, float]] = []
    rec_v: list[tuple[float, float]] = []
    rec_c: list[bool] = []
    rec_clock: list[float] = []
    next_record = 0.0
    t_start: float | None = None
    start_state = (m.start.north, m.start.east, 0.0, 0.0, 0.0)
    outcome = ""
    reached = 0
    force_sum = 0.0
    force_max = 0.0
    force_ticks = 0
    zero3 = (0.0, 0.0, 0.0)
    servo_dt = 1.0 / spec.servo_hz
    max_force_step = device.safety_config.max_force_rate * servo_dt  # N per servo period
    was_engaged = False
    port_energy = -math.inf  # the passivity observer's largest E while engaged (J)
    rms_force = 0.0  # the largest running RMS of the device's force (N)
    continuous_force = math.inf  # its bound (N)
    max_ticks = math.ceil((spec.max_trial_s + 30.0) * spec.servo_hz)
    recent_force: deque[float] = deque(maxlen=max(1, math.ceil(PRE_CRASH_WINDOW_S * spec.servo_hz)))
    with device:
        ds = device.read()
        for _ in range(max_ticks):
            v_n, v_e, _, v_vn, v_ve, _ = vehicle.kinematics()
            pos = np.array((v_n, v_e))
            vel = np.array((v_vn, v_ve))
            out = controller.step(ds.position, bool(ds.buttons & 1), bool(ds.buttons & 2),
                                  VehicleSample(pos, vel, vehicle.yaw), stylus_velocity=ds.velocity,
                                  period_s=servo_dt, applied_force=ds.force,
                                  max_force_step=max_force_step)  # fmt: skip
            engaged = engagement.update(None, out.in_dead_zone)
            if engaged and not was_engaged:
                controller.reset_port()
            elif engaged:
                port_energy = max(port_energy, out.port_energy_j)
            was_engaged = engaged
            rms_now, continuous_force = device.force_budget
            rms_force = max(rms_force, rms_now)
            if engaged:
                f = out.force_device.tolist()
                device.command_force(f)
                sp_n, sp_e = out.velocity_setpoint.tolist()
                vehicle.set_setpoint(Setpoint.velocity_ned(sp_n, sp_e, 0.0, out.yaw_rate))
                if t_start is None and not out.in_dead_zone:
                    t_start = vehicle.t
                    next_record = t_start
                    start_state = (vehicle.n, vehicle.e, vehicle.vn, vehicle.ve, vehicle.contact_time)
                fn = math.hypot(f[0], f[2])
                recent_force.append(fn)
                force_sum += fn
                force_max = max(force_max, fn)
                force_ticks += 1
            else:
                device.command_force(zero3)
                vehicle.set_setpoint(_HOVER)
            for _sub in range(substeps):
                vehicle.step(dt_phys)
                if t_start is not None:
                    t = vehicle.t
                    p_n, p_e = vehicle.n, vehicle.e
                    while reached < n_targets:
                        cn, ce, r = targets[reached]
                        if math.hypot(p_n - cn, p_e - ce) > r:
                            break
                        reached += 1
                    if reached == n_targets:
                        outcome = "success"
                    elif vehicle.crashed:
                        outcome = "crash"
                    elif t - t_start >= spec.max_trial_s:
                        outcome = "timeout"
                    if t + 1e-9 >= next_record or outcome:
                        rec_t.append(t)
                        rec_p.append((p_n, p_e))
                        rec_v.append((vehicle.vn, vehicle.ve))
                        rec_c.append(vehicle.in_contact)
                        rec_clock.append(vehicle.contact_time)
                        next_record += record_dt
                    if outcome:
                        break
                view.next_target = reached
                ds = device.read()
            if outcome:
                break
    if not outcome:
        outcome = "timeout"
    t_end = rec_t[-1] if rec_t else vehicle.t
    if t_start is None:
        t_start = t_end
    # prepend the state at the first non-zero command (the vehicle hovering at the start)
    n0, e0, vn0, ve0, clock0 = start_state
    traj = Trajectory(
        t=np.array([t_start, *rec_t]),
        position=np.array([(n0, e0), *rec_p]).reshape(-1, 2),
        velocity=np.array([(vn0, ve0), *rec_v]).reshape(-1, 2),
        in_contact=np.array([False, *rec_c], dtype=bool),
        contact_clock=np.array([clock0, *rec_clock]),
    )
    metrics = compute_metrics(traj, t_start, t_end, outcome, reached)
    row: dict[str, Any] = {
        "subject": spec.subject,
        "condition": spec.condition.value,
        "block": spec.block,
        "trial": spec.trial,
        **metrics.as_dict(),
        "t_start": t_start,
        "crash_speed": vehicle.crash.impact_speed if vehicle.crash is not None else 0.0,
        "crash_obstacle": vehicle.crash.obstacle if vehicle.crash is not None else "",
        "pre_crash_force_n": max(recent_force, default=0.0) if vehicle.crash is not None else 0.0,
        "impact_force_n": recent_force[-1] if vehicle.crash is not None and recent_force else 0.0,
        "contact_events": vehicle.contact_events,
        "mean_force_n": force_sum / max(force_ticks, 1),
        "max_force_n": force_max,
        "max_port_energy_mj": port_energy * 1e3 if math.isfinite(port_energy) else 0.0,
        "max_rms_force_n": rms_force,
        "continuous_force_n": continuous_force,
        "lapses": pilot.lapses,
        "trust_end": pilot.trust,
        "trust_mean": pilot.mean_trust,
        "cue_judged_s": pilot.judged_s,
        "cue_needless_s": pilot.needless_s,
        "servo_hz": spec.servo_hz,
        "physics_hz": spec.servo_hz * substeps,
        "seed": "-".join(str(s) for s in spec.seed),
    }
    return TrialResult(row, traj if spec.keep_trajectory else None)


def run_block(specs: Sequence[TrialSpec]) -> list[TrialResult]:
    """Fly one subject's block of one condition, its trials in order, with the pilot's
    trust carried from trial to trial (``PilotParams.trust_carryover`` = c): each trial
    after the first starts at ``trust_initial + c (T_prev - trust_initial)``, T_prev the
    trust the previous trial ended with."""
    ordered = sorted(specs, key=lambda sp: sp.trial)
    if len({(sp.subject, sp.condition, sp.block) for sp in ordered}) > 1:
        raise ValueError("run_block: the specs must be one subject's block of one condition")
    results: list[TrialResult] = []
    for sp in ordered:
        p = sp.pilot
        if results and p.trust_carryover > 0.0:
            previous = float(results[-1].row["trust_end"])
            # in [0, 1]: a convex combination of two trusts, with carryover in [0, 1]
            start = p.trust_initial + p.trust_carryover * (previous - p.trust_initial)
            sp = replace(sp, pilot=replace(p, trust_initial=start))
        results.append(run_trial(sp))
    return results


def _blocks(specs: Sequence[TrialSpec]) -> list[list[TrialSpec]]:
    """The specs grouped by (subject, block), in protocol order."""
    blocks: dict[tuple[int, int], list[TrialSpec]] = {}
    for sp in specs:
        blocks.setdefault((sp.subject, sp.block), []).append(sp)
    return list(blocks.values())


# ------------------------------------------------------------------------ executors
class TrialExecutor(Protocol):
    """Runs trials, yielding results as they complete (any order)."""

    workers: int

    def run(self, fn: Callable[[_T], _R], specs: Sequence[_T]) -> Iterator[_R]:
        """``fn`` of each item (a trial's spec, or a block's specs), yielded as done."""
        ...

    def close(self) -> None: ...


class SerialExecutor:
    """In this process, one trial after the other."""

    workers = 1

    def run(self, fn: Callable[[_T], _R], specs: Sequence[_T]) -> Iterator[_R]:
        for s in specs:
            yield fn(s)

    def close(self) -> None:
        """Nothing to release."""


def _warm(map_name: str) -> None:
    _context(map_name)


_imports_frozen = False


def _freeze_imports() -> None:
    """Move every object alive now (the imported modules: numba's and scipy's are large)
    out of the cyclic garbage collector's reach, once per worker process. Each collection
    of the oldest generation would otherwise walk them all again, about 8 % of a trial's
    time. Called before the first trial, so no trial's garbage is frozen with them."""
    global _imports_frozen
    if not _imports_frozen:
        gc.freeze()
        _imports_frozen = True


class LocalExecutor:
    """A pool of local processes (``workers``, default: the CPU count)."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = int(workers or os.cpu_count() or 1)
        self._pool: ProcessPoolExecutor | None = None

    def run(self, fn: Callable[[_T], _R], specs: Sequence[_T]) -> Iterator[_R]:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers, initializer=_freeze_imports)
        pool = self._pool
        # longest-first is not known in advance; submit with a bounded window
        pending: set[Future[_R]] = set()
        it = iter(specs)
        window = 4 * self.workers
        exhausted = False
        while True:
            while not exhausted and len(pending) < window:
                try:
                    pending.add(pool.submit(fn, next(it)))
                except StopIteration:
                    exhausted = True
            if not pending:
                return
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()

    def close(self) -> None:
        """Shut the pool down (waits for its processes)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def _run_chunk(fn: Callable[[_T], _R], specs: Sequence[_T]) -> list[_R]:
    _freeze_imports()
    return [fn(s) for s in specs]


class RayExecutor:
    """Ray tasks (optional dependency ``ray``). ``address`` None starts a local Ray with
    ``workers`` CPUs and shuts it down on :meth:`close`; otherwise connects to a cluster.

    Trials go out in chunks of ``chunk`` (default: enough for ~4 chunks per CPU, at most
    16 trials), as Ray's guide advises against tasks of a fraction of a second: one
    trial at the calibrated rate is ~0.2 s, and one task per trial ran the 5x study at
    0.6x the local pool's speed."""

    def __init__(self, workers: int | None = None, address: str | None = None, chunk: int | None = None) -> None:
        self.chunk = chunk
        try:
            import ray
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise RuntimeError("the ray executor needs the optional dependency: pip install 'ray'") from exc
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address is not None:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = int(workers or os.cpu_count() or 1)
            ray.init(**kwargs)
            self._started = True
        self.workers = int(ray.cluster_resources().get("CPU", 1))

    def run(self, fn: Callable[[_T], _R], specs: Sequence[_T]) -> Iterator[_R]:
        ray = self._ray
        chunk = self.chunk or max(1, min(16, math.ceil(len(specs) / (4 * self.workers))))
        remote = ray.remote(num_cpus=1)(_run_chunk)
        fn_ref = ray.put(fn)
        pending = [remote.remote(fn_ref, list(specs[i : i + chunk])) for i in range(0, len(specs), chunk)]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield from ray.get(ref)

    def close(self) -> None:
        """Shut down the Ray instance this executor started."""
        if self._started:
            self._ray.shutdown()
            self._started = False


def make_executor(kind: str = "local", workers: int | None = None, address: str | None = None) -> TrialExecutor:
    """``local`` (processes), ``serial`` or ``ray``."""
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "serial":
        return SerialExecutor()
    if kind == "ray":
        return RayExecutor(workers, address)
    raise ValueError(f"unknown executor {kind!r} (local, serial, ray)")


# ------------------------------------------------------------------------ the study
@dataclass
class StudyResult:
    """The trial table (``rows``, one dict per trial sorted by subject, block, trial), the
    subjects' parameters, the condition orders, the wall time (s) and the workers used."""

    config: StudyConfig
    rows: list[dict[str, Any]]
    subjects: list[PilotParams]
    orders: list[list[str]]
    wall_s: float
    workers: int
    trajectories: dict[tuple[int, str, int], Trajectory] = field(default_factory=dict)

    def to_csv(self, path: str | Path) -> Path:
        """Write the trial table as CSV."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.rows:
            raise ValueError("no trials to write")
        with path.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(self.rows[0]))
            writer.writeheader()
            writer.writerows(self.rows)
        return path

    def subjects_csv(self, path: str | Path) -> Path:
        """Write the per-subject pilot parameters and condition orders as CSV."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as fh:
            names = list(asdict(self.subjects[0])) if self.subjects else []
            writer = csv.writer(fh)
            writer.writerow(["subject", "order", *names])
            for i, (p, order) in enumerate(zip(self.subjects, self.orders, strict=True)):
                writer.writerow([i, "-".join(order), *(f"{v:.6g}" for v in asdict(p).values())])
        return path

    def failures(self) -> dict[str, int]:
        """Crashes per condition."""
        out = {c.value: 0 for c in self.config.conditions}
        for r in self.rows:
            out[r["condition"]] += int(bool(r["failed"]))
        return out


def run_study(
    config: StudyConfig,
    executor: TrialExecutor | None = None,
    *,
    progress: bool = True,
    subjects: Sequence[PilotParams] | None = None,
) -> StudyResult:
    """Run every trial of ``config`` (see the module docstring); ``executor`` defaults to
    a :class:`LocalExecutor` that is closed afterwards."""
    pilots = list(subjects) if subjects is not None else draw_subjects(config.subjects, config.seed, config.population)
    specs = trial_specs(config, pilots)
    own = executor is None
    ex: TrialExecutor = executor if executor is not None else LocalExecutor()
    orders = latin_square(len(config.conditions))
    order_names = [[config.conditions[i].value for i in orders[s % len(orders)]] for s in range(len(pilots))]
    bar: Any = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=len(specs), unit="trial", desc="study", smoothing=0.1)
        except ImportError:  # pragma: no cover - tqdm is optional
            bar = None
    t0 = time.perf_counter()
    results: list[TrialResult] = []
    try:
        stream: Iterator[TrialResult]
        if any(sp.pilot.trust_carryover > 0.0 for sp in specs):  # trials in order within each block
            stream = (res for block in ex.run(run_block, _blocks(specs)) for res in block)
        else:
            stream = ex.run(run_trial, specs)
        for res in stream:
            results.append(res)
            if bar is not None:
                bar.update(1)
            elif progress:
                print(f"\rstudy: {len(results)}/{len(specs)} trials", end="", flush=True)
    finally:
        if bar is not None:
            bar.close()
        elif progress:
            print()
        if own:
            ex.close()
    wall = time.perf_counter() - t0
    results.sort(key=lambda r: (r.row["subject"], r.row["block"], r.row["trial"]))
    trajectories = {
        (r.row["subject"], r.row["condition"], r.row["trial"]): r.trajectory
        for r in results
        if r.trajectory is not None
    }
    return StudyResult(config, [r.row for r in results], pilots, order_names, wall, ex.workers, trajectories)
