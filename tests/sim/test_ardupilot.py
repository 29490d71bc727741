"""ArduCopter flavour (sim.ardupilot), against what ArduCopter 4.7 SITL does (the module
docstring names each source). Lockstep on simulated time, loopback only."""

from __future__ import annotations

import math
from collections import Counter

import pytest
from conftest import M, MavClient, acks, step_until, texts

from companion.maps import Map
from sim.ardupilot import ArduCopterAutopilot, CopterMode
from sim.emulator import Emulator, EmulatorConfig

VEL_ONLY = 0x0DC7  # ArduPilot's velocity-only type_mask (SITL fact 6)
AP_MODE = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def run(emu: Emulator, c: MavClient, seconds: float, send: object = None, every: int = 10) -> None:
    for i in range(round(seconds / emu.dt)):
        if send is not None and i % every == 0:
            send()  # type: ignore[operator]
        emu.step()
        c.drain()


def request(c: MavClient, msg_id: int, hz: float) -> None:
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)


def velocity_sp(c: MavClient, vn: float, ve: float) -> None:
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, vn, ve, 0, 0, 0, 0, 0, 0))


def set_mode(c: MavClient, mode: int) -> None:
    c.command(M.MAV_CMD_DO_SET_MODE, AP_MODE, mode)


def hover(emu: Emulator, c: MavClient, alt: float = 1.5) -> None:
    """GUIDED, arm, take off (as MAVSDK does on ArduPilot) and wait until in the air."""
    for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
        request(c, msg_id, 20.0)
    set_mode(c, CopterMode.GUIDED)
    assert step_until(emu, [c], lambda: emu.autopilot.warm, max_seconds=60.0)
    run(emu, c, 0.1)
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt)
    assert step_until(emu, [c], lambda: emu.autopilot.landed_state() == 2, max_seconds=15.0)
    run(emu, c, 1.0)


def test_heartbeat_is_ardupilot_copter_in_stabilize(lockstep_ardupilot: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep_ardupilot
    hb = c.of_type("HEARTBEAT")[-1]
    assert (hb.type, hb.autopilot, hb.custom_mode) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
    run(emu, c, 3.5)
    hb = c.of_type("HEARTBEAT")[-1]
    assert hb.base_mode == 81 and hb.system_status == M.MAV_STATE_STANDBY  # probe: 81, STANDBY
    set_mode(c, CopterMode.GUIDED)  # accepted at once, before the EKF is ready (SITL fact 12)
    run(emu, c, 1.1)
    assert acks(c, M.MAV_CMD_DO_SET_MODE) == [M.MAV_RESULT_ACCEPTED]  # exactly one ACK
    hb = c.of_type("HEARTBEAT")[-1]
    assert (hb.custom_mode, hb.base_mode) == (CopterMode.GUIDED, 89)  # GUIDED_ENABLED, disarmed (probe)


def test_nothing_streams_until_asked(lockstep_ardupilot: tuple[Emulator, MavClient]) -> None:
    """Default stream rates 0 (GCS_MAVLink_Parameters.cpp:59-69): HEARTBEAT and STATUSTEXT only."""
    emu, c = lockstep_ardupilot
    c.clear()
    run(emu, c, 3.0)
    assert set(Counter(m.get_type() for m in c.received)) <= {"HEARTBEAT", "STATUSTEXT"}
    request(c, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0)  # in no stream group: only this way
    request(c, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0)
    run(emu, c, 0.05)
    c.clear()
    run(emu, c, 2.0)
    n = Counter(m.get_type() for m in c.received)
    assert n["EXTENDED_SYS_STATE"] == pytest.approx(10, abs=1)
    assert n["GLOBAL_POSITION_INT"] == pytest.approx(20, abs=1)
    assert n["LOCAL_POSITION_NED"] == 0 and n["ATTITUDE"] == 0


def test_message_interval_answers(lockstep_ardupilot: tuple[Emulator, MavClient]) -> None:
    """Probe: ODOMETRY / ESTIMATOR_STATUS DENIED with "No ap_message for mavlink id (N)";
    param3 != 0 DENIED; HEARTBEAT ACCEPTED (GCS_Common.cpp:3159-3214)."""
    emu, c = lockstep_ardupilot
    request(c, M.MAVLINK_MSG_ID_ODOMETRY, 30.0)
    request(c, M.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 1.0)
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 100_000, 1)
    request(c, M.MAVLINK_MSG_ID_HEARTBEAT, 2.0)
    run(emu, c, 0.05)
    assert acks(c, M.MAV_CMD_SET_MESSAGE_INTERVAL) == [M.MAV_RESULT_DENIED, M.MAV_RESULT_DENIED,
                                                       M.MAV_RESULT_DENIED, M.MAV_RESULT_ACCEPTED]  # fmt: skip
    t = texts(c)
    assert "No ap_message for mavlink id (331)" in t and "No ap_message for mavlink id (230)" in t
    run(emu, c, 1.0)
    assert not c.of_type("ODOMETRY") and not c.of_type("ESTIMATOR_STATUS") and not c.of_type("ATTITUDE")


