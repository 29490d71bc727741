"""Non-blocking MAVLink byte transports for the emulator: UDP (server or client), TCP
(server or client) and serial. All polling is bounded (a byte budget per call), so a
flood of input can never stall the emulator's loop; excess datagrams are left to the
kernel, which drops them when its buffer is full.

Endpoint URLs: ``udp://HOST:PORT``, ``tcp://HOST:PORT``, ``serial:///dev/ttyUSB0:57600``
(or ``serial:/dev/ttyUSB0:57600``). With ``--listen`` UDP/TCP bind and serve every client
that talks to them; with ``--connect`` they send to / connect to the given address.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
import termios
import time
import tty
from dataclasses import dataclass
from urllib.parse import urlsplit

from sim.errors import EmulatorConfigError, EndpointError

__all__ = [
    "Endpoint",
    "Link",
    "SerialLink",
    "TcpClientLink",
    "TcpServerLink",
    "UdpClientLink",
    "UdpServerLink",
    "open_link",
    "parse_endpoint",
]

#: A UDP client that has been silent this long (s) stops receiving telemetry.
PEER_TIMEOUT_S = 10.0
_MAX_DATAGRAM = 65535
_TCP_OUT_CAP = 256 * 1024

PeerKey = object


@dataclass(frozen=True)
class Endpoint:
    """A parsed endpoint: scheme ``udp``/``tcp``/``serial``, host/port or device/baud,
    and whether the emulator listens (server) or connects (client)."""

    scheme: str
    host: str
    port: int
    listen: bool

    @property
    def device(self) -> str:
        return self.host

    @property
    def baud(self) -> int:
        return self.port

    def __str__(self) -> str:
        role = "listen" if self.listen else "connect"
        return f"{role} {self.scheme}://{self.host}:{self.port}"


def parse_endpoint(url: str, *, listen: bool) -> Endpoint:
    """Parse ``udp://h:p``, ``tcp://h:p`` or ``serial:///dev/x:baud``; raises EmulatorConfigError."""
    if url.startswith("serial:"):
        rest = url[len("serial:") :].lstrip("/")
        device, _, baud = rest.rpartition(":")
        if not device or not baud.isdigit():
            raise EmulatorConfigError(f"bad serial endpoint {url!r} (want serial:///dev/ttyUSB0:57600)")
        return Endpoint("serial", "/" + device, int(baud), listen)
    parts = urlsplit(url)
    if parts.scheme not in ("udp", "tcp"):
        raise EmulatorConfigError(f"bad endpoint {url!r}: scheme must be udp://, tcp:// or serial://")
    try:
        port = parts.port
    except ValueError:
        port = None
    if port is None or not parts.hostname:
        raise EmulatorConfigError(f"bad endpoint {url!r}: want {parts.scheme}://HOST:PORT")
    return Endpoint(parts.scheme, parts.hostname, port, listen)


class Link:
    """Base class: ``poll`` returns received chunks per peer, ``send`` writes to all peers."""

    #: True if chunks are a byte stream (TCP, serial); False for datagrams (UDP).
    stream = False

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint

    def poll(self, budget: int) -> list[tuple[PeerKey, bytes]]:
        """Read at most ``budget`` bytes that are waiting, without blocking."""
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        """Write ``data`` to every active peer, without blocking (drops if full)."""
        raise NotImplementedError

    def has_peers(self) -> bool:
        """True if someone would receive a send."""
        raise NotImplementedError

    def fileno(self) -> int | None:
        """A descriptor that is readable whenever :meth:`poll` has data, or None (then the
        emulator calls ``poll`` every tick)."""
        return None

    def peers(self) -> list[PeerKey]:
        """Active peers."""
        raise NotImplementedError

    def dropped(self, peer: PeerKey) -> bool:
        """True if ``peer`` has gone (its parser state can be freed)."""
        return peer not in self.peers()

    def close(self) -> None:
        raise NotImplementedError

    def address(self) -> tuple[str, int]:
        """Local (host, port) for socket links; for serial (device, baud)."""
        return (self.endpoint.host, self.endpoint.port)


