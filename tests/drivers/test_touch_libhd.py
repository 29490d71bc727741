"""The ``touch`` backend against the fake libHD (built from C by the fixture), plus the
real-device test that is skipped when no OpenHaptics device is present."""

from __future__ import annotations

import ctypes.util
import os

import pytest
from driver_harness import FakeHD, bounded

from drivers.base import ZERO
from drivers.errors import (
    BackendUnavailableError,
    DeviceApiError,
    DeviceConnectionError,
    DeviceError,
    DeviceTimeoutError,
    ForceLimitError,
    MotorTemperatureError,
)
from drivers.touch import (
    HD_ERRORS,
    HD_FORCE_OUTPUT,
    HD_FORCE_RAMPING,
    HD_MAX_FORCE_CLAMPING,
    TouchDevice,
    hd_error,
)

FAST = {"ramp_time": 0.0, "max_force_rate": 1e6}


def _device(fake: FakeHD, **options: object) -> TouchDevice:
    return TouchDevice(library=str(fake.path), **options)  # type: ignore[arg-type]


def _engage(dev: TouchDevice) -> None:
    for _ in bounded():
        dev.command_force(ZERO)
        dev.read(timeout=1.0)
        if dev.safety_phase == "engaged":
            return
    raise AssertionError("never engaged")


def test_open_initialises_by_name_and_enables_device_safety(fake_hd: FakeHD) -> None:
    with _device(fake_hd, device_name="Left Touch") as dev:
        assert fake_hd.init_name() == "Left Touch"
        assert fake_hd.enabled(HD_FORCE_OUTPUT) == 1
        assert fake_hd.enabled(HD_MAX_FORCE_CLAMPING) == 1
        assert fake_hd.enabled(HD_FORCE_RAMPING) == 1
        assert fake_hd.running() == 1
        caps = dev.capabilities
        assert caps.model == "Touch (fake libHD)"
        assert caps.max_force == pytest.approx(3.3)
        assert caps.max_continuous_force == pytest.approx(0.88)
        assert caps.workspace == ((-0.08, -0.06, -0.035), (0.08, 0.06, 0.035))
        assert caps.rate_hz == 1000.0
        dev.read(timeout=1.0)
    assert fake_hd.running() == 0 and fake_hd.initialised() == 0
    assert fake_hd.disable_calls() == 1


def test_default_device_and_max_force_read_from_the_device(fake_hd: FakeHD) -> None:
    fake_hd.set_max_force(2.5)
    with _device(fake_hd) as dev:
        assert fake_hd.init_name() == "<HD_DEFAULT_DEVICE>"
        assert dev.capabilities.max_force == pytest.approx(2.5)


def test_forces_are_written_inside_servo_frames_in_newtons(fake_hd: FakeHD) -> None:
    with _device(fake_hd, safety=FAST) as dev:
        _engage(dev)
        for _ in bounded():
            dev.command_force((0.3, -0.2, 0.1))
            dev.read(timeout=1.0)
            if fake_hd.last_force() == pytest.approx((0.3, -0.2, 0.1)):
                break
        assert fake_hd.last_force() == pytest.approx((0.3, -0.2, 0.1))
        assert fake_hd.forces_outside_frame() == 0
        assert fake_hd.frames() > 0
        assert fake_hd.max_force_norm_seen() <= 3.3 + 1e-9
        assert fake_hd.forces_clamped() == 0  # the driver saturates before the device has to


def test_positions_and_buttons_convert_from_mm(fake_hd: FakeHD) -> None:
    fake_hd.set_buttons(0b10)
    with _device(fake_hd, safety=FAST) as dev:
        _engage(dev)
        x = 0.0
        for _ in bounded():
            dev.command_force((0.5, 0.0, 0.0))
            s = dev.read(timeout=1.0)
            x = s.position[0]
            if abs(x - 0.01) < 2e-4:  # 0.5 N on the fake's 50 N/m spring: 10 mm = 0.01 m
                break
        assert abs(x - 0.01) < 2e-4
        assert s.buttons == 0b10


@pytest.mark.parametrize(("code", "cls"), [
    (0x0200, MotorTemperatureError), (0x0201, ForceLimitError), (0x0202, ForceLimitError),
    (0x0203, ForceLimitError), (0x0104, DeviceApiError), (0x0400, DeviceApiError),
])
def test_servo_errors_map_to_the_error_tree_and_zero_the_force(
    fake_hd: FakeHD, code: int, cls: type[DeviceError]
) -> None:
    with _device(fake_hd, safety=FAST) as dev:
        _engage(dev)
        for _ in bounded():
            dev.command_force((0.5, 0.0, 0.0))
            dev.read(timeout=1.0)
            if fake_hd.last_force()[0] == pytest.approx(0.5):
                break
        fake_hd.inject_error(code, 0)
        with pytest.raises(cls) as info:
            for _ in bounded(5000):
                dev.command_force((0.5, 0.0, 0.0))
                dev.read(timeout=1.0)
        assert info.value.code == code  # type: ignore[attr-defined]
        assert HD_ERRORS[code][0] in str(info.value)
        assert dev.connected and dev.stats.faults == 1
        assert dev.safety_phase == "waiting"
        for _ in bounded():
            dev.read(timeout=1.0)
            if fake_hd.last_force() == ZERO:
                break
        assert fake_hd.last_force() == ZERO


