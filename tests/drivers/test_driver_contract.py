"""The driver contract, run against every backend (like python-can's back2back tests).

Each parameter is a backend with a probe into the device side of its link, so forces are
checked where the device received them, not where the driver thinks it sent them. Loops are
bounded by iteration count and a deadline; nothing asserts on elapsed time.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import pytest
from driver_harness import Harness, HarnessFactory, bounded, wait_for

from drivers.base import ZERO, HapticDevice, Vec3
from drivers.errors import (
    DeviceConnectionError,
    DeviceError,
    DeviceStateError,
    DeviceTimeoutError,
    UnsafeForceError,
)

#: Force quantisation of the slowest link (the CAN frame carries 1 mN) plus margin, N.
TOL = 2.5e-3
FAST: dict[str, Any] = {"ramp_time": 0.0, "max_force_rate": 1e6}


def _norm(v: Vec3) -> float:
    return math.sqrt(sum(c * c for c in v))


def _close(a: Vec3, b: Vec3, tol: float = TOL) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def _cycle(dev: HapticDevice, force: Vec3) -> Vec3:
    """One servo cycle: command, then read (the read also services the watchdog)."""
    out = dev.command_force(force)
    dev.read(timeout=1.0)
    return out


def _engage(dev: HapticDevice) -> None:
    for _ in bounded(2000):
        _cycle(dev, ZERO)
        if dev.safety_phase == "engaged":
            return
    raise AssertionError(f"never engaged (phase {dev.safety_phase})")


def _drive_until(h: Harness, force: Vec3, target: Vec3, tol: float = TOL) -> Vec3:
    """Command ``force`` each cycle until the device side renders ``target``; return it."""
    seen = ZERO
    for _ in bounded():
        _cycle(h.device, force)
        seen = h.device_force()
        if _close(seen, target, tol):
            return seen
    raise AssertionError(f"device renders {seen}, expected {target}")


def _wait_device_zero(h: Harness, command: Vec3 | None = None) -> None:
    for _ in bounded():
        if command is not None:
            h.device.command_force(command)
        h.device.read(timeout=1.0)
        if _close(h.device_force(), ZERO, 1e-9):
            return
    raise AssertionError(f"device force stayed {h.device_force()}")


def test_open_reports_capabilities(make_harness: HarnessFactory) -> None:
    h = make_harness()
    with pytest.raises(DeviceStateError):
        h.device.read()
    with h.device as dev:
        caps = dev.capabilities
        assert caps.axes == 3
        assert 0.0 < caps.max_continuous_force <= caps.max_force
        assert caps.max_force == pytest.approx(3.3, abs=0.06)
        assert caps.rate_hz >= 100.0
        lo, hi = caps.workspace
        assert all(a < b for a, b in zip(lo, hi, strict=True))
        assert dev.connected and dev.safety_phase == "waiting"


def test_read_rate_and_state_fields(make_harness: HarnessFactory) -> None:
    h = make_harness()
    with h.device as dev:
        states = [dev.read(timeout=1.0) for _ in range(60)]
        lo, hi = dev.capabilities.workspace
        for prev, cur in itertools.pairwise(states):
            assert cur.seq == prev.seq + 1
            assert cur.timestamp >= prev.timestamp
        for s in states:
            assert all(math.isfinite(c) for c in (*s.position, *s.velocity))
            assert all(lo[i] - 0.01 <= s.position[i] <= hi[i] + 0.01 for i in range(3))
            assert isinstance(s.buttons, int) and s.buttons >= 0
        # Every read returns a new device sample, so reads cannot outpace the device rate.
        span = states[-1].timestamp - states[0].timestamp
        assert span / (len(states) - 1) >= 0.5 / dev.capabilities.rate_hz
        assert dev.stats.samples == 60


def test_force_round_trip(make_harness: HarnessFactory) -> None:
    h = make_harness(safety=FAST)
    with h.device as dev:
        _engage(dev)
        target = (0.5, -0.3, 0.2)
        seen = _drive_until(h, target, target)
        assert _close(seen, target)
        assert dev.applied_force == pytest.approx(target)
        state = dev.read(timeout=1.0)
        assert state.force == pytest.approx(target)


def test_rendered_force_moves_the_stylus(make_harness: HarnessFactory) -> None:
    h = make_harness(safety=FAST)
    with h.device as dev:
        _engage(dev)
        x0 = dev.read(timeout=1.0).position[0]
        x = x0
        for _ in bounded(3000):
            _cycle(dev, (1.0, 0.0, 0.0))
            x = dev.read(timeout=1.0).position[0]
            if x > x0 + 0.005:
                break
        assert x > x0 + 0.005, "1 N along +x did not move the stylus towards +x"


@pytest.mark.parametrize(("limit", "expected"), [(None, "device"), (1.0, 1.0), (50.0, "device")])
def test_saturation(make_harness: HarnessFactory, limit: float | None, expected: Any) -> None:
    h = make_harness(safety={**FAST, "max_force": limit})
    with h.device as dev:
        lim = dev.capabilities.max_force if expected == "device" else float(expected)
        _engage(dev)
        command = (10.0, -10.0, 5.0)
        direction = tuple(c / _norm(command) for c in command)
        for _ in bounded(50):
            out = _cycle(dev, command)
            assert _norm(out) <= lim + 1e-9
        assert _norm(out) == pytest.approx(lim)
        assert out == pytest.approx(tuple(lim * d for d in direction))
        seen = _drive_until(h, command, out)
        assert _norm(seen) <= lim + TOL
        assert dev.stats.saturated_commands >= 50


@pytest.mark.parametrize("bad", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0),
                                 (0.0, 0.0, -math.inf), (1.0, 2.0), (1.0, 2.0, 3.0, 4.0), "abc"])
def test_nan_inf_and_bad_shapes_rejected(make_harness: HarnessFactory, bad: Any) -> None:
    h = make_harness(safety=FAST)
    with h.device as dev:
        _engage(dev)
        _drive_until(h, (0.5, 0.0, 0.0), (0.5, 0.0, 0.0))
        with pytest.raises(UnsafeForceError):
            dev.command_force(bad)
        assert dev.stats.rejected_commands == 1
        assert dev.applied_force == ZERO
        _wait_device_zero(h)
        assert dev.safety_phase == "waiting"


def test_watchdog_zeroes_force(make_harness: HarnessFactory) -> None:
    h = make_harness(safety={**FAST, "watchdog_timeout": 0.05})
    with h.device as dev:
        _engage(dev)
        _drive_until(h, (0.8, 0.0, 0.0), (0.8, 0.0, 0.0))
        _wait_device_zero(h)  # reads only: no new command
        assert dev.stats.watchdog_trips >= 1
        assert dev.applied_force == ZERO
        # After a trip the ramp-in gate is re-armed: a large command is not rendered.
        assert dev.safety_phase == "waiting"
        assert dev.command_force((0.8, 0.0, 0.0)) == ZERO


def test_ramp_in_waits_for_small_force_then_ramps(make_harness: HarnessFactory) -> None:
    h = make_harness(safety={"ramp_time": 1.0, "max_force_rate": 1e6, "small_force_cycles": 5,
                             "watchdog_timeout": 5.0})
    with h.device as dev:
        for _ in range(30):  # a large command right after connect is held at zero
            assert _cycle(dev, (1.0, 0.0, 0.0)) == ZERO
            assert dev.safety_phase == "waiting"
        assert _close(h.device_force(), ZERO, 1e-9)
        for _ in range(4):  # 4 small commands: not enough
            _cycle(dev, (0.1, 0.0, 0.0))
        assert dev.safety_phase == "waiting"
        _cycle(dev, (0.1, 0.0, 0.0))
        assert dev.safety_phase == "ramping"
        outputs = []
        for _ in bounded(20000):
            outputs.append(_cycle(dev, (1.0, 0.0, 0.0))[0])
            if dev.safety_phase == "engaged":
                break
        assert dev.safety_phase == "engaged"
        assert outputs[0] < 1.0
        assert all(b >= a - 1e-12 for a, b in itertools.pairwise(outputs))
        assert outputs[-1] == pytest.approx(1.0)
        _drive_until(h, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0))


def test_rate_limit_bounds_a_step(make_harness: HarnessFactory) -> None:
    h = make_harness(safety={"ramp_time": 0.0, "max_force_rate": 5.0})
    with h.device as dev:
        _engage(dev)
        first = _cycle(dev, (2.0, 0.0, 0.0))
        # one step may move at most 5 N/s * 0.1 s (the longest interval the limiter credits)
        assert 0.0 <= first[0] <= 0.5 + 1e-9
        outputs = [first[0]]
        for _ in bounded():
            outputs.append(_cycle(dev, (2.0, 0.0, 0.0))[0])
            if outputs[-1] >= 2.0 - 1e-9:
                break
        assert outputs[-1] == pytest.approx(2.0)
        assert all(b >= a for a, b in itertools.pairwise(outputs))
        assert dev.stats.rate_limited_commands >= 1


def test_reconnect_after_fault(make_harness: HarnessFactory) -> None:
    h = make_harness(safety=FAST, reconnect={"first_retry_delay": 0.01, "max_delay": 0.05})
    with h.device as dev:
        _engage(dev)
        _drive_until(h, (0.6, 0.0, 0.0), (0.6, 0.0, 0.0))
        h.inject_fault()
        failures = 0
        recovered = False
        for _ in bounded(20000):
            try:
                dev.read(timeout=0.2)
            except DeviceConnectionError:
                failures += 1
                continue
            except DeviceTimeoutError:
                continue
            if failures and dev.connected:
                recovered = True
                break
            try:
                dev.command_force((0.6, 0.0, 0.0))
            except DeviceConnectionError:
                failures += 1
        assert failures >= 1, "the injected fault was not reported"
        assert recovered, f"never reconnected: {dev.stats}"
        stats = dev.stats
        assert stats.disconnects >= 1 and stats.reconnects >= 1
        assert dev.safety_phase == "waiting"
        # the gate holds a large command at zero after the reconnect
        assert dev.command_force((0.6, 0.0, 0.0)) == ZERO
        _wait_device_zero(h, command=(0.6, 0.0, 0.0))
        _engage(dev)
        _drive_until(h, (0.4, 0.0, 0.0), (0.4, 0.0, 0.0))


def test_close_zeroes_force_and_is_final(make_harness: HarnessFactory) -> None:
    h = make_harness(safety=FAST)
    dev = h.device
    dev.open()
    _engage(dev)
    _drive_until(h, (0.7, 0.0, 0.0), (0.7, 0.0, 0.0))
    dev.close()
    dev.close()  # idempotent
    assert not dev.is_open
    with pytest.raises(DeviceStateError):
        dev.read()
    with pytest.raises(DeviceStateError):
        dev.command_force(ZERO)
    with pytest.raises(DeviceStateError):
        dev.open()
    assert wait_for(lambda: _close(h.device_force(), ZERO, 1e-9))


def test_errors_belong_to_the_project_tree(make_harness: HarnessFactory) -> None:
    from companion.errors import DeviceError as CompanionDeviceError
    from companion.errors import HapticCbfError

    h = make_harness()
    with h.device as dev:
        try:
            dev.command_force((math.nan, 0, 0))
        except DeviceError as exc:
            assert isinstance(exc, CompanionDeviceError)
            assert isinstance(exc, HapticCbfError)
            assert isinstance(exc, ValueError)
        else:
            raise AssertionError("NaN accepted")
