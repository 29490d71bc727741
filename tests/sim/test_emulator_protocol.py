"""MAVLink behaviour of the emulator, driven in lockstep over UDP loopback with pymavlink."""

from __future__ import annotations

import itertools
import math
import os
import pty
import socket
import struct
from collections import Counter

import pytest
from conftest import M, MavClient, _lockstep, acks, fly_to_hover, step_until, texts
from pymavlink.dialects.v20 import common as mavlink

from companion.maps import Map
from sim.emulator import FLIGHT_SW_VERSION, Emulator, EmulatorConfig

VEL_ONLY = 0b1001_1100_0111  # ignore position, acceleration, yaw rate (yaw set)


def velocity_sp(c: MavClient, vn: float, ve: float, vd: float = 0.0, frame: int = 1, yaw: float = 0.0) -> None:
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, frame, VEL_ONLY, 0, 0, 0, vn, ve, vd, 0, 0, 0, yaw, 0))


def stream(emu: Emulator, c: MavClient, seconds: float, send: object) -> None:
    """Call ``send()`` at 20 Hz of simulated time for ``seconds``."""
    for i in range(round(seconds / emu.dt)):
        if i % 10 == 0:
            send()  # type: ignore[operator]
        emu.step()
        c.drain()


def test_heartbeat_is_px4_quadrotor_in_hold_over_mavlink2(lockstep: tuple[Emulator, MavClient]) -> None:
    _, c = lockstep
    hb = c.of_type("HEARTBEAT")[-1]
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == 0x03040000
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 frame
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1


def test_default_rates_match_px4(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    c.clear()
    step_until(emu, [c], lambda: False, max_seconds=2.0)
    n = Counter(m.get_type() for m in c.received)
    assert n["ATTITUDE"] == pytest.approx(200, abs=2)
    assert n["GLOBAL_POSITION_INT"] == pytest.approx(100, abs=2)
    assert n["LOCAL_POSITION_NED"] == pytest.approx(60, abs=2)
    assert n["SYS_STATUS"] == pytest.approx(10, abs=1)
    assert n["EXTENDED_SYS_STATE"] == pytest.approx(10, abs=1)
    assert n["HEARTBEAT"] == pytest.approx(2, abs=1)
    assert n["HOME_POSITION"] >= 1


def test_set_message_interval_and_get(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10_000)  # 100 Hz
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1)  # off
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 424242, 10_000)  # no such message
    step_until(emu, [c], lambda: len(acks(c, M.MAV_CMD_SET_MESSAGE_INTERVAL)) == 3, max_seconds=0.1)
    assert acks(c, M.MAV_CMD_SET_MESSAGE_INTERVAL) == [0, 0, M.MAV_RESULT_UNSUPPORTED]
    c.clear()
    step_until(emu, [c], lambda: False, max_seconds=1.0)
    n = Counter(m.get_type() for m in c.received)
    assert n["LOCAL_POSITION_NED"] == pytest.approx(100, abs=2)
    assert n["ATTITUDE"] == 0
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0)  # back to default
    c.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE)
    assert step_until(emu, [c], lambda: bool(c.of_type("MESSAGE_INTERVAL")), max_seconds=0.1)
    mi = c.of_type("MESSAGE_INTERVAL")[-1]
    assert (mi.message_id, mi.interval_us) == (M.MAVLINK_MSG_ID_ATTITUDE, 10_000)


def test_autopilot_version_and_home_on_request(lockstep: tuple[Emulator, MavClient], hallway: Map) -> None:
    emu, c = lockstep
    c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    c.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    c.clear()
    c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert step_until(emu, [c], lambda: len(c.of_type("AUTOPILOT_VERSION")) >= 1 and bool(c.of_type("HOME_POSITION")))
    av = c.of_type("AUTOPILOT_VERSION")[-1]
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert av.flight_sw_version == FLIGHT_SW_VERSION and av.flight_sw_version >> 16 == 0x0111
    home = c.of_type("HOME_POSITION")[-1]
    # the autopilot booted at local (0, 0), the map's start; the origin is its geodetic position
    assert (home.x, home.y) == (0.0, 0.0)
    assert emu.local_to_map(0.0, 0.0) == (hallway.start.north, hallway.start.east)
    lat0, _, alt0 = emu.config.origin
    assert home.latitude / 1e7 == pytest.approx(lat0, abs=2e-7)
    assert home.altitude == round(alt0 * 1000)