def test_estimator_warm_up(hallway: Map) -> None:
    """SITL fact 3 / probe: GPS at ~1/4, EKF origin and home at ~1/2 of the warm-up,
    LOCAL_POSITION_NED and arming only after it; "PreArm: Need Position Estimate" every 30 s."""
    emu = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot", warmup_s=41.0), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        step_until(emu, [c], lambda: bool(c.of_type("HEARTBEAT")))
        for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                       M.MAVLINK_MSG_ID_HOME_POSITION, 193, M.MAVLINK_MSG_ID_SYS_STATUS):  # fmt: skip
            request(c, msg_id, 2.0)
        run(emu, c, 5.0)
        assert not c.of_type("LOCAL_POSITION_NED") and not c.of_type("HOME_POSITION")
        assert c.of_type("GLOBAL_POSITION_INT")[-1].lat == 0  # no GPS yet: zeros (probe)
        assert c.of_type("EKF_STATUS_REPORT")[-1].flags in (1024, 167)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        run(emu, c, 0.05)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM) == [M.MAV_RESULT_FAILED]
        assert "Arm: Accels inconsistent" in texts(c)
        run(emu, c, 20.0)  # 25 s: GPS and origin
        assert c.of_type("HOME_POSITION") and c.of_type("GLOBAL_POSITION_INT")[-1].lat != 0
        assert not c.of_type("LOCAL_POSITION_NED")
        assert "PreArm: Need Position Estimate" not in texts(c)
        run(emu, c, 10.0)  # 35 s
        assert "PreArm: Need Position Estimate" in texts(c)
        assert not c.of_type("LOCAL_POSITION_NED")
        assert not c.of_type("SYS_STATUS")[-1].onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
        set_mode(c, CopterMode.GUIDED)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # in GUIDED: no position yet
        run(emu, c, 0.05)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == M.MAV_RESULT_FAILED
        assert "Arm: Need Position Estimate" in texts(c)
        run(emu, c, 7.0)  # 42 s
        assert "EKF3 IMU0 is using GPS" in texts(c) and c.of_type("LOCAL_POSITION_NED")
        assert c.of_type("EKF_STATUS_REPORT")[-1].flags == 831
        assert c.of_type("SYS_STATUS")[-1].onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        run(emu, c, 0.05)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == M.MAV_RESULT_ACCEPTED
        assert "Arming motors" in texts(c)
    finally:
        c.close()
        emu.close()


def test_takeoff_only_in_guided_armed_and_landed(lockstep_ardupilot: tuple[Emulator, MavClient]) -> None:
    """takeoff.cpp:18-34; probe: FAILED disarmed and in the air; the climb starts ~3 s
    after the command; landed_state ON_GROUND -> TAKEOFF -> IN_AIR."""
    emu, c = lockstep_ardupilot
    request(c, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 20.0)
    assert step_until(emu, [c], lambda: emu.autopilot.warm, max_seconds=5.0)
    c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)  # disarmed
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # in STABILIZE: fine
    c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)  # not GUIDED
    run(emu, c, 0.05)
    assert acks(c, M.MAV_CMD_NAV_TAKEOFF) == [M.MAV_RESULT_FAILED, M.MAV_RESULT_FAILED]
    set_mode(c, CopterMode.GUIDED)
    c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)
    run(emu, c, 0.05)
    assert acks(c, M.MAV_CMD_NAV_TAKEOFF)[-1] == M.MAV_RESULT_ACCEPTED
    run(emu, c, 2.5)
    assert emu.vehicle.on_ground and c.of_type("EXTENDED_SYS_STATE")[-1].landed_state == 1
    assert step_until(emu, [c], lambda: c.of_type("EXTENDED_SYS_STATE")[-1].landed_state == 3, max_seconds=1.0)
    assert step_until(emu, [c], lambda: c.of_type("EXTENDED_SYS_STATE")[-1].landed_state == 2, max_seconds=5.0)
    assert emu.truth_local()[2] == pytest.approx(-1.5, abs=0.1)
    c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)
    run(emu, c, 0.05)
    assert acks(c, M.MAV_CMD_NAV_TAKEOFF)[-1] == M.MAV_RESULT_FAILED  # already flying


