"""MAVLink 2 framing for the emulator's output, without pymavlink's per-message objects.

pymavlink stays the reference. A :class:`FrameSpec` is derived from pymavlink's own
message class (its wire-order fields, struct layout and CRC extra), and the tests check
every frame byte for byte against pymavlink's ``pack``. What it saves is the Python
around the bytes: building a message object, its header object and a bytearray for
every frame. At 200 Hz physics with PX4's default stream rates the emulator sends
about one frame per tick, so this is a large share of a lockstep tick.

    spec = FrameSpec.of(mavlink.MAVLink_attitude_message)   # once
    writer = FrameWriter(system_id=1, component_id=1)       # one per link (own sequence)
    frame = writer.frame(spec, (time_boot_ms, roll, pitch, yaw, p, q, r))

Values are given as pymavlink's ``*_encode`` arguments (``fieldnames`` order); trailing
arguments with a default there (extension fields, HEARTBEAT's mavlink_version = 3) may
be left out and get the same default.
Messages with numeric array fields have no spec (``FrameSpec.of`` returns None); frame
those with :meth:`FrameWriter.frame_message`. Signing is not done here: signed links
use pymavlink's encoder and parser.

Input has the mirror image: :func:`decode_frame` turns a datagram that is exactly one
unsigned frame of a known scalar type into the message object pymavlink's decoder would
build (about 4x faster than its byte-wise parser); anything else goes to pymavlink.
"""

from __future__ import annotations

import inspect
import operator
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

from pymavlink.dialects.v20 import common as mavlink

try:  # pymavlink's own accelerator; pymavlink depends on it
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx

    def crc_x25(data: bytes) -> int:
        """CRC-16/MCRF4XX (MAVLink's X.25 CRC) of ``data``."""
        return int(_mcrf4xx(data, 0xFFFF))

except ImportError:  # pragma: no cover - fastcrc is a dependency of pymavlink

    def crc_x25(data: bytes) -> int:
        """CRC-16/MCRF4XX (MAVLink's X.25 CRC) of ``data``."""
        return int(mavlink.x25crc(data).crc)


__all__ = ["MAGIC_V2", "FrameSpec", "FrameWriter", "crc_x25", "decode_frame"]

MAGIC_V2 = 0xFD
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


@dataclass(frozen=True, slots=True)
class FrameSpec:
    """How to lay out one message type: id, CRC extra, payload struct, field order."""

    msg_id: int
    name: str
    crc_extra: bytes  #: the one CRC-extra byte appended to the checksummed data
    payload: struct.Struct  #: the full (untruncated) MAVLink 2 payload, wire order
    to_wire: Callable[[Sequence[Any]], tuple[Any, ...]]  #: encode-argument order -> wire order
    padding: tuple[Any, ...]  #: pymavlink's encode default of every field (0 if none)
    from_wire: Callable[[Sequence[Any]], tuple[Any, ...]]  #: wire order -> encode-argument order
    chars: tuple[int, ...]  #: encode-argument positions of char fields (decoded with NULs stripped)
    message_class: type  #: pymavlink's class (decoded frames become instances of it)

    @classmethod
    def of(cls, message_class: type, *, arrays: bool = False) -> FrameSpec | None:
        """The spec of a pymavlink message class, or None if it has numeric arrays (unless
        ``arrays``: then the spec frames them, values given as sequences, and decodes
        nothing: its ``from_wire`` raises)."""
        names: list[str] = list(message_class.fieldnames)  # type: ignore[attr-defined]
        types: list[str] = list(message_class.fieldtypes)  # type: ignore[attr-defined]
        lengths = dict(zip(message_class.ordered_fieldnames, message_class.array_lengths, strict=True))  # type: ignore[attr-defined]
        numeric_arrays = [n for n, t in zip(names, types, strict=True) if lengths[n] and t != "char"]
        if numeric_arrays and not arrays:
            return None
        order = [names.index(n) for n in message_class.ordered_fieldnames]  # type: ignore[attr-defined]
        to_wire: Callable[[Sequence[Any]], tuple[Any, ...]]
        from_wire: Callable[[Sequence[Any]], tuple[Any, ...]]
        if numeric_arrays:
            to_wire = _flattening([(i, lengths[names[i]] if names[i] in numeric_arrays else 0) for i in order])
            from_wire = _no_decode
        else:
            to_wire = _permutation(order)
            from_wire = _permutation([order.index(i) for i in range(len(order))])
        encode = getattr(mavlink.MAVLink, f"{str(message_class.msgname).lower()}_encode")  # type: ignore[attr-defined]
        defaults = {
            p.name: p.default for p in inspect.signature(encode).parameters.values() if p.default is not p.empty
        }
        padding = tuple(
            defaults.get(n, b"" if t == "char" else ([0] * lengths[n] if n in numeric_arrays else 0))
            for n, t in zip(names, types, strict=True)
        )
        return cls(
            int(message_class.id),  # type: ignore[attr-defined]
            str(message_class.msgname),  # type: ignore[attr-defined]
            bytes((int(message_class.crc_extra),)),  # type: ignore[attr-defined]
            struct.Struct(message_class.unpacker.format),  # type: ignore[attr-defined]
            to_wire,
            padding,
            from_wire,
            tuple(i for i, t in enumerate(types) if t == "char"),
            message_class,
        )


