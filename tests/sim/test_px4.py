"""PX4 flavour (sim.px4): offboard loss, Return, re-entry, the second ACK, home altitude,
the estimator's messages. Lockstep on simulated time, loopback only."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

import numpy as np
import pytest
from conftest import M, MavClient, acks, fly_to_hover, step_until, texts

from companion.maps import Map
from sim.emulator import Emulator, EmulatorConfig
from sim.estimator import PROFILES
from sim.px4 import Mode, PX4Autopilot, rtl_altitude
from sim.vehicle import Setpoint

VEL_ONLY = 0b1001_1100_0111


def velocity_sp(c: MavClient, vn: float, ve: float, vd: float = 0.0) -> None:
    c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))


def stream(emu: Emulator, c: MavClient, seconds: float, send: object = None, every: int = 10) -> None:
    for i in range(round(seconds / emu.dt)):
        if send is not None and i % every == 0:
            send()  # type: ignore[operator]
        emu.step()
        c.drain()


def into_offboard(emu: Emulator, c: MavClient, vn: float = 0.5, ve: float = 0.0) -> None:
    fly_to_hover(emu, c)
    stream(emu, c, 0.5, lambda: velocity_sp(c, vn, ve))
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    stream(emu, c, 1.0, lambda: velocity_sp(c, vn, ve))
    assert emu.autopilot.mode == Mode.OFFBOARD


def test_rtl_altitude_follows_px4s_cone() -> None:
    """rtl.cpp:596-641 with the multicopter defaults (facts 3.2)."""
    p = PX4Autopilot.make_params()
    assert [rtl_altitude(d, 1.0, p) for d in (0.0, 0.5, 2.0)] == [1.0, 1.0, 4.0]
    got = [rtl_altitude(d, 0.0, p) for d in (1.5, 3.0, 4.0, 7.0, 10.0, 11.0)]
    assert got == pytest.approx([3.0, 4.0, 4.0, 7.0, 10.0, 30.0])
    assert rtl_altitude(3.0, 6.0, p) == 6.0  # never below the current altitude
    assert rtl_altitude(50.0, 40.0, p) == 40.0


def test_default_offboard_loss_is_return_climb_home_land(lockstep: tuple[Emulator, MavClient]) -> None:
    """COM_OBL_RC_ACT 0 needs RC; with none PX4 uses NAV_RCL_ACT 2 Return (facts 1.5-1.6):
    climb to 4 m at 2-4 m from home, fly home at that height, land, disarm (SITL fact 5)."""
    emu, c = lockstep
    assert (emu.params["COM_OBL_RC_ACT"], emu.params["NAV_RCL_ACT"], emu.params["COM_OF_LOSS_T"]) == (0, 2, 1.0)
    into_offboard(emu, c, 0.6)
    stream(emu, c, 4.5, lambda: velocity_sp(c, 0.6, 0.0))  # north up the west lane
    ap = emu.autopilot
    dist = ap.horizontal_distance_home()
    assert 2.0 < dist < 4.0
    c.clear()
    stream(emu, c, 1.0 + 2 * emu.dt)
    assert ap.mode == Mode.AUTO_RTL and ap.failsafe
    assert ap.user_mode == Mode.OFFBOARD  # the intention stays (failsafe.cpp:659-666)
    t = texts(c)
    assert "Failsafe activated" in t and any(x.startswith("RTL: start return at") and "(4 m above" in x for x in t)
    assert step_until(emu, [c], lambda: c.of_type("HEARTBEAT")[-1].system_status == M.MAV_STATE_CRITICAL)
    top = -math.inf
    n0 = emu.truth_local()[0]
    for _ in range(round(6.0 / emu.dt)):  # the climb happens before the flight home
        emu.step()
        n, _, d, *_ = emu.truth_local()
        top = max(top, -d)
        if top < 3.8:
            assert abs(n - n0) < 0.25  # climbing at the current position
    assert top == pytest.approx(4.0, abs=0.2)
    assert step_until(emu, [c], lambda: not emu.vehicle.armed, max_seconds=30.0)
    n, e, *_ = emu.truth_local()
    assert math.hypot(n, e) < 0.5  # landed at home
    assert "Landing detected" in texts(c)


@pytest.mark.parametrize(
    ("obl", "rcl", "mode"),
    [(0, 1, Mode.AUTO_LOITER), (1, 3, Mode.AUTO_LAND), (2, 2, Mode.AUTO_RTL), (3, 1, Mode.AUTO_RTL),
     (4, 2, Mode.AUTO_LAND), (5, 2, Mode.AUTO_LOITER)],
)  # fmt: skip
def test_offboard_loss_action_table(hallway: Map, obl: int, rcl: int, mode: Mode) -> None:
    """0/1/2 fall through to NAV_RCL_ACT without RC; 3/4/5 are used as they are (failsafe.cpp:280-327, 673-679)."""
    emu = Emulator(EmulatorConfig(map=hallway, airborne=True, params={"COM_OBL_RC_ACT": obl, "NAV_RCL_ACT": rcl}))
    ap = emu.autopilot
    assert isinstance(ap, PX4Autopilot)
    sp = Setpoint.velocity_ned(0.0, 0.0)
    for i in range(100):
        if i % 10 == 0:
            ap.offboard_setpoint(sp)
        emu.step()
    assert ap.set_mode(Mode.OFFBOARD).result == 0
    emu.run_lockstep(1.0 + 2 * emu.dt)
    assert ap.mode == mode and ap.failsafe
    emu.close()


@pytest.mark.parametrize("obl", [6, 7])
def test_terminate_and_disarm_actions_stop_the_motors(hallway: Map, obl: int) -> None:
    emu = Emulator(EmulatorConfig(map=hallway, airborne=True, params={"COM_OBL_RC_ACT": obl}))
    ap = emu.autopilot
    ap.offboard_setpoint(Setpoint.velocity_ned(0.0, 0.0))
    emu.step()
    ap.set_mode(Mode.OFFBOARD)  # type: ignore[attr-defined]
    emu.run_lockstep(1.1)
    assert not emu.vehicle.armed
    emu.run_lockstep(2.0)
    assert emu.vehicle.on_ground  # it fell
    emu.close()


def test_offboard_loss_timeout_has_no_rate_rule(hallway: Map) -> None:
    """One setpoint every 0.9 s keeps Offboard with COM_OF_LOSS_T 1 s (offboardCheck.cpp:38-66)."""
    emu = Emulator(EmulatorConfig(map=hallway, airborne=True))
    ap = emu.autopilot
    assert isinstance(ap, PX4Autopilot)
    ap.offboard_setpoint(Setpoint.velocity_ned(0.0, 0.0))
    emu.step()
    assert ap.set_mode(Mode.OFFBOARD).result == 0
    for i in range(round(6.0 / emu.dt)):
        if i % round(0.9 / emu.dt) == 0:
            ap.offboard_setpoint(Setpoint.velocity_ned(0.0, 0.0))
        emu.step()
    assert ap.mode == Mode.OFFBOARD and not ap.failsafe
    emu.close()


@pytest.mark.parametrize("action", [3, 4])
def test_setpoints_resuming_during_the_failsafe_reenter_offboard(hallway: Map, action: int) -> None:
    """Mid-Return or mid-Land, the vehicle goes back to Offboard by itself when setpoints
    resume (framework.cpp:376-407, facts 2.2; SITL fact 9: 60 ms after the link came back)."""
    emu = Emulator(EmulatorConfig(map=hallway, params={"COM_OBL_RC_ACT": action}), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        step_until(emu, [c], lambda: bool(c.of_type("HEARTBEAT")))
        into_offboard(emu, c, 0.3)
        stream(emu, c, 2.0)  # link cut: no setpoints
        ap = emu.autopilot
        assert ap.mode == (Mode.AUTO_RTL if action == 3 else Mode.AUTO_LAND) and ap.failsafe
        assert emu.vehicle.armed and not emu.vehicle.on_ground
        velocity_sp(c, 0.3, 0.0)  # MAVSDK's re-sent setpoint arrives again
        stream(emu, c, 0.05)
        assert ap.mode == Mode.OFFBOARD and not ap.failsafe
        assert step_until(emu, [c], lambda: c.of_type("HEARTBEAT")[-1].custom_mode == Mode.OFFBOARD)
    finally:
        c.close()
        emu.close()


def test_a_user_mode_change_during_the_failsafe_sticks(lockstep: tuple[Emulator, MavClient]) -> None:
    """DO_SET_MODE Hold replaces the intention (Commander.cpp:962): resumed setpoints do not
    re-enter Offboard (facts 2.3)."""
    emu, c = lockstep
    into_offboard(emu, c, 0.3)
    stream(emu, c, 1.5)
    ap = emu.autopilot
    assert isinstance(ap, PX4Autopilot)
    assert ap.mode == Mode.AUTO_RTL
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
    stream(emu, c, 0.1)
    assert ap.mode == ap.user_mode == Mode.AUTO_LOITER and not ap.failsafe
    stream(emu, c, 3.0, lambda: velocity_sp(c, 0.3, 0.0))  # setpoints resume
    assert ap.mode == Mode.AUTO_LOITER
    assert math.hypot(emu.vehicle.vn, emu.vehicle.ve) < 0.1  # holding, not flying the stale setpoint
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)  # only a new request does
    stream(emu, c, 0.1, lambda: velocity_sp(c, 0.3, 0.0), every=2)
    assert ap.mode == Mode.OFFBOARD


def test_do_set_mode_gets_two_acks_the_second_is_the_verdict(lockstep: tuple[Emulator, MavClient]) -> None:
    """mavlink_receiver.cpp:564-565/627-628/763-764 ACCEPTED, then commander's verdict (SITL fact 3)."""
    emu, c = lockstep
    fly_to_hover(emu, c)
    c.clear()
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)  # no stream: refused
    stream(emu, c, 0.05)
    assert acks(c, M.MAV_CMD_DO_SET_MODE) == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED]
    assert emu.autopilot.mode == Mode.AUTO_LOITER
    c.clear()
    c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 6)  # Land: accepted twice
    stream(emu, c, 0.05)
    assert acks(c, M.MAV_CMD_DO_SET_MODE) == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_ACCEPTED]


