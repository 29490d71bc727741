"""The emulator's MAVLink 2 framer against pymavlink, byte for byte, for every message
type of the common dialect."""

from __future__ import annotations

import inspect
import struct
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.mavframe import FrameSpec, FrameWriter, crc_x25

_INT_RANGES = {
    "uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1),
}  # fmt: skip


def _value(rng: np.random.Generator, ftype: str, length: int, zero: bool) -> Any:
    if ftype == "char":
        n = 0 if zero else int(rng.integers(0, length + 1))
        return bytes(rng.integers(33, 127, n, dtype=np.uint8))
    if length:
        return [_value(rng, ftype, 0, zero) for _ in range(length)]
    if zero:
        return 0
    if ftype in ("float", "double"):
        v = float(rng.normal() * 10.0 ** int(rng.integers(-3, 6)))
        return float(np.float32(v)) if ftype == "float" else v
    lo, hi = _INT_RANGES[ftype.replace("_mavlink_version", "")]
    return int(rng.integers(lo, hi, endpoint=True, dtype=np.uint64 if lo == 0 else np.int64))


def _encode_args(cls: type, rng: np.random.Generator, zero: bool) -> tuple[Any, ...]:
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # type: ignore[attr-defined]
    return tuple(
        _value(rng, t, lengths[n], zero)
        for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)  # type: ignore[attr-defined]
    )


def _reference(cls: type, args: tuple[Any, ...], seq: int) -> bytes:
    mav = mavlink.MAVLink(None, 42, 17)
    mav.seq = seq
    encode = getattr(mav, f"{cls.msgname.lower()}_encode")  # type: ignore[attr-defined]
    return bytes(encode(*args).pack(mav))


CLASSES = sorted(mavlink.mavlink_map.values(), key=lambda c: c.id)  # type: ignore[attr-defined]


def test_every_scalar_message_type_frames_like_pymavlink() -> None:
    rng = np.random.default_rng(5)
    writer = FrameWriter(42, 17)
    with_spec = 0
    for cls in CLASSES:
        spec = FrameSpec.of(cls)
        has_numeric_array = any(
            length and t != "char"
            for length, t in zip(
                [dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))[n] for n in cls.fieldnames],
                cls.fieldtypes,
                strict=True,
            )
        )
        assert (spec is None) == has_numeric_array, cls.msgname
        if spec is None:
            continue
        with_spec += 1
        for trial in range(6):
            args = _encode_args(cls, rng, zero=trial == 0)  # trial 0: all zero, a 1-byte payload
            seq = writer.seq
            assert writer.frame(spec, args) == _reference(cls, args, seq), cls.msgname
    assert with_spec > 120  # of the 210 types in common.xml


def test_every_message_type_including_arrays_through_frame_message() -> None:
    rng = np.random.default_rng(6)
    writer = FrameWriter(42, 17)
    mav = mavlink.MAVLink(None, 42, 17)
    for cls in CLASSES:
        for trial in range(3):
            args = _encode_args(cls, rng, zero=trial == 0)
            seq = writer.seq
            msg = getattr(mav, f"{cls.msgname.lower()}_encode")(*args)
            assert writer.frame_message(msg) == _reference(cls, args, seq), cls.msgname


def test_left_out_arguments_take_pymavlink_defaults() -> None:
    writer = FrameWriter(42, 17)
    hb = FrameSpec.of(mavlink.MAVLink_heartbeat_message)
    assert hb is not None
    frame = writer.frame(hb, (2, 12, 29, 0x03040000, 4))  # mavlink_version left out
    assert frame == _reference(mavlink.MAVLink_heartbeat_message, (2, 12, 29, 0x03040000, 4), 0)
    parsed = mavlink.MAVLink(None).parse_char(frame)
    assert parsed.mavlink_version == 3
    sys_status = FrameSpec.of(mavlink.MAVLink_sys_status_message)
    assert sys_status is not None
    args = (1, 2, 3, 250, 16200, 0, 100, 0, 0, 0, 0, 0, 0)  # extension fields left out
    assert writer.frame(sys_status, args) == _reference(mavlink.MAVLink_sys_status_message, args, 1)


def test_sequence_wraps_and_frames_parse() -> None:
    writer = FrameWriter(1, 1)
    spec = FrameSpec.of(mavlink.MAVLink_attitude_message)
    assert spec is not None
    parser = mavlink.MAVLink(None)
    seqs = []
    for i in range(300):
        msg = parser.parse_char(writer.frame(spec, (i, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)))
        assert msg is not None and msg.time_boot_ms == i
        seqs.append(msg.get_seq())
    assert seqs[:3] == [0, 1, 2] and seqs[255:258] == [255, 0, 1]


def test_crc_is_mavlinks_x25() -> None:
    data = b"123456789"
    assert crc_x25(data) == mavlink.x25crc(data).crc == 0x6F91


