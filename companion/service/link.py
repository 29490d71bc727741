"""The link to the flight controller: one abstract seam, one MAVSDK implementation.

:class:`VehicleLink` is what the service needs from an autopilot; tests inject their own
(the httpx transport idea) instead of patching sockets. :class:`MavsdkLink` speaks
MAVSDK >= 4 (the native ctypes binding) to PX4 (offboard) or ArduPilot (GUIDED); what
differs between the two lives in :mod:`companion.service.autopilots`.

How MAVSDK is driven, and why:

- the **synchronous** plugins, each call on one of two daemon worker threads (commands;
  setpoints), awaited with a timeout. The asyncio wrappers run every call on the event
  loop's default executor, whose threads ``asyncio.run`` joins at exit and
  ``concurrent.futures`` joins at interpreter exit: one MAVSDK call that never returns
  then hangs the whole service with the vehicle flying (issue 11's PX4 flyaway);
- telemetry arrives by MAVSDK callbacks on MAVSDK's own thread, written straight into the
  :class:`~companion.service.state.VehicleBox` (no event-loop hop for the 1 kHz servo);
- HEARTBEAT, ODOMETRY, GPS_RAW_INT and COMMAND_ACK are read raw (MavlinkDirect), so the
  service sees the autopilot's own mode numbers, the EKF's covariances and PX4's second
  DO_SET_MODE verdict, which MAVSDK's plugins hide;
- one :class:`Offboard` plugin object: MAVSDK re-sends its last setpoint at 20 Hz until
  ``stop()``, and ``stop()`` cancels that re-send *before* it commands Hold, so it stops
  the re-send even when the link is down (the mode command then times out).
  :meth:`MavsdkLink.stop_setpoints_now` does it from any thread (the loop watchdog).
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from companion.errors import LinkError
from companion.service.autopilots import AutopilotQuirks, quirks_for
from companion.service.realtime import promote_current_thread
from companion.service.sensors import SCAN_MESSAGES
from companion.service.state import VehicleBox

__all__ = ["CommandAck", "Health", "MavsdkLink", "VehicleLink", "in_daemon_thread"]

log = logging.getLogger("haptic_cbf.link")

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class Health:
    """MAVSDK's health flags (from SYS_STATUS): local position, home, armable."""

    local_position_ok: bool = False
    home_ok: bool = False
    armable: bool = False
    received: float = -math.inf


@dataclass(frozen=True, slots=True)
class CommandAck:
    """A COMMAND_ACK the vehicle sent: command id, MAV_RESULT, monotonic receive time."""

    command: int
    result: int
    received: float


class VehicleLink(abc.ABC):
    """What the service asks of an autopilot. Coroutines run on the service loop and raise
    :class:`~companion.errors.LinkError` on failure, each within its own timeout."""

    autopilot: str = "unknown"
    quirks: AutopilotQuirks | None = None
    #: set before connect to receive range-sensor messages: (name, fields, monotonic s),
    #: from any component of the vehicle (a lidar may speak MAVLink beside the autopilot)
    scan_sink: Callable[[str, dict[str, Any], float], None] | None = None

    @abc.abstractmethod
    async def connect(self, box: VehicleBox) -> None:
        """Connect, wait for the autopilot, and keep ``box`` fed with telemetry."""

    @abc.abstractmethod
    async def request_message(self, msg_id: int, rate_hz: float) -> int:
        """SET_MESSAGE_INTERVAL for ``msg_id`` at ``rate_hz``; returns the MAV_RESULT."""

    @abc.abstractmethod
    async def get_param(self, name: str, is_float: bool) -> float:
        """Read an autopilot parameter."""

    @abc.abstractmethod
    async def set_param(self, name: str, value: float, is_float: bool) -> None:
        """Write an autopilot parameter."""

    @abc.abstractmethod
    def health(self) -> Health:
        """The latest health flags."""

    @abc.abstractmethod
    def acks_since(self, t: float, command: int) -> list[CommandAck]:
        """COMMAND_ACKs for ``command`` received since monotonic ``t``."""

    @abc.abstractmethod
    async def arm(self) -> None:
        """Arm."""

    @abc.abstractmethod
    async def takeoff(self, altitude_m: float) -> None:
        """Command a take-off to ``altitude_m`` above home (returns when accepted)."""

    @abc.abstractmethod
    async def set_mode(self, mode: str) -> int:
        """DO_SET_MODE to this autopilot's ``mode``; returns the (first final) MAV_RESULT."""

    @abc.abstractmethod
    async def send_velocity(self, north: float, east: float, down: float, yaw_deg: float) -> float | None:
        """One velocity setpoint (m/s, local NED) with absolute yaw (deg); returns when it left
        (monotonic s, taken where the link hands it to the socket; None: not known)."""

    @abc.abstractmethod
    async def start_offboard(self) -> None:
        """Enter offboard (PX4) / GUIDED (ArduPilot); setpoints must already be streaming."""

    @abc.abstractmethod
    async def stop_offboard(self) -> None:
        """Stop the setpoint re-send and command the hold mode (PX4 Hold; ArduPilot BRAKE with MAVSDK 4.1)."""

    @abc.abstractmethod
    def stop_setpoints_now(self) -> None:
        """Stop any setpoint re-sending at once, from any thread (the loop watchdog)."""

    @abc.abstractmethod
    async def land(self) -> None:
        """Land (the autopilot disarms on touchdown)."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Release the connection; never blocks for long."""

    async def promote_setpoint_sender(self, priority: int) -> str:
        """Ask SCHED_FIFO at ``priority`` for whatever sends the setpoints; say what it got."""
        return "setpoints: sent from the event loop (nothing to promote)"