def test_comm_error_reconnects_with_backoff(fake_hd: FakeHD) -> None:
    with _device(fake_hd, reconnect={"first_retry_delay": 0.01, "max_delay": 0.02}) as dev:
        dev.read(timeout=1.0)
        fake_hd.set_init_failures(3)
        fake_hd.inject_error(0x0302, 0)
        with pytest.raises(DeviceConnectionError, match="HD_COMM_ERROR"):
            for _ in bounded(5000):
                dev.read(timeout=1.0)
        for _ in bounded(5000):
            try:
                dev.read(timeout=0.2)
            except DeviceConnectionError:
                continue
            break
        assert dev.connected
        assert dev.stats.reconnect_failures == 3 and dev.stats.reconnects == 1
        assert fake_hd.init_calls() == 5


def test_stalled_servo_loop_is_a_disconnect(fake_hd: FakeHD) -> None:
    with _device(fake_hd, stall_timeout=0.05, reconnect={"enabled": False}) as dev:
        dev.read(timeout=1.0)
        fake_hd.set_stall(1)
        timeouts = 0
        with pytest.raises(DeviceConnectionError, match="stalled"):
            for _ in bounded(5000):
                try:
                    dev.read(timeout=0.02)
                except DeviceTimeoutError:
                    timeouts += 1  # a late sample first times out, then counts as a stall
        assert dev.stats.disconnects == 1
        fake_hd.set_stall(0)
        with pytest.raises(DeviceConnectionError, match="disabled"):
            dev.read()
        dev.reconnect()
        assert dev.connected
        dev.read(timeout=1.0)


def test_motor_temperature_derates_towards_continuous_force(fake_hd: FakeHD) -> None:
    with _device(fake_hd, safety=FAST) as dev:
        assert dev.force_limit == pytest.approx(3.3)
        fake_hd.set_motor_temperature(0.825)  # halfway between derate_start 0.7 and full 0.95
        for _ in bounded():
            dev.read(timeout=1.0)
            if dev.motor_temperature == pytest.approx(0.825):
                break
        assert dev.force_limit == pytest.approx((3.3 + 0.88) / 2)
        _engage(dev)
        assert abs(dev.command_force((0.0, 0.0, 3.0))[2]) == pytest.approx((3.3 + 0.88) / 2)
        fake_hd.set_motor_temperature(0.99)
        for _ in bounded():
            dev.read(timeout=1.0)
            if dev.motor_temperature == pytest.approx(0.99):
                break
        assert dev.force_limit == 0.0
        assert dev.command_force((0.0, 0.0, 3.0)) == ZERO


def test_servo_watchdog_zeroes_without_the_service(fake_hd: FakeHD) -> None:
    with _device(fake_hd, safety={**FAST, "watchdog_timeout": 0.02}) as dev:
        _engage(dev)
        for _ in bounded():
            dev.command_force((0.4, 0.0, 0.0))
            dev.read(timeout=1.0)
            if fake_hd.last_force()[0] == pytest.approx(0.4):
                break
        from driver_harness import wait_for

        # no read, no command: the servo callback alone must zero the force
        assert wait_for(lambda: fake_hd.last_force() == ZERO)
        assert dev.servo_watchdog_trips == 1


def test_missing_library_names_what_to_install(tmp_path: os.PathLike[str]) -> None:
    dev = TouchDevice(library=os.path.join(str(tmp_path), "no-such-libHD.so"))
    with pytest.raises(BackendUnavailableError, match="OpenHaptics"):
        dev.open()
    dev.close()


def test_unknown_hd_error_code_is_a_device_fault() -> None:
    err = hd_error(0x0999, 3, "somewhere")
    assert isinstance(err, DeviceError) and "0x0999" in str(err)


def _real_libhd() -> str | None:
    return os.environ.get("HAPTIC_CBF_REAL_LIBHD") or ctypes.util.find_library("HD")


@pytest.mark.skipif(_real_libhd() is None, reason="no OpenHaptics libHD / Touch device here")
def test_real_touch_device() -> None:  # pragma: no cover - needs the hardware
    with TouchDevice(library=_real_libhd(), device_name=os.environ.get("HAPTIC_CBF_TOUCH_NAME"),
                     safety={"max_force": 0.5}) as dev:
        assert dev.capabilities.max_force > 0.0
        states = [dev.read(timeout=1.0) for _ in range(100)]
        assert states[-1].seq == states[0].seq + 99
        for _ in range(100):
            dev.command_force(ZERO)
            dev.read(timeout=1.0)
