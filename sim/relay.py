"""A UDP relay between an autopilot and the service that can cut the link, for tests.

PX4 SITL sends its offboard link to UDP 14540 and answers whoever writes back; the
emulator's ``--connect`` does the same. The relay listens where the autopilot sends
(``vehicle_port``), passes every datagram on to the service's ``udpin`` port, and the
service's answers back to the autopilot. Either direction can be cut (``drop_down``:
vehicle -> service; ``drop_up``: service -> vehicle), and chosen MAVLink messages can be
dropped from the vehicle's datagrams (``drop_ids``: a stream that never arrives) or from
the service's (``drop_up_ids``: e.g. only its setpoints).

It also maps the autopilot's boot clock to the caller's: every ATTITUDE's
``time_boot_ms`` is recorded with its arrival time, and :meth:`to_boot` takes the
smallest difference near the time asked about (PX4 SIH's clock runs about 1 % slow, so
one offset for a whole flight is not enough).
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time

__all__ = ["UdpRelay", "split_frames"]

_ATTITUDE = 30


def split_frames(data: bytes) -> list[bytes]:
    """The MAVLink frames of one datagram (v2 and v1), in order; a truncated tail is kept
    as it is (the receiver's parser rejects it)."""
    frames = []
    i = 0
    while i < len(data):
        magic = data[i]
        if magic == 0xFD and i + 10 <= len(data):
            signed = data[i + 2] & 0x01
            size = 12 + data[i + 1] + (13 if signed else 0)
        elif magic == 0xFE and i + 6 <= len(data):
            size = 8 + data[i + 1]
        else:
            frames.append(data[i:])
            break
        frames.append(data[i : i + size])
        i += size
    return frames


def _msg_id(frame: bytes) -> int:
    if frame[0] == 0xFD and len(frame) >= 10:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if frame[0] == 0xFE and len(frame) >= 6:
        return frame[5]
    return -1


class UdpRelay:
    """See the module docstring. All on 127.0.0.1; two daemon threads; :meth:`close` ends them."""

    def __init__(self, vehicle_port: int, service_port: int) -> None:
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", vehicle_port))
        self.vehicle_side.settimeout(0.05)
        self.service_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.service_side.bind(("127.0.0.1", 0))
        self.service_side.settimeout(0.05)
        self.vehicle_port = int(self.vehicle_side.getsockname()[1])
        self.service = ("127.0.0.1", service_port)
        self.vehicle: tuple[str, int] | None = None
        self.drop_down = False
        self.drop_up = False
        self.drop_ids: set[int] = set()
        self.drop_up_ids: set[int] = set()
        self.dropped = 0
        self._clock: list[tuple[float, float]] = []  # (monotonic s, monotonic - boot s)
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._down, name="relay-down", daemon=True),
            threading.Thread(target=self._up, name="relay-up", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _filter(self, data: bytes, ids: set[int]) -> bytes:
        if not ids:
            return data
        frames = split_frames(data)
        kept = [f for f in frames if _msg_id(f) not in ids]
        self.dropped += len(frames) - len(kept)
        return b"".join(kept)

    def _down(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.vehicle_side.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            self.vehicle = addr
            for frame in split_frames(data):
                if _msg_id(frame) == _ATTITUDE and frame[0] == 0xFD and len(frame) >= 14:
                    with contextlib.suppress(struct.error):
                        (boot_ms,) = struct.unpack_from("<I", frame, 10)
                        self._clock.append((now, now - boot_ms / 1000.0))
                        if len(self._clock) > 200_000:
                            del self._clock[:100_000]
            if self.drop_down:
                self.dropped += 1
                continue
            data = self._filter(data, self.drop_ids)
            if data:
                self.service_side.sendto(data, self.service)

    def _up(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.service_side.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if self.drop_up or self.vehicle is None:
                self.dropped += 1
                continue
            data = self._filter(data, self.drop_up_ids)
            if data:
                self.vehicle_side.sendto(data, self.vehicle)

    def to_boot(self, t_monotonic: float) -> float:
        """Monotonic time (s) as the autopilot's boot time (s): the smallest offset (the
        least delayed ATTITUDE) within 0.25 s of it. A SITL's clock can fall behind the
        host's under load (PX4 SIH lost 0.6 s in 40 s here), so only nearby samples count."""
        for window in (0.25, 2.0):
            near = [offset for t, offset in self._clock if abs(t - t_monotonic) <= window]
            if near:
                return t_monotonic - min(near)
        raise ValueError("no ATTITUDE from the autopilot near that time: cannot map the clocks")

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(1.0)
        self.vehicle_side.close()
        self.service_side.close()