def test_heartbeat_rate_cannot_be_changed(lockstep: tuple[Emulator, MavClient]) -> None:
    """SET_MESSAGE_INTERVAL for HEARTBEAT -> MAV_RESULT_FAILED (SITL fact 12)."""
    emu, c = lockstep
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 100_000)
    stream(emu, c, 0.02)
    assert acks(c, M.MAV_CMD_SET_MESSAGE_INTERVAL) == [M.MAV_RESULT_FAILED]


def test_estimator_status_and_odometry_report_the_accuracy(lockstep: tuple[Emulator, MavClient]) -> None:
    """ESTIMATOR_STATUS 1 Hz, ODOMETRY 30 Hz on the onboard link (facts 5.4); accuracy as
    eph (facts 5.1) and covariance diagonals (facts 5.2); vision profile: what PX4 SIH's EKF2 reported
    on the vision bridge, 0.0126 m / 0.0234 m/s (less than its real error: sim/estimator.py)."""
    emu, c = lockstep
    c.clear()
    stream(emu, c, 2.0)
    n = Counter(m.get_type() for m in c.received)
    assert n["ESTIMATOR_STATUS"] == pytest.approx(2, abs=1)
    assert n["ODOMETRY"] == pytest.approx(60, abs=2)
    es = c.of_type("ESTIMATOR_STATUS")[-1]
    assert es.pos_horiz_accuracy == pytest.approx(0.0126) and es.flags & M.ESTIMATOR_POS_HORIZ_ABS
    od = c.of_type("ODOMETRY")[-1]
    assert (od.frame_id, od.child_frame_id, od.estimator_type) == (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED,
                                                                   M.MAV_ESTIMATOR_TYPE_AUTOPILOT)  # fmt: skip
    assert math.sqrt(od.pose_covariance[0] + od.pose_covariance[6]) == pytest.approx(0.0126, rel=1e-3)
    assert math.sqrt(od.velocity_covariance[0] + od.velocity_covariance[6]) == pytest.approx(0.0234, rel=1e-3)
    gps = c.of_type("GPS_RAW_INT")[-1]
    assert gps.h_acc == 30