class UdpServerLink(Link):
    """Bound UDP socket; every address that sends to it is a peer until silent for
    :data:`PEER_TIMEOUT_S`."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((endpoint.host, endpoint.port))
        except OSError as exc:
            self.sock.close()
            raise EndpointError(f"cannot bind UDP {endpoint.host}:{endpoint.port}: {exc.strerror}") from None
        self.sock.setblocking(False)
        self._peers: dict[tuple[str, int], float] = {}
        self._active: list[tuple[str, int]] = []
        self._next_expiry = 0.0

    def address(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def fileno(self) -> int | None:
        return self.sock.fileno()

    def poll(self, budget: int) -> list[tuple[PeerKey, bytes]]:
        out: list[tuple[PeerKey, bytes]] = []
        now = time.monotonic()
        while budget > 0:
            try:
                data, addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on Linux
                continue
            if addr not in self._peers:
                self._peers[addr] = now
                self._active = list(self._peers)
            self._peers[addr] = now
            out.append((addr, data))
            budget -= max(len(data), 128)
        if now >= self._next_expiry:
            self._expire(now)
        return out

    def peers(self) -> list[PeerKey]:
        return list(self._active)

    def has_peers(self) -> bool:
        return bool(self._active)

    def _expire(self, now: float) -> None:
        for addr in [a for a, seen in self._peers.items() if now - seen > PEER_TIMEOUT_S]:
            del self._peers[addr]
        self._active = list(self._peers)
        self._next_expiry = now + 1.0

    def send(self, data: bytes) -> None:
        for addr in self._active:
            try:  # noqa: SIM105 - hot path, suppress() costs a microsecond
                self.sock.sendto(data, addr)
            except OSError:
                pass

    def close(self) -> None:
        self.sock.close()


class UdpClientLink(Link):
    """UDP socket sending to a fixed address (as PX4 SITL does towards MAVSDK's ``udpin``);
    replies from anywhere are accepted."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.target = socket.getaddrinfo(endpoint.host, endpoint.port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
        except OSError as exc:
            self.sock.close()
            raise EndpointError(f"cannot resolve {endpoint.host}: {exc}") from None

    def address(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def fileno(self) -> int | None:
        return self.sock.fileno()

    def poll(self, budget: int) -> list[tuple[PeerKey, bytes]]:
        out: list[tuple[PeerKey, bytes]] = []
        while budget > 0:
            try:
                data, _addr = self.sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # nobody listening yet (ICMP unreachable)
                continue
            out.append((self.target, data))
            budget -= max(len(data), 128)
        return out

    def peers(self) -> list[PeerKey]:
        return [self.target]

    def has_peers(self) -> bool:
        return True

    def send(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(data, self.target)

    def close(self) -> None:
        self.sock.close()


class _TcpConn:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.out = bytearray()

    def flush(self) -> bool:
        """Write what fits; False if the connection is dead."""
        try:
            while self.out:
                n = self.sock.send(self.out)
                del self.out[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            return False
        return True


class TcpServerLink(Link):
    """Listening TCP socket; each accepted connection is a peer."""

    stream = True

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((endpoint.host, endpoint.port))
            self.sock.listen(8)
        except OSError as exc:
            self.sock.close()
            raise EndpointError(f"cannot listen on TCP {endpoint.host}:{endpoint.port}: {exc.strerror}") from None
        self.sock.setblocking(False)
        self.conns: dict[int, _TcpConn] = {}

    def address(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def poll(self, budget: int) -> list[tuple[PeerKey, bytes]]:
        while True:
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.conns[conn.fileno()] = _TcpConn(conn)
        out: list[tuple[PeerKey, bytes]] = []
        for key, c in list(self.conns.items()):
            if budget <= 0:
                break
            try:
                data = c.sock.recv(min(budget, 65536))
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if not data:
                self._drop(key)
                continue
            out.append((key, data))
            budget -= len(data)
        return out

    def _drop(self, key: int) -> None:
        c = self.conns.pop(key, None)
        if c is not None:
            c.sock.close()

    def peers(self) -> list[PeerKey]:
        return list(self.conns)

    def has_peers(self) -> bool:
        return bool(self.conns)

    def send(self, data: bytes) -> None:
        for key, c in list(self.conns.items()):
            if len(c.out) + len(data) <= _TCP_OUT_CAP:
                c.out += data
            if not c.flush():
                self._drop(key)

    def close(self) -> None:
        for key in list(self.conns):
            self._drop(key)
        self.sock.close()


class TcpClientLink(Link):
    """Connects to a TCP server (retrying every second while it is not there)."""

    stream = True
    RETRY_S = 1.0

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self.conn: _TcpConn | None = None
        self._pending: socket.socket | None = None
        self._next_try = 0.0
        self._generation = 0

    def _try_connect(self) -> None:
        now = time.monotonic()
        if self._pending is None:
            if now < self._next_try:
                return
            self._next_try = now + self.RETRY_S
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setblocking(False)
            err = s.connect_ex((self.endpoint.host, self.endpoint.port))
            if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
                s.close()
                return
            self._pending = s
        err = self._pending.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err == 0:
            try:
                self._pending.getpeername()
            except OSError:
                if now > self._next_try:
                    self._pending.close()
                    self._pending = None
                return
            self._pending.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.conn = _TcpConn(self._pending)
            self._pending = None
            self._generation += 1
        elif err not in (errno.EINPROGRESS, errno.EALREADY):
            self._pending.close()
            self._pending = None

    def poll(self, budget: int) -> list[tuple[PeerKey, bytes]]:
        if self.conn is None:
            self._try_connect()
            return []
        try:
            data = self.conn.sock.recv(min(max(budget, 1), 65536))
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:
            self.conn.sock.close()
            self.conn = None
            return []
        return [(self._generation, data)]

    def peers(self) -> list[PeerKey]:
        return [self._generation] if self.conn is not None else []

    def has_peers(self) -> bool:
        return self.conn is not None

    def send(self, data: bytes) -> None:
        if self.conn is None:
            return
        if len(self.conn.out) + len(data) <= _TCP_OUT_CAP:
            self.conn.out += data
        if not self.conn.flush():
            self.conn.sock.close()
            self.conn = None

    def close(self) -> None:
        if self.conn is not None:
            self.conn.sock.close()
        if self._pending is not None:
            self._pending.close()


_BAUDS = {
    9600: termios.B9600, 19200: termios.B19200, 38400: termios.B38400, 57600: termios.B57600,
    115200: termios.B115200, 230400: termios.B230400, 460800: termios.B460800, 921600: termios.B921600,
}  # fmt: skip


class SerialLink(Link):
    """A serial device (or pty) in raw mode at the given baud rate."""

    stream = True

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        if endpoint.baud not in _BAUDS:
            raise EmulatorConfigError(f"unsupported baud rate {endpoint.baud} (known: {sorted(_BAUDS)})")
        try:
            self.fd = os.open(endpoint.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise EndpointError(f"cannot open serial device {endpoint.device}: {exc.strerror}") from None
        try:
            tty.setraw(self.fd)
            attrs = termios.tcgetattr(self.fd)
            attrs[4] = attrs[5] = _BAUDS[endpoint.baud]
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            os.close(self.fd)
            raise EndpointError(f"cannot configure {endpoint.device}: {exc}") from None

    def poll(self, budget: int) -> list[tuple[PeerKey, bytes]]:
        try:
            data = os.read(self.fd, min(max(budget, 1), 65536))
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            return []
        return [(0, data)] if data else []

    def peers(self) -> list[PeerKey]:
        return [0]

    def has_peers(self) -> bool:
        return True

    def send(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            os.write(self.fd, data)

    def close(self) -> None:
        os.close(self.fd)


def open_link(endpoint: Endpoint) -> Link:
    """Open the transport for ``endpoint``."""
    if endpoint.scheme == "udp":
        return UdpServerLink(endpoint) if endpoint.listen else UdpClientLink(endpoint)
    if endpoint.scheme == "tcp":
        return TcpServerLink(endpoint) if endpoint.listen else TcpClientLink(endpoint)
    if endpoint.scheme == "serial":
        return SerialLink(endpoint)
    raise EmulatorConfigError(f"unknown endpoint scheme {endpoint.scheme!r}")