def test_every_command_is_acked_and_unknown_ones_unsupported(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    c.command(M.MAV_CMD_DO_DIGICAM_CONTROL)
    c.command(31999)
    c.send(c.mav.command_int_encode(1, 1, 0, M.MAV_CMD_DO_SET_ROI_NONE, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=42)  # not for us: silence, as PX4
    step_until(emu, [c], lambda: False, max_seconds=0.1)
    result = {(m.command, m.result) for m in c.of_type("COMMAND_ACK")}
    assert result == {
        (M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_RESULT_UNSUPPORTED),
        (31999, M.MAV_RESULT_UNSUPPORTED),
        (M.MAV_CMD_DO_SET_ROI_NONE, M.MAV_RESULT_UNSUPPORTED),
    }
    ack = c.of_type("COMMAND_ACK")[0]
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert not emu.vehicle.armed


def test_arm_takeoff_land_over_mavlink(lockstep: tuple[Emulator, MavClient], hallway: Map) -> None:
    emu, c = lockstep
    fly_to_hover(emu, c)
    assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM) == [0]
    assert acks(c, M.MAV_CMD_NAV_TAKEOFF) == [0]
    assert "Armed by external command" in texts(c)
    assert step_until(emu, [c], lambda: c.of_type("EXTENDED_SYS_STATE")[-1].landed_state == 2, max_seconds=1.0)
    hb = c.of_type("HEARTBEAT")[-1]
    assert step_until(emu, [c], lambda: c.of_type("HEARTBEAT")[-1] is not hb, max_seconds=1.5)
    hb = c.of_type("HEARTBEAT")[-1]
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 0x03040000
    gp = c.of_type("GLOBAL_POSITION_INT")[-1]
    # the estimate after the climb: the realistic loop's dead time overshoots a little (70 mm
    # with no estimator error), and PX4's vertical velocity error on vision (sd 0.06 m/s,
    # sim/estimator.py) moves the climb's end by as much again: 1451-1631 mm over seeds 0-3
    assert gp.relative_alt == pytest.approx(hallway.altitude_m * 1000, abs=200)
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    step_until(emu, [c], lambda: len(acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)) == 2, max_seconds=0.1)
    assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Disarming denied: not landed" in texts(c)
    c.command(M.MAV_CMD_NAV_LAND)
    assert step_until(emu, [c], lambda: not emu.vehicle.armed, max_seconds=10.0)
    assert acks(c, M.MAV_CMD_NAV_LAND) == [0]
    assert "Landing detected" in texts(c)


def test_arming_refused_with_a_reason(hallway: Map) -> None:
    emu = Emulator(EmulatorConfig(map=hallway, airborne=True, fixed_altitude=True), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        # fly into the west divider at 3 m/s in offboard: a crash
        stream(emu, c, 0.5, lambda: velocity_sp(c, 0.0, 3.0))
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        stream(emu, c, 2.0, lambda: velocity_sp(c, 0.0, 3.0))
        assert emu.vehicle.crashed
        assert any(t.startswith("Crash detected") and "west_divider" in t for t in texts(c))
        assert step_until(emu, [c], lambda: c.of_type("HEARTBEAT")[-1].system_status == M.MAV_STATE_EMERGENCY)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        step_until(emu, [c], lambda: bool(acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)), max_seconds=0.1)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM) == [M.MAV_RESULT_TEMPORARILY_REJECTED]
        assert any(t.startswith("Arming denied: vehicle crashed") for t in texts(c))
        c.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
        step_until(emu, [c], lambda: bool(acks(c, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN)), max_seconds=0.1)
        assert acks(c, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) == [0]
        assert not emu.vehicle.crashed
    finally:
        c.close()
        emu.close()