def test_gps_sih_estimate_drifts_from_the_truth_and_resets_are_counted(hallway: Map) -> None:
    """PX4 flies its estimate: hovering in Hold with the SIH-grade EKF the truth is 0.1-0.5 m
    off the estimate, and telemetry reports the estimate (SITL README fact 7)."""
    emu = Emulator(EmulatorConfig(map=hallway, airborne=True, fixed_altitude=True, estimator="gps-sih", seed=4,
                                  params={"SIM_CRASH_SPD": 50.0}),
                   listen=["udp://127.0.0.1:0"])  # fmt: skip
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        err = []
        for i in range(round(240.0 / emu.dt)):
            emu.step()
            if i % 20 == 0:
                t = emu.truth_local()
                e = emu.estimate_local()
                err.append(math.hypot(t[0] - e[0], t[1] - e[1]))
            if i % 200 == 0:
                c.drain()
                c.clear()
        err_a = np.array(err)
        assert 0.05 < np.median(err_a) < 0.4 and err_a.max() > 0.2
        c.clear()
        stream(emu, c, 0.2)
        lp = c.of_type("LOCAL_POSITION_NED")[-1]  # telemetry is the estimate, not the truth
        est_now, truth_now = emu.estimate_local(), emu.truth_local()
        assert (lp.x, lp.y) == pytest.approx(est_now[:2], abs=0.05)
        assert math.hypot(lp.x - truth_now[0], lp.y - truth_now[1]) > 0.03
        od = c.of_type("ODOMETRY")[-1]
        assert od.reset_counter == emu.autopilot.estimator.reset_count >= 1
        assert math.sqrt(od.pose_covariance[0] + od.pose_covariance[6]) == pytest.approx(0.29, rel=1e-3)
        assert c.of_type("ESTIMATOR_STATUS")[-1].pos_horiz_accuracy == pytest.approx(0.29)
    finally:
        c.close()
        emu.close()