class _Worker:
    """One daemon thread that runs blocking MAVSDK calls in order.

    Daemon, and never joined: a MAVSDK call that does not return cannot keep the process
    from exiting (unlike the default executor, which ``asyncio.run`` and the interpreter
    join at exit)."""

    def __init__(self, name: str) -> None:
        self._queue: queue.SimpleQueue[tuple[asyncio.AbstractEventLoop, asyncio.Future[Any], Callable[[], Any]] | None]
        self._queue = queue.SimpleQueue()
        self.busy_since = math.inf  #: monotonic s the running call started (inf: idle)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            loop, future, fn = item
            self.busy_since = time.monotonic()
            try:
                result = fn()
            except BaseException as exc:  # handed to the awaiting coroutine
                _resolve(loop, future, None, exc)
            else:
                _resolve(loop, future, result, None)
            finally:
                self.busy_since = math.inf

    def submit(self, fn: Callable[[], T]) -> asyncio.Future[T]:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[T] = loop.create_future()
        self._queue.put((loop, future, fn))
        return future

    def close(self) -> None:
        self._queue.put(None)


def _resolve(
    loop: asyncio.AbstractEventLoop, future: asyncio.Future[Any], result: Any, exc: BaseException | None
) -> None:
    def apply() -> None:
        if future.done():
            return
        if exc is not None:
            future.set_exception(exc)
        else:
            future.set_result(result)

    with contextlib.suppress(RuntimeError):  # the loop is closed: nobody is waiting any more
        loop.call_soon_threadsafe(apply)


async def _within(future: asyncio.Future[T], timeout_s: float, what: str) -> T:
    """``future``'s result within ``timeout_s`` (s), else :class:`LinkError` naming ``what``.

    ``asyncio.timeout``, not ``asyncio.wait_for``: on Python 3.11, wait_for returns the
    result when a cancellation arrives as the future completes, and the cancellation is
    lost (CPython gh-86296, fixed in 3.12). The setpoint sender then ran on through a
    stop, and every way out waited 2 s for it before braking (seen twice in CI)."""
    try:
        async with asyncio.timeout(timeout_s):
            return await future
    except TimeoutError:
        raise LinkError(f"{what}: no answer within {timeout_s:g} s") from None
    except LinkError:
        raise
    except Exception as exc:  # MAVSDK's ActionError, OffboardError, ... carry the reason
        raise LinkError(f"{what}: {type(exc).__name__}: {exc}") from exc


def _covariance_sigma(values: Any) -> float:
    """sqrt(var_x + var_y) from a MAVLink 21-element upper-triangular covariance (NaN: unknown)."""
    try:
        xx, yy = float(values[0]), float(values[6])
    except (TypeError, ValueError, IndexError):
        return math.nan
    if not (math.isfinite(xx) and math.isfinite(yy)) or xx < 0.0 or yy < 0.0:
        return math.nan
    return math.sqrt(xx + yy)


#: EKF_STATUS_REPORT flags (ardupilotmega.xml EKF_STATUS_FLAGS)
_EKF_VEL_HORIZ, _EKF_POS_HORIZ_REL, _EKF_POS_HORIZ_ABS, _EKF_CONST_POS_MODE, _EKF_GPS_GLITCHING = 2, 8, 16, 128, 1 << 15


