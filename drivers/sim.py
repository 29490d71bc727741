"""The ``sim`` backend: a simulated 3D Systems Touch for tests and the demo.

The stylus is a mass-spring-damper in the device frame (x right, y up, z towards the operator;
m, m/s, N)::

    m * a = F_hand + sat(F_rendered + F_springs) - c * v

``F_hand`` comes from a pluggable :class:`Operator` (a scripted hand, the replay of a recorded
device log, or the pilot model in ``sim/``); ``F_rendered`` is what the driver writes through
:meth:`~drivers.base.HapticDevice.command_force`, so feedback really moves the stylus;
``F_springs`` are the paper's light centring spring (in the x-z plane) and the plane-constraint
spring that holds the stylus in a horizontal plane (y = ``plane_height``). Like the motors of a
real Touch, the rendered force plus the springs are saturated at ``max_force`` (3.3 N).

Set ``springs=None`` when the service renders those springs itself, so they are not counted
twice. Two timing modes: ``realtime=True`` follows the wall clock (one physics step per device
period); ``realtime=False`` (lock-step, deterministic) advances exactly one period per
:meth:`read`, and the driver clock is the simulated time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

from drivers.base import ZERO, Capabilities, HapticDevice, Sample, Vec3
from drivers.devicelog import DeviceLog, read_device_log
from drivers.errors import DeviceConfigError, DeviceConnectionError

__all__ = [
    "TOUCH_WORKSPACE",
    "HandAction",
    "IdleOperator",
    "Operator",
    "PaperSprings",
    "ReplayOperator",
    "ScriptStep",
    "ScriptedOperator",
    "SimDevice",
    "StylusModel",
    "StylusState",
]

#: The usable workspace of a 3D Systems Touch (about 160 x 120 x 70 mm), m.
TOUCH_WORKSPACE: tuple[Vec3, Vec3] = ((-0.08, -0.06, -0.035), (0.08, 0.06, 0.035))


def _vec3(value: Sequence[float], name: str) -> Vec3:
    try:
        x, y, z = (float(c) for c in value)
    except (TypeError, ValueError) as exc:
        raise DeviceConfigError(f"{name}: expected 3 numbers, got {value!r}") from exc
    if not all(math.isfinite(c) for c in (x, y, z)):
        raise DeviceConfigError(f"{name}: non-finite value {value!r}")
    return (x, y, z)


class StylusState(NamedTuple):
    """What the operator feels and sees: time s, position m, velocity m/s, rendered force N
    (the device's motor force including the springs)."""

    t: float
    position: Vec3
    velocity: Vec3
    rendered_force: Vec3


class HandAction(NamedTuple):
    """The hand's action for one device period.

    ``force`` N on the stylus; ``buttons`` bitmask held; ``position``/``velocity`` (m, m/s), when
    given, move the stylus kinematically (used by replay: the recorded motion is ground truth).
    """

    force: Vec3 = ZERO
    buttons: int = 0
    position: Vec3 | None = None
    velocity: Vec3 | None = None


@runtime_checkable
class Operator(Protocol):
    """The hand on the simulated stylus.

    The sim calls :meth:`reset` once when the device opens and :meth:`act` once per device
    period (1 ms at 1 kHz) *before* integrating that period, with the stylus state at the start
    of the period; the returned :class:`HandAction` acts during the period. Implementations must
    be deterministic given the same sequence of states (replay and lock-step tests rely on it)
    and must not block. The pilot model in ``sim/`` implements this protocol.
    """

    def reset(self) -> None:
        """Forget any progress: the next :meth:`act` is the first of a new session."""
        ...

    def act(self, state: StylusState) -> HandAction:
        """Return the hand force (N), buttons and optional kinematic override for this period."""
        ...


class IdleOperator:
    """No hand on the stylus: zero force, no buttons."""

    def reset(self) -> None:
        """Nothing to forget."""

    def act(self, state: StylusState) -> HandAction:
        """Zero hand force."""
        return HandAction()


@dataclass(frozen=True, slots=True)
class ScriptStep:
    """One segment of a scripted hand: for ``duration`` s push ``force`` N and, if ``target``
    (m) is given, pull the stylus towards it like a hand (a spring-damper); hold ``buttons``."""

    duration: float
    target: Vec3 | None = None
    force: Vec3 = ZERO
    buttons: int = 0


class ScriptedOperator:
    """A hand following a script of :class:`ScriptStep`; holds the last step once done.

    ``hand_stiffness`` N/m and ``hand_damping`` N*s/m model the grip towards a target.
    """

    def __init__(
        self, steps: Iterable[ScriptStep], *, hand_stiffness: float = 80.0,
        hand_damping: float = 3.0, loop: bool = False,
    ) -> None:
        self.steps = list(steps)
        if not self.steps or any(not (s.duration > 0.0) for s in self.steps):
            raise DeviceConfigError("ScriptedOperator: need steps with duration > 0 s")
        self.hand_stiffness = float(hand_stiffness)
        self.hand_damping = float(hand_damping)
        self.loop = loop
        self._t0: float | None = None

    @property
    def total_duration(self) -> float:
        """Length of one pass through the script, s."""
        return sum(s.duration for s in self.steps)

    def reset(self) -> None:
        """Restart the script at the next :meth:`act`."""
        self._t0 = None

    def _step_at(self, elapsed: float) -> ScriptStep:
        if self.loop:
            elapsed %= self.total_duration
        acc = 0.0
        for step in self.steps:
            acc += step.duration
            if elapsed < acc:
                return step
        return self.steps[-1]

    def act(self, state: StylusState) -> HandAction:
        """Hand force of the current script step, N."""
        if self._t0 is None:
            self._t0 = state.t
        step = self._step_at(state.t - self._t0)
        fx, fy, fz = step.force
        if step.target is not None:
            k, b = self.hand_stiffness, self.hand_damping
            p, v, tg = state.position, state.velocity, step.target
            fx += k * (tg[0] - p[0]) - b * v[0]
            fy += k * (tg[1] - p[1]) - b * v[1]
            fz += k * (tg[2] - p[2]) - b * v[2]
        return HandAction(force=(fx, fy, fz), buttons=step.buttons)


class ReplayOperator:
    """Replays a recorded device log: period *i* moves the stylus to recorded state *i*.

    With a lock-step :class:`SimDevice` at the log's rate, the driver returns the recorded
    positions, velocities and buttons exactly. After the last state the stylus is held there.
    """

    def __init__(self, log: DeviceLog | str | Path) -> None:
        self.log = log if isinstance(log, DeviceLog) else read_device_log(log)
        if not self.log.states:
            raise DeviceConfigError("ReplayOperator: the device log has no states")
        self._i = 0

    @property
    def finished(self) -> bool:
        """True once every recorded state has been replayed."""
        return self._i >= len(self.log.states)

    def reset(self) -> None:
        """Start again at the first recorded state."""
        self._i = 0

    def act(self, state: StylusState) -> HandAction:
        """The next recorded state as a kinematic override."""
        rec = self.log.states[min(self._i, len(self.log.states) - 1)]
        self._i += 1
        velocity = rec.velocity if self._i <= len(self.log.states) else ZERO
        return HandAction(buttons=rec.buttons, position=rec.position, velocity=velocity)


@dataclass(frozen=True, slots=True)
class PaperSprings:
    """The paper's virtual springs: a light centring spring in the horizontal (x-z) plane
    towards ``centre`` (m) and a stiff plane-constraint spring-damper holding y at
    ``plane_height`` (m). Stiffness N/m, damping N*s/m."""

    centring_stiffness: float = 15.0
    plane_stiffness: float = 300.0
    plane_damping: float = 2.0
    centre: tuple[float, float] = (0.0, 0.0)
    plane_height: float = 0.0

    def force(self, position: Vec3, velocity: Vec3) -> Vec3:
        """Spring force on the stylus at ``position`` m moving at ``velocity`` m/s, N."""
        x, y, z = position
        return (
            -self.centring_stiffness * (x - self.centre[0]),
            -self.plane_stiffness * (y - self.plane_height) - self.plane_damping * velocity[1],
            -self.centring_stiffness * (z - self.centre[1]),
        )


@dataclass(slots=True)
class StylusModel:
    """Stylus + hand as a point mass: ``mass`` kg, viscous ``damping`` N*s/m, hard stops at the
    ``workspace`` box (m), ``max_force`` N motor saturation, optional ``springs``."""

    mass: float = 0.15
    damping: float = 1.0
    max_force: float = 3.3
    workspace: tuple[Vec3, Vec3] = TOUCH_WORKSPACE
    springs: PaperSprings | None = field(default_factory=PaperSprings)
    position: Vec3 = ZERO
    velocity: Vec3 = ZERO
    motor_force: Vec3 = ZERO

    def step(self, dt: float, action: HandAction, rendered: Vec3) -> None:
        """Advance ``dt`` s under the hand ``action`` and the ``rendered`` force (N)."""
        p, v = self.position, self.velocity
        motor = rendered
        if self.springs is not None:
            s = self.springs.force(p, v)
            motor = (motor[0] + s[0], motor[1] + s[1], motor[2] + s[2])
        mag = math.sqrt(motor[0] ** 2 + motor[1] ** 2 + motor[2] ** 2)
        if mag > self.max_force:
            k = self.max_force / mag
            motor = (motor[0] * k, motor[1] * k, motor[2] * k)
        self.motor_force = motor
        if action.position is not None:
            self.position = action.position
            self.velocity = action.velocity if action.velocity is not None else ZERO
            return
        (lo_x, lo_y, lo_z), (hi_x, hi_y, hi_z) = self.workspace
        f, c, mass = action.force, self.damping, self.mass
        # semi-implicit Euler per axis, stopped (v = 0) at the workspace's hard stops
        vx = v[0] + (f[0] + motor[0] - c * v[0]) / mass * dt
        vy = v[1] + (f[1] + motor[1] - c * v[1]) / mass * dt
        vz = v[2] + (f[2] + motor[2] - c * v[2]) / mass * dt
        px, py, pz = p[0] + vx * dt, p[1] + vy * dt, p[2] + vz * dt
        if px < lo_x or px > hi_x:
            px, vx = min(max(px, lo_x), hi_x), 0.0
        if py < lo_y or py > hi_y:
            py, vy = min(max(py, lo_y), hi_y), 0.0
        if pz < lo_z or pz > hi_z:
            pz, vz = min(max(pz, lo_z), hi_z), 0.0
        self.position = (px, py, pz)
        self.velocity = (vx, vy, vz)


class SimDevice(HapticDevice):
    """A simulated Touch-like device (backend ``sim``).

    Options: ``operator`` (an :class:`Operator`, default idle hand), ``rate_hz`` (1000),
    ``realtime`` (True: follow the wall clock; False: lock-step, one period per read), ``max_force`` N (3.3),
    ``max_continuous_force`` N (0.88), ``mass`` kg, ``damping`` N*s/m, ``springs``
    (:class:`PaperSprings`, a mapping of its fields, or None), ``start_position`` m,
    ``workspace`` ((min), (max)) m, plus the base options (``safety``, ``reconnect``, ...).
    ``replay`` (a device-log path) is a config shortcut for ``operator=ReplayOperator(path)``.
    """

    backend = "sim"

    def __init__(
        self,
        *,
        operator: Operator | None = None,
        replay: str | Path | None = None,
        rate_hz: float = 1000.0,
        realtime: bool = True,
        max_force: float = 3.3,
        max_continuous_force: float = 0.88,
        mass: float = 0.15,
        damping: float = 1.0,
        springs: PaperSprings | dict[str, Any] | None = PaperSprings(),
        start_position: Sequence[float] = ZERO,
        workspace: Sequence[Sequence[float]] = TOUCH_WORKSPACE,
        **base_options: Any,
    ) -> None:
        if not (0.0 < rate_hz <= 20000.0):
            raise DeviceConfigError(f"rate_hz={rate_hz!r} must be in (0, 20000]")
        if not (mass > 0.0 and damping >= 0.0):
            raise DeviceConfigError("mass must be > 0 kg and damping >= 0 N*s/m")
        if replay is not None:
            if operator is not None:
                raise DeviceConfigError("give either operator or replay, not both")
            operator = ReplayOperator(replay)
        if operator is None:
            operator = IdleOperator()
        if not isinstance(operator, Operator):
            raise DeviceConfigError(f"operator {operator!r} does not implement reset()/act()")
        if isinstance(springs, dict):
            try:
                springs = PaperSprings(**springs)
            except TypeError as exc:
                raise DeviceConfigError(f"springs: {exc}") from exc
        ws = (_vec3(workspace[0], "workspace[0]"), _vec3(workspace[1], "workspace[1]"))
        self.operator: Operator = operator
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.realtime = realtime
        self._sim_time = 0.0
        if not realtime:
            base_options.setdefault("clock", self._sim_clock)
        super().__init__(**base_options)
        self._max_force = float(max_force)
        self._max_cont = float(max_continuous_force)
        self._start = _vec3(start_position, "start_position")
        self.model = StylusModel(
            mass=float(mass), damping=float(damping), max_force=self._max_force,
            workspace=ws, springs=springs, position=self._start,
        )
        self._rendered: Vec3 = ZERO
        self._buttons = 0
        self._last_tick = 0.0
        self._fail_next_read = False
        self._failing_opens = 0
        self._link_up = False
        self._operator_reset = False

    # -- fault injection for tests and demos
    def inject_disconnect(self, failed_reconnects: int = 0) -> None:
        """Simulate an unplug: the next read fails with a connection error and the next
        ``failed_reconnects`` reconnect attempts fail too."""
        self._fail_next_read = True
        self._failing_opens = int(failed_reconnects)

    @property
    def rendered_force(self) -> Vec3:
        """The force (N) the simulated device received last (the device side of the link)."""
        return self._rendered

    @property
    def sim_time(self) -> float:
        """Simulated time, s."""
        return self._sim_time

    def _sim_clock(self) -> float:
        return self._sim_time

    def _sleep(self, seconds: float) -> None:
        if self.realtime:
            super()._sleep(seconds)
        elif seconds > 0.0:
            self._sim_time += seconds

    # -- hooks
    def _open_internal(self) -> Capabilities:
        if self._failing_opens > 0:
            self._failing_opens -= 1
            raise DeviceConnectionError("sim: device not present (injected)")
        if not self._operator_reset:
            self.operator.reset()
            self._operator_reset = True
        self._last_tick = self._clock()
        self._rendered = ZERO
        self._link_up = True
        return Capabilities(
            model="simulated Touch", axes=3, max_force=self._max_force,
            max_continuous_force=self._max_cont, workspace=self.model.workspace,
            rate_hz=self.rate_hz, device_watchdog=False,
        )

    def _close_internal(self) -> None:
        self._link_up = False
        self._rendered = ZERO

    def _physics_step(self, t: float) -> None:
        m = self.model
        action = self.operator.act(StylusState(t, m.position, m.velocity, m.motor_force))
        self._buttons = int(action.buttons)
        m.step(self.period, action, self._rendered)

    def _read_internal(self, timeout: float) -> Sample | None:
        if self._fail_next_read:
            self._fail_next_read = False
            self._link_up = False
            raise DeviceConnectionError("sim: link lost (injected)")
        if not self.realtime:
            self._physics_step(self._sim_time)
            self._sim_time += self.period
            self._last_tick = self._sim_time
        else:
            now = time.monotonic()
            due = self._last_tick + self.period
            if due - now > timeout:
                time.sleep(max(timeout, 0.0))
                return None
            if due > now:
                time.sleep(due - now)
                now = time.monotonic()
            steps = int((now - self._last_tick) / self.period)
            if steps > 1000:  # far behind (debugger, suspend): resynchronise, do not spiral
                self._last_tick = now - self.period
                steps = 1
            for _ in range(max(steps, 1)):
                self._physics_step(self._last_tick)
                self._last_tick += self.period
        m = self.model
        return Sample(m.position, m.velocity, self._buttons, self._last_tick)

    def _write_force_internal(self, force: Vec3) -> None:
        if not self._link_up:
            raise DeviceConnectionError("sim: link is down")
        self._rendered = force
