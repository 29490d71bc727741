"""Garbage, truncated, malformed and hostile MAVLink never crash or stall the emulator."""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import Counter

import numpy as np
from conftest import M, MavClient, step_until

from companion.maps import Map
from sim.emulator import _INPUT_BUDGET, Emulator, EmulatorConfig


def hostile_frames(rng: np.random.Generator, mav: M.MAVLink) -> list[bytes]:
    """One round of assorted bad input."""
    good = mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    out = [
        rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(),  # noise
        good[: int(rng.integers(1, len(good)))],  # truncated
        good[:-1] + bytes([good[-1] ^ 0xFF]),  # bad CRC
        bytes([0xFD, 0xFF, 0, 0, 0, 1, 1]) + rng.integers(0, 256, 40, dtype=np.uint8).tobytes(),  # lying length
        bytes([0xFD, 0, 0x02, 0, 0, 1, 1, 0, 0, 0, 0, 0]),  # unknown incompat flag
        bytes([0xFD, 4, 0, 0, 7, 1, 1, 0x60, 0xEA, 0x00, 1, 2, 3, 4, 0x12, 0x34]),  # unknown msg id 60000
        bytes([0xFD, 0, 0x01, 0, 0, 1, 1, 0, 0, 0, 0, 0]) + bytes(13),  # "signed" junk
        bytes([0xFE, 9, 0, 1, 1, 0]) + bytes(11),  # MAVLink 1 heartbeat, bad CRC
        bytes([0xFD]) * 64,  # start markers only
    ]
    nan, inf = math.nan, math.inf
    # well-formed frames carrying hostile values
    out += [
        mav.command_long_encode(1, 1, 400, 0, nan, inf, nan, nan, nan, nan, nan).pack(mav),
        mav.command_long_encode(1, 1, 176, 0, nan, nan, nan, 0, 0, 0, 0).pack(mav),
        mav.command_long_encode(1, 1, 176, 0, 1, 1e30, -5, 0, 0, 0, 0).pack(mav),
        mav.command_long_encode(1, 1, 511, 0, 1e12, -1e30, 0, 0, 0, 0, 0).pack(mav),
        mav.command_long_encode(1, 1, 512, 0, -7, 0, 0, 0, 0, 0, 0).pack(mav),
        mav.command_long_encode(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, inf).pack(mav),
        mav.command_int_encode(1, 1, 99, 22, 0, 0, nan, nan, nan, nan, 2**31 - 1, -(2**31), nan).pack(mav),
        mav.param_set_encode(1, 1, bytes([0xC3, 0x28, 0xFF, 0x00, 0x41]), nan, 200).pack(mav),
        mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", inf, 6).pack(mav),
        mav.param_request_read_encode(1, 1, b"\xff\xfe", 32000).pack(mav),
        mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, 0, inf, nan, -inf, 1e38, -1e38, nan, inf, inf, inf, nan, inf
        ).pack(mav),
        mav.set_position_target_local_ned_encode(0, 1, 1, 250, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav),
        mav.set_position_target_global_int_encode(
            0, 1, 1, 6, 0, 2**31 - 1, -(2**31), nan, 0, 0, 0, 0, 0, 0, 0, 0
        ).pack(mav),
        mav.set_mode_encode(1, 255, 0xFFFFFFFF).pack(mav),
        mav.timesync_encode(0, -(2**63)).pack(mav),
    ]  # fmt: skip
    return out


