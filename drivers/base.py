"""The haptic-device base class: public methods own every check, backends implement hooks.

Modelled on python-can's ``BusABC``: :class:`HapticDevice` implements ``open``/``close``/
``read``/``command_force``/``capabilities`` and the force-safety chain; a backend only
implements the private hooks ``_open_internal``, ``_close_internal``, ``_read_internal`` and
``_write_force_internal`` (and optionally ``_force_limit_internal`` for derating).

Device frame (OpenHaptics convention, used by every backend): origin at the workspace centre,
**x right, y up, z towards the operator**; positions in metres (m), velocities in m/s, forces
in newtons (N), times in seconds (s) of a monotonic clock.

Force safety, applied in this order to every command of every backend:

1. reject NaN/inf or a wrong shape (:class:`~drivers.errors.UnsafeForceError`; the output is
   zeroed, nothing stale stays on the motors);
2. saturate the vector norm to ``min(safety.max_force, device max force, derating limit)``;
3. ramp-in gate after open, reconnect, a fault or a watchdog trip: output stays zero until the
   commanded force stayed below ``small_force`` (0.2 N) for ``small_force_cycles`` commands
   (as CHAI3D does), then scales from 0 to 1 over ``ramp_time``;
4. rate-of-change (impulse) limit ``max_force_rate`` (N/s) on the output vector;
   during ramp-in the ramp itself bounds the change;
4b. continuous-force budget: a motor-heating model, as OpenHaptics keeps one (it reports
   HD_NOMINAL_MAX_CONTINUOUS_FORCE, 0.88 N on a Touch against its 3.3 N peak, and a
   modelled motor temperature). Heat h (N^2) is |F|^2 averaged with time constant
   ``thermal_time_s``; its root sqrt(h) is the output's running RMS. The limit is the
   peak while sqrt(h) <= ``budget_knee`` * F_c, falls linearly to F_c as sqrt(h) reaches
   F_c, and stays there: F_c = ``continuous_force`` (None: the device's
   ``max_continuous_force``). Since h moves towards |F|^2 <= F_c^2 whenever it is at the
   budget, sqrt(h) <= F_c always: short peaks up to the maximum, a sustained push at most
   the continuous force;
5. watchdog: when no command arrived for ``watchdog_timeout`` the driver writes zero (checked
   on every ``read``); backends with a device-side watchdog (``Capabilities.device_watchdog``)
   also zero it in the device when the host goes silent.

Threading: call ``read``/``command_force`` from one thread (the servo loop); ``close`` may be
called from any thread.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import math
import threading
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal, NamedTuple, Self

from drivers.errors import (
    DeviceConfigError,
    DeviceConnectionError,
    DeviceError,
    DeviceStateError,
    DeviceTimeoutError,
    ProtocolError,
    UnsafeForceError,
)

if TYPE_CHECKING:
    from types import TracebackType

    from drivers.devicelog import DeviceLogWriter

__all__ = [
    "ZERO",
    "Capabilities",
    "DeviceState",
    "DriverStats",
    "ForceSafety",
    "ForceSafetyConfig",
    "HapticDevice",
    "ReconnectPolicy",
    "Sample",
    "Vec3",
]

Vec3 = tuple[float, float, float]
ZERO: Vec3 = (0.0, 0.0, 0.0)


class DeviceState(NamedTuple):
    """One stylus sample in the device frame (x right, y up, z towards the operator).

    ``position`` m; ``velocity`` m/s; ``buttons`` bitmask (bit 0 = button 1); ``timestamp`` s
    of the driver's monotonic clock; ``seq`` strictly increasing per state returned by this
    driver object (across reconnects); ``force`` N, the force last written to the device
    (after the safety chain) when the sample was returned.
    """

    position: Vec3
    velocity: Vec3
    buttons: int
    timestamp: float
    seq: int
    force: Vec3 = ZERO


class Sample(NamedTuple):
    """What a backend's ``_read_internal`` returns: m, m/s, button bitmask, s (driver clock)."""

    position: Vec3
    velocity: Vec3
    buttons: int
    timestamp: float


