"""The haptic-joystick CAN protocol: the shipped DBC file, cantools codec, E2E protection.

Three classic-CAN frames of 8 bytes (see ``haptic_joystick.dbc`` in this package):

=============  ======  ===========  ==================================================
frame          ID      direction    content
=============  ======  ===========  ==================================================
JoystickState  0x101   device→host  position x/y/z (int16, 10 µm), buttons (4 bits)
ForceCommand   0x201   host→device  force x/y/z (int16, 1 mN), enable bit
JoystickStatus 0x301   device→host  mode, fault flags, motor temperature, max/continuous
                                    force, watchdog timeout, derating, sample rate
=============  ======  ===========  ==================================================

Every frame ends with a 4-bit alive counter (bits 52..55, +1 mod 16 per frame of that ID)
and a CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xor-out 0xFF) in byte 7, computed over the
data ID (the arbitration ID as 2 little-endian bytes) followed by bytes 0..6. A receiver
accepts a frame only if its length is 8, the CRC matches and the counter is the previous
accepted counter + 1; a repeated counter, a skipped counter (the receiver resynchronises on
it but rejects that frame), a bad CRC or a wrong length are counted and the frame dropped.
"""

from __future__ import annotations

import enum
import functools
import math
from collections import Counter
from dataclasses import dataclass
from importlib import resources
from typing import Any

import cantools

from drivers.base import Vec3

__all__ = [
    "FORCE_ID",
    "MODE_ACTIVE",
    "MODE_FAULT",
    "MODE_INIT",
    "MODE_READY",
    "RATE_CODES",
    "STATE_ID",
    "STATUS_ID",
    "E2EReceiver",
    "E2ESender",
    "E2EStatus",
    "JoystickCodec",
    "StatusInfo",
    "crc8_j1850",
    "dbc_text",
    "e2e_crc",
    "load_database",
]

STATE_ID = 0x101
FORCE_ID = 0x201
STATUS_ID = 0x301
FRAME_LENGTH = 8
MODE_INIT, MODE_READY, MODE_ACTIVE, MODE_FAULT = 0, 1, 2, 3
#: RateCode signal value -> sample rate, Hz.
RATE_CODES: dict[int, float] = {0: 100.0, 1: 250.0, 2: 500.0, 3: 1000.0, 4: 2000.0}
DBC_NAME = "haptic_joystick.dbc"


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_TABLE = _crc_table()


def crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, xor-out 0xFF (check value of b"123456789": 0x4B)."""
    crc = 0xFF
    for b in data:
        crc = _TABLE[crc ^ b]
    return crc ^ 0xFF


def e2e_crc(frame_id: int, payload7: bytes) -> int:
    """The E2E CRC of a frame: over the 2-byte little-endian data ID then bytes 0..6."""
    return crc8_j1850(frame_id.to_bytes(2, "little") + bytes(payload7[:7]))


def dbc_text() -> str:
    """The shipped DBC file's text."""
    return resources.files("drivers.can").joinpath(DBC_NAME).read_text(encoding="utf-8")


@functools.lru_cache(maxsize=1)
def load_database() -> Any:
    """The protocol as a cantools database, loaded from the DBC shipped in this package."""
    return cantools.database.load_string(dbc_text(), database_format="dbc")


class E2EStatus(enum.Enum):
    """Outcome of an end-to-end check."""

    OK = "ok"
    WRONG_LENGTH = "wrong_length"
    BAD_CRC = "bad_crc"
    REPEATED = "repeated_counter"
    SKIPPED = "skipped_counter"


class E2ESender:
    """Alive counters for the frames one node sends (per arbitration ID)."""

    def __init__(self) -> None:
        self._next: dict[int, int] = {}

    def next(self, frame_id: int) -> int:
        """The counter for the next frame with ``frame_id``."""
        value = self._next.get(frame_id, 0)
        self._next[frame_id] = (value + 1) & 0xF
        return value

    def last(self, frame_id: int) -> int | None:
        """The counter of the frame last sent with ``frame_id``; None before the first."""
        value = self._next.get(frame_id)
        return None if value is None else (value - 1) & 0xF

    def reset(self) -> None:
        """Start all counters at 0 again."""
        self._next.clear()


class E2EReceiver:
    """Checks length, CRC and alive counter of received frames; counts every outcome.

    The first frame of an ID after :meth:`reset` is accepted if length and CRC are good.
    """

    def __init__(self) -> None:
        self._last: dict[int, int] = {}
        self.counts: Counter[E2EStatus] = Counter()

    def reset(self) -> None:
        """Forget the counters (after a reconnect); keep the statistics."""
        self._last.clear()

    def last_counter(self, frame_id: int) -> int | None:
        """The alive counter of the last accepted frame with ``frame_id``."""
        return self._last.get(frame_id)

    @property
    def errors(self) -> int:
        """Number of frames rejected so far."""
        return sum(n for status, n in self.counts.items() if status is not E2EStatus.OK)

    def check(self, frame_id: int, data: bytes) -> E2EStatus:
        """Check one frame's data; update the counter state; return and count the outcome."""
        status = self._check(frame_id, bytes(data))
        self.counts[status] += 1
        return status

    def _check(self, frame_id: int, data: bytes) -> E2EStatus:
        if len(data) != FRAME_LENGTH:
            return E2EStatus.WRONG_LENGTH
        if e2e_crc(frame_id, data[:7]) != data[7]:
            return E2EStatus.BAD_CRC
        counter = (data[6] >> 4) & 0xF
        last = self._last.get(frame_id)
        if last is None:
            self._last[frame_id] = counter
            return E2EStatus.OK
        if counter == last:
            return E2EStatus.REPEATED
        self._last[frame_id] = counter
        if counter != (last + 1) & 0xF:
            return E2EStatus.SKIPPED
        return E2EStatus.OK


