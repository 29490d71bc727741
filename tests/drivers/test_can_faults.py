"""CAN faults: every corrupted frame is detected, counted and never becomes a sample or a
rendered force; error frames, bus-off and a lost heartbeat are faults with reconnect."""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator

import can
import pytest
from driver_harness import bounded, wait_for

from drivers.base import ZERO, DeviceState
from drivers.can import POISON_POSITION, CanDevice, JoystickEmulator
from drivers.can.protocol import FORCE_ID, E2ESender, JoystickCodec
from drivers.errors import BusOffError, DeviceConnectionError, DeviceError, DeviceTimeoutError

FAST = {"ramp_time": 0.0, "max_force_rate": 1e6}


@pytest.fixture()
def channel() -> str:
    return f"haptic-fault-{uuid.uuid4().hex[:8]}"


@pytest.fixture()
def emulator(channel: str) -> Iterator[JoystickEmulator]:
    emu = JoystickEmulator(channel=channel, interface="virtual", rate_hz=500.0).start()
    yield emu
    emu.stop()


@pytest.fixture()
def host(channel: str, emulator: JoystickEmulator) -> Iterator[CanDevice]:
    dev = CanDevice(interface="virtual", channel=channel, heartbeat_timeout=1.0,
                    connect_timeout=2.0, safety=FAST,
                    reconnect={"first_retry_delay": 0.01, "max_delay": 0.05})
    dev.open()
    yield dev
    dev.close()


def _read_until(
    dev: CanDevice, predicate: Callable[[], bool], *, poison_check: bool = True
) -> list[DeviceState]:
    """Read until ``predicate`` holds; every state must be clean (never the poison)."""
    states: list[DeviceState] = []
    for _ in bounded(5000):
        try:
            s = dev.read(timeout=0.5)
        except DeviceTimeoutError:
            continue
        states.append(s)
        if poison_check:
            assert s.position != POISON_POSITION
        if predicate():
            return states
    raise AssertionError(f"condition never met; e2e={dev.e2e_counts} stats={dev.stats}")


@pytest.mark.parametrize(("kind", "counter"), [
    ("crc", "bad_crc"), ("repeat", "repeated_counter"), ("skip", "skipped_counter"),
    ("length", "wrong_length"),
])
def test_corrupted_state_frame_is_detected_counted_and_dropped(
    host: CanDevice, emulator: JoystickEmulator, kind: str, counter: str
) -> None:
    _read_until(host, lambda: host.stats.samples >= 20)
    before = host.e2e_counts[counter]
    errors_before = host.stats.protocol_errors
    for _ in range(3):
        emulator.corrupt_next_state(kind)  # type: ignore[arg-type]
    states = _read_until(host, lambda: host.e2e_counts[counter] >= before + 3)
    states += _read_until(host, lambda: host.stats.samples >= len(states) + 40)
    assert all(s.position != POISON_POSITION for s in states)
    assert host.e2e_counts[counter] == before + 3
    assert host.stats.protocol_errors >= errors_before + 3
    assert emulator.corrupted_sent == 3
    assert host.connected  # frame errors are dropped, not a disconnect


@pytest.mark.parametrize("kind", ["crc", "repeat", "skip", "length"])
def test_corrupted_force_frame_never_reaches_the_motors(
    channel: str, emulator: JoystickEmulator, kind: str
) -> None:
    """A rogue node sends force frames with each corruption: the device rejects all."""
    codec, tx = JoystickCodec(), E2ESender()
    with can.Bus(interface="virtual", channel=channel) as rogue:
        def send(data: bytes) -> None:
            rogue.send(can.Message(arbitration_id=FORCE_ID, data=data, is_extended_id=False))

        send(codec.encode_force((0.25, 0.0, 0.0), True, tx.next(FORCE_ID)))  # valid, accepted
        assert wait_for(lambda: emulator.forces_received == 1)
        last = emulator.last_force_counter
        assert last is not None
        big = (2.0, 0.0, 0.0)
        if kind == "crc":
            good = codec.encode_force(big, True, (last + 1) & 0xF)
            data = good[:7] + bytes([good[7] ^ 0xFF])
        elif kind == "repeat":
            data = codec.encode_force(big, True, last)
        elif kind == "skip":
            data = codec.encode_force(big, True, (last + 2) & 0xF)
        else:
            data = codec.encode_force(big, True, (last + 1) & 0xF)[:6]
        errors_before = emulator.rx.errors
        send(data)
        assert wait_for(lambda: emulator.rx.errors == errors_before + 1)
        assert emulator.forces_received == 1
        assert big not in list(emulator.force_history)
        assert emulator.applied_force != big


