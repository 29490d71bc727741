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