@pytest.mark.parametrize(("timeout", "held"), [(3.0, 3.0), (0.5, 0.5)])
def test_guid_timeout_keeps_the_last_velocity_then_stops_in_guided(
    lockstep_ardupilot: tuple[Emulator, MavClient], timeout: float, held: float
) -> None:
    """GUID_TIMEOUT (Parameters.cpp:982-988, mode_guided.cpp:811-819): the last velocity for
    GUID_TIMEOUT, then a shaped stop and a hover, still GUIDED (probe: 0.8 m/s held 3.0 s,
    stopped 1.2 s later; SITL fact 8)."""
    emu, c = lockstep_ardupilot
    hover(emu, c)
    c.send(c.mav.param_set_encode(1, 1, b"GUID_TIMEOUT", timeout, M.MAV_PARAM_TYPE_REAL32))
    run(emu, c, 3.0, lambda: velocity_sp(c, 0.8, 0.0))  # north up the hallway's west lane
    speed = lambda: math.hypot(emu.vehicle.vn, emu.vehicle.ve)  # noqa: E731
    assert speed() == pytest.approx(0.8, abs=0.05)
    run(emu, c, held - 0.1)
    assert speed() == pytest.approx(0.8, abs=0.05)  # still flying the last setpoint
    run(emu, c, 2.0)
    assert speed() < 0.05
    assert emu.autopilot.mode == CopterMode.GUIDED
    assert c.of_type("HEARTBEAT")[-1].custom_mode == CopterMode.GUIDED


def test_brake_stops_and_holds_and_ignores_setpoints(lockstep_ardupilot: tuple[Emulator, MavClient]) -> None:
    """MAVSDK 4.1's offboard.stop() sends DO_SET_MODE(129, 17) (probe); BRAKE stops and holds
    (probe: 20 s within 3 cm); setpoints are ignored outside GUIDED."""
    emu, c = lockstep_ardupilot
    hover(emu, c)
    run(emu, c, 2.0, lambda: velocity_sp(c, 1.0, 0.0))
    c.command(M.MAV_CMD_DO_SET_MODE, AP_MODE | M.MAV_MODE_FLAG_SAFETY_ARMED, CopterMode.BRAKE)
    run(emu, c, 3.0, lambda: velocity_sp(c, 1.0, 0.0))
    assert emu.autopilot.mode == CopterMode.BRAKE
    assert math.hypot(emu.vehicle.vn, emu.vehicle.ve) < 0.05
    here = emu.estimate_local()  # the probe measured the estimate (the truth drifts by its error)
    run(emu, c, 20.0, lambda: velocity_sp(c, 1.0, 0.0))
    assert math.dist(here[:3], emu.estimate_local()[:3]) < 0.05
    c.command(M.MAV_CMD_NAV_LAND)
    assert step_until(emu, [c], lambda: not emu.vehicle.armed, max_seconds=10.0)
    set_mode(c, CopterMode.BRAKE)
    c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    run(emu, c, 0.05)
    assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == M.MAV_RESULT_FAILED
    assert "Arm: BRAKE mode not armable" in texts(c)