def test_do_set_mode_offboard_without_stream_two_acks(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    fly_to_hover(emu, c)
    c.clear()
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    arrival: list[tuple[float, int]] = []
    for _ in range(10):
        emu.step()
        for m in c.drain():
            if m.get_type() == "COMMAND_ACK":
                arrival.append((emu.time, m.result))
    assert [r for _, r in arrival] == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED]
    assert arrival[1][0] - arrival[0][0] == pytest.approx(0.010, abs=emu.dt + 1e-9)
    assert "Switching to Offboard is currently not available" in texts(c)
    assert emu.autopilot.mode.name == "AUTO_LOITER"


def test_offboard_velocity_local_and_body_frames_then_stop_to_hold(
    lockstep_ideal: tuple[Emulator, MavClient],
) -> None:
    emu, c = lockstep_ideal
    fly_to_hover(emu, c)
    v = emu.vehicle
    # yaw to east first (Hold keeps the heading), through a position+yaw setpoint in offboard
    mask_pos_yaw = 0b1001_1111_1000  # ignore velocity, acceleration, yaw rate
    here = emu.truth_local()  # setpoints are in the autopilot's local frame
    hold_east = lambda: c.send(  # noqa: E731
        c.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, mask_pos_yaw, here[0], here[1], here[2], 0, 0, 0, 0, 0, 0, math.pi / 2, 0
        )
    )
    stream(emu, c, 0.5, hold_east)
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    stream(emu, c, 3.0, hold_east)
    assert acks(c, M.MAV_CMD_DO_SET_MODE) == [0, 0]
    assert c.of_type("HEARTBEAT")[-1].custom_mode == 0x00060000
    assert v.yaw == pytest.approx(math.pi / 2, abs=0.02)
    # body frame: forward (x) is east now; the west lane runs north, so fly "left" = north
    stream(emu, c, 3.0, lambda: velocity_sp(c, 0.0, -0.5, frame=M.MAV_FRAME_BODY_NED, yaw=math.pi / 2))
    assert (v.vn, v.ve) == pytest.approx((0.5, 0.0), abs=0.03)
    # local frame: south
    n0 = v.n
    stream(emu, c, 2.0, lambda: velocity_sp(c, -0.5, 0.0, yaw=math.pi / 2))
    assert v.vn == pytest.approx(-0.5, abs=0.03)
    assert v.n < n0
    lp = c.of_type("LOCAL_POSITION_NED")[-1]
    assert lp.vx == pytest.approx(-0.5, abs=0.05) and lp.x == pytest.approx(emu.truth_local()[0], abs=0.05)
    # "stop offboard" = DO_SET_MODE Hold
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
    stream(emu, c, 3.0, lambda: velocity_sp(c, -0.5, 0.0, yaw=math.pi / 2))
    assert emu.autopilot.mode.name == "AUTO_LOITER"
    assert math.hypot(v.vn, v.ve) < 0.05
    assert c.of_type("HEARTBEAT")[-1].custom_mode == 0x03040000


