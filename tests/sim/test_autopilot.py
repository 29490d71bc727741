"""PX4-like mode logic of sim.autopilot, in lockstep on simulated time (no network)."""

from __future__ import annotations

import math

import pytest

from companion.maps import Map
from sim.autopilot import Autopilot, CommandResult, Mode, Params
from sim.errors import EmulatorConfigError
from sim.vehicle import Setpoint, Vehicle

DT = 0.005


def make(hallway: Map, **params: float) -> Autopilot:
    overrides = {"MIS_TAKEOFF_ALT": hallway.altitude_m, **params}
    return Autopilot(Vehicle.from_map(hallway), Params(overrides))


def run(ap: Autopilot, seconds: float, setpoint: Setpoint | None = None, every: int = 10) -> None:
    for i in range(round(seconds / DT)):
        if setpoint is not None and i % every == 0:
            ap.offboard_setpoint(setpoint)
        ap.step(DT)


def texts(ap: Autopilot) -> list[str]:
    return [e.text for e in ap.pop_events()]


def hover(ap: Autopilot) -> None:
    assert ap.arm().result == CommandResult.ACCEPTED
    assert ap.takeoff(None).result == CommandResult.ACCEPTED
    assert ap.mode == Mode.AUTO_TAKEOFF
    run(ap, 5.0)
    assert ap.mode == Mode.AUTO_LOITER
    assert ap.vehicle.d == pytest.approx(-1.5, abs=0.05)
    assert "Takeoff detected" in texts(ap)


def test_mode_encoding_matches_px4() -> None:
    assert Mode.AUTO_LOITER == 0x03040000
    assert Mode.OFFBOARD == 0x00060000
    assert Mode.from_main_sub(4, 3) == Mode.AUTO_LOITER
    assert Mode.from_main_sub(4, 0) == Mode.AUTO_LOITER
    assert Mode.from_main_sub(6, 0) == Mode.OFFBOARD
    assert Mode.from_main_sub(99, 0) is None


def test_arm_takeoff_hold_land_and_auto_disarm(hallway: Map) -> None:
    ap = make(hallway)
    hover(ap)
    assert ap.landed_state() == 2
    assert ap.land().result == CommandResult.ACCEPTED
    assert ap.landed_state() == 4
    run(ap, 4.0)
    assert ap.vehicle.on_ground
    assert "Landing detected" in texts(ap)
    run(ap, ap.params["COM_DISARM_LAND"] + 0.1)
    assert not ap.vehicle.armed
    assert "Disarmed by landing" in texts(ap)


def test_takeoff_refused_when_disarmed_and_disarm_refused_in_air(hallway: Map) -> None:
    ap = make(hallway)
    out = ap.takeoff(None)
    assert out.result == CommandResult.TEMPORARILY_REJECTED and "arm first" in out.text
    hover(ap)
    out = ap.disarm()
    assert out.result == CommandResult.TEMPORARILY_REJECTED and "not landed" in out.text
    assert ap.vehicle.armed
    assert ap.disarm(force=True).result == CommandResult.ACCEPTED
    assert not ap.vehicle.armed


def test_preflight_auto_disarm(hallway: Map) -> None:
    ap = make(hallway, COM_DISARM_PRFLT=1.0)
    ap.arm()
    run(ap, 1.1)
    assert not ap.vehicle.armed
    assert "Disarmed by auto preflight disarming" in texts(ap)


def test_modes_needing_rc_are_refused(hallway: Map) -> None:
    ap = make(hallway)
    out = ap.set_mode(Mode.POSCTL)
    assert out.result == CommandResult.TEMPORARILY_REJECTED
    assert out.text == "Switching to Position is currently not available"
    assert ap.mode == Mode.AUTO_LOITER


def test_offboard_refused_without_setpoint_stream(hallway: Map) -> None:
    ap = make(hallway)
    hover(ap)
    out = ap.set_mode(Mode.OFFBOARD)
    assert out.result == CommandResult.TEMPORARILY_REJECTED
    assert "Switching to Offboard is currently not available" in texts(ap)
    # one setpoint is not a stream
    # PX4 has no rate rule: the signal is "last setpoint younger than COM_OF_LOSS_T" (facts 6.2)
    ap.offboard_setpoint(Setpoint.velocity_ned(0.5, 0.0))
    run(ap, ap.params["COM_OF_LOSS_T"] + 0.01)
    assert ap.set_mode(Mode.OFFBOARD).result == CommandResult.TEMPORARILY_REJECTED
    assert ap.mode == Mode.AUTO_LOITER
    ap.offboard_setpoint(Setpoint.velocity_ned(0.5, 0.0))
    run(ap, 0.1)
    assert ap.set_mode(Mode.OFFBOARD).result == CommandResult.ACCEPTED