@dataclass(frozen=True, slots=True)
class Capabilities:
    """What a device can do.

    ``axes`` force-output axes; ``max_force`` N (peak); ``max_continuous_force`` N;
    ``workspace`` (min corner, max corner) m in the device frame; ``rate_hz`` sample rate;
    ``device_watchdog`` whether the device zeroes force by itself when commands stop.
    """

    model: str
    axes: int
    max_force: float
    max_continuous_force: float
    workspace: tuple[Vec3, Vec3]
    rate_hz: float
    device_watchdog: bool = False

    def validate(self) -> None:
        """Raise :class:`DeviceConfigError` on a nonsensical capability report."""
        if self.axes != 3:
            raise DeviceConfigError(f"{self.model}: axes={self.axes}, only 3-axis devices")
        if not (math.isfinite(self.max_force) and self.max_force > 0.0):
            raise DeviceConfigError(f"{self.model}: max_force={self.max_force} N is invalid")
        if not (0.0 < self.max_continuous_force <= self.max_force):
            raise DeviceConfigError(
                f"{self.model}: max_continuous_force={self.max_continuous_force} N is invalid"
            )
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise DeviceConfigError(f"{self.model}: rate_hz={self.rate_hz} is invalid")


@dataclass(frozen=True, slots=True)
class ForceSafetyConfig:
    """Force-safety settings (see the module docstring for the chain).

    ``max_force`` N (None: the device's; a higher value than the device's is capped to it);
    ``max_force_rate`` N/s; ``small_force`` N and ``small_force_cycles`` for the ramp-in gate;
    ``ramp_time`` s (0 disables the ramp, not the small-force gate); ``watchdog_timeout`` s;
    ``continuous_force`` N (None: the device's), ``thermal_time_s`` s and ``budget_knee``
    (fraction of the continuous force where the limit starts to fall) for the budget.
    """

    max_force: float | None = None
    max_force_rate: float = 200.0
    small_force: float = 0.2
    small_force_cycles: int = 5
    ramp_time: float = 1.0
    watchdog_timeout: float = 0.05
    continuous_force: float | None = None
    thermal_time_s: float = 10.0
    budget_knee: float = 0.8

    def __post_init__(self) -> None:
        checks: list[tuple[str, bool]] = [
            ("max_force", self.max_force is None or (0.0 < self.max_force < math.inf)),
            ("max_force_rate", 0.0 < self.max_force_rate <= math.inf),
            ("small_force", 0.0 < self.small_force < math.inf),
            ("small_force_cycles", self.small_force_cycles >= 1),
            ("ramp_time", 0.0 <= self.ramp_time < math.inf),
            ("watchdog_timeout", 0.0 < self.watchdog_timeout < math.inf),
            ("continuous_force", self.continuous_force is None or (0.0 < self.continuous_force < math.inf)),
            ("thermal_time_s", 0.0 < self.thermal_time_s < math.inf),
            ("budget_knee", 0.0 < self.budget_knee < 1.0),
        ]
        for key, ok in checks:
            if not ok:
                raise DeviceConfigError(f"safety.{key}={getattr(self, key)!r} is out of range")


@dataclass(frozen=True, slots=True)
class ReconnectPolicy:
    """Reconnect with exponential backoff: first attempt after ``initial_delay`` s, each failure
    multiplies the delay by ``factor`` up to ``max_delay`` s. ``enabled=False`` stays down until
    :meth:`HapticDevice.reconnect` is called."""

    enabled: bool = True
    initial_delay: float = 0.0
    max_delay: float = 2.0
    factor: float = 2.0
    first_retry_delay: float = 0.05

    def __post_init__(self) -> None:
        if not (0.0 <= self.initial_delay <= self.max_delay and self.factor >= 1.0):
            raise DeviceConfigError(f"reconnect policy {self!r} is inconsistent")
        if not 0.0 < self.first_retry_delay <= self.max_delay:
            raise DeviceConfigError("reconnect.first_retry_delay must be in (0, max_delay]")


@dataclass(slots=True)
class DriverStats:
    """Counters kept by the base (backends add ``protocol_errors`` and ``error_frames``)."""

    samples: int = 0
    commands: int = 0
    rejected_commands: int = 0
    saturated_commands: int = 0
    rate_limited_commands: int = 0
    watchdog_trips: int = 0
    faults: int = 0
    disconnects: int = 0
    reconnects: int = 0
    reconnect_failures: int = 0
    protocol_errors: int = 0
    error_frames: int = 0


def _norm(v: Sequence[float]) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


Phase = Literal["waiting", "ramping", "engaged"]


