"""The servo loop in its own process (issue 12): the shared-memory slot it talks through,
and the ways it can end, each a test: told to stop, killed under the service (the vehicle
holds, the run fails), and orphaned (it stops by itself when the service dies)."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
import time
from multiprocessing import shared_memory

import pytest
from conftest import Flight, run_flight, wait_until

from companion.service.demo import DemoTouch
from companion.service.servo_process import SharedSlot

HOLDING = {"px4": {"Hold"}, "ardupilot": {"BRAKE"}}


# ---------------------------------------------------------------- the slot
def test_a_slot_gives_the_latest_value_once() -> None:
    slot = SharedSlot(256)
    reader = SharedSlot(buffer=slot.buffer)
    assert not reader.read() and reader.value is None  # nothing written yet
    slot.write((1, "one"))
    slot.write((2, "two"))
    assert reader.read() and reader.value == (2, "two")  # latest value only
    assert not reader.read() and reader.value == (2, "two")  # unchanged: no new value


def test_a_value_too_big_for_the_slot_is_refused_with_both_sizes() -> None:
    slot = SharedSlot(64)
    with pytest.raises(ValueError, match=r"a \d+-byte value does not fit in 64 bytes"):
        slot.write("x" * 100)


def test_a_torn_or_corrupt_slot_keeps_the_previous_value() -> None:
    slot = SharedSlot(256)
    reader = SharedSlot(buffer=slot.buffer)
    slot.write({"v": 1})
    assert reader.read()
    view = memoryview(slot.buffer).cast("B")
    slot.write({"v": 2})
    view[0] |= 1  # the writer stopped half-way (odd sequence)
    assert not reader.read() and reader.value == {"v": 1} and reader.torn_reads == 1
    view[0] &= ~1 & 0xFF
    view[20] ^= 0xFF  # a payload byte changed after the CRC was taken
    view[0] = (view[0] + 2) & 0xFF  # under a new, even sequence
    assert not reader.read() and reader.value == {"v": 1} and reader.torn_reads == 2


_WRITER = textwrap.dedent(
    """
    from multiprocessing import resource_tracker, shared_memory
    from companion.service.servo_process import SharedSlot

    shm = shared_memory.SharedMemory(name={name!r})
    resource_tracker.unregister(shm._name, "shared_memory")  # the test owns it
    slot = SharedSlot(buffer=shm.buf)
    for i in range(1, 100_001):
        slot.write((i, 2 * i, "x" * (i % 200)))
    del slot
    shm.close()
    """
)


def test_a_reader_in_another_process_never_sees_a_torn_value() -> None:
    """A writer in another process as fast as it can go (the service writes at 500 Hz)."""
    shm = shared_memory.SharedMemory(create=True, size=16 + 512)
    slot = SharedSlot(buffer=shm.buf)
    try:
        writer = subprocess.Popen([sys.executable, "-c", _WRITER.format(name=shm.name)])
        seen, last, repeats = 0, 0, 0
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            finished = writer.poll() is not None  # before the read: the last value is then in the slot
            if slot.read():
                i, j, text = slot.value
                assert j == 2 * i and len(text) == i % 200  # consistent
                assert i > last  # never the same or an older value again
                repeats += i == last
                last, seen = i, seen + 1
            elif finished:
                break
        assert writer.wait(10.0) == 0
        # (with the sequence packed by struct, which zeroes then writes byte by byte, a racing
        # read saw sequences that were never written and delivered the latest value twice)
        print(f"{seen} values read while 100000 were written; {slot.torn_reads} reads stayed torn, "
              f"{repeats} repeated")  # fmt: skip
        assert last == 100_000 and seen > 100
    finally:
        slot.close()
        shm.close()
        shm.unlink()


# ------------------------------------------------------------- its ways out
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_killed_servo_process_leaves_the_vehicle_holding_and_the_run_failed(hallway, autopilot: str) -> None:
    async def scenario(flight: Flight) -> None:
        servo = flight.service.servo
        assert servo is not None and getattr(servo, "pid", None)
        await wait_until(lambda: float((flight.velocity() ** 2).sum()) > 0.09, 20.0, "the pilot to fly")
        flight.mark("out")
        os.kill(servo.pid, signal.SIGKILL)  # type: ignore[union-attr]
        await asyncio.sleep(4.0)

    flight = run_flight(
        hallway, scenario, operator_factory=lambda _: None, autopilot=autopilot, modes=True,
        device_factory=DemoTouch(hallway, None, {}),
    )  # fmt: skip
    assert flight.modes is not None and flight.report is not None
    hold = flight.modes.first_after(flight.marks["out"], HOLDING[autopilot]) - flight.marks["out"]
    print(f"{autopilot}: holding +{hold:.2f} s, exit {flight.report.exit_code} ({flight.report.reason})")
    print("\n".join(flight.events_after("out")))
    assert hold <= 2.0
    assert flight.report.exit_code == 1 and "servo process ended on its own" in flight.report.reason
    assert flight.mode() in HOLDING[autopilot]


_ORPHAN = textwrap.dedent(
    """
    import sys, time
    from companion.service.config import ServiceConfig
    from companion.service.servo_process import ServoProcess, ServoSpec
    from companion.service.state import LinkStatus, PlacementBox, VehicleBox
    from companion.controller import TeleopController
    from companion.maps import load_map

    if __name__ == "__main__":
        cfg = ServiceConfig()
        m = load_map(cfg.map)
        spec = ServoSpec(TeleopController(m, cfg.params), cfg.control, cfg.safety, cfg.estimator, None,
                         {"backend": "sim"})
        servo = ServoProcess(spec, VehicleBox(), LinkStatus(), PlacementBox(), is_offboard=lambda: False)
        servo.start()
        print(servo.pid, flush=True)
        time.sleep(60)
    """
)


def _running(pid: int) -> bool:
    """Alive and not a zombie (an orphan may wait to be reaped)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in f)
    except FileNotFoundError:
        return False


def test_an_orphaned_servo_process_stops_by_itself(tmp_path) -> None:  # type: ignore[no-untyped-def]
    script = tmp_path / "orphan.py"
    script.write_text(_ORPHAN)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=os.getcwd())
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        os.kill(child, 0)  # running
        parent.kill()  # the service dies without a word
        parent.wait(10.0)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            if not _running(child):
                break
            time.sleep(0.05)
        else:
            os.kill(child, signal.SIGKILL)
            pytest.fail("the servo process outlived the service by 5 s")
        print(f"servo process {child} gone {5.0 - (deadline - time.monotonic()):.2f} s after its parent")
    finally:
        if parent.poll() is None:
            parent.kill()