def test_offboard_flies_the_stream_then_failsafe_hold_after_timeout(hallway: Map) -> None:
    ap = make(hallway, COM_OBL_RC_ACT=5)  # Hold (PX4's default is Return, see test_px4.py)
    hover(ap)
    sp = Setpoint.velocity_ned(1.0, 0.0)
    run(ap, 0.5, sp)  # 20 Hz
    assert ap.set_mode(Mode.OFFBOARD).result == CommandResult.ACCEPTED
    run(ap, 2.0, sp)
    v = ap.vehicle
    assert v.vn == pytest.approx(1.0, abs=0.05)
    texts(ap)
    last = ap.time
    ap.offboard_setpoint(sp)
    steps_to_failsafe = 0
    while ap.mode == Mode.OFFBOARD:
        ap.step(DT)
        steps_to_failsafe += 1
        assert steps_to_failsafe < 1000
    elapsed = ap.time - last
    timeout = ap.params["COM_OF_LOSS_T"]
    assert timeout < elapsed <= timeout + DT + 1e-9
    assert ap.mode == Mode.AUTO_LOITER and ap.failsafe
    events = texts(ap)
    assert events[0] == "Failsafe activated"
    at_failsafe = (v.n, v.e)
    run(ap, 8.0)
    assert math.hypot(v.vn, v.ve) < 0.02  # holding
    assert math.dist((v.n, v.e), at_failsafe) < 1.0


@pytest.mark.parametrize(("action", "mode"), [(4, Mode.AUTO_LAND), (3, Mode.AUTO_RTL)])
def test_offboard_loss_action_is_a_parameter(hallway: Map, action: int, mode: Mode) -> None:
    ap = make(hallway, COM_OBL_RC_ACT=action, COM_OF_LOSS_T=0.5)
    hover(ap)
    sp = Setpoint.velocity_ned(0.5, 0.0)
    run(ap, 0.5, sp)
    assert ap.set_mode(Mode.OFFBOARD).result == CommandResult.ACCEPTED
    run(ap, 2.0, sp)
    run(ap, 0.5 + 2 * DT)
    assert ap.mode == mode
    run(ap, 15.0)
    assert ap.vehicle.on_ground
    if mode == Mode.AUTO_RTL:  # home is local (0, 0): where the vehicle booted
        assert ap.truth_local()[:2] == pytest.approx(ap.home[:2], abs=0.35)


def test_arming_denied_after_crash_until_reboot(hallway: Map) -> None:
    ap = Autopilot(Vehicle.from_map(hallway, airborne=True, fixed_altitude=True))
    sp = Setpoint.velocity_ned(0.0, 3.0)
    run(ap, 0.5, sp)
    ap.set_mode(Mode.OFFBOARD)
    run(ap, 2.0, sp)
    assert ap.vehicle.crashed
    assert any(t.startswith("Crash detected") for t in texts(ap))
    out = ap.arm()
    assert out.result == CommandResult.TEMPORARILY_REJECTED and "crashed" in out.text
    assert not ap.vehicle.armed
    ap.reboot()
    assert not ap.vehicle.crashed


def test_params_validate() -> None:
    p = Params()
    assert p["COM_OF_LOSS_T"] == 1.0 and p["COM_OBL_RC_ACT"] == 0 and p["NAV_RCL_ACT"] == 2  # PX4's defaults
    with pytest.raises(EmulatorConfigError):
        p.set("COM_OBL_RC_ACT", 8)
    with pytest.raises(EmulatorConfigError):
        p.set("NAV_RCL_ACT", 4)
    with pytest.raises(EmulatorConfigError):
        p.set("COM_OF_LOSS_T", -1)
    with pytest.raises(EmulatorConfigError):
        p.set("NOPE", 1)
    spec = p.specs["COM_OBL_RC_ACT"]
    assert Params.decode_wire(spec, Params.encode_wire(spec, 4)) == 4
    assert Params.decode_wire(spec, 4.0) == 4  # a plain cast is understood too


def test_vehicle_params_follow_px4_params(hallway: Map) -> None:
    ap = make(hallway)
    ap.params.set("MPC_XY_VEL_P_ACC", 4.0)
    ap.params.set("SIM_CRASH_SPD", 2.5)
    assert ap.vehicle.params.vel_tau_xy == pytest.approx(0.25)
    assert ap.vehicle.params.crash_speed == 2.5


def test_custom_vehicle_params_survive_the_autopilot(hallway: Map) -> None:
    from sim.emulator import Emulator, EmulatorConfig
    from sim.vehicle import VehicleParams

    vp = VehicleParams(max_vel_xy=3.0, crash_speed=0.5, vel_tau_xy=0.2)
    ap = Autopilot(Vehicle.from_map(hallway, params=vp))
    assert ap.vehicle.params.max_vel_xy == 3.0 and ap.vehicle.params.crash_speed == 0.5
    assert ap.vehicle.params.vel_tau_xy == pytest.approx(0.2)
    assert ap.params["MPC_XY_VEL_MAX"] == 3.0 and ap.params["SIM_CRASH_SPD"] == 0.5
    emu = Emulator(EmulatorConfig(map=hallway, vehicle_params=vp, params={"SIM_CRASH_SPD": 2.0}))
    assert emu.params["MPC_XY_VEL_MAX"] == 3.0 and emu.vehicle.params.max_vel_xy == 3.0
    assert emu.vehicle.params.crash_speed == 2.0  # explicit PX4 parameters win
    assert emu.params["MIS_TAKEOFF_ALT"] == hallway.altitude_m
    emu.close()