def test_offboard_loss_failsafe_within_timeout_plus_one_step(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    fly_to_hover(emu, c)
    stream(emu, c, 0.5, lambda: velocity_sp(c, 0.5, 0.0))
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    stream(emu, c, 1.0, lambda: velocity_sp(c, 0.5, 0.0))
    assert emu.autopilot.mode.name == "OFFBOARD"
    velocity_sp(c, 0.5, 0.0)
    emu.step()
    last_setpoint = emu.time - emu.dt  # processed at the start of that tick
    c.clear()
    seen_at = None
    for _ in range(400):
        emu.step()
        if any(m.get_type() == "STATUSTEXT" and m.text == "Failsafe activated" for m in c.drain()):
            seen_at = emu.time
            break
    assert seen_at is not None
    timeout = emu.params["COM_OF_LOSS_T"]
    assert timeout < seen_at - last_setpoint <= timeout + 2 * emu.dt + 1e-9
    # PX4's default offboard-loss action without RC: COM_OBL_RC_ACT 0 -> NAV_RCL_ACT 2, Return
    assert step_until(emu, [c], lambda: c.of_type("HEARTBEAT")[-1].custom_mode == 0x05040000, max_seconds=1.5)


def test_parameter_protocol(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    c.send(c.mav.param_request_list_encode(1, 1))
    assert step_until(emu, [c], lambda: len(c.of_type("PARAM_VALUE")) >= len(emu.params), max_seconds=0.2)
    values = {m.param_id: m for m in c.of_type("PARAM_VALUE")}
    assert set(values) == set(emu.params.names)
    assert {m.param_count for m in values.values()} == {len(emu.params)}
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert values["COM_OBL_RC_ACT"].param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", values["COM_OBL_RC_ACT"].param_value))[0] == 0  # PX4's default
    c.clear()
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, M.MAV_PARAM_TYPE_REAL32))
    bytewise_4 = struct.unpack("<f", struct.pack("<i", 4))[0]
    c.send(c.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", bytewise_4, M.MAV_PARAM_TYPE_INT32))
    c.send(c.mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", -3.0, M.MAV_PARAM_TYPE_REAL32))  # out of range
    c.send(c.mav.param_request_read_encode(1, 1, b"", emu.params.names.index("MIS_TAKEOFF_ALT")))
    assert step_until(emu, [c], lambda: len(c.of_type("PARAM_VALUE")) >= 4, max_seconds=0.2)
    got = {m.param_id: m.param_value for m in c.of_type("PARAM_VALUE")}
    assert got["COM_OF_LOSS_T"] == pytest.approx(0.5)
    assert got["COM_OBL_RC_ACT"] == bytewise_4
    assert got["MPC_XY_VEL_MAX"] == pytest.approx(12.0)  # echoed unchanged
    assert got["MIS_TAKEOFF_ALT"] == pytest.approx(1.5)  # the map altitude
    assert emu.params["COM_OF_LOSS_T"] == 0.5 and emu.params["COM_OBL_RC_ACT"] == 4
    assert any("MPC_XY_VEL_MAX" in t for t in texts(c))


def test_one_tick_goes_out_in_datagrams_below_the_mtu_with_contiguous_sequence(
    lockstep: tuple[Emulator, MavClient],
) -> None:
    """Frames of a tick are batched (as PX4 does); a parameter dump splits into datagrams
    of at most 1400 bytes that carry whole frames, numbered without gaps."""
    emu, c = lockstep
    c.drain()
    for _ in range(3):  # three dumps (~2.3 kB) answered within one tick
        c.send(c.mav.param_request_list_encode(1, 1))
    emu.step()
    datagrams = []
    while True:
        try:
            datagrams.append(c.sock.recv(65535))
        except BlockingIOError:
            break
    assert len(datagrams) >= 2 and all(len(d) <= 1400 for d in datagrams)
    frames = []
    for d in datagrams:
        parser = mavlink.MAVLink(None)
        msgs = parser.parse_buffer(d) or []
        assert sum(len(m.get_msgbuf()) for m in msgs) == len(d)  # whole frames only
        frames += msgs
    assert sum(m.get_type() == "PARAM_VALUE" for m in frames) == 3 * len(emu.params)
    seqs = [m.get_seq() for m in frames]
    assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))


