"""The link to the flight controller: one abstract seam, one MAVSDK implementation.

:class:`VehicleLink` is what the service needs from an autopilot; tests can inject their
own (the httpx transport idea) instead of patching sockets. :class:`MavsdkLink` speaks
MAVSDK >= 4 (the native ctypes binding, ``mavsdk.asyncio``) to PX4 (offboard) or
ArduPilot (GUIDED), detected from the heartbeat.

ArduPilot quirks handled here (ArduCopter 4.7 SITL with mavsdk 4.1): ``action.arm()``
succeeds before the estimator has a position, so :meth:`MavsdkLink.wait_ready` waits for
``is_local_position_ok`` and ``is_home_position_ok`` only (``is_global_position_ok`` and
``is_armable`` can stay false on ArduPilot even in flight); GUIDED stops the vehicle after
GUID_TIMEOUT = 3 s without setpoints, PX4 fails safe after COM_OF_LOSS_T = 1 s.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import math
import time
from collections.abc import Awaitable
from typing import Any, TypeVar

import numpy as np

from companion.errors import LinkError
from companion.service.state import VehicleBox

__all__ = ["MavsdkLink", "VehicleLink"]

T = TypeVar("T")


class VehicleLink(abc.ABC):
    """What the service asks of an autopilot. All methods are coroutines on the service loop;
    failures raise :class:`~companion.errors.LinkError`."""

    autopilot: str = "unknown"

    @abc.abstractmethod
    async def connect(self, box: VehicleBox) -> None:
        """Connect, wait for the autopilot, and keep ``box`` fed with telemetry."""

    @abc.abstractmethod
    async def wait_ready(self, timeout_s: float) -> None:
        """Wait until the vehicle has a local position and home (health checks)."""

    @abc.abstractmethod
    async def arm_and_takeoff(self, altitude_m: float, timeout_s: float) -> None:
        """Arm, take off to ``altitude_m`` (m above home) and wait until there."""

    @abc.abstractmethod
    async def send_velocity(self, north: float, east: float, down: float, yaw_deg: float) -> None:
        """One velocity setpoint (m/s, NED) with absolute yaw (deg)."""

    @abc.abstractmethod
    async def start_offboard(self) -> None:
        """Enter offboard (PX4) / GUIDED (ArduPilot); setpoints must already be streaming."""

    @abc.abstractmethod
    async def stop_offboard(self) -> None:
        """Leave offboard to hold (PX4 Hold; ArduPilot BRAKE)."""

    @abc.abstractmethod
    async def land(self) -> None:
        """Land and disarm."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Release the connection."""


async def _within(aw: Awaitable[T], timeout_s: float, what: str) -> T:
    try:
        return await asyncio.wait_for(aw, timeout_s)
    except TimeoutError:
        raise LinkError(f"{what}: no answer within {timeout_s:g} s") from None
    except LinkError:
        raise
    except Exception as exc:  # MAVSDK's ActionError, OffboardError, ... carry the reason
        raise LinkError(f"{what}: {type(exc).__name__}: {exc}") from exc


