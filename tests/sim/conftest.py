"""Fixtures and a small pymavlink test client for the emulator tests (loopback only)."""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega
from pymavlink.dialects.v20 import common as mavlink

from companion.maps import Map, load_map
from sim.emulator import Emulator, EmulatorConfig

M = mavlink
NAN = float("nan")


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now (below the ephemeral range)."""
    from companion.service.demo import free_udp_port as below_ephemeral

    return below_ephemeral()


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class MavClient:
    """A ground-station-like pymavlink client on a UDP socket (bounded, non-blocking)."""

    def __init__(
        self,
        target: tuple[str, int] | None,
        *,
        sysid: int = 255,
        compid: int = 190,
        key: bytes | None = None,
        bind: tuple[str, int] = ("127.0.0.1", 0),
    ) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.target = target
        self.mav = mavlink.MAVLink(None, sysid, compid)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 7
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.parser = ardupilotmega.MAVLink(None)  # common + ArduPilot's (EKF_STATUS_REPORT)
        self.parser.robust_parsing = True
        self.received: list[Any] = []
        self.last_frame = b""

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def send(self, msg: Any) -> bytes:
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send_raw(frame)
        self.last_frame = frame
        return frame

    def send_raw(self, data: bytes) -> None:
        assert self.target is not None, "no target: receive first"
        self.sock.sendto(data, self.target)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def command(self, command: int, *params: float, target: int = 1) -> None:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(self.mav.command_long_encode(target, 1, command, 0, *p))

    def drain(self) -> list[Any]:
        """Read and parse everything waiting; returns the new messages."""
        new: list[Any] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            if self.target is None:
                self.target = addr
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA":
                    new.append(msg)
        self.received.extend(new)
        return new

    def of_type(self, name: str) -> list[Any]:
        return [m for m in self.received if m.get_type() == name]

    def clear(self) -> None:
        self.received.clear()

    def close(self) -> None:
        self.sock.close()


def step_until(emu: Emulator, clients: list[MavClient], pred: Callable[[], bool], *, max_seconds: float = 5.0) -> bool:
    """Lockstep: step ``emu`` (draining clients every tick) until ``pred()`` or the
    simulated-time limit; returns ``pred()``."""
    for _ in range(round(max_seconds / emu.dt)):
        emu.step()
        for c in clients:
            c.drain()
        if pred():
            return True
    return pred()


def wait_until(clients: list[MavClient], pred: Callable[[], bool], *, timeout: float = 10.0) -> bool:
    """Real time: drain until ``pred()`` or ``timeout`` wall seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for c in clients:
            c.drain()
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def acks(client: MavClient, command: int) -> list[int]:
    return [m.result for m in client.of_type("COMMAND_ACK") if m.command == command]


def texts(client: MavClient) -> list[str]:
    """STATUSTEXTs received, chunked ones (id != 0) reassembled."""
    out: list[str] = []
    chunks: dict[int, list[str]] = {}
    for m in client.of_type("STATUSTEXT"):
        if m.id == 0:
            out.append(m.text)
            continue
        if m.id not in chunks:
            chunks[m.id] = []
            out.append(f"\0{m.id}")
        chunks[m.id].append(m.text)
    return ["".join(chunks[int(t[1:])]) if t.startswith("\0") else t for t in out]


@pytest.fixture(scope="session")
def hallway() -> Map:
    return load_map("paper_hallway")


def _lockstep(config: EmulatorConfig) -> Iterator[tuple[Emulator, MavClient]]:
    emu = Emulator(config, listen=["udp://127.0.0.1:0"])
    client = MavClient(emu.endpoint_addresses()[0])
    client.heartbeat()
    try:
        assert step_until(emu, [client], lambda: bool(client.of_type("HEARTBEAT")), max_seconds=2.0)
        yield emu, client
    finally:
        client.close()
        emu.close()


@pytest.fixture
def lockstep(hallway: Map) -> Iterator[tuple[Emulator, MavClient]]:
    """A lockstep emulator (default: PX4 flavour, realistic loop, vision estimator) on the
    paper hallway with one UDP client that said hello."""
    yield from _lockstep(EmulatorConfig(map=hallway))


@pytest.fixture
def lockstep_ideal(hallway: Map) -> Iterator[tuple[Emulator, MavClient]]:
    """As ``lockstep`` with the ideal loop and estimator, for tests of exact kinematics."""
    yield from _lockstep(EmulatorConfig(map=hallway, realistic_loop=False, estimator="ideal"))


@pytest.fixture
def lockstep_ardupilot(hallway: Map) -> Iterator[tuple[Emulator, MavClient]]:
    """A lockstep ArduCopter-flavoured emulator with a 2 s estimator warm-up."""
    yield from _lockstep(EmulatorConfig(map=hallway, autopilot="ardupilot", warmup_s=2.0))


def fly_to_hover(emu: Emulator, client: MavClient) -> None:
    """Arm and take off to the map altitude via MAVLink; returns when hovering in Hold."""
    client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN)
    assert step_until(
        emu, [client], lambda: emu.autopilot.mode.name == "AUTO_LOITER" and not emu.vehicle.on_ground, max_seconds=8.0
    )