def test_timesync_is_answered(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    c.send(c.mav.timesync_encode(0, 123456789))
    assert step_until(emu, [c], lambda: bool(c.of_type("TIMESYNC")), max_seconds=0.1)
    ts = c.of_type("TIMESYNC")[-1]
    assert ts.ts1 == 123456789 and ts.tc1 == pytest.approx(emu.time * 1e9, abs=2 * emu.dt * 1e9)


def test_two_clients_see_the_same_vehicle(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    other = MavClient(c.target, sysid=254)
    try:
        other.heartbeat()
        assert step_until(emu, [c, other], lambda: bool(other.of_type("HEARTBEAT")), max_seconds=2.0)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert step_until(
            emu, [c, other], lambda: other.of_type("HEARTBEAT")[-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED != 0
        )
        assert "Armed by external command" in texts(other)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM) == [0]
    finally:
        other.close()


def test_signing_rejects_unsigned_and_replayed_frames(hallway: Map) -> None:
    key = bytes(range(32))
    emu = Emulator(EmulatorConfig(map=hallway, signing_key=key), listen=["udp://127.0.0.1:0"])
    addr = emu.endpoint_addresses()[0]
    plain, signed = MavClient(addr, sysid=250), MavClient(addr, sysid=251, key=key)
    try:
        plain.heartbeat()  # unsigned heartbeats pass
        assert step_until(emu, [plain, signed], lambda: bool(plain.of_type("HEARTBEAT")), max_seconds=2.0)
        hb = plain.of_type("HEARTBEAT")[-1]
        assert hb.get_msgbuf()[2] & M.MAVLINK_IFLAG_SIGNED  # telemetry is signed
        # ... with the key: a verifying parser accepts the emulator's frames
        signed.parser.signing.secret_key = key
        signed.heartbeat()
        assert step_until(emu, [signed], lambda: len(signed.of_type("ATTITUDE")) > 5, max_seconds=1.0)
        assert signed.parser.signing.goodsig_count > 5 and signed.parser.signing.badsig_count == 0
        rejected = emu.stats.rx_rejected_signature
        plain.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        stream(emu, plain, 1.0, lambda: velocity_sp(plain, 1.0, 0.0))
        assert not acks(plain, M.MAV_CMD_COMPONENT_ARM_DISARM)
        assert not emu.vehicle.armed
        assert emu.stats.setpoints == 0
        assert emu.stats.rx_rejected_signature >= rejected + 21
        # a signed command works; replaying its exact bytes is rejected
        signed.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert step_until(emu, [signed], lambda: bool(acks(signed, M.MAV_CMD_COMPONENT_ARM_DISARM)), max_seconds=0.1)
        assert emu.vehicle.armed
        frame = signed.last_frame
        signed.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        assert step_until(emu, [signed], lambda: not emu.vehicle.armed, max_seconds=0.1)
        before = emu.stats.rx_rejected_signature
        signed.send_raw(frame)  # replay of the arm command
        step_until(emu, [signed], lambda: False, max_seconds=0.05)
        assert not emu.vehicle.armed
        assert emu.stats.rx_rejected_signature == before + 1
        # a frame signed with the wrong key
        forger = MavClient(addr, sysid=251, key=bytes(32))
        try:
            forger.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            step_until(emu, [forger], lambda: False, max_seconds=0.05)
            assert not emu.vehicle.armed
        finally:
            forger.close()
        # the forged frame did not poison the signed client's stream
        signed.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert step_until(emu, [signed], lambda: emu.vehicle.armed, max_seconds=0.1)
    finally:
        plain.close()
        signed.close()
        emu.close()


def test_udp_connect_mode_sends_to_a_listening_client(hallway: Map) -> None:
    c = MavClient(None)
    emu = Emulator(EmulatorConfig(map=hallway), connect=[f"udp://127.0.0.1:{c.port}"])
    try:
        assert step_until(emu, [c], lambda: bool(c.of_type("HEARTBEAT")), max_seconds=2.0)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert step_until(emu, [c], lambda: bool(acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)), max_seconds=0.1)
        assert emu.vehicle.armed
    finally:
        c.close()
        emu.close()


def _stream_roundtrip(emu: Emulator, read: object, write: object) -> list[object]:
    """Exchange a PARAM_REQUEST_READ over a byte stream; returns the messages received."""
    mav = M.MAVLink(None, 255, 190)
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    write(mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1).pack(mav))  # type: ignore[operator]
    got: list[object] = []
    for _ in range(400):
        emu.step()
        data = read()  # type: ignore[operator]
        if data:
            got += parser.parse_buffer(data) or []
        if any(m.get_type() == "PARAM_VALUE" for m in got):  # type: ignore[attr-defined]
            break
    return got