def test_error_frames_are_counted_and_a_storm_is_a_fault_with_reconnect(
    host: CanDevice, emulator: JoystickEmulator
) -> None:
    _read_until(host, lambda: host.stats.samples >= 10)
    host.command_force(ZERO)
    emulator.error_storm(5)  # below the storm threshold: counted, link stays up
    _read_until(host, lambda: host.stats.error_frames >= 5)
    assert host.connected and host.stats.disconnects == 0
    for _ in range(10):
        _ = host.read(timeout=0.5)
    emulator.error_storm(host.error_storm_threshold + 10)
    storm_seen = False
    for _ in bounded(5000):
        try:
            s = host.read(timeout=0.5)
        except BusOffError:
            storm_seen = True
            continue
        except DeviceConnectionError:
            continue
        assert s.position != POISON_POSITION
        if storm_seen and host.connected:
            break
    assert storm_seen
    assert host.stats.error_frames >= host.error_storm_threshold
    assert host.stats.disconnects >= 1 and host.stats.reconnects >= 1
    assert host.safety_phase == "waiting"


def engage_and_push(host: CanDevice, emulator: JoystickEmulator, force: tuple[float, float, float]) -> None:
    """Let the host engage with zero force, then command ``force`` until the device applies it."""
    for _ in bounded():
        host.command_force(ZERO)
        host.read(timeout=0.5)
        if host.safety_phase == "engaged":
            break
    for _ in bounded():
        host.command_force(force)
        host.read(timeout=0.5)
        if emulator.applied_force == pytest.approx(force, abs=2e-3):
            break


def test_bus_off_zeroes_the_force_and_reconnects(host: CanDevice, emulator: JoystickEmulator) -> None:
    engage_and_push(host, emulator, (0.9, 0.0, 0.0))
    emulator.bus_off()
    with pytest.raises(BusOffError):
        for _ in bounded(5000):
            host.read(timeout=0.5)
    assert wait_for(lambda: emulator.applied_force == ZERO)
    for _ in bounded(5000):
        try:
            host.read(timeout=0.5)
        except DeviceError:
            continue
        if host.connected:
            break
    assert host.connected and host.stats.reconnects >= 1


def test_lost_heartbeat_is_a_disconnect_and_the_link_comes_back(
    channel: str, emulator: JoystickEmulator
) -> None:
    dev = CanDevice(interface="virtual", channel=channel, heartbeat_timeout=0.1,
                    connect_timeout=0.2, reconnect={"first_retry_delay": 0.01, "max_delay": 0.05})
    with dev:
        dev.read(timeout=1.0)
        emulator.silence(0.6)
        lost = False
        for _ in bounded(5000):
            try:
                dev.read(timeout=0.05)
            except DeviceConnectionError:
                lost = True
                break
            except DeviceTimeoutError:
                continue
        assert lost
        recovered = False
        for _ in bounded(5000):
            try:
                dev.read(timeout=0.2)
            except (DeviceConnectionError, DeviceTimeoutError):
                continue
            recovered = True
            break
        assert recovered and dev.stats.reconnects >= 1
        assert dev.stats.reconnect_failures >= 0


def test_device_side_watchdog_zeroes_when_the_host_goes_silent(
    host: CanDevice, emulator: JoystickEmulator
) -> None:
    engage_and_push(host, emulator, (0.5, 0.0, 0.0))
    trips = emulator.watchdog_trips
    # The host neither commands nor reads: only the device can zero the force.
    assert wait_for(lambda: emulator.applied_force == ZERO)
    assert emulator.watchdog_trips == trips + 1


def test_motor_temperature_derates_and_overheat_is_a_fault(
    host: CanDevice, emulator: JoystickEmulator
) -> None:
    emulator.motor_temperature = 75.0  # 50 % derating
    for _ in bounded():
        host.read(timeout=0.5)
        if host.status is not None and host.status.derate_pct == pytest.approx(50.0):
            break
    assert host.force_limit == pytest.approx(3.3 * 0.5)
    emulator.motor_temperature = 88.0
    from drivers.errors import MotorTemperatureError

    with pytest.raises(MotorTemperatureError):
        for _ in bounded(5000):
            host.read(timeout=0.5)
    assert host.stats.faults == 1 and host.safety_phase == "waiting"


def test_open_without_a_device_fails_cleanly(channel: str) -> None:
    dev = CanDevice(interface="virtual", channel=channel + "-nobody", connect_timeout=0.05)
    with pytest.raises(DeviceConnectionError, match="no valid heartbeat"):
        dev.open()
    dev.close()


def test_enetdown_is_a_network_fault_and_the_driver_reconnects(
    host: CanDevice, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The interface goes down (socketcan raises ENETDOWN): NetworkDownError, then a fresh bus."""
    import errno

    from drivers.errors import NetworkDownError

    host.read(timeout=1.0)
    bus = host._bus
    assert bus is not None

    def down(timeout: float | None = None) -> can.Message | None:
        raise can.CanOperationError("Network is down", error_code=errno.ENETDOWN)

    monkeypatch.setattr(bus, "recv", down)
    with pytest.raises(NetworkDownError) as info:
        host.read(timeout=0.5)
    assert info.value.code == errno.ENETDOWN
    assert not host.connected and host.stats.disconnects == 1
    for _ in bounded(5000):
        try:
            host.read(timeout=0.5)
        except DeviceError:
            continue
        break
    assert host.connected and host._bus is not bus and host.stats.reconnects == 1