def test_the_vision_estimate_lags_the_truth_in_flight(hallway: Map) -> None:
    """The PX4 flavour hands the truth's velocity to its estimator: flying 1 m/s north on the
    vision profile, the estimate reads lag_pos_s x 1 m behind the truth, against the same
    flight (same seed, same OU draws) with the motion part taken out (PX4 SIH's log:
    0.017-0.023 s; sim/estimator.py)."""
    vision = PROFILES["vision"]
    gaps: list[float] = []
    for profile in (vision, replace(vision, name="vision-still", lag_pos_s=0.0, lag_vel_s=0.0)):
        emu = Emulator(EmulatorConfig(map=hallway, airborne=True, fixed_altitude=True, estimator=profile, seed=7,
                                      boot_position=(1.0, 1.0), params={"SIM_CRASH_SPD": 50.0}),
                       listen=["udp://127.0.0.1:0"])  # fmt: skip
        c = MavClient(emu.endpoint_addresses()[0])
        try:
            into_offboard(emu, c, vn=1.0)
            errors = []
            for i in range(round(3.0 / emu.dt)):
                if i % 10 == 0:
                    velocity_sp(c, 1.0, 0.0)
                emu.step()
                c.drain()
                if i % 20 == 0:
                    errors.append(emu.estimate_local()[0] - emu.truth_local()[0])
            assert emu.truth_local()[3] == pytest.approx(1.0, abs=0.1)
            gaps.append(float(np.mean(errors)))
        finally:
            c.close()
            emu.close()
    print(f"estimate - truth, north: {gaps[0]:+.4f} m with the motion part, {gaps[1]:+.4f} m without")
    assert gaps[0] - gaps[1] == pytest.approx(-0.02, abs=0.004)