def test_tcp_server_link(hallway: Map) -> None:
    emu = Emulator(EmulatorConfig(map=hallway), listen=["tcp://127.0.0.1:0"])
    sock = socket.create_connection(emu.endpoint_addresses()[0], timeout=2.0)
    sock.setblocking(False)

    def read() -> bytes:
        try:
            return sock.recv(65536)
        except BlockingIOError:
            return b""

    try:
        got = _stream_roundtrip(emu, read, sock.sendall)
        types = {m.get_type() for m in got}  # type: ignore[attr-defined]
        assert {"HEARTBEAT", "PARAM_VALUE"} <= types
    finally:
        sock.close()
        emu.close()


def test_serial_link_on_a_pty(hallway: Map) -> None:
    master, slave = pty.openpty()
    os.set_blocking(master, False)
    emu = Emulator(EmulatorConfig(map=hallway), listen=[f"serial://{os.ttyname(slave)}:57600"])

    def read() -> bytes:
        try:
            return os.read(master, 65536)
        except BlockingIOError:
            return b""

    try:
        got = _stream_roundtrip(emu, read, lambda b: os.write(master, b))
        types = {m.get_type() for m in got}  # type: ignore[attr-defined]
        assert {"HEARTBEAT", "PARAM_VALUE"} <= types
    finally:
        emu.close()
        os.close(master)
        os.close(slave)


def test_bad_endpoints_raise_emulator_errors(hallway: Map) -> None:
    from companion.errors import EmulatorError

    with pytest.raises(EmulatorError, match="scheme"):
        Emulator(EmulatorConfig(map=hallway), listen=["http://127.0.0.1:1"])
    with pytest.raises(EmulatorError, match="serial"):
        Emulator(EmulatorConfig(map=hallway), listen=["serial:///nonexistent/tty:57600"])
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(EmulatorError, match="cannot bind"):
            Emulator(EmulatorConfig(map=hallway), listen=[f"udp://127.0.0.1:{busy.getsockname()[1]}"])
    finally:
        busy.close()


def test_tcp_client_link_connects_to_a_server(hallway: Map) -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(0.0)
    emu = Emulator(EmulatorConfig(map=hallway), connect=[f"tcp://127.0.0.1:{server.getsockname()[1]}"])
    conn: socket.socket | None = None
    try:
        for _ in range(400):  # the link connects from inside the loop, without blocking it
            emu.step()
            try:
                conn, _ = server.accept()
                break
            except BlockingIOError:
                continue
        assert conn is not None
        conn.setblocking(False)

        def read() -> bytes:
            try:
                return conn.recv(65536)  # type: ignore[union-attr]
            except BlockingIOError:
                return b""

        got = _stream_roundtrip(emu, read, conn.sendall)
        assert {"HEARTBEAT", "PARAM_VALUE"} <= {m.get_type() for m in got}  # type: ignore[attr-defined]
    finally:
        if conn is not None:
            conn.close()
        server.close()
        emu.close()


def test_signing_key_files(tmp_path: object) -> None:
    import hashlib
    from pathlib import Path

    from sim.emulator import load_signing_key
    from sim.errors import EmulatorConfigError

    d = Path(str(tmp_path))
    raw = bytes(range(32))
    (d / "raw.key").write_bytes(raw)
    (d / "hex.key").write_text(raw.hex() + "\n")
    (d / "phrase.key").write_text("correct horse battery staple\n")
    (d / "empty.key").write_text("  \n")
    assert load_signing_key(d / "raw.key") == raw
    assert load_signing_key(d / "hex.key") == raw
    assert load_signing_key(d / "phrase.key") == hashlib.sha256(b"correct horse battery staple").digest()
    with pytest.raises(EmulatorConfigError, match="empty"):
        load_signing_key(d / "empty.key")
    with pytest.raises(EmulatorConfigError, match="cannot read"):
        load_signing_key(d / "missing.key")


