"""Emulator benchmark: lockstep real-time factor and real-time loop period with MAVSDK.

    .venv/bin/python benchmarks/bench_emulator.py [--seconds 60] [--realtime 15]

1. Lockstep, 200 Hz physics, paper hallway, one core: simulated seconds per wall second
   (a) of the in-process step API the study uses (Autopilot + Vehicle, offboard velocity
   commands sweeping the hallway with wall contacts), (b) of the whole MAVLink emulator
   tick flying the same sweep, its setpoints arriving over MAVLink at 20 Hz from a UDP
   peer that receives PX4's default telemetry, and (c) the same emulator idle on the
   ground (telemetry only).
   Target: >= 200x real time.
2. Real time, 200 Hz, while a MAVSDK client (separate process) is connected, armed,
   flying offboard at 20 Hz setpoints: the loop period distribution.
   Target: p99 within 10 % of the nominal 5 ms.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from companion.maps import load_map
from sim.autopilot import Autopilot, Mode, Params
from sim.emulator import Emulator, EmulatorConfig
from sim.vehicle import Setpoint, Vehicle

RATE_HZ = 200.0
DT = 1.0 / RATE_HZ


def _pin_one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def _commands(i: int) -> Setpoint:
    """A sweeping velocity command: north/east oscillation that keeps touching walls."""
    t = i * DT
    return Setpoint.velocity_ned(0.9 * math.sin(0.31 * t), 0.8 * math.cos(0.23 * t), 0.0, 0.2)


def bench_core(seconds: float) -> tuple[float, float, bool]:
    """(real-time factor, contact seconds, crashed) of Autopilot + Vehicle in lockstep."""
    m = load_map("paper_hallway")
    ap = Autopilot(Vehicle.from_map(m, airborne=True, fixed_altitude=True), Params({"SIM_CRASH_SPD": 1.0}))
    steps = round(seconds / DT)
    sps = [_commands(i) for i in range(0, steps, 10)]
    ap.offboard_setpoint(sps[0])
    ap.step(DT)
    ap.offboard_setpoint(sps[0])
    ap.set_mode(Mode.OFFBOARD)
    t0 = time.perf_counter()
    for i in range(steps):
        if i % 10 == 0:  # 20 Hz setpoints, as MAVSDK sends them
            ap.offboard_setpoint(sps[i // 10])
        ap.step(DT)
    wall = time.perf_counter() - t0
    return seconds / wall, ap.vehicle.contact_time, ap.vehicle.crashed


def bench_emulator_lockstep(seconds: float, *, flying: bool) -> tuple[float, float]:
    """(real-time factor, contact s) of Emulator.step() with one UDP peer on loopback
    receiving PX4's default telemetry. ``flying``: airborne in Offboard, the peer streaming
    velocity setpoints at 20 Hz over MAVLink (the sweeping pattern of ``bench_core``), as
    the service does; otherwise disarmed on the ground. The peer's own socket calls (one
    send per 10 ticks, a drain per 256) run inside the timed loop."""
    m = load_map("paper_hallway")
    cfg = EmulatorConfig(map=m, rate_hz=RATE_HZ, airborne=flying, fixed_altitude=flying, params={"SIM_CRASH_SPD": 1.0})
    with Emulator(cfg, listen=["udp://127.0.0.1:0"]) as emu:
        peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer.bind(("127.0.0.1", 0))
        peer.setblocking(False)
        from pymavlink.dialects.v20 import common as mavlink

        target = emu.endpoint_addresses()[0]
        mav = mavlink.MAVLink(None, 255, 190)

        def frame(msg: object) -> bytes:
            data = bytes(msg.pack(mav))  # type: ignore[attr-defined]
            mav.seq = (mav.seq + 1) % 256
            return data

        def drain() -> None:
            with contextlib.suppress(BlockingIOError):
                while True:
                    peer.recv(65535)

        steps = round(seconds / DT)
        vel_only = 0b1001_1100_0111
        setpoints = [
            frame(mav.set_position_target_local_ned_encode(0, 1, 1, 1, vel_only, 0, 0, 0, sp.velocity[0],
                                                           sp.velocity[1], 0, 0, 0, 0, 0, 0))
            for sp in (_commands(i) for i in range(0, steps + 1, 10))
        ]  # fmt: skip
        peer.sendto(frame(mav.heartbeat_encode(6, 8, 0, 0, 0)), target)
        emu.step()
        if flying:  # prime the setpoint stream, then switch to Offboard (main mode 6)
            for i in range(40):
                if i % 10 == 0:
                    peer.sendto(setpoints[0], target)
                emu.step()
            set_mode = mav.command_long_encode(1, 1, 176, 0, 1 | 128, 6, 0, 0, 0, 0, 0)
            peer.sendto(frame(set_mode), target)
            for _ in range(10):
                emu.step()
            if emu.autopilot.mode != Mode.OFFBOARD:
                raise RuntimeError(f"emulator did not enter Offboard: {emu.autopilot.mode}")
        drain()
        contact0 = emu.vehicle.contact_time
        t0 = time.perf_counter()
        for i in range(steps):
            if flying and i % 10 == 0:
                peer.sendto(setpoints[i // 10], target)
            emu.step()
            if i % 256 == 0:  # keep the peer's buffer from filling
                drain()
        wall = time.perf_counter() - t0
        if flying and emu.autopilot.mode != Mode.OFFBOARD:
            raise RuntimeError(f"emulator left Offboard during the run: {emu.autopilot.mode}")
        contact = emu.vehicle.contact_time - contact0
        peer.close()
        return seconds / wall, contact


MAVSDK_CLIENT = textwrap.dedent(
    """
    import asyncio, sys
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async def main(port, seconds):
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mav:
            await mav.add_any_connection(f"udpout://127.0.0.1:{port}")
            system = await mav.first_autopilot(timeout_s=10.0)
            action, tel, off = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
            await action.arm()
            await action.takeoff()
            async for p in tel.subscribe_position():
                if p.relative_altitude_m > 1.4:
                    break
            await asyncio.sleep(1.0)
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await off.start()
            print("OFFBOARD", flush=True)
            loop = asyncio.get_running_loop()
            end = loop.time() + seconds
            k = 0
            while loop.time() < end:
                k += 1
                await off.set_velocity_ned(VelocityNedYaw(0.3 if (k // 40) % 2 else -0.3, 0.0, 0.0, 0.0))
                await asyncio.sleep(0.05)
            print("DONE", flush=True)

    asyncio.run(asyncio.wait_for(main(int(sys.argv[1]), float(sys.argv[2])), float(sys.argv[2]) + 60))
    """
)


def bench_realtime(seconds: float) -> np.ndarray:
    """Loop periods (s) of the real-time emulator while MAVSDK flies it offboard."""
    m = load_map("paper_hallway")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    emu = Emulator(EmulatorConfig(map=m, rate_hz=RATE_HZ), listen=[f"udp://127.0.0.1:{port}"])
    emu.start()
    proc = subprocess.Popen(
        [sys.executable, "-c", MAVSDK_CLIENT, str(port), str(seconds)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if "OFFBOARD" not in line:
            raise RuntimeError(f"MAVSDK client failed to reach offboard: {line!r}")
        start_count = emu._period_count
        proc.wait(timeout=seconds + 60)
        n = emu._period_count - start_count
        periods = emu.loop_periods()[-n:] if n > 0 else np.zeros(0)
        return periods
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        emu.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per lockstep run")
    parser.add_argument("--realtime", type=float, default=15.0, help="wall seconds of the MAVSDK run")
    args = parser.parse_args()

    _pin_one_core()
    core_rtf, contact, crashed = bench_core(args.seconds)
    idle_rtf, _ = bench_emulator_lockstep(args.seconds, flying=False)
    emu_rtf, emu_contact = bench_emulator_lockstep(args.seconds, flying=True)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    periods = bench_realtime(args.realtime) * 1e3
    nominal = DT * 1e3
    p50, p99 = (float(np.percentile(periods, q)) for q in (50, 99))

    print(f"emulator benchmark, {RATE_HZ:g} Hz physics, paper_hallway")
    print(f"{'metric':<58}{'measured':>14}{'target':>14}  ok")
    rows = [
        ("lockstep RTF, step API (Autopilot+Vehicle), 1 core", f"{core_rtf:,.0f}x", ">= 200x", core_rtf >= 200),
        ("lockstep RTF, MAVLink emulator, flying offboard, 1 UDP peer", f"{emu_rtf:,.0f}x", "-", True),
        ("lockstep RTF, MAVLink emulator, idle on the ground", f"{idle_rtf:,.0f}x", "-", True),
        (f"real-time loop period p50 ({len(periods)} ticks, MAVSDK on)", f"{p50:.3f} ms", f"{nominal:.1f} ms", True),
        ("real-time loop period p99 (MAVSDK connected, offboard)", f"{p99:.3f} ms",
         f"<= {1.1 * nominal:.2f} ms", p99 <= 1.1 * nominal),
        ("real-time loop period max", f"{periods.max():.3f} ms", "-", True),
    ]  # fmt: skip
    for name, value, target, ok in rows:
        print(f"{name:<58}{value:>14}{target:>14}  {'yes' if ok else 'NO'}")
    print(
        "(the 200x target is the issue's lockstep mode, the in-process step API the study runs on; "
        "MAVLink runs are real-time mode, held to the loop-period p99. The MAVLink emulator stepped "
        "without sleeping is reported for reference.)"
    )
    print(
        f"(lockstep runs: {args.seconds:g} s simulated each; step API {contact:.1f} s of wall contact, "
        f"crashed: {'yes' if crashed else 'no'}; MAVLink flying run {emu_contact:.1f} s of wall contact)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