def test_loiter_with_the_sitls_rc_descends_and_lands(lockstep_ardupilot: tuple[Emulator, MavClient]) -> None:
    """Probe: the SITL's RC holds the throttle at 1000; LOITER from 2 m was on the ground
    1.5 s later and disarmed after DISARM_DELAY (10 s)."""
    emu, c = lockstep_ardupilot
    hover(emu, c)
    here = emu.estimate_local()
    set_mode(c, CopterMode.LOITER)
    t0 = emu.time
    assert step_until(emu, [c], lambda: emu.vehicle.on_ground, max_seconds=3.0)
    assert emu.time - t0 < 2.0
    assert math.dist(here[:2], emu.estimate_local()[:2]) < 0.1  # straight down
    assert step_until(emu, [c], lambda: not emu.vehicle.armed, max_seconds=13.0)
    assert emu.time - t0 > 10.0 and emu.autopilot.mode == CopterMode.LOITER


def test_loiter_with_the_throttle_centred_holds(hallway: Map) -> None:
    emu = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot", warmup_s=1.0,
                                  params={"SIM_RC_THR_PWM": 1500}), listen=["udp://127.0.0.1:0"])  # fmt: skip
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        step_until(emu, [c], lambda: bool(c.of_type("HEARTBEAT")))
        hover(emu, c)
        set_mode(c, CopterMode.LOITER)
        run(emu, c, 0.5)
        here = emu.estimate_local()
        run(emu, c, 10.0)
        assert math.dist(here[:3], emu.estimate_local()[:3]) < 0.05 and emu.autopilot.mode == CopterMode.LOITER
    finally:
        c.close()
        emu.close()


def test_arming_in_stabilize_before_the_ekf_then_takeoff_fails(hallway: Map) -> None:
    """Probe: arm FAILED "Arm: Accels inconsistent" at 10 s, ACCEPTED in STABILIZE at 25 s
    (before the EKF at 41 s); MAVSDK's takeoff then switches to GUIDED, which fails
    "Mode change to GUIDED failed: requires position" (SITL fact 4)."""
    emu = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot", warmup_s=41.0), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        run(emu, c, 10.0)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        run(emu, c, 15.0)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        run(emu, c, 0.05)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM) == [M.MAV_RESULT_FAILED, M.MAV_RESULT_ACCEPTED]
        assert "Arm: Accels inconsistent" in texts(c)
        set_mode(c, CopterMode.GUIDED)
        run(emu, c, 0.05)
        assert acks(c, M.MAV_CMD_DO_SET_MODE) == [M.MAV_RESULT_FAILED]
        assert "Mode change to GUIDED failed: requires position" in texts(c)
        run(emu, c, 10.0)
        assert not emu.vehicle.armed and "Disarming motors" in texts(c)  # DISARM_DELAY
    finally:
        c.close()
        emu.close()


def test_land_disarms_once_landed(lockstep_ardupilot: tuple[Emulator, MavClient]) -> None:
    """SITL fact 11: touchdown ~3.5 s, disarmed ~6.5 s after the request from 1.5 m."""
    emu, c = lockstep_ardupilot
    hover(emu, c)
    c.command(M.MAV_CMD_NAV_LAND)
    t0 = emu.time
    assert step_until(emu, [c], lambda: emu.vehicle.on_ground, max_seconds=10.0)
    touchdown = emu.time - t0
    assert step_until(emu, [c], lambda: not emu.vehicle.armed, max_seconds=5.0)
    assert 2.5 < touchdown < 4.5 and emu.time - t0 < 7.0
    assert emu.autopilot.mode == CopterMode.LAND and "Disarming motors" in texts(c)


def test_rtl_climbs_by_the_cone_returns_waits_and_lands(hallway: Map) -> None:
    """mode_rtl.cpp:478-513: max(RTL_ALT, current), capped by RTL_CONE_SLOPE * distance;
    RTL_LOIT_TIME over home; land (probe: landed_state LANDING only in the final descent)."""
    emu = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot", warmup_s=1.0, estimator="ideal"),
                   listen=["udp://127.0.0.1:0"])  # fmt: skip
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        step_until(emu, [c], lambda: bool(c.of_type("HEARTBEAT")))
        hover(emu, c)
        run(emu, c, 1.2, lambda: velocity_sp(c, 1.0, 0.0))  # north up the west lane
        run(emu, c, 1.0)
        dist = math.hypot(*emu.truth_local()[:2])
        set_mode(c, CopterMode.RTL)
        top = 0.0
        states = []
        for _ in range(round(30.0 / emu.dt)):
            emu.step()
            c.drain()
            top = max(top, -emu.truth_local()[2])
            states.append(emu.autopilot.landed_state())
            if not emu.vehicle.armed:
                break
        assert top == pytest.approx(min(15.0, 3.0 * dist), abs=0.2)
        assert not emu.vehicle.armed and math.hypot(*emu.truth_local()[:2]) < 0.3
        assert 4 in states and states.index(4) > states.index(2)
    finally:
        c.close()
        emu.close()