def _ekf_problem(fields: dict[str, Any]) -> str:
    """Why ArduPilot's EKF_STATUS_REPORT does not show a usable horizontal solution ("" if it does)."""
    flags = int(fields.get("flags", 0))
    problems = []
    if not flags & _EKF_VEL_HORIZ:
        problems.append("no horizontal velocity")
    if not flags & (_EKF_POS_HORIZ_REL | _EKF_POS_HORIZ_ABS):
        problems.append("no horizontal position")
    if flags & _EKF_CONST_POS_MODE:
        problems.append("constant-position mode")
    if flags & _EKF_GPS_GLITCHING:
        problems.append("GPS glitching")
    for key, what in (("pos_horiz_variance", "position"), ("velocity_variance", "velocity")):
        ratio = float(fields.get(key, 0.0))
        if not ratio < 1.0:
            problems.append(f"{what} innovation test ratio {ratio:.2f} >= 1")
    return "; ".join(problems) + (f" (EKF_STATUS_REPORT flags 0x{flags:x})" if problems else "")


class MavsdkLink(VehicleLink):
    """MAVSDK (mavsdk >= 4) to PX4 or ArduPilot at ``url`` (e.g. ``udpin://0.0.0.0:14540``)."""

    def __init__(self, url: str, *, connect_timeout_s: float = 30.0, command_timeout_s: float = 5.0) -> None:
        self.url = url
        self.connect_timeout_s = connect_timeout_s
        self.command_timeout_s = command_timeout_s
        self._mavsdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._telemetry: Any = None
        self._param: Any = None
        self._direct: Any = None
        self._velocity_type: Any = None
        self._message_type: Any = None
        self._sysid = 1
        self._health = Health()
        self._acks: list[CommandAck] = []
        self._acks_lock = threading.Lock()
        self._commands = _Worker("mavsdk-commands")
        self._setpoints = _Worker("mavsdk-setpoints")
        self._stop_lock = threading.Lock()
        self._closed = False

    # ------------------------------------------------------------------ connect
    async def connect(self, box: VehicleBox) -> None:
        from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
        from mavsdk.autopilot import Autopilot
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage
        from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry

        def open_connection() -> Any:
            mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
            result = mavsdk.add_any_connection(self.url)
            if result != ConnectionResult.SUCCESS:
                mavsdk.destroy()
                raise LinkError(f"cannot open {self.url}: {ConnectionResult(result).name}")
            return mavsdk

        self._mavsdk = await _within(self._commands.submit(open_connection), 10.0, f"open {self.url}")
        self._system = await _within(
            self._commands.submit(lambda: self._mavsdk.first_autopilot(self.connect_timeout_s)),
            self.connect_timeout_s + 5.0,
            f"waiting for an autopilot on {self.url}",
        )
        if self._system is None:
            raise LinkError(f"no autopilot heartbeat on {self.url} within {self.connect_timeout_s:g} s")
        system = self._system
        known = {Autopilot.PX4: "px4", Autopilot.ARDUPILOT: "ardupilot"}
        kind = Autopilot.UNKNOWN
        for _ in range(50):  # MAVSDK may report the system before it has decoded its heartbeat
            kind = await _within(self._commands.submit(system.autopilot_type), 5.0, "autopilot type")
            if kind in known:
                break
            await asyncio.sleep(0.1)
        self.autopilot = known.get(kind, f"unknown ({Autopilot(kind).name})")
        self.quirks = quirks_for(self.autopilot)
        self._sysid = int(await _within(self._commands.submit(system.get_system_id), 5.0, "system id"))

        def plugins() -> None:
            self._action = Action(system)
            self._offboard = Offboard(system)
            self._telemetry = Telemetry(system)
            self._param = Param(system)
            self._direct = MavlinkDirect(system)

        await _within(self._commands.submit(plugins), 10.0, "MAVSDK plugins")
        self._velocity_type = VelocityNedYaw
        self._message_type = MavlinkMessage
        await _within(self._commands.submit(lambda: self._subscribe(box)), 10.0, "telemetry subscriptions")

    def _subscribe(self, box: VehicleBox) -> None:
        """Telemetry callbacks (run on MAVSDK's callback thread; they only write boxes)."""
        quirks = self.quirks
        assert quirks is not None
        tel, direct = self._telemetry, self._direct

        def position_velocity(pv: Any, _ud: Any) -> None:
            p, v = pv.position, pv.velocity
            box.update_position_velocity(
                np.array((p.north_m, p.east_m, p.down_m)), np.array((v.north_m_s, v.east_m_s, v.down_m_s))
            )

        def attitude(euler: Any, _ud: Any) -> None:
            box.update_yaw(math.radians(euler.yaw_deg))

        def landed(state: Any, _ud: Any) -> None:
            box.update_landed_state(int(state))

        def home(h: Any, _ud: Any) -> None:
            box.update_home(
                h.latitude_deg, h.longitude_deg, h.absolute_altitude_m, h.local_north_m, h.local_east_m, h.local_down_m
            )

        def health(h: Any, _ud: Any) -> None:
            self._health = Health(bool(h.is_local_position_ok), bool(h.is_home_position_ok), bool(h.is_armable),
                                  time.monotonic())  # fmt: skip

        def status_text(st: Any, _ud: Any) -> None:
            box.add_text(int(st.type), str(st.text))

        def raw(message: Any, _ud: Any) -> None:
            if message.component_id != 1:  # the autopilot's own messages only
                return
            try:
                fields = json.loads(message.fields_json)
            except ValueError:
                return
            name = message.message_name
            now = time.monotonic()
            if name == "HEARTBEAT":
                base, custom = int(fields.get("base_mode", 0)), int(fields.get("custom_mode", 0))
                box.update_mode(quirks.mode_name(base, custom), bool(base & 128), now)
            elif name == "ODOMETRY":
                box.update_accuracy(
                    _covariance_sigma(fields.get("pose_covariance")),
                    _covariance_sigma(fields.get("velocity_covariance")),
                    "ODOMETRY", now,
                )  # fmt: skip
            elif name == "EKF_STATUS_REPORT":
                problem = _ekf_problem(fields)
                box.update_accuracy(math.nan, math.nan, name, now, healthy=not problem, problem=problem)
            elif name == "SYS_STATUS":
                box.note("SYS_STATUS", now)
            elif name == "POSITION_TARGET_LOCAL_NED":
                if not int(fields.get("type_mask", 0)) & (8 | 16):  # velocity set
                    box.update_target(float(fields.get("vx", math.nan)), float(fields.get("vy", math.nan)), now)
            elif name == "COMMAND_ACK":
                with self._acks_lock:
                    self._acks.append(CommandAck(int(fields.get("command", -1)), int(fields.get("result", -1)), now))
                    if len(self._acks) > 64:
                        del self._acks[:32]

        tel.subscribe_position_velocity_ned(position_velocity)
        tel.subscribe_attitude_euler(attitude)
        tel.subscribe_landed_state(landed)
        tel.subscribe_home(home)
        tel.subscribe_health(health)
        tel.subscribe_status_text(status_text)
        names = ["HEARTBEAT", "COMMAND_ACK", "SYS_STATUS", "POSITION_TARGET_LOCAL_NED"]
        if quirks.accuracy_stream:
            names.append(quirks.accuracy_stream)
        for name in names:
            direct.subscribe_message(name, raw)
        sink = self.scan_sink
        if sink is not None:

            def scan(message: Any, _ud: Any) -> None:
                now = time.monotonic()
                name = message.message_name
                try:
                    fields = json.loads(message.fields_json)
                except ValueError:
                    fields = {"_undecodable": message.fields_json}  # the feed rejects it, by name
                try:
                    sink(name, fields, now)
                except Exception:  # a bug in the feed must not end MAVSDK's callback thread
                    log.exception("range-sensor feed failed on %s", name)

            for name in SCAN_MESSAGES:
                direct.subscribe_message(name, scan)

    # ---------------------------------------------------------------- queries
    def health(self) -> Health:
        return self._health

    def acks_since(self, t: float, command: int) -> list[CommandAck]:
        with self._acks_lock:
            return [a for a in self._acks if a.received >= t and a.command == command]

    async def _command_long(self, command: int, params: tuple[float, ...], what: str) -> int:
        """A COMMAND_LONG through MavlinkDirect; the first final ACK's MAV_RESULT."""
        p = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
        fields = {"target_system": self._sysid, "target_component": 1, "command": command, "confirmation": 0,
                  **{f"param{i + 1}": float(v) for i, v in enumerate(p)}}  # fmt: skip
        message = self._message_type("COMMAND_LONG", 0, 0, self._sysid, 1, json.dumps(fields))
        ack = await _within(
            self._commands.submit(lambda: self._direct.send_command(message)), self.command_timeout_s, what
        )
        try:
            return int(json.loads(ack.fields_json or "{}").get("result", -1))
        except ValueError:
            return -1

    async def request_message(self, msg_id: int, rate_hz: float) -> int:
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        return await self._command_long(511, (float(msg_id), interval_us), f"SET_MESSAGE_INTERVAL {msg_id}")

    async def get_param(self, name: str, is_float: bool) -> float:
        getter = self._param.get_param_float if is_float else self._param.get_param_int
        return float(await _within(self._commands.submit(lambda: getter(name)), self.command_timeout_s, f"read {name}"))

    async def set_param(self, name: str, value: float, is_float: bool) -> None:
        if is_float:
            await _within(self._commands.submit(lambda: self._param.set_param_float(name, float(value))),
                          self.command_timeout_s, f"set {name}")  # fmt: skip
        else:
            await _within(self._commands.submit(lambda: self._param.set_param_int(name, round(value))),
                          self.command_timeout_s, f"set {name}")  # fmt: skip

    # --------------------------------------------------------------- commands
    async def arm(self) -> None:
        await _within(self._commands.submit(self._action.arm), self.command_timeout_s, "arm")

    async def takeoff(self, altitude_m: float) -> None:
        with contextlib.suppress(LinkError):  # PX4: MIS_TAKEOFF_ALT; ArduPilot: MAVSDK keeps it
            await _within(self._commands.submit(lambda: self._action.set_takeoff_altitude(float(altitude_m))),
                          self.command_timeout_s, "set take-off altitude")  # fmt: skip
        await _within(self._commands.submit(self._action.takeoff), self.command_timeout_s, "take-off")

    async def set_mode(self, mode: str) -> int:
        assert self.quirks is not None
        armed = True
        p1, p2, p3 = self.quirks.mode_command(mode, armed)
        return await self._command_long(176, (p1, p2, p3), f"DO_SET_MODE {mode}")

    async def send_velocity(self, north: float, east: float, down: float, yaw_deg: float) -> float | None:
        setpoint = self._velocity_type(north, east, down, yaw_deg)

        def send() -> float:
            self._offboard.set_velocity_ned(setpoint)  # MAVSDK has sent it when this returns
            return time.monotonic()

        return await _within(self._setpoints.submit(send), 1.0, "velocity setpoint")

    async def start_offboard(self) -> None:
        await _within(self._commands.submit(self._offboard.start), self.command_timeout_s, "start offboard")

    async def stop_offboard(self) -> None:
        await _within(self._commands.submit(self._stop_offboard), self.command_timeout_s, "stop offboard")

    def _stop_offboard(self) -> None:
        with self._stop_lock:
            self._offboard.stop()

    def stop_setpoints_now(self) -> None:
        """``Offboard.stop()`` on the calling thread: MAVSDK cancels its re-send first, then
        commands Hold (which may time out when the link is down: the re-send stays stopped)."""
        offboard = self._offboard
        if offboard is None or self._closed:
            return
        with self._stop_lock, contextlib.suppress(Exception):
            offboard.stop()

    async def land(self) -> None:
        await _within(self._commands.submit(self._action.land), self.command_timeout_s, "land")

    async def promote_setpoint_sender(self, priority: int) -> str:
        """SCHED_FIFO for the worker that calls ``set_velocity_ned`` (the last hop of every
        setpoint); say what it got. Only with the servo loop in its own process: a FIFO
        thread here holding the GIL would delay a servo *thread*."""
        text = await _within(self._setpoints.submit(lambda: promote_current_thread(priority)), 2.0, "promote")
        return f"setpoint worker {text}"

    async def close(self) -> None:
        self._closed = True
        mavsdk = self._mavsdk
        self._mavsdk = None
        if mavsdk is not None:
            # destroy() may wait for MAVSDK's threads; never let it block the loop or the exit
            finished, _ = await in_daemon_thread(mavsdk.destroy, "mavsdk-destroy", 3.0, poll_s=0.02)
            if not finished:
                log.warning("MAVSDK did not shut down within 3 s; leaving it to the process exit")
        self._commands.close()
        self._setpoints.close()


async def in_daemon_thread(
    fn: Callable[[], object], name: str, timeout_s: float, *, poll_s: float = 0.05
) -> tuple[bool, Exception | None]:
    """Run ``fn`` on a daemon thread named ``name`` and wait for it, at most ``timeout_s``
    (s), without blocking the event loop: (finished, the exception it raised). A call still
    running is left behind: a daemon thread does not hold up the exit, where the default
    executor would (``asyncio.run`` joins it)."""
    done = threading.Event()
    error: list[Exception] = []

    def run() -> None:
        try:
            fn()
        except Exception as exc:
            error.append(exc)
        finally:
            done.set()

    threading.Thread(target=run, name=name, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not done.is_set() and time.monotonic() < deadline:
        await asyncio.sleep(poll_s)
    return done.is_set(), (error[0] if error else None)


def monotonic() -> float:
    """The service clock (s)."""
    return time.monotonic()