def test_a_tick_reads_a_bounded_amount_of_input(hallway: Map) -> None:
    """Deterministic half of 'never stalls': a flood is consumed at most a budget per tick."""
    emu = Emulator(EmulatorConfig(map=hallway), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.sock.setsockopt(__import__("socket").SOL_SOCKET, __import__("socket").SO_SNDBUF, 1 << 20)
        rng = np.random.default_rng(0)
        for _ in range(600):
            c.send_raw(rng.integers(0, 256, 1000, dtype=np.uint8).tobytes())
        link = emu.links[0]
        chunks = link.poll(_INPUT_BUDGET)
        assert 0 < sum(len(d) for _, d in chunks) <= _INPUT_BUDGET + 1000  # budget + one datagram
        left = link.poll(_INPUT_BUDGET)
        assert left, "the flood should not fit into one tick's budget"
        for _ in range(20):
            emu.step()
        assert emu.stats.rx_bad > 0 and emu.stats.ticks == 20
    finally:
        c.close()
        emu.close()


def test_fuzzing_for_seconds_keeps_rate_and_answers(hallway: Map) -> None:
    emu = Emulator(EmulatorConfig(map=hallway), listen=["udp://127.0.0.1:0"])
    addr = emu.endpoint_addresses()[0]
    good, fuzzer = MavClient(addr, sysid=200), MavClient(addr, sysid=201)
    emu.start()
    stop = threading.Event()

    def fuzz() -> None:
        rng = np.random.default_rng(1234)
        while not stop.is_set():
            for frame in hostile_frames(rng, fuzzer.mav):
                fuzzer.send_raw(frame)
            time.sleep(0.01)  # ~2000 hostile datagrams/s, far beyond a telemetry radio

    thread = threading.Thread(target=fuzz, daemon=True)
    try:
        good.heartbeat()
        deadline = time.monotonic() + 10.0
        while not good.of_type("HEARTBEAT") and time.monotonic() < deadline:
            good.drain()
            time.sleep(0.01)
        assert good.of_type("HEARTBEAT")
        thread.start()
        answers = 0
        sim_start = emu.time
        good.clear()
        for i in range(30):  # ~3 s of fuzzing, asking for a parameter every 0.1 s
            good.send(good.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
            end = time.monotonic() + 0.1
            while time.monotonic() < end:
                good.drain()
                time.sleep(0.005)
            answers = len([m for m in good.of_type("PARAM_VALUE") if m.param_id == "COM_OF_LOSS_T"])
            if i % 10 == 0:
                good.heartbeat()
        stop.set()
        thread.join(5.0)
        good.drain()
        sim_elapsed = emu.time - sim_start
        counts = Counter(m.get_type() for m in good.received)
    finally:
        stop.set()
        emu.close()
        good.close()
        fuzzer.close()
    assert emu.stats.rx_bad + emu.stats.rx_unknown > 100
    assert answers >= 25  # nearly every request answered while under fire
    assert sim_elapsed > 1.0
    # telemetry still at its rate in simulated time (ATTITUDE 100 Hz, HEARTBEAT 1 Hz)
    assert counts["ATTITUDE"] >= 0.9 * 100 * sim_elapsed
    assert counts["HEARTBEAT"] >= int(sim_elapsed) - 1
    assert not emu.vehicle.crashed
    # the hostile-but-valid frames reached handlers without breaking anything
    assert emu.stats.commands > 0


def test_hostile_values_leave_a_sane_vehicle(hallway: Map) -> None:
    """Lockstep replay of the hostile frames: state stays finite, every command acked."""
    emu = Emulator(EmulatorConfig(map=hallway), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        rng = np.random.default_rng(7)
        for _ in range(20):
            for frame in hostile_frames(rng, c.mav):
                c.send_raw(frame)
            emu.step()
            c.drain()
        step_until(emu, [c], lambda: False, max_seconds=0.5)
        s = emu.vehicle.state()
        assert all(math.isfinite(x) for x in (*s.position, *s.velocity, s.yaw))
        acked = Counter(m.command for m in c.of_type("COMMAND_ACK"))
        assert acked[400] >= 20 and acked[22] >= 20 and acked[511] >= 20 and acked[512] >= 20
        assert emu.params["COM_OBL_RC_ACT"] == 0  # the default, untouched
        assert struct.calcsize("<f") == 4
    finally:
        c.close()
        emu.close()