def test_parameters_have_ardupilot_names_types_and_cast_encoding(
    lockstep_ardupilot: tuple[Emulator, MavClient],
) -> None:
    """Probe: GUID_TIMEOUT REAL32 3.0, FS_GCS_ENABLE INT8 0, MAV_GCS_SYSID INT16 255, RTL_ALT
    INT32 1500, values as plain floats, a read by name answered with param_index 65535."""
    emu, c = lockstep_ardupilot
    for name in (b"GUID_TIMEOUT", b"FS_GCS_ENABLE", b"MAV_GCS_SYSID", b"RTL_ALT", b"NO_SUCH_PARAM"):
        c.send(c.mav.param_request_read_encode(1, 1, name, -1))
    run(emu, c, 0.05)
    got = {m.param_id: m for m in c.of_type("PARAM_VALUE")}
    assert set(got) == {"GUID_TIMEOUT", "FS_GCS_ENABLE", "MAV_GCS_SYSID", "RTL_ALT"}
    assert (got["GUID_TIMEOUT"].param_type, got["GUID_TIMEOUT"].param_value) == (M.MAV_PARAM_TYPE_REAL32, 3.0)
    assert (got["FS_GCS_ENABLE"].param_type, got["FS_GCS_ENABLE"].param_value) == (M.MAV_PARAM_TYPE_INT8, 0.0)
    assert (got["MAV_GCS_SYSID"].param_type, got["MAV_GCS_SYSID"].param_value) == (M.MAV_PARAM_TYPE_INT16, 255.0)
    assert (got["RTL_ALT"].param_type, got["RTL_ALT"].param_value) == (M.MAV_PARAM_TYPE_INT32, 1500.0)
    assert {m.param_index for m in got.values()} == {65535}
    c.clear()
    c.send(c.mav.param_set_encode(1, 1, b"FS_GCS_ENABLE", 5.0, M.MAV_PARAM_TYPE_INT8))
    c.send(c.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32))
    run(emu, c, 0.05)
    assert [(m.param_id, m.param_value) for m in c.of_type("PARAM_VALUE")] == [("FS_GCS_ENABLE", 5.0)]
    assert emu.params["FS_GCS_ENABLE"] == 5 and not texts(c)
    c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    run(emu, c, 0.05)
    av = c.of_type("AUTOPILOT_VERSION")[-1]
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert not av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.flight_sw_version >> 16 == 0x0407