@dataclass(frozen=True, slots=True)
class StatusInfo:
    """Decoded JoystickStatus: temperatures °C, forces N, watchdog ms, derating %, rate Hz."""

    mode: int = MODE_ACTIVE
    over_temp: bool = False
    watchdog_tripped: bool = False
    rx_e2e_error: bool = False
    motor_fault: bool = False
    motor_temp: float = 30.0
    max_force: float = 3.3
    max_continuous_force: float = 0.9
    watchdog_timeout_ms: int = 50
    derate_pct: float = 100.0
    rate_hz: float = 1000.0


def _r(value: Any) -> float:
    """A decoded physical value without the scaling's binary noise (1e-9 resolution)."""
    return round(float(value), 9)


def _clamp(value: float, lo: float, hi: float) -> float:
    return min(max(value, lo), hi)


class JoystickCodec:
    """Encode and decode the protocol's frames with cantools, adding/stripping E2E fields."""

    def __init__(self) -> None:
        db = load_database()
        self.state_msg = db.get_message_by_frame_id(STATE_ID)
        self.force_msg = db.get_message_by_frame_id(FORCE_ID)
        self.status_msg = db.get_message_by_frame_id(STATUS_ID)

    @staticmethod
    def _seal(frame_id: int, raw: bytes) -> bytes:
        data = bytearray(raw)
        data[7] = e2e_crc(frame_id, bytes(data[:7]))
        return bytes(data)

    def encode_state(self, position: Vec3, buttons: int, counter: int) -> bytes:
        """A JoystickState frame; position m (clamped to ±0.327 m), buttons bitmask."""
        lim = 0.32767
        p = [_clamp(round(c / 1e-5) * 1e-5, -0.32768, lim) for c in position]
        raw = self.state_msg.encode({
            "PosX": p[0], "PosY": p[1], "PosZ": p[2], "Buttons": buttons & 0xF,
            "AliveCounter": counter & 0xF, "Crc": 0,
        })
        return self._seal(STATE_ID, raw)

    def encode_force(self, force: Vec3, enable: bool, counter: int) -> bytes:
        """A ForceCommand frame; force N (clamped to ±32.7 N)."""
        f = [_clamp(round(c / 1e-3) * 1e-3, -32.768, 32.767) for c in force]
        raw = self.force_msg.encode({
            "ForceX": f[0], "ForceY": f[1], "ForceZ": f[2], "Enable": int(enable),
            "Reserved": 0, "AliveCounter": counter & 0xF, "Crc": 0,
        })
        return self._seal(FORCE_ID, raw)

    def encode_status(self, s: StatusInfo, counter: int) -> bytes:
        """A JoystickStatus frame."""
        codes = {hz: code for code, hz in RATE_CODES.items()}
        if s.rate_hz not in codes:
            raise ValueError(f"rate {s.rate_hz} Hz has no RateCode (known {sorted(codes)})")
        raw = self.status_msg.encode({
            "DeviceMode": s.mode, "FaultOverTemp": int(s.over_temp),
            "FaultWatchdog": int(s.watchdog_tripped), "FaultRxE2E": int(s.rx_e2e_error),
            "FaultMotor": int(s.motor_fault), "MotorTemp": _clamp(s.motor_temp, -20.0, 107.5),
            "MaxForce": _clamp(s.max_force, 0.0, 12.75),
            "MaxContForce": _clamp(s.max_continuous_force, 0.0, 12.75),
            "WatchdogTimeout": int(_clamp(s.watchdog_timeout_ms, 1, 255)),
            "ForceDerate": _clamp(s.derate_pct, 0.0, 100.0), "RateCode": codes[s.rate_hz],
            "AliveCounter": counter & 0xF, "Crc": 0,
        })
        return self._seal(STATUS_ID, raw)

    def decode_state(self, data: bytes) -> tuple[Vec3, int]:
        """Position m and buttons of an E2E-checked JoystickState frame."""
        d = self.state_msg.decode(data, decode_choices=False)
        return (_r(d["PosX"]), _r(d["PosY"]), _r(d["PosZ"])), int(d["Buttons"])

    def decode_force(self, data: bytes) -> tuple[Vec3, bool]:
        """Force N and enable bit of an E2E-checked ForceCommand frame."""
        d = self.force_msg.decode(data, decode_choices=False)
        return (_r(d["ForceX"]), _r(d["ForceY"]), _r(d["ForceZ"])), bool(d["Enable"])

    def decode_status(self, data: bytes) -> StatusInfo:
        """An E2E-checked JoystickStatus frame."""
        d = self.status_msg.decode(data, decode_choices=False)
        rate = RATE_CODES.get(int(d["RateCode"]), math.nan)
        return StatusInfo(
            mode=int(d["DeviceMode"]), over_temp=bool(d["FaultOverTemp"]),
            watchdog_tripped=bool(d["FaultWatchdog"]), rx_e2e_error=bool(d["FaultRxE2E"]),
            motor_fault=bool(d["FaultMotor"]), motor_temp=_r(d["MotorTemp"]),
            max_force=_r(d["MaxForce"]), max_continuous_force=_r(d["MaxContForce"]),
            watchdog_timeout_ms=int(d["WatchdogTimeout"]), derate_pct=_r(d["ForceDerate"]),
            rate_hz=rate,
        )
