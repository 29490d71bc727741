"""The CAN protocol: shipped DBC, cantools codec, CRC and alive-counter checks."""

from __future__ import annotations

from importlib import resources

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.can.protocol import (
    FORCE_ID,
    STATE_ID,
    STATUS_ID,
    E2EReceiver,
    E2ESender,
    E2EStatus,
    JoystickCodec,
    StatusInfo,
    crc8_j1850,
    load_database,
)


def test_dbc_ships_in_the_package_and_defines_the_frames() -> None:
    dbc = resources.files("drivers.can").joinpath("haptic_joystick.dbc")
    assert dbc.is_file()
    db = load_database()
    names = {m.frame_id: m.name for m in db.messages}
    assert names == {STATE_ID: "JoystickState", FORCE_ID: "ForceCommand",
                     STATUS_ID: "JoystickStatus"}
    for m in db.messages:
        assert m.length == 8
        sig = {s.name: s for s in m.signals}
        assert sig["AliveCounter"].start == 52 and sig["AliveCounter"].length == 4
        assert sig["Crc"].start == 56 and sig["Crc"].length == 8


def test_crc8_j1850_check_value() -> None:
    # The catalogued check value of CRC-8/SAE-J1850 for "123456789".
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850(b"") == 0x00


positions = st.floats(min_value=-0.3, max_value=0.3, allow_nan=False)
forces = st.floats(min_value=-30.0, max_value=30.0, allow_nan=False)


@given(p=st.tuples(positions, positions, positions), buttons=st.integers(0, 15),
       counter=st.integers(0, 15))
def test_state_round_trip_within_resolution(
    p: tuple[float, float, float], buttons: int, counter: int
) -> None:
    codec = JoystickCodec()
    data = codec.encode_state(p, buttons, counter)
    assert len(data) == 8
    assert (data[6] >> 4) == counter
    pos, b = codec.decode_state(data)
    assert b == buttons
    assert pos == pytest.approx(p, abs=0.5e-5 + 1e-12)


@given(f=st.tuples(forces, forces, forces), enable=st.booleans())
def test_force_round_trip_within_resolution(f: tuple[float, float, float], enable: bool) -> None:
    codec = JoystickCodec()
    out, en = codec.decode_force(codec.encode_force(f, enable, 3))
    assert en == enable
    assert out == pytest.approx(f, abs=0.5e-3 + 1e-12)


def test_status_round_trip() -> None:
    codec = JoystickCodec()
    info = StatusInfo(mode=2, over_temp=True, watchdog_tripped=True, motor_temp=61.5,
                      max_force=3.3, max_continuous_force=0.9, watchdog_timeout_ms=50,
                      derate_pct=80.0, rate_hz=500.0)
    assert codec.decode_status(codec.encode_status(info, 9)) == info


def test_receiver_accepts_a_clean_sequence_with_wraparound() -> None:
    codec, rx, tx = JoystickCodec(), E2EReceiver(), E2ESender()
    for _ in range(40):
        assert rx.check(STATE_ID, codec.encode_state((0.0, 0.0, 0.0), 0, tx.next(STATE_ID))) \
            is E2EStatus.OK
    assert rx.errors == 0


def test_receiver_rejects_each_corruption() -> None:
    codec, rx = JoystickCodec(), E2EReceiver()
    good = [codec.encode_state((0.01 * i, 0.0, 0.0), 0, i) for i in range(8)]
    assert rx.check(STATE_ID, good[0]) is E2EStatus.OK
    assert rx.check(STATE_ID, good[1]) is E2EStatus.OK
    bad_crc = good[2][:7] + bytes([good[2][7] ^ 0x01])
    assert rx.check(STATE_ID, bad_crc) is E2EStatus.BAD_CRC
    flipped = bytes([good[2][0] ^ 0x80]) + good[2][1:]
    assert rx.check(STATE_ID, flipped) is E2EStatus.BAD_CRC
    assert rx.check(STATE_ID, good[2]) is E2EStatus.OK
    assert rx.check(STATE_ID, good[2]) is E2EStatus.REPEATED
    assert rx.check(STATE_ID, good[4]) is E2EStatus.SKIPPED   # resynchronises on 4
    assert rx.check(STATE_ID, good[5]) is E2EStatus.OK
    assert rx.check(STATE_ID, good[6][:7]) is E2EStatus.WRONG_LENGTH
    assert rx.check(STATE_ID, good[6] + b"\x00") is E2EStatus.WRONG_LENGTH
    assert rx.check(STATE_ID, good[6]) is E2EStatus.OK
    # a frame sealed for another ID fails the CRC: the data ID is part of it
    force_frame = codec.encode_force((0.0, 0.0, 0.0), False, 7)
    assert rx.check(STATE_ID, force_frame) is E2EStatus.BAD_CRC
    assert rx.counts[E2EStatus.BAD_CRC] == 3
    assert rx.counts[E2EStatus.REPEATED] == 1
    assert rx.counts[E2EStatus.SKIPPED] == 1
    assert rx.counts[E2EStatus.WRONG_LENGTH] == 2
    assert rx.errors == 7