def test_writer_rejects_bad_ids_and_wrong_values() -> None:
    with pytest.raises(ValueError, match=r"0\.\.255"):
        FrameWriter(256, 1)
    spec = FrameSpec.of(mavlink.MAVLink_attitude_message)
    assert spec is not None
    with pytest.raises(struct.error):
        FrameWriter(1, 1).frame(spec, (-1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # uint32 time below zero


def test_specs_follow_pymavlinks_signatures() -> None:
    """Every encode argument has a field: the padding table lines up with fieldnames."""
    for cls in CLASSES:
        spec = FrameSpec.of(cls)
        if spec is None:
            continue
        encode = getattr(mavlink.MAVLink, f"{cls.msgname.lower()}_encode")
        params = [p for p in inspect.signature(encode).parameters if p != "self"]
        assert params == list(cls.fieldnames), cls.msgname
        assert len(spec.padding) == len(params)


def _same_message(a: Any, b: Any) -> None:
    assert type(a) is type(b)
    assert a.to_dict() == b.to_dict()
    assert (a.get_seq(), a.get_srcSystem(), a.get_srcComponent(), a.get_msgId()) == (
        b.get_seq(), b.get_srcSystem(), b.get_srcComponent(), b.get_msgId(),
    )  # fmt: skip
    assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf()) and a.get_crc() == b.get_crc()
    assert a.get_signed() is False


def test_decode_gives_what_pymavlinks_parser_gives_for_every_scalar_type() -> None:
    from sim.mavframe import decode_frame

    rng = np.random.default_rng(7)
    specs = {cls.id: FrameSpec.of(cls) for cls in CLASSES}
    decoded = 0
    for cls in CLASSES:
        if specs[cls.id] is None:
            continue
        for trial in range(4):
            args = _encode_args(cls, rng, zero=trial == 0)
            frame = _reference(cls, args, trial)
            reference = mavlink.MAVLink(None).parse_buffer(frame)
            assert reference is not None and len(reference) == 1
            fast = decode_frame(frame, specs)
            assert fast is not None, cls.msgname
            _same_message(fast, reference[0])
            decoded += 1
    assert decoded > 400


def test_decode_leaves_everything_else_to_pymavlink() -> None:
    from sim.mavframe import decode_frame

    specs = {cls.id: FrameSpec.of(cls) for cls in CLASSES}
    mav = mavlink.MAVLink(None, 255, 190)
    frame = bytes(mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav))
    assert decode_frame(frame, specs) is not None
    bad_crc = frame[:-1] + bytes(((frame[-1] + 1) % 256,))
    assert decode_frame(bad_crc, specs) is None
    assert decode_frame(frame[:-1], specs) is None  # truncated
    assert decode_frame(frame + frame, specs) is None  # two frames in one datagram
    assert decode_frame(frame, {}) is None  # a type the caller does not fast-path
    assert decode_frame(b"\xfe" + frame[1:], specs) is None  # MAVLink 1 magic
    signer = mavlink.MAVLink(None, 255, 190)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    signed = bytes(signer.heartbeat_encode(6, 8, 0, 0, 0).pack(signer))
    assert decode_frame(signed, specs) is None  # signed: pymavlink checks the signature
    rng = np.random.default_rng(8)
    for _ in range(5000):  # garbage never raises
        n = int(rng.integers(0, 80))
        junk = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if n > 2 and rng.random() < 0.5:
            junk[0] = 0xFD
            junk[1] = max(0, n - 12) & 0xFF
            junk[2] = 0
        decode_frame(bytes(junk), specs)


def test_array_specs_frame_like_pymavlink() -> None:
    """FrameSpec.of(..., arrays=True) for the types with numeric arrays (ODOMETRY, the
    emulator's, among them): the same bytes as pymavlink's pack."""
    rng = np.random.default_rng(5)
    checked = 0
    for cls in mavlink.mavlink_map.values():
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # type: ignore[attr-defined]
        if not any(lengths[n] and t != "char" for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)):  # type: ignore[attr-defined]
            continue
        spec = FrameSpec.of(cls, arrays=True)
        assert spec is not None
        values = []
        for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True):  # type: ignore[attr-defined]
            count = lengths[n]
            if t == "char":
                values.append(b"ab"[: max(count, 1)])
            elif t in ("float", "double"):
                values.append([float(x) for x in rng.normal(size=count)] if count else float(rng.normal()))
            else:
                ints = [int(x) for x in rng.integers(0, 100, size=max(count, 1))]
                values.append(ints if count else ints[0])
        mav = mavlink.MAVLink(None, 42, 17)
        mav.seq = 9
        expected = bytes(getattr(mav, f"{cls.msgname.lower()}_encode")(*values).pack(mav))  # type: ignore[attr-defined]
        w = FrameWriter(42, 17)
        w.seq = 9
        assert w.frame(spec, values) == expected, cls.msgname  # type: ignore[attr-defined]
        with pytest.raises(TypeError):
            spec.from_wire(())
        checked += 1
    assert checked > 10