class MavsdkLink(VehicleLink):
    """MAVSDK (mavsdk >= 4) to PX4 or ArduPilot at ``url`` (e.g. ``udpout://127.0.0.1:14540``)."""

    def __init__(self, url: str, *, connect_timeout_s: float = 30.0, telemetry_rate_hz: float = 100.0) -> None:
        self.url = url
        self.connect_timeout_s = connect_timeout_s
        self.telemetry_rate_hz = telemetry_rate_hz
        self._mavsdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._telemetry: Any = None
        self._velocity_type: Any = None
        self._tasks: list[asyncio.Task[None]] = []

    async def connect(self, box: VehicleBox) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(config)
        await _within(self._mavsdk.add_any_connection(self.url), 5.0, f"add connection {self.url}")
        self._system = await _within(
            self._mavsdk.first_autopilot(timeout_s=self.connect_timeout_s), self.connect_timeout_s + 2.0,
            f"waiting for an autopilot on {self.url}",
        )  # fmt: skip
        if self._system is None:
            raise LinkError(f"no autopilot on {self.url} within {self.connect_timeout_s:g} s")
        from mavsdk.asyncio import Autopilot

        kind = await _within(self._system.autopilot_type(), 5.0, "autopilot type")
        self.autopilot = {Autopilot.PX4: "px4", Autopilot.ARDUPILOT: "ardupilot"}.get(kind, f"unknown ({kind})")
        self._action = ActionAsync(self._system)
        self._offboard = OffboardAsync(self._system)
        self._telemetry = TelemetryAsync(self._system)
        self._velocity_type = VelocityNedYaw
        tel = self._telemetry
        for setter in (tel.set_rate_position_velocity_ned, tel.set_rate_attitude_euler):
            with contextlib.suppress(Exception):  # ArduPilot may refuse; defaults still flow
                await _within(setter(self.telemetry_rate_hz), 3.0, "set telemetry rate")
        self._tasks = [
            asyncio.create_task(self._feed_position(box), name="telemetry.position"),
            asyncio.create_task(self._feed_attitude(box), name="telemetry.attitude"),
            asyncio.create_task(self._feed_status(box), name="telemetry.status"),
        ]

    async def _feed_position(self, box: VehicleBox) -> None:
        async for pv in self._telemetry.subscribe_position_velocity_ned():
            p, v = pv.position, pv.velocity
            box.update_position_velocity(
                np.array((p.north_m, p.east_m, p.down_m)), np.array((v.north_m_s, v.east_m_s, v.down_m_s))
            )

    async def _feed_attitude(self, box: VehicleBox) -> None:
        async for euler in self._telemetry.subscribe_attitude_euler():
            box.update_yaw(math.radians(euler.yaw_deg))

    async def _feed_status(self, box: VehicleBox) -> None:
        async def modes() -> None:
            async for mode in self._telemetry.subscribe_flight_mode():
                box.update_status(flight_mode=str(mode).rsplit(".", 1)[-1])

        async def armed() -> None:
            async for value in self._telemetry.subscribe_armed():
                box.update_status(armed=bool(value))

        async def in_air() -> None:
            async for value in self._telemetry.subscribe_in_air():
                box.update_status(in_air=bool(value))

        await asyncio.gather(modes(), armed(), in_air())

    async def wait_ready(self, timeout_s: float) -> None:
        async def healthy() -> None:
            async for health in self._telemetry.subscribe_health():
                if health.is_local_position_ok and health.is_home_position_ok:
                    return

        await _within(healthy(), timeout_s, "waiting for local position and home")

    async def _ardupilot_guided(self) -> None:
        """ArduCopter refuses to arm in BRAKE (where MAVSDK's offboard.stop() leaves it): switch
        to GUIDED (custom mode 4) with a raw MAV_CMD_DO_SET_MODE through MavlinkDirect."""
        import json

        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.plugins.mavlink_direct.mavlink_direct import MavlinkMessage

        direct = MavlinkDirectAsync(self._system)
        sysid = await _within(self._system.get_system_id(), 3.0, "system id")
        fields = {"target_system": sysid, "target_component": 1, "command": 176, "confirmation": 0,
                  "param1": 1.0, "param2": 4.0, "param3": 0.0, "param4": 0.0, "param5": 0.0,
                  "param6": 0.0, "param7": 0.0}  # fmt: skip
        message = MavlinkMessage("COMMAND_LONG", 0, 0, sysid, 1, json.dumps(fields))
        ack = await _within(direct.send_command(message), 5.0, "DO_SET_MODE GUIDED")
        result = json.loads(getattr(ack, "fields_json", "{}") or "{}").get("result", 0)
        if result != 0:
            raise LinkError(f"ArduPilot refused GUIDED (MAV_RESULT {result})")

    async def arm_and_takeoff(self, altitude_m: float, timeout_s: float) -> None:
        if self.autopilot == "ardupilot":
            await self._ardupilot_guided()
        with contextlib.suppress(LinkError):
            await _within(self._action.set_takeoff_altitude(float(altitude_m)), 3.0, "set takeoff altitude")
        await _within(self._action.arm(), 10.0, "arm")
        await _within(self._action.takeoff(), 10.0, "takeoff")

        async def at_altitude() -> None:
            async for position in self._telemetry.subscribe_position():
                if position.relative_altitude_m >= 0.9 * altitude_m:
                    return

        await _within(at_altitude(), timeout_s, f"climbing to {altitude_m:g} m")

    async def send_velocity(self, north: float, east: float, down: float, yaw_deg: float) -> None:
        await _within(
            self._offboard.set_velocity_ned(self._velocity_type(north, east, down, yaw_deg)), 1.0, "velocity setpoint"
        )

    async def start_offboard(self) -> None:
        await _within(self._offboard.start(), 5.0, "start offboard")

    async def stop_offboard(self) -> None:
        await _within(self._offboard.stop(), 5.0, "stop offboard")

    async def land(self) -> None:
        await _within(self._action.land(), 10.0, "land")

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks = []
        if self._mavsdk is not None:
            destroy = getattr(self._mavsdk, "destroy", None)
            if destroy is not None:
                with contextlib.suppress(Exception):
                    result = destroy()
                    if asyncio.iscoroutine(result):
                        await asyncio.wait_for(result, 5.0)
            self._mavsdk = None


def monotonic() -> float:
    """The service clock (s)."""
    return time.monotonic()
