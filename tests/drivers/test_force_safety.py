"""The base's force-safety chain as a pure state machine (explicit clock, no device)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import ZERO, ForceSafety, ForceSafetyConfig, ReconnectPolicy
from drivers.errors import DeviceConfigError

finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False, allow_infinity=False)
vec = st.tuples(finite, finite, finite)


def _norm(v: tuple[float, float, float]) -> float:
    return math.sqrt(sum(c * c for c in v))


def _engaged(cfg: ForceSafetyConfig, max_force: float = 3.3) -> ForceSafety:
    s = ForceSafety(cfg, max_force)
    s.rearm(0.0)
    t = 0.0
    for _ in range(cfg.small_force_cycles):
        t += 0.001
        s.filter(ZERO, t)
    return s


@settings(max_examples=200, deadline=None)
@given(commands=st.lists(vec, min_size=1, max_size=60),
       dts=st.lists(st.floats(min_value=0.0, max_value=0.2), min_size=60, max_size=60),
       derate=st.one_of(st.none(), st.floats(min_value=0.0, max_value=5.0)))
def test_output_never_exceeds_limit_or_rate(
    commands: list[tuple[float, float, float]], dts: list[float], derate: float | None
) -> None:
    cfg = ForceSafetyConfig(max_force=2.5, max_force_rate=40.0, ramp_time=0.05)
    s = _engaged(cfg)
    t = cfg.small_force_cycles * 0.001  # the time of the last engagement command
    last = s.output
    for cmd, dt in zip(commands, dts, strict=False):
        t += dt
        out = s.filter(cmd, t, derate)
        assert all(math.isfinite(c) for c in out)
        assert _norm(out) <= s.limit(derate) + 1e-9
        step = _norm(tuple(a - b for a, b in zip(out, last, strict=True)))  # type: ignore[arg-type]
        assert step <= cfg.max_force_rate * min(dt, 0.1) + 1e-9
        last = out


def test_saturation_keeps_direction() -> None:
    s = _engaged(ForceSafetyConfig(ramp_time=0.0, max_force_rate=math.inf))
    out = s.filter((30.0, 40.0, 0.0), 1.0)
    assert out == pytest.approx((3.3 * 0.6, 3.3 * 0.8, 0.0))
    assert s.last_saturated


def test_configured_limit_below_device_and_derating() -> None:
    s = _engaged(ForceSafetyConfig(max_force=1.0, ramp_time=0.0, max_force_rate=math.inf))
    assert s.limit(None) == 1.0
    assert s.limit(0.4) == 0.4
    assert _norm(s.filter((0.0, 0.0, 9.0), 1.0, 0.4)) == pytest.approx(0.4)
    big = ForceSafety(ForceSafetyConfig(max_force=10.0), 3.3)
    assert big.limit(None) == 3.3


def test_gate_needs_consecutive_small_commands() -> None:
    cfg = ForceSafetyConfig(small_force=0.2, small_force_cycles=3, ramp_time=0.0,
                            max_force_rate=math.inf)
    s = ForceSafety(cfg, 3.3)
    s.rearm(0.0)
    t = 0.0
    for cmd in [(0.1, 0, 0), (0.1, 0, 0), (0.5, 0, 0), (0.1, 0, 0), (0.1, 0, 0)]:
        t += 0.001
        assert s.filter(cmd, t) == ZERO  # the large one resets the count
    assert s.phase == "waiting"
    t += 0.001
    s.filter((0.19, 0.0, 0.0), t)
    assert s.phase == "engaged"
    t += 0.001
    assert s.filter((1.0, 0.0, 0.0), t) == (1.0, 0.0, 0.0)


def test_ramp_scales_linearly_with_time() -> None:
    cfg = ForceSafetyConfig(small_force_cycles=1, ramp_time=1.0, max_force_rate=math.inf)
    s = ForceSafety(cfg, 3.3)
    s.rearm(0.0)
    s.filter(ZERO, 10.0)
    assert s.phase == "ramping"
    assert s.filter((2.0, 0.0, 0.0), 10.25)[0] == pytest.approx(0.5)
    assert s.filter((2.0, 0.0, 0.0), 10.5)[0] == pytest.approx(1.0)
    assert s.filter((2.0, 0.0, 0.0), 11.0)[0] == pytest.approx(2.0)
    assert s.phase == "engaged"


def test_rearm_zeroes_immediately() -> None:
    s = _engaged(ForceSafetyConfig(ramp_time=0.0, max_force_rate=math.inf))
    s.filter((1.0, 1.0, 1.0), 2.0)
    s.rearm(2.001)
    assert s.output == ZERO and s.phase == "waiting"


@pytest.mark.parametrize("kwargs", [
    {"max_force": -1.0}, {"max_force": math.nan}, {"max_force_rate": 0.0}, {"small_force": 0.0},
    {"small_force_cycles": 0}, {"ramp_time": -1.0}, {"watchdog_timeout": 0.0},
])
def test_invalid_safety_config_names_the_key(kwargs: dict[str, float]) -> None:
    with pytest.raises(DeviceConfigError, match=next(iter(kwargs))):
        ForceSafetyConfig(**kwargs)  # type: ignore[arg-type]


def test_invalid_reconnect_policy() -> None:
    with pytest.raises(DeviceConfigError):
        ReconnectPolicy(initial_delay=5.0, max_delay=1.0)
    with pytest.raises(DeviceConfigError):
        ReconnectPolicy(factor=0.5)


# ---------------------------------------------------------------- continuous-force budget
def _budgeted(**kwargs: float) -> ForceSafety:
    cfg = ForceSafetyConfig(ramp_time=0.0, max_force_rate=math.inf, **kwargs)  # type: ignore[arg-type]
    s = ForceSafety(cfg, 3.3, 0.88)
    s.rearm(0.0)
    for k in range(cfg.small_force_cycles):
        s.filter(ZERO, (k + 1) * 0.001)
    return s


def test_budget_allows_the_peak_then_the_continuous_force() -> None:
    """A sustained 3.3 N push on a Touch (0.88 N continuous, 10 s heating): the peak while
    the RMS is under 0.8 * 0.88 N (hand-checked: 3.3^2 (1 - exp(-t/10)) = 0.704^2 at
    t = 0.466 s), then down to 0.88 N and held there."""
    s = _budgeted()
    t, out = 0.005, []
    for _ in range(20000):  # 20 s at 1 kHz
        t += 0.001
        out.append(_norm(s.filter((3.3, 0.0, 0.0), t)))
        assert s.rms_force <= 0.88 + 1e-9
    assert out[400] == pytest.approx(3.3)  # 0.4 s: still the peak
    assert out[600] < 3.3  # 0.6 s: derating
    assert out[-1] == pytest.approx(0.88, abs=1e-6)
    assert s.budget_limited > 0


@settings(max_examples=100, deadline=None)
@given(commands=st.lists(vec, min_size=50, max_size=400), hold=st.floats(min_value=0.001, max_value=0.1))
def test_budget_rms_never_exceeds_the_continuous_force(commands: list[tuple[float, float, float]], hold: float) -> None:
    s = _budgeted(thermal_time_s=0.5)  # a short time constant so that a few hundred commands heat it
    t = 0.005
    for cmd in commands:
        t += hold
        s.filter(cmd, t)
        assert s.rms_force <= 0.88 + 1e-9


def test_budget_follows_the_configured_continuous_force() -> None:
    s = _budgeted(continuous_force=0.5)
    assert s.continuous_force == 0.5
    with pytest.raises(DeviceConfigError, match="budget_knee"):
        ForceSafetyConfig(budget_knee=1.0)