def _permutation(order: list[int]) -> Callable[[Sequence[Any]], tuple[Any, ...]]:
    """values -> tuple(values[i] for i in order), at C speed."""
    if len(order) == 1:
        only = order[0]
        return lambda values: (values[only],)  # itemgetter of one index returns no tuple
    return cast(Callable[[Sequence[Any]], tuple[Any, ...]], operator.itemgetter(*order))


def _flattening(fields: list[tuple[int, int]]) -> Callable[[Sequence[Any]], tuple[Any, ...]]:
    """values -> wire-order tuple with the array fields (length > 0) spread out."""

    def to_wire(values: Sequence[Any]) -> tuple[Any, ...]:
        out: list[Any] = []
        for i, n in fields:
            if n:
                v = values[i]
                if len(v) != n:
                    raise ValueError(f"array field {i} wants {n} values, got {len(v)}")
                out.extend(v)
            else:
                out.append(values[i])
        return tuple(out)

    return to_wire


def _no_decode(values: Sequence[Any]) -> tuple[Any, ...]:
    raise TypeError("an array spec frames messages, it does not decode them")


def decode_frame(data: bytes, specs: dict[int, FrameSpec | None]) -> Any | None:
    """The pymavlink message object of ``data`` if it is exactly one unsigned MAVLink 2
    frame of a type in ``specs`` with a good CRC, else None (hand it to pymavlink's
    parser then: this never raises and never judges anything else). The object is what
    pymavlink's own decoder builds: fields, header, ``get_msgbuf()``, ``get_crc()``."""
    n = len(data)
    if n < 12 or data[0] != MAGIC_V2 or data[2] != 0 or n != 12 + data[1]:
        return None
    msg_id = data[7] | (data[8] << 8) | (data[9] << 16)
    spec = specs.get(msg_id)
    if spec is None:
        return None
    crc = data[n - 2] | (data[n - 1] << 8)
    if crc_x25(data[1 : n - 2] + spec.crc_extra) != crc:
        return None
    size = spec.payload.size
    body = data[10 : n - 2]
    if len(body) > size:
        return None
    values = spec.from_wire(spec.payload.unpack(body + bytes(size - len(body)) if len(body) < size else body))
    if spec.chars:
        listed = list(values)
        for i in spec.chars:
            listed[i] = listed[i].rstrip(b"\0")
        values = tuple(listed)
    try:
        msg = spec.message_class(*values)
    except Exception:  # leave odd payloads to pymavlink's parser
        return None
    msg._signed = False
    msg._msgbuf = bytearray(data)
    msg._payload = msg._msgbuf[6 : n - 2]
    msg._crc = crc
    msg._header = mavlink.MAVLink_header(msg_id, 0, data[3], data[1], data[4], data[5], data[6])
    return msg


class FrameWriter:
    """Unsigned MAVLink 2 frames from one (system, component), with its sequence number.

    ``seq`` is the next frame's sequence number (0-255); callers that also send through
    a pymavlink encoder on the same link keep the two counters in step.
    """

    def __init__(self, system_id: int, component_id: int) -> None:
        if not (0 <= system_id <= 255 and 0 <= component_id <= 255):
            raise ValueError(f"system_id and component_id must be in 0..255, got {system_id}, {component_id}")
        self.system_id = system_id
        self.component_id = component_id
        self.seq = 0

    def frame(self, spec: FrameSpec, values: Sequence[Any]) -> bytes:
        """One frame of ``spec`` with ``values`` in encode-argument order."""
        if len(values) != len(spec.padding):
            values = (*values, *spec.padding[len(values) :])
        payload = spec.payload.pack(*spec.to_wire(values))
        return self._finish(spec.msg_id, spec.crc_extra, payload)

    def frame_message(self, msg: Any) -> bytes:
        """One frame of a pymavlink message object (any type, arrays included)."""
        captured: list[bytes] = []

        def capture(_mav: Any, _crc_extra: int, payload: bytes, force_mavlink1: bool = False) -> bytes:
            captured.append(payload)
            return b""

        msg._pack = capture  # pymavlink's pack() hands its payload to _pack(); take it there
        try:
            msg.pack(None)
        finally:
            del msg._pack
        return self._finish(int(msg.get_msgId()), bytes((int(type(msg).crc_extra),)), captured[0])

    def _finish(self, msg_id: int, crc_extra: bytes, payload: bytes) -> bytes:
        body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps one byte
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        header = _HEADER.pack(
            MAGIC_V2, len(body), 0, 0, seq, self.system_id, self.component_id, msg_id & 0xFFFF, msg_id >> 16
        )
        data = header + body
        return data + _CRC.pack(crc_x25(data[1:] + crc_extra))