@dataclass(slots=True)
class ForceSafety:
    """The force-safety state machine (saturation, ramp-in gate, rate limit); pure, clocked by
    the caller. Output forces are N; ``now`` is s of the driver clock."""

    config: ForceSafetyConfig
    device_max_force: float
    device_continuous_force: float | None = None
    phase: Phase = "waiting"
    output: Vec3 = ZERO
    last_saturated: bool = False
    last_rate_limited: bool = False
    heat: float = 0.0  #: N^2: the output's |F|^2 averaged over thermal_time_s
    budget_limited: int = 0  #: commands the continuous-force budget cut
    _quiet: int = 0
    _ramp_start: float = 0.0
    _last_time: float | None = None
    _heating_dt: float = math.nan  #: the dt (s) ``_heating`` was computed for
    _heating: float = 0.0

    @property
    def continuous_force(self) -> float:
        """F_c (N): the configured continuous force, else the device's, else unbounded."""
        fc = self.config.continuous_force if self.config.continuous_force is not None else self.device_continuous_force
        return math.inf if fc is None else fc

    @property
    def rms_force(self) -> float:
        """The output's running RMS (N) over ``thermal_time_s``."""
        return math.sqrt(self.heat)

    def budget_limit(self) -> float:
        """The continuous-force budget's limit now (N; see the module docstring, 4b)."""
        fc = self.continuous_force
        if not math.isfinite(fc):
            return math.inf
        knee = self.config.budget_knee * fc
        rms = self.rms_force
        if rms <= knee:
            return self.device_max_force
        share = min(1.0, (rms - knee) / (fc - knee))
        return max(fc, self.device_max_force - (self.device_max_force - fc) * share)

    def limit(self, derated: float | None) -> float:
        """The current saturation limit, N."""
        return self._limit(derated, self.budget_limit())

    def _limit(self, derated: float | None, budget: float) -> float:
        lim = min(self.device_max_force, budget)
        if self.config.max_force is not None:
            lim = min(lim, self.config.max_force)
        if derated is not None:
            lim = min(lim, max(0.0, derated))
        return lim

    def rearm(self, now: float) -> None:
        """Zero the output and wait for a small command before ramping in again."""
        self.phase = "waiting"
        self._quiet = 0
        self.output = ZERO
        self._last_time = now

    def filter(self, command: Vec3, now: float, derated: float | None = None) -> Vec3:
        """Return the force to write for a validated, finite ``command`` (N)."""
        cfg = self.config
        dt = 0.0 if self._last_time is None else min(max(now - self._last_time, 0.0), 0.1)
        if dt != self._heating_dt:  # the heating factor, once per period length
            self._heating_dt = dt
            self._heating = 1.0 - math.exp(-dt / cfg.thermal_time_s)
        heating = self._heating
        budget = self.budget_limit()
        lim = self._limit(derated, budget)
        fc = self.continuous_force
        budget_bound = lim < self.device_max_force and lim == budget
        if heating > 0.0 and math.isfinite(fc):
            # never heat past the budget within this step, whatever its length
            hard = math.sqrt(max(0.0, self.heat + (fc * fc - self.heat) / heating))
            if hard < lim:
                lim, budget_bound = hard, True
        mag = _norm(command)
        requested = mag
        target = command
        self.last_saturated = mag > lim
        if self.last_saturated:
            s = lim / mag if mag > 0.0 else 0.0
            target = (command[0] * s, command[1] * s, command[2] * s)
            mag = lim
        if self.phase == "waiting":
            self._quiet = self._quiet + 1 if mag < cfg.small_force else 0
            if self._quiet >= cfg.small_force_cycles:
                self.phase = "ramping" if cfg.ramp_time > 0.0 else "engaged"
                self._ramp_start = now
            target = ZERO
        if self.phase == "ramping":
            scale = min(1.0, max(0.0, (now - self._ramp_start) / cfg.ramp_time))
            if scale >= 1.0:
                self.phase = "engaged"
            target = (target[0] * scale, target[1] * scale, target[2] * scale)
        last = self.output
        self._last_time = now
        delta = (target[0] - last[0], target[1] - last[1], target[2] - last[2])
        step = _norm(delta)
        max_step = cfg.max_force_rate * dt
        self.last_rate_limited = step > max_step
        if self.last_rate_limited:
            s = max_step / step
            delta = (delta[0] * s, delta[1] * s, delta[2] * s)
        out = (last[0] + delta[0], last[1] + delta[1], last[2] + delta[2])
        # Saturate again: rounding in the rate limit must never exceed the limit.
        out_mag = _norm(out)
        if out_mag > lim:
            s = lim / out_mag
            out = (out[0] * s, out[1] * s, out[2] * s)
            out_mag = lim
        if requested > lim and budget_bound:
            self.budget_limited += 1
        self.output = out
        # the motors heat: h moves towards |F|^2 (exact for a force held over dt)
        self.heat += (out_mag * out_mag - self.heat) * heating
        return out


