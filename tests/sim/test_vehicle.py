"""Physics of sim.vehicle: inner loop, limits, yaw, fixed altitude, contact, crash, records."""

from __future__ import annotations

import math

import pytest

from companion.maps import Map
from sim.vehicle import GROUND_TRUTH_FIELDS, Setpoint, Vehicle, VehicleParams

DT = 0.005


def free(params: VehicleParams | None = None, airborne: bool = True) -> Vehicle:
    return Vehicle(None, 0.25, params=params, start=(0.0, 0.0, -1.5), airborne=airborne)


def run(v: Vehicle, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        v.step(DT)


def test_velocity_loop_is_first_order_with_the_time_constant() -> None:
    v = free()
    tau = v.params.vel_tau_xy
    v.set_setpoint(Setpoint.velocity_ned(1.0, 0.0))
    k = round(tau / DT)
    run(v, k * DT)
    # semi-implicit Euler of dv/dt = (1 - v) / tau, exactly
    assert v.vn == pytest.approx(1.0 - (1.0 - DT / tau) ** k, rel=1e-9)
    assert v.vn == pytest.approx(1.0 - math.exp(-1.0), abs=0.01)
    assert v.ve == 0.0
    assert v.d == pytest.approx(-1.5)


def test_acceleration_and_velocity_limits() -> None:
    p = VehicleParams(max_acc_xy=2.0, max_vel_xy=3.0)
    v = free(p)
    v.set_setpoint(Setpoint.velocity_ned(0.0, 10.0))
    run(v, 0.5)
    assert v.ve == pytest.approx(1.0, abs=1e-9)  # 2 m/s^2 for 0.5 s
    run(v, 20.0)
    assert v.ve == pytest.approx(3.0, abs=1e-6)  # clamped to max_vel_xy
    v.set_setpoint(Setpoint.velocity_ned(0.0, 0.0, -10.0))
    run(v, 5.0)
    assert v.vd == pytest.approx(-p.max_vel_up, abs=1e-6)


def test_position_setpoint_converges_and_yaw_tracks() -> None:
    v = free()
    v.set_setpoint(Setpoint.hold(2.0, -1.0, -2.0, math.radians(90)))
    run(v, 20.0)
    assert (v.n, v.e, v.d) == pytest.approx((2.0, -1.0, -2.0), abs=1e-3)
    assert v.yaw == pytest.approx(math.radians(90), abs=1e-3)


def test_yaw_rate_setpoint_is_rate_limited_and_wraps() -> None:
    v = free(VehicleParams(max_yaw_rate=1.0))
    v.set_setpoint(Setpoint(velocity=(0.0, 0.0, 0.0), yaw_rate=5.0))
    run(v, 1.0)
    assert v.yaw_rate == pytest.approx(1.0)
    assert v.yaw == pytest.approx(1.0, abs=1e-9)
    run(v, 3.0)
    assert -math.pi <= v.yaw < math.pi
    assert v.yaw == pytest.approx(4.0 - 2 * math.pi, abs=1e-9)


def test_acceleration_only_setpoint_is_flown_open_loop() -> None:
    v = free()
    v.set_setpoint(Setpoint(acceleration=(1.0, 0.0, math.nan)))
    run(v, 1.0)
    assert v.vn == pytest.approx(1.0, abs=1e-9)


def test_fixed_altitude_ignores_vertical_setpoints() -> None:
    v = free(VehicleParams(fixed_altitude=1.5))
    v.set_setpoint(Setpoint.velocity_ned(0.5, 0.0, 1.0))
    run(v, 3.0)
    assert v.d == pytest.approx(-1.5, abs=1e-9)
    assert v.vn > 0.4


def test_disarmed_in_air_falls_to_the_ground_and_stays() -> None:
    v = free()
    v.disarm()
    run(v, 1.0)
    assert v.on_ground and v.d == 0.0 and v.vd == 0.0
    v.set_setpoint(Setpoint.velocity_ned(0.0, 0.0, -2.0))
    run(v, 1.0)
    assert v.d == 0.0


def _hallway(hallway: Map, **kw: float) -> Vehicle:
    return Vehicle.from_map(hallway, params=VehicleParams(**kw), airborne=True, fixed_altitude=True)


def test_light_contact_stops_at_the_wall_and_counts_contact_time(hallway: Map) -> None:
    # West lane: the west divider's west face is at east = 2.0; radius 0.25 -> centre stops at 1.75
    v = _hallway(hallway)
    v.set_setpoint(Setpoint.velocity_ned(0.0, 0.5))
    run(v, 4.0)
    assert not v.crashed and v.armed
    assert v.in_contact
    assert v.e == pytest.approx(1.75, abs=1e-9)
    assert v.n == pytest.approx(1.0, abs=1e-9)
    assert v.ve == pytest.approx(0.0, abs=1e-12)
    gt = v.ground_truth
    contact = gt.column("in_contact")
    t = gt.column("t")
    first = t[contact > 0][0]
    assert v.contact_time == pytest.approx(v.t - first + gt.interval, abs=2 * gt.interval)
    assert v.contact_events == 1
    assert gt.column("clearance")[-1] == pytest.approx(0.0, abs=1e-9)


def test_sliding_along_the_wall_keeps_the_tangential_velocity(hallway: Map) -> None:
    v = _hallway(hallway)
    v.set_setpoint(Setpoint.velocity_ned(0.5, 0.3))
    run(v, 6.0)
    assert not v.crashed
    assert v.in_contact
    assert v.e == pytest.approx(1.75, abs=1e-9)
    assert v.vn == pytest.approx(0.5, abs=0.01)
    assert v.n > 3.0


def test_hard_hit_is_a_crash_at_the_wall_and_the_vehicle_stays_down(hallway: Map) -> None:
    v = _hallway(hallway)
    v.set_setpoint(Setpoint.velocity_ned(0.0, 3.0))
    run(v, 2.0)
    assert v.crashed and not v.armed
    crash = v.crash
    assert crash is not None
    assert crash.obstacle == "rectangle west_divider"
    assert crash.impact_speed > v.params.crash_speed
    assert crash.position[0] == pytest.approx(1.0, abs=1e-9)
    assert 1.75 - 0.05 < crash.position[1] <= 1.75 + 1e-9
    run(v, 2.0)
    assert v.on_ground and v.d == 0.0
    assert v.e == pytest.approx(1.75, abs=1e-9)
    v.arm()
    v.set_setpoint(Setpoint.velocity_ned(0.0, 0.0, -1.0))
    run(v, 1.0)
    assert not v.armed and v.on_ground
    assert v.ground_truth.column("crashed")[-1] == 1.0


@pytest.mark.parametrize(("threshold", "crashes"), [(0.3, True), (1.0, False)])
def test_crash_threshold_is_a_parameter(hallway: Map, threshold: float, crashes: bool) -> None:
    v = _hallway(hallway, crash_speed=threshold)
    v.set_setpoint(Setpoint.velocity_ned(0.0, 0.6))
    run(v, 4.0)
    assert v.crashed is crashes
    assert v.e == pytest.approx(1.75, abs=1e-9)
    if not crashes:
        assert v.in_contact and v.contact_time > 0.5


def test_corner_contact_is_resolved_against_both_walls(hallway: Map) -> None:
    # south-west corner: boundary walls at north = 0 and east = 0
    v = _hallway(hallway)
    v.set_setpoint(Setpoint.velocity_ned(-0.5, -0.5))
    run(v, 5.0)
    assert not v.crashed
    assert (v.n, v.e) == pytest.approx((0.25, 0.25), abs=1e-6)


def test_ground_truth_rate_fields_and_setpoint_flags(hallway: Map) -> None:
    v = Vehicle.from_map(hallway, airborne=True, record_interval=0.05)
    for i in range(400):  # 2 s; a setpoint every 20 steps (10 Hz)
        if i % 20 == 0:
            v.set_setpoint(Setpoint.velocity_ned(0.2, 0.0))
        v.step(DT)
    arr = v.ground_truth.as_array()
    assert arr.shape == (41, len(GROUND_TRUTH_FIELDS))  # t = 0, 0.05, ..., 2.0
    gaps = arr[1:, 0] - arr[:-1, 0]
    assert gaps == pytest.approx([0.05] * len(gaps), abs=1e-9)  # 20 Hz
    assert v.ground_truth.column("setpoints")[-1] == 20
    assert v.ground_truth.column("setpoint_fresh").sum() == 20
    assert v.ground_truth.column("sp_v_north")[-1] == pytest.approx(0.2)


def test_ground_truth_csv(tmp_path: object, hallway: Map) -> None:
    from pathlib import Path

    v = Vehicle.from_map(hallway, airborne=True)
    run(v, 0.2)
    path = Path(str(tmp_path)) / "gt.csv"
    v.ground_truth.to_csv(str(path))
    lines = path.read_text().splitlines()
    assert lines[0].split(",") == list(GROUND_TRUTH_FIELDS)
    assert len(lines) == 1 + len(v.ground_truth.rows) == 12


def test_stepping_is_deterministic(hallway: Map) -> None:
    def fly() -> list[tuple[float, ...]]:
        v = _hallway(hallway)
        for i in range(1000):
            v.set_setpoint(Setpoint.velocity_ned(math.sin(i * 0.01), 0.8 * math.cos(i * 0.013)))
            v.step(DT)
        return v.ground_truth.rows

    assert fly() == fly()


def test_reset_returns_to_the_start(hallway: Map) -> None:
    v = _hallway(hallway)
    v.set_setpoint(Setpoint.velocity_ned(0.0, 3.0))
    run(v, 2.0)
    assert v.crashed
    v.reset()
    assert not v.crashed and v.armed
    assert (v.n, v.e, v.d) == pytest.approx((1.0, 1.0, -1.5))
    assert len(v.ground_truth.rows) == 1 and v.ground_truth.rows[0][0] == 0.0


def test_bad_parameters_raise_emulator_errors() -> None:
    from companion.errors import EmulatorError

    with pytest.raises(EmulatorError, match="crash_speed"):
        VehicleParams(crash_speed=-1.0)
    with pytest.raises(EmulatorError, match="record_interval"):
        Vehicle(None, 0.25, record_interval=0.1)


def test_new_params_take_effect_in_the_compiled_step() -> None:
    """The step runs on a packed copy of the parameters: assigning new ones must reach it."""
    from dataclasses import replace

    v = free()
    v.set_setpoint(Setpoint.velocity_ned(0.0, 10.0))
    run(v, 20.0)
    assert v.ve == pytest.approx(10.0, abs=1e-3)
    v.params = replace(v.params, max_vel_xy=2.0)
    run(v, 20.0)
    assert v.ve == pytest.approx(2.0, abs=1e-3)


def test_state_attributes_are_plain_values_and_kinematics_agrees(hallway: Map) -> None:
    v = Vehicle.from_map(hallway, airborne=True)
    v.set_setpoint(Setpoint.velocity_ned(0.4, 0.3))
    run(v, 1.0)
    assert type(v.n) is float and type(v.armed) is bool and type(v.contact_events) is int
    assert v.kinematics() == (v.n, v.e, v.d, v.vn, v.ve, v.vd)
    state = v.state()
    assert state.position == (v.n, v.e, v.d) and state.time == pytest.approx(1.0)