def test_setpoint_validation_follows_px4(lockstep_ideal: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep_ideal
    enc = c.mav.set_position_target_local_ned_encode
    c.send(enc(0, 1, 1, M.MAV_FRAME_LOCAL_OFFSET_NED, VEL_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0))
    c.send(enc(0, 1, 1, 1, 0b0000_1111_1111_1111, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))  # everything ignored
    c.send(enc(0, 1, 1, 1, 0b0000_1110_0011_1111, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0))  # FORCE acceleration
    step_until(emu, [c], lambda: False, max_seconds=0.05)
    assert emu.stats.setpoints == 0 and emu.stats.setpoints_ignored == 3
    t = texts(c)
    assert "SET_POSITION_TARGET_LOCAL_NED coordinate frame 7 unsupported" in t
    assert "SET_POSITION_TARGET_LOCAL_NED invalid" in t
    assert "SET_POSITION_TARGET_LOCAL_NED force not supported" in t
    assert not emu.autopilot.offboard_signal()
    # a global setpoint: hover 1 m north of the start at 2 m relative altitude
    fly_to_hover(emu, c)
    here = emu.truth_local()
    lat, lon, _ = emu.local_to_global(here[0] + 1.0, here[1], 0.0)
    target = (emu.vehicle.n + 1.0, emu.vehicle.e, -2.0)  # in the map frame
    mask = 0b1001_1111_1000  # position only
    gl = c.mav.set_position_target_global_int_encode

    def send_global() -> None:
        c.send(
            gl(
                0,
                1,
                1,
                M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                mask,
                round(lat * 1e7),
                round(lon * 1e7),
                2.0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )

    stream(emu, c, 0.5, send_global)
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    stream(emu, c, 12.0, send_global)
    v = emu.vehicle
    assert (v.n, v.e, v.d) == pytest.approx(target, abs=0.02)


def test_range_sensors_stream_as_px4_sends_them(hallway: Map) -> None:
    """Issue 13: PX4 SIH's down-facing rangefinder (DISTANCE_SENSOR, 10 Hz on the onboard link,
    as the real PX4 SIH flight showed), and the lidar's OBSTACLE_DISTANCE at its own rate in
    the format of PX4's stream (BODY_FRD, increment 0 with increment_f, 72 cm values)."""
    from companion.scans import decode_obstacle_distance
    from sim.lidar import LidarConfig

    gen = _lockstep(EmulatorConfig(map=hallway, lidar=LidarConfig(rate_hz=20.0)))
    emu, c = next(gen)
    try:
        c.clear()
        step_until(emu, [c], lambda: False, max_seconds=2.0)
        n = Counter(m.get_type() for m in c.received)
        assert n["DISTANCE_SENSOR"] == pytest.approx(20, abs=1)
        assert n["OBSTACLE_DISTANCE"] == pytest.approx(40, abs=1)
        down = c.of_type("DISTANCE_SENSOR")[-1]
        assert down.orientation == M.MAV_SENSOR_ROTATION_PITCH_270 and down.max_distance == 10000
        scan = c.of_type("OBSTACLE_DISTANCE")[-1]
        assert (scan.frame, scan.increment, scan.increment_f) == (M.MAV_FRAME_BODY_FRD, 0, 5.0)
        assert scan.max_distance == 1200 and len(scan.distances) == 72
        decoded = decode_obstacle_distance(scan.to_dict())
        # on the ground at the start (1, 1): the boundary walls 1 m south and 1 m west
        assert decoded.ranges[36] == pytest.approx(1.0, abs=0.011)  # behind (south)
        assert decoded.ranges[54] == pytest.approx(1.0, abs=0.011)  # left (west)
    finally:
        gen.close()
    ardupilot = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot"))
    try:
        assert M.MAVLINK_MSG_ID_DISTANCE_SENSOR not in ardupilot._builders  # SIH's, not ArduCopter's
    finally:
        ardupilot.close()