def _coerce(cls: type[Any], value: Any, key: str) -> Any:
    """Build a settings dataclass from itself, None or a mapping, naming a bad key."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        names = {f.name for f in dataclasses.fields(cls)}
        for k in value:
            if k not in names:
                raise DeviceConfigError(f"{key}.{k}: unknown option (known: {sorted(names)})")
        try:
            return cls(**value)
        except TypeError as exc:
            raise DeviceConfigError(f"{key}: {exc}") from exc
    raise DeviceConfigError(f"{key}: expected a table, got {type(value).__name__}")


class HapticDevice(abc.ABC):
    """A haptic device. Use as a context manager, or call :meth:`open` and :meth:`close`.

    ``safety`` (:class:`ForceSafetyConfig` or a mapping), ``reconnect``
    (:class:`ReconnectPolicy` or a mapping), ``read_timeout`` s (default for :meth:`read`),
    ``recorder`` (a :class:`~drivers.devicelog.DeviceLogWriter` that gets every state and
    command), ``clock`` (monotonic seconds; default :func:`time.monotonic`).
    """

    #: The registry name of the backend.
    backend: ClassVar[str] = "abstract"

    def __init__(
        self,
        *,
        safety: ForceSafetyConfig | Mapping[str, Any] | None = None,
        reconnect: ReconnectPolicy | Mapping[str, Any] | None = None,
        read_timeout: float = 0.1,
        recorder: DeviceLogWriter | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        if not 0.0 < read_timeout < math.inf:
            raise DeviceConfigError(f"read_timeout={read_timeout!r} must be > 0 s")
        self.safety_config: ForceSafetyConfig = _coerce(ForceSafetyConfig, safety, "safety")
        self.reconnect_policy: ReconnectPolicy = _coerce(ReconnectPolicy, reconnect, "reconnect")
        self.read_timeout = float(read_timeout)
        self.recorder = recorder
        self._clock: Callable[[], float] = clock if clock is not None else time.monotonic
        self._lock = threading.RLock()
        self._opened = False
        self._closed = False
        self._connected = False
        self._caps: Capabilities | None = None
        self._safety: ForceSafety | None = None
        self._stats = DriverStats()
        self._seq = 0
        self._last_ts = -math.inf
        self._last_command_time: float | None = None
        self._next_attempt = 0.0
        self._delay = 0.0
        self._last_error: DeviceError | None = None

    # ----------------------------------------------------------------- hooks
    @abc.abstractmethod
    def _open_internal(self) -> Capabilities:
        """Connect to the device and return its capabilities; raise a DeviceError on failure."""

    @abc.abstractmethod
    def _close_internal(self) -> None:
        """Release the device; must not raise for an already broken link."""

    @abc.abstractmethod
    def _read_internal(self, timeout: float) -> Sample | None:
        """Return the newest sample, waiting at most ``timeout`` s; None on timeout."""

    @abc.abstractmethod
    def _write_force_internal(self, force: Vec3) -> None:
        """Write an already safe force (N, device frame) to the device."""

    def _force_limit_internal(self) -> float | None:
        """A device-specific, lower force limit (N) e.g. from motor temperature; None: none."""
        return None

    def _sleep(self, seconds: float) -> None:
        """Wait ``seconds`` s of the driver clock (simulated backends advance their clock)."""
        if seconds > 0.0:
            time.sleep(seconds)

    # ------------------------------------------------------------ public API
    @property
    def is_open(self) -> bool:
        """True between a successful :meth:`open` and :meth:`close`."""
        return self._opened and not self._closed

    @property
    def connected(self) -> bool:
        """True while the link is up (False while reconnecting)."""
        return self.is_open and self._connected

    @property
    def capabilities(self) -> Capabilities:
        """The capabilities reported at the last (re)connect."""
        if self._caps is None:
            raise DeviceStateError(f"{self.backend}: capabilities unknown before open()")
        return self._caps

    @property
    def force_budget(self) -> tuple[float, float]:
        """The continuous-force budget now: (running RMS of the output, its bound F_c), N."""
        if self._safety is None:
            return 0.0, math.inf
        return self._safety.rms_force, self._safety.continuous_force

    @property
    def stats(self) -> DriverStats:
        """A snapshot of the driver counters."""
        return dataclasses.replace(self._stats)

    @property
    def safety_phase(self) -> Phase:
        """``waiting`` (force held at zero), ``ramping`` or ``engaged``."""
        return self._safety.phase if self._safety is not None else "waiting"

    @property
    def applied_force(self) -> Vec3:
        """The force (N) last written to the device."""
        return self._safety.output if self._safety is not None else ZERO

    @property
    def force_limit(self) -> float:
        """The current saturation limit (N), including derating."""
        if self._safety is None:
            raise DeviceStateError(f"{self.backend}: not open")
        return self._safety.limit(self._force_limit_internal())

    def open(self) -> Self:
        """Connect; raises a :class:`DeviceError` subclass when the device is not usable."""
        with self._lock:
            if self._closed:
                raise DeviceStateError(f"{self.backend}: a closed device cannot be reopened")
            if self._opened:
                return self
            self._connect()
            self._opened = True
            return self

    def close(self) -> None:
        """Zero the force and release the device; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if not self._opened:
                return
            if self._connected:
                self._best_effort_zero()
            self._connected = False
            self._close_internal()

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_opened", False) and not getattr(self, "_closed", True):
            warnings.warn(
                f"{type(self).__name__} was not closed; closing it now", ResourceWarning,
                stacklevel=2,
            )
            with contextlib.suppress(Exception):
                self.close()

    def read(self, timeout: float | None = None) -> DeviceState:
        """Return the newest stylus state, waiting at most ``timeout`` s (default
        ``read_timeout``). Raises :class:`DeviceTimeoutError`, :class:`DeviceConnectionError`
        (the driver is reconnecting with backoff; call again), or :class:`DeviceFaultError`."""
        wait = self.read_timeout if timeout is None else float(timeout)
        with self._lock:
            self._require_open()
            if not self._connected:
                self._maybe_reconnect(wait)
            try:
                sample = self._read_internal(wait)
            except DeviceConnectionError as exc:
                self._on_disconnect(exc)
                raise
            except ProtocolError:
                self._stats.protocol_errors += 1
                raise
            except DeviceError as exc:  # a fault, an API error, anything else: force to zero
                self._on_fault(exc)
                raise
            now = self._clock()
            self._service_watchdog(now)
            if sample is None:
                raise DeviceTimeoutError(f"{self.backend}: no sample within {wait:.3f} s")
            (px, py, pz), (vx, vy, vz) = sample.position, sample.velocity
            # a finite sum means every term is finite (NaN and inf propagate); only a
            # non-finite sum needs the term-by-term check
            if not math.isfinite(px + py + pz + vx + vy + vz + sample.timestamp) and not all(
                map(math.isfinite, (px, py, pz, vx, vy, vz, sample.timestamp))
            ):
                self._stats.protocol_errors += 1
                raise ProtocolError(f"{self.backend}: non-finite sample {sample!r} dropped")
            ts = max(sample.timestamp, self._last_ts)
            self._last_ts = ts
            state = DeviceState(
                sample.position, sample.velocity, int(sample.buttons), ts, self._seq,
                self.applied_force,
            )
            self._seq += 1
            self._stats.samples += 1
            if self.recorder is not None:
                self.recorder.write_state(state)
            return state

    def command_force(self, force: Sequence[float] | Any) -> Vec3:
        """Command a force (N, device frame, 3 components); returns the force actually written
        after the safety chain. NaN/inf or a wrong shape raises :class:`UnsafeForceError` and
        zeroes the output."""
        with self._lock:
            self._require_open()
            try:
                vec = tuple(map(float, force))
            except (TypeError, ValueError) as exc:
                self._reject()
                raise UnsafeForceError(f"force {force!r} is not 3 numbers (N)") from exc
            if len(vec) != 3 or not all(map(math.isfinite, vec)):
                self._reject()
                raise UnsafeForceError(f"force {force!r} rejected: need 3 finite values (N)")
            if not self._connected:
                raise DeviceConnectionError(f"{self.backend}: disconnected, force not written")
            assert self._safety is not None
            now = self._clock()
            self._last_command_time = now
            out = self._safety.filter((vec[0], vec[1], vec[2]), now, self._force_limit_internal())
            self._stats.commands += 1
            self._stats.saturated_commands += int(self._safety.last_saturated)
            self._stats.rate_limited_commands += int(self._safety.last_rate_limited)
            self._write(out)
            if self.recorder is not None:
                self.recorder.write_command(now, (vec[0], vec[1], vec[2]), out)
            return out

    def zero_force(self) -> None:
        """Write zero now (bypasses the rate limit) and re-arm the ramp-in gate."""
        with self._lock:
            self._require_open()
            if self._connected and self._safety is not None:
                self._safety.rearm(self._clock())
                self._write(ZERO)

    def reconnect(self) -> None:
        """Drop and re-establish the link now (ignores the backoff schedule)."""
        with self._lock:
            self._require_open()
            if self._connected:
                self._on_disconnect(DeviceConnectionError(f"{self.backend}: reconnect requested"))
            self._next_attempt = -math.inf
            self._maybe_reconnect(0.0)

    # -------------------------------------------------------------- internals
    def _require_open(self) -> None:
        if not self._opened:
            raise DeviceStateError(f"{self.backend}: call open() first")
        if self._closed:
            raise DeviceStateError(f"{self.backend}: device is closed")

    def _connect(self) -> None:
        caps = self._open_internal()
        try:
            caps.validate()
        except DeviceError:
            self._close_internal()
            raise
        self._caps = caps
        self._safety = ForceSafety(self.safety_config, caps.max_force, caps.max_continuous_force)
        self._safety.rearm(self._clock())
        self._connected = True
        self._last_command_time = None
        try:
            self._write_force_internal(ZERO)
        except DeviceError:
            self._connected = False
            self._close_internal()
            raise

    def _write(self, out: Vec3) -> None:
        try:
            self._write_force_internal(out)
        except DeviceConnectionError as exc:
            self._on_disconnect(exc)
            raise
        except DeviceError as exc:
            self._on_fault(exc)
            raise

    def _best_effort_zero(self) -> None:
        if self._safety is not None:
            self._safety.rearm(self._clock())
        with contextlib.suppress(DeviceError):
            self._write_force_internal(ZERO)

    def _reject(self) -> None:
        self._stats.rejected_commands += 1
        if self._connected:
            self._best_effort_zero()

    def _service_watchdog(self, now: float) -> None:
        safety = self._safety
        if safety is None or not self._connected:
            return
        last = self._last_command_time
        if last is not None and now - last > self.safety_config.watchdog_timeout:
            self._last_command_time = None
            if safety.output != ZERO or safety.phase != "waiting":
                self._stats.watchdog_trips += 1
                self._best_effort_zero()

    def _on_fault(self, exc: DeviceError) -> None:
        self._stats.faults += 1
        self._last_error = exc
        self._best_effort_zero()

    def _on_disconnect(self, exc: DeviceConnectionError) -> None:
        self._stats.disconnects += 1
        self._last_error = exc
        if self._connected:
            self._best_effort_zero()
        self._connected = False
        with contextlib.suppress(DeviceError):
            self._close_internal()
        self._delay = self.reconnect_policy.initial_delay
        self._next_attempt = self._clock() + self._delay

    def _maybe_reconnect(self, wait: float) -> None:
        policy = self.reconnect_policy
        if not policy.enabled and self._next_attempt != -math.inf:
            raise DeviceConnectionError(
                f"{self.backend}: disconnected ({self._last_error}); reconnect is disabled"
            )
        remaining = self._next_attempt - self._clock()
        if remaining > 0.0:
            self._sleep(min(remaining, wait))
            remaining = self._next_attempt - self._clock()
            if remaining > 0.0:
                raise DeviceConnectionError(
                    f"{self.backend}: disconnected ({self._last_error}); "
                    f"next reconnect attempt in {remaining:.3f} s"
                )
        try:
            self._connect()
        except DeviceError as exc:
            self._stats.reconnect_failures += 1
            self._last_error = exc
            self._delay = min(
                policy.max_delay,
                max(self._delay * policy.factor, policy.first_retry_delay),
            )
            self._next_attempt = self._clock() + self._delay
            raise DeviceConnectionError(
                f"{self.backend}: reconnect failed ({exc}); retry in {self._delay:.3f} s"
            ) from exc
        self._stats.reconnects += 1