def test_home_altitude_is_corrected_in_jumps_in_the_first_120_s(hallway: Map) -> None:
    """relative_alt = alt - home.alt moves by > 1 m at a time while LOCAL_POSITION_NED z does
    not (HomePosition.cpp:370-402; SITL fact 6: home z between -1.15 and +2.01 m)."""
    emu = Emulator(EmulatorConfig(map=hallway, estimator="gps-sih", seed=1), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        fly_to_hover(emu, c)
        ap = emu.autopilot
        assert isinstance(ap, PX4Autopilot) and ap.home_alt_corrections
        takeoff = ap.takeoff_time
        gaps: list[tuple[float, float]] = []  # (t since takeoff, relative_alt + local z)
        homes: list[float] = []
        for i in range(round(180.0 / emu.dt)):
            emu.step()
            if i % 100 == 0:
                new = c.drain()
                gp = [m for m in new if m.get_type() == "GLOBAL_POSITION_INT"]
                lp = [m for m in new if m.get_type() == "LOCAL_POSITION_NED"]
                if gp and lp:
                    gaps.append((emu.time - takeoff, gp[-1].relative_alt / 1000.0 + lp[-1].z))
                homes += [m.z for m in new if m.get_type() == "HOME_POSITION"]
                c.clear()
        early = [g for t, g in gaps if t < 120.0]
        late = [g for t, g in gaps if t > 125.0]
        assert max(abs(g) for g in early) > 1.0  # relative_alt disagrees with local z by more than 1 m
        assert np.ptp(late) < 0.1  # no corrections after the window
        assert ap._home_model.corrections >= 2  # jumps, not a drift
        assert np.ptp(homes) > 1.0  # HOME_POSITION.z moved with it
        lz = emu.estimate_local()[2]
        assert lz == pytest.approx(-hallway.altitude_m, abs=0.3)  # local z unaffected
    finally:
        c.close()
        emu.close()


def test_no_home_corrections_with_the_vision_estimator(lockstep: tuple[Emulator, MavClient]) -> None:
    emu, c = lockstep
    fly_to_hover(emu, c)
    stream(emu, c, 20.0)
    gp, lp = c.of_type("GLOBAL_POSITION_INT")[-1], c.of_type("LOCAL_POSITION_NED")[-1]
    assert abs(gp.relative_alt / 1000.0 + lp.z) < 0.05


def test_ground_truth_on_request_as_hil_state_quaternion(lockstep: tuple[Emulator, MavClient]) -> None:
    """PX4 SIH's truth message (SITL README, Ground truth): not streamed unless asked."""
    emu, c = lockstep
    stream(emu, c, 0.5)
    assert not c.of_type("HIL_STATE_QUATERNION")
    c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 40_000)
    stream(emu, c, 1.0)
    hil = c.of_type("HIL_STATE_QUATERNION")
    assert len(hil) == pytest.approx(25, abs=1)
    n, e = emu.global_to_local(hil[-1].lat / 1e7, hil[-1].lon / 1e7)
    assert (n, e) == pytest.approx(emu.truth_local()[:2], abs=0.02)
    assert not c.of_type("SIM_STATE")  # that one is ArduPilot SITL's


def test_arming_waits_for_the_estimate(hallway: Map) -> None:
    emu = Emulator(EmulatorConfig(map=hallway, warmup_s=2.0), listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        stream(emu, c, 0.5)
        assert not c.of_type("LOCAL_POSITION_NED")
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        stream(emu, c, 0.05)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM) == [M.MAV_RESULT_TEMPORARILY_REJECTED]
        stream(emu, c, 2.0)
        assert c.of_type("LOCAL_POSITION_NED")
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        stream(emu, c, 0.05)
        assert acks(c, M.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == M.MAV_RESULT_ACCEPTED
    finally:
        c.close()
        emu.close()
