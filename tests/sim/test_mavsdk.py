"""A real MAVSDK (mavsdk >= 4, ctypes binding) client flies the emulator over UDP loopback."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Awaitable
from typing import Any, TypeVar

import numpy as np
import pytest
from conftest import free_udp_port

from companion.maps import Map
from sim.emulator import Emulator, EmulatorConfig

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

T = TypeVar("T")
STEP_TIMEOUT = 15.0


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


async def fly(port: int, emu: Emulator) -> dict[str, Any]:
    out: dict[str, Any] = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mav:
        await within(mav.add_any_connection(f"udpout://127.0.0.1:{port}"))
        system = await within(mav.first_autopilot(timeout_s=10.0))
        assert system is not None, "MAVSDK did not discover the emulator"
        action, telemetry, offboard = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
        out["autopilot"] = await within(system.autopilot_type())
        await within(action.arm())
        out["armed"] = await first(telemetry.subscribe_armed(), bool)
        await within(action.takeoff())
        await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 1.4)
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
        out["in_air"] = await first(telemetry.subscribe_in_air(), bool)
        # prime the setpoint stream (MAVSDK repeats it at 20 Hz), then start offboard
        await within(offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
        await asyncio.sleep(0.5)
        await within(offboard.start())
        await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
        start = await first(telemetry.subscribe_position_velocity_ned(), lambda _: True)
        await within(offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0)))
        fast = await first(telemetry.subscribe_position_velocity_ned(), lambda pv: pv.velocity.north_m_s > 0.97)
        out["start"], out["fast"] = start, fast
        await within(offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
        await first(telemetry.subscribe_position_velocity_ned(), lambda pv: abs(pv.velocity.north_m_s) < 0.01)
        await within(offboard.stop())
        out["after_stop"] = await first(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
        await asyncio.sleep(0.3)
        out["end"] = await first(telemetry.subscribe_position_velocity_ned(), lambda _: True)
        with emu.lock:
            out["truth"] = (emu.vehicle.n, emu.vehicle.e, emu.vehicle.d)
    return out


def test_mavsdk_discovers_arms_takes_off_flies_offboard_and_holds(hallway: Map) -> None:
    """The ideal loop and estimator (the emulator's defaults fly a realistic loop, whose gain
    stays below 1 for seconds: test_flavours_mavsdk.py flies those)."""
    port = free_udp_port()
    config = EmulatorConfig(map=hallway, realistic_loop=False, estimator="ideal")
    emu = Emulator(config, listen=[f"udp://127.0.0.1:{port}"])
    emu.start()
    try:
        out = asyncio.run(asyncio.wait_for(fly(port, emu), 90.0))
    finally:
        emu.close()
    assert out["armed"] and out["in_air"]
    assert out["after_stop"] == FlightMode.HOLD
    start, fast, end = out["start"], out["fast"], out["end"]
    # the vehicle flew north in the west lane, east unchanged
    assert end.position.north_m - start.position.north_m > 1.0
    assert end.position.east_m == pytest.approx(start.position.east_m, abs=0.02)
    assert end.position.down_m == pytest.approx(-hallway.altitude_m, abs=0.05)
    # telemetry is the emulator's own state, in the autopilot's frame (local (0, 0) = the map's start)
    truth = (*emu.map_to_local(*out["truth"][:2]), out["truth"][2])
    assert (end.position.north_m, end.position.east_m, end.position.down_m) == pytest.approx(truth, abs=0.02)
    # the physics: first-order velocity response with tau = 1 / MPC_XY_VEL_P_ACC from rest;
    # the ground truth of the 1 m/s phase must follow x(t) = t - tau (1 - exp(-t / tau))
    gt = emu.vehicle.ground_truth
    t, north, sp = gt.column("t"), gt.column("north"), gt.column("sp_v_north")
    on = np.nonzero(np.isclose(sp, 1.0))[0]
    assert len(on) > 20
    i0 = on[0] - 1
    tau = 1.0 / emu.params["MPC_XY_VEL_P_ACC"]
    for i in on[:: max(1, len(on) // 10)]:
        dt = t[i] - t[i0]
        expected = dt - tau * (1.0 - math.exp(-dt / tau))
        assert north[i] - north[i0] == pytest.approx(expected, abs=0.03)
    assert fast.velocity.north_m_s == pytest.approx(1.0, abs=0.03)


async def discover_udpin(port: int) -> tuple[bool, Any]:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mav:
        await within(mav.add_any_connection(f"udpin://127.0.0.1:{port}"))
        system = await within(mav.first_autopilot(timeout_s=10.0))
        assert system is not None, "MAVSDK did not discover the emulator"
        action, telemetry = ActionAsync(system), TelemetryAsync(system)
        await within(action.arm())
        armed = await first(telemetry.subscribe_armed(), bool)
        mode = await first(telemetry.subscribe_flight_mode(), lambda _: True)
        await within(action.disarm())
        return armed, mode


def test_mavsdk_udpin_with_the_emulator_connecting(hallway: Map) -> None:
    """PX4 SITL style: MAVSDK listens (udpin), the emulator sends to it (--connect)."""
    port = free_udp_port()
    emu = Emulator(EmulatorConfig(map=hallway), connect=[f"udp://127.0.0.1:{port}"])
    emu.start()
    try:
        armed, mode = asyncio.run(asyncio.wait_for(discover_udpin(port), 60.0))
    finally:
        emu.close()
    assert armed and mode == FlightMode.HOLD
    assert not emu.vehicle.armed
