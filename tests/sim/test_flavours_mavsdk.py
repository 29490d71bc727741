"""MAVSDK 4.1 (python ``mavsdk``) flies each emulator flavour end to end, with the
emulator's defaults (realistic loop, the flavour's estimator), as it flies the SITLs:
PX4 as in /work/shared/sitl/px4-sih/fly_check.py, ArduCopter as in mavsdk_check.py
(the emulator sends to MAVSDK's udpin port, as both SITLs do). Loopback only."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Awaitable
from typing import Any, TypeVar

import pytest
from conftest import free_udp_port

from companion.maps import Map
from sim.ardupilot import CopterMode
from sim.emulator import Emulator, EmulatorConfig
from sim.px4 import Mode

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

T = TypeVar("T")
STEP_TIMEOUT = 20.0


async def within(aw: Awaitable[T], timeout: float = STEP_TIMEOUT) -> T:
    return await asyncio.wait_for(aw, timeout)


async def first(gen: AsyncIterator[Any], pred: Any, timeout: float = STEP_TIMEOUT) -> Any:
    async def scan() -> Any:
        async for item in gen:
            if pred(item):
                return item
        raise AssertionError("stream ended")

    try:
        return await asyncio.wait_for(scan(), timeout)
    finally:
        await gen.aclose()


async def fly(port: int, emu: Emulator, ardupilot: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mav:
        await within(mav.add_any_connection(f"udpin://127.0.0.1:{port}"))
        system = await within(mav.first_autopilot(timeout_s=15.0))
        assert system is not None, "MAVSDK did not discover the emulator"
        out["autopilot"] = await within(system.autopilot_type())
        action, telemetry, offboard = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
        if ardupilot:  # nothing streams until asked (ArduPilot SITL README fact 1)
            for set_rate in (telemetry.set_rate_position_velocity_ned, telemetry.set_rate_position,
                             telemetry.set_rate_landed_state, telemetry.set_rate_in_air):  # fmt: skip
                await within(set_rate(20.0))
        await first(telemetry.subscribe_health(), lambda h: h.is_local_position_ok and h.is_home_position_ok)
        await within(action.set_takeoff_altitude(1.5))
        await within(action.arm())
        out["armed"] = await first(telemetry.subscribe_armed(), bool)
        await within(action.takeoff())
        # local z, not relative_altitude_m (PX4 corrects its home altitude; issue 11 point 2)
        await first(telemetry.subscribe_position_velocity_ned(), lambda pv: pv.position.down_m < -1.3)
        out["in_air"] = await first(telemetry.subscribe_in_air(), bool)
        if not ardupilot:  # PX4: AUTO_TAKEOFF ends in Hold
            await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
        else:
            with emu.lock:
                out["mode_after_takeoff"] = emu.autopilot.mode
            try:
                await within(action.takeoff())
                out["second_takeoff"] = "accepted"
            except ActionError as exc:
                out["second_takeoff"] = exc.result.name
        await within(offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
        await asyncio.sleep(0.5)
        await within(offboard.start())
        out["offboard_mode"] = await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
        start = await first(telemetry.subscribe_position_velocity_ned(), lambda _: True)
        for _ in range(60):  # 3 s north at 1 m/s, up the west lane
            await within(offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0)))
            await asyncio.sleep(0.05)
        moved = await first(telemetry.subscribe_position_velocity_ned(), lambda _: True)
        out["north_m"] = moved.position.north_m - start.position.north_m
        out["east_m"] = moved.position.east_m - start.position.east_m
        await within(offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
        await asyncio.sleep(1.5)
        await within(offboard.stop())
        out["after_stop"] = await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
        with emu.lock:
            out["emu_mode_after_stop"] = emu.autopilot.mode
        await within(action.land())
        await first(telemetry.subscribe_armed(), lambda a: not a, timeout=30.0)
        out["disarmed"] = True
    return out


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mavsdk_flies_each_flavour(hallway: Map, autopilot: str) -> None:
    port = free_udp_port()
    ardupilot = autopilot == "ardupilot"
    cfg = EmulatorConfig(map=hallway, autopilot=autopilot, warmup_s=2.0 if ardupilot else None)
    emu = Emulator(cfg, connect=[f"udp://127.0.0.1:{port}"])
    emu.start()
    try:
        out = asyncio.run(asyncio.wait_for(fly(port, emu, ardupilot), 150.0))
    finally:
        emu.close()
    print(out)
    assert out["autopilot"] == (Autopilot.ARDUPILOT if ardupilot else Autopilot.PX4)
    assert out["armed"] and out["in_air"] and out["disarmed"]
    assert out["offboard_mode"] == FlightMode.OFFBOARD and out["after_stop"] == FlightMode.HOLD
    if ardupilot:
        assert out["mode_after_takeoff"] == CopterMode.GUIDED  # MAVSDK's takeoff() switched to GUIDED
        assert out["second_takeoff"] == "FAILED"  # ArduCopter refuses a takeoff in the air
        assert out["emu_mode_after_stop"] == CopterMode.BRAKE  # MAVSDK 4.1's "Hold" is BRAKE
        assert 1.8 < out["north_m"] < 2.8  # SITL: 2.37-2.40 m in 3 s through MAVSDK
    else:
        assert out["emu_mode_after_stop"] == Mode.AUTO_LOITER
        assert 1.4 < out["north_m"] < 2.6  # the SIH-like loop's gain is ~0.74 for seconds
    assert abs(out["east_m"]) < 0.15
    assert not emu.vehicle.crashed and math.isfinite(emu.vehicle.n)