def test_sim_state_is_the_truth_on_request(hallway: Map) -> None:
    """SIM_STATE (108) as ArduPilot SITL sends it, only when asked (GCS_Common.cpp:6613-6623)."""
    emu = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot", airborne=True, fixed_altitude=True,
                                  estimator="gps-sih"), listen=["udp://127.0.0.1:0"])  # fmt: skip
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        run(emu, c, 1.0)
        assert not c.of_type("SIM_STATE")
        request(c, M.MAVLINK_MSG_ID_SIM_STATE, 10.0)
        request(c, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
        run(emu, c, 20.0)
        sim, lp = c.of_type("SIM_STATE")[-1], c.of_type("LOCAL_POSITION_NED")[-1]
        assert len(c.of_type("SIM_STATE")) == pytest.approx(200, abs=2)
        n, e = emu.global_to_local(sim.lat_int / 1e7, sim.lon_int / 1e7)
        truth, est = emu.truth_local(), emu.estimate_local()
        assert (n, e) == pytest.approx(truth[:2], abs=0.02)
        assert sim.lat == pytest.approx(sim.lat_int, abs=64)  # the float field carries degE7 too
        assert (lp.x, lp.y) == pytest.approx(est[:2], abs=0.05)  # telemetry: the estimate
        assert sim.alt == pytest.approx(emu.config.origin[2] - truth[2], abs=0.01)
    finally:
        c.close()
        emu.close()


def test_gcs_failsafe_needs_the_gcs_sysid(lockstep_ardupilot: tuple[Emulator, MavClient]) -> None:
    """FS_GCS_ENABLE (default off), FS_GCS_TIMEOUT 5 s, heartbeats from MAV_GCS_SYSID (255)
    only (events.cpp:126-136, GCS_Common.cpp:4266-4272). The test client is sysid 255."""
    emu, c = lockstep_ardupilot
    hover(emu, c)
    ap = emu.autopilot
    assert isinstance(ap, ArduCopterAutopilot)
    run(emu, c, 8.0)  # the client went quiet long ago: FS_GCS_ENABLE 0, nothing happens
    assert ap.mode == CopterMode.GUIDED and not ap.gcs_failsafe
    c.send(c.mav.param_set_encode(1, 1, b"FS_GCS_ENABLE", 5.0, M.MAV_PARAM_TYPE_INT8))  # Land
    c.heartbeat()
    run(emu, c, 4.0)
    assert not ap.gcs_failsafe
    run(emu, c, 1.5)
    assert ap.gcs_failsafe and ap.mode == CopterMode.LAND and "GCS Failsafe" in texts(c)
    assert c.of_type("HEARTBEAT")[-1].system_status == M.MAV_STATE_CRITICAL


def test_gcs_failsafe_ignores_other_sysids_and_pilot_modes(hallway: Map) -> None:
    emu = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot", warmup_s=1.0, params={"FS_GCS_ENABLE": 1}),
                   listen=["udp://127.0.0.1:0"])  # fmt: skip
    c = MavClient(emu.endpoint_addresses()[0], sysid=245)  # MAVSDK's default GCS sysid
    try:
        c.heartbeat()
        step_until(emu, [c], lambda: bool(c.of_type("HEARTBEAT")))
        hover(emu, c)
        run(emu, c, 8.0)
        ap = emu.autopilot
        assert isinstance(ap, ArduCopterAutopilot) and not ap.gcs_failsafe  # 245 never counted
        c.send(c.mav.param_set_encode(1, 1, b"MAV_GCS_SYSID", 245.0, M.MAV_PARAM_TYPE_INT16))
        c.heartbeat()
        set_mode(c, CopterMode.BRAKE)
        run(emu, c, 6.0)
        assert ap.gcs_failsafe and ap.mode == CopterMode.BRAKE  # FS_OPTIONS bit 4: pilot control continues
        assert "GCS Failsafe - Continuing Pilot Control" in texts(c)
    finally:
        c.close()
        emu.close()


def test_stream_rate_parameters_per_link(hallway: Map) -> None:
    """MAVn_<group> (Hz) streams a group on the n-th link (SITL fact 2: MAV2_POSITION=10 ->
    GLOBAL_POSITION_INT at 10 Hz on the second port; GCS_MAVLink_Parameters.cpp:239-373)."""
    emu = Emulator(EmulatorConfig(map=hallway, autopilot="ardupilot", warmup_s=0.5, params={"MAV2_POSITION": 10}),
                   listen=["udp://127.0.0.1:0", "udp://127.0.0.1:0"])  # fmt: skip
    first, second = (MavClient(a) for a in emu.endpoint_addresses())
    try:
        for c in (first, second):
            c.heartbeat()
        run(emu, first, 1.0)
        second.drain()
        first.clear()
        second.clear()
        run(emu, first, 2.0)
        second.drain()
        n1 = Counter(m.get_type() for m in first.received)
        n2 = Counter(m.get_type() for m in second.received)
        assert n1["GLOBAL_POSITION_INT"] == 0 and n2["GLOBAL_POSITION_INT"] == pytest.approx(20, abs=1)
        assert n2["LOCAL_POSITION_NED"] == pytest.approx(20, abs=1)
        first.send(first.mav.param_set_encode(1, 1, b"MAV1_EXTRA1", 20.0, M.MAV_PARAM_TYPE_INT16))
        run(emu, first, 0.1)
        first.clear()
        run(emu, first, 1.0)
        assert Counter(m.get_type() for m in first.received)["ATTITUDE"] == pytest.approx(20, abs=1)
    finally:
        first.close()
        second.close()
        emu.close()
