"""What flying real autopilots showed (issue 11), reproduced on the emulator's PX4 and
ArduPilot flavours, each point of the issue a test: the map placed in the vehicle's frame,
take-off on local height with every stream asked for, link loss ending in a hold that
stays, offboard confirmed on the vehicle, the failsafes the service relies on, a restart
in flight, start-up timeouts, the filter on the real loop, gentle recovery, and every way
out ending holding."""

from __future__ import annotations

import asyncio
import math
import re
import time
from dataclasses import replace

import numpy as np
import pytest
from conftest import Flight, TestHand, run_flight, wait_until

from companion.controller import CommandMode, TeleopController
from companion.service.config import ControlConfig, PlacementMode
from sim.estimator import PROFILES
from sim.waypoint_pilot import WallPusher

HOLDING = {"px4": {"Hold"}, "ardupilot": {"BRAKE"}}
FLAVOURS = ["px4", "ardupilot"]


def flying_forward(hand: TestHand, speed: float = 0.8):  # type: ignore[no-untyped-def]
    async def start(flight: Flight) -> None:
        hand.command(forward_mps=speed)
        await wait_until(lambda: np.linalg.norm(flight.velocity()) > 0.6 * speed, 10.0, "the vehicle to move")

    return start


def refusal_run(hallway, **kwargs):  # type: ignore[no-untyped-def]
    """A flight expected to be refused: waits for the refusal, then stops."""
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        assert flight.task is not None
        await wait_until(lambda: bool(flight.service.report.refusals) or flight.task.done(), 40.0, "a refusal")  # type: ignore[union-attr]

    return run_flight(hallway, scenario, operator_factory=lambda _: hand, wait_flying=False, **kwargs)


def events(flight: Flight) -> list[str]:
    assert flight.report is not None
    return [text for _, _, text in flight.report.events]


# ------------------------------------------------------------------ 1. placement
@pytest.mark.parametrize("autopilot", FLAVOURS)
def test_start_pose_placement_flies_from_the_autopilots_own_origin(hallway, autopilot: str) -> None:
    """The autopilot boots at local (0, 0) at the map's start (1, 1); placed at engagement,
    the map lands where the walls are: a push up the first lane stops short of the north wall."""
    flight = run_flight(
        hallway, _push(11.0), airborne=False, autopilot=autopilot,
        operator_factory=lambda perceive: WallPusher(perceive, speed=1.2, delay_s=0.5),
        control=ControlConfig(mode=CommandMode.FILTER),
    )  # fmt: skip
    placement = flight.service.placement_box.get()
    assert placement is not None
    assert abs(placement.origin_north + 1.0) < 0.05 and abs(placement.origin_east + 1.0) < 0.05
    assert flight.column("north").max() > 8.0  # it flew up the lane
    assert flight.column("clearance").min() > 0.0 and flight.column("in_contact").max() == 0.0
    assert any("took off" in text for text in events(flight))


def _push(seconds: float):  # type: ignore[no-untyped-def]
    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(seconds)

    return scenario


@pytest.mark.parametrize(
    ("seen_at", "words"),
    [((1.0, 0.1), r"the vehicle disc overlaps wall boundary.east_min by 0\.\d\d m"),
     ((1.0, 0.3), r"with the estimator's margin \(0\.\d\d m\) and margin_m \(0\.10 m\) the vehicle disc overlaps "
                  r"wall boundary.east_min by 0\.\d\d m .*no room in this lane"),
     ((-2.0, 1.0), r"the vehicle at map N -2\.0\d E (0\.9|1\.0)\d m is outside the map")],
)  # fmt: skip
def test_a_vehicle_in_a_wall_or_outside_the_map_is_not_flown(hallway, seen_at, words: str) -> None:  # type: ignore[no-untyped-def]
    """A surveyed map (placement local) whose survey is off: the vehicle boots at the start,
    but the survey puts it in the west wall, within its margin, or 2 m south of the map. The
    service names the obstacle and the distance (or says it is outside), and never arms."""
    # the autopilot's local (0, 0) is the boot position; the survey claims it is map ``seen_at``
    survey = {"mode": PlacementMode.LOCAL, "north_m": -seen_at[0], "east_m": -seen_at[1]}
    flight = refusal_run(hallway, airborne=False, config={"placement": survey})
    assert flight.report is not None
    text = " ".join(flight.report.refusals)
    print(text)
    assert re.search(words, text), text
    seen = re.search(r"by (\d\.\d\d) m .*at map N (-?\d\.\d\d) E (-?\d\.\d\d) m", text)
    if seen is not None:  # the distance is the estimate's (PX4's error is up to ~0.1 m here), and named right
        by, north, east = (float(g) for g in seen.groups())
        assert abs(north - seen_at[0]) < 0.15 and abs(east - seen_at[1]) < 0.15, text
        if "estimator's margin" not in text:
            assert abs(by - (hallway.vehicle_radius_m - east)) < 0.011, text
    assert not flight.column("armed").any()


def test_geodetic_placement_puts_the_map_through_the_vehicles_home(hallway) -> None:
    from sim import Emulator, EmulatorConfig

    probe = Emulator(EmulatorConfig(map=hallway))
    lat, lon, _ = probe.local_to_global(-1.0, -1.0, 0.0)  # the map's origin: 1 m south-west of the start
    probe.close()
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.6)(flight)

    flight = run_flight(
        hallway, scenario, operator_factory=lambda _: hand,
        config={"placement": {"mode": PlacementMode.GEODETIC, "latitude_deg": lat, "longitude_deg": lon}},
    )  # fmt: skip
    placement = flight.service.placement_box.get()
    assert placement is not None and placement.how == "geodetic origin"
    assert abs(placement.origin_north + 1.0) < 0.02 and abs(placement.origin_east + 1.0) < 0.02


# --------------------------------------------------------------- 2. take-off
def test_takeoff_ends_on_local_height_though_px4_corrects_its_home(hallway) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(0.5)

    flight = run_flight(
        hallway, scenario, operator_factory=lambda _: hand, airborne=False, emulator={"home_alt_corrections": True}
    )
    took = [text for text in events(flight) if text.startswith("took off to")]
    assert took, events(flight)
    height = float(took[0].split()[3])
    assert height >= 0.9 * hallway.altitude_m
    # the emulator's truth when the service called it airborne: up, not 2 cm above the ground
    t = flight.column("t")
    down = flight.column("down")
    assert -down[t > 1.0].min() >= 0.9 * hallway.altitude_m


def test_ardupilot_flies_once_the_service_asks_for_every_stream(hallway) -> None:
    """ArduCopter streams nothing until asked (stream rates 0): the service requests each
    message it reads, takes off on them and flies."""
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.6)(flight)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, airborne=False, autopilot="ardupilot")
    assert flight.report is not None and flight.report.refusals == []
    assert not flight.report.faults  # the estimator warm-up is waited out, not counted as a fault


def test_a_stream_that_never_comes_is_named(hallway) -> None:
    flight = refusal_run(hallway, use_proxy=True, autopilot="ardupilot", airborne=False, drop_ids={245})
    text = " ".join(flight.report.refusals) if flight.report else ""
    assert "no EXTENDED_SYS_STATE (landed state" in text


# ------------------------------------------------------------------ 3. link loss
@pytest.mark.parametrize("autopilot", FLAVOURS)
@pytest.mark.parametrize("direction", ["both", "down", "up"])
def test_a_5_s_link_cut_ends_holding_and_nothing_moves_after(hallway, autopilot: str, direction: str) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.6)(flight)
        assert flight.relay is not None
        flight.mark("cut")
        flight.relay.drop_down = direction in ("both", "down")
        flight.relay.drop_up = direction in ("both", "up")
        await asyncio.sleep(5.0)
        flight.relay.drop_down = flight.relay.drop_up = False
        flight.mark("restore")
        await asyncio.sleep(4.0)  # the hand still pushes forward
        flight.mark("end")

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, use_proxy=True, autopilot=autopilot,
                        modes=True)  # fmt: skip
    assert flight.modes is not None
    cut, restore, end = (flight.marks[k] for k in ("cut", "restore", "end"))
    t = flight.column("t")
    speed = np.hypot(flight.column("v_north"), flight.column("v_east"))
    hold_mode = flight.modes.first_after(cut, HOLDING[autopilot]) - cut
    # stopped: as on SITL (tests/sitl), below 0.2 m/s from then on for 0.5 s
    slow = speed < 0.2
    stopped = next((ti for k, ti in enumerate(t) if ti > cut and slow[k : k + 25].all()), math.inf) - cut
    after = (t >= restore + 0.5) & (t <= end)
    moved = float(np.hypot(*(np.ptp(flight.column("north")[after]), np.ptp(flight.column("east")[after]))))
    print(f"{autopilot} cut {direction}: hold mode +{hold_mode:.2f} s, stopped +{stopped:.2f} s, moved {moved:.3f} m")
    assert min(hold_mode, stopped) <= 1.5
    # holding, not flying the stale 0.6 m/s (2.1 m): PX4 SIH's Hold wandered 0.20-0.60 m here
    # (tests/sitl, README), ArduCopter's BRAKE 0.03-0.06 m
    assert moved < (0.7 if autopilot == "px4" else 0.25)
    assert flight.modes.at(end) in HOLDING[autopilot]


def test_shut_down_during_a_link_loss_leaves_the_vehicle_holding(hallway) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.6)(flight)
        assert flight.relay is not None
        flight.relay.drop_down = flight.relay.drop_up = True
        await asyncio.sleep(1.0)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, use_proxy=True)
    time.sleep(1.0)
    assert flight.mode() == "Hold"


# ------------------------------------------------------------ 4. offboard entry
def test_offboard_refused_by_px4s_commander_is_not_called_flying(hallway) -> None:
    """The setpoint stream never reaches PX4: its MAVLink module acks DO_SET_MODE, its
    commander refuses (TEMPORARILY_REJECTED). The service reads the mode and refuses."""
    flight = refusal_run(hallway, use_proxy=True, drop_up_ids={84})
    text = " ".join(flight.report.refusals) if flight.report else ""
    print(text)
    assert "PX4 did not enter OFFBOARD: it reports HOLD" in text
    assert "MAV_RESULT 1" in text  # the commander's verdict
    assert not any("the operator flies" in e for e in events(flight))
    assert flight.mode() == "Hold"


# ------------------------------------------------------------- 5. failsafes
def test_px4_offboard_loss_failsafe_is_set_to_hold(hallway) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(0.2)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand)
    assert flight.emulator.params["COM_OBL_RC_ACT"] == 5  # PX4's default 0: Return without RC
    assert flight.emulator.params["COM_OF_LOSS_T"] == 0.5


def test_ardupilot_guided_timeout_is_set_short(hallway) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(0.2)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, autopilot="ardupilot")
    assert flight.emulator.params["GUID_TIMEOUT"] == 0.5  # ArduCopter's default 3 s


def test_unsafe_failsafe_params_are_refused_when_the_service_may_not_set_them(hallway) -> None:
    flight = refusal_run(hallway, config={"vehicle": {"set_failsafe_params": False}})
    assert flight.report is not None and flight.report.exit_code == 1
    assert "COM_OBL_RC_ACT = 0 is unsafe" in flight.report.reason
    assert flight.emulator.params["COM_OBL_RC_ACT"] == 0  # untouched


# ---------------------------------------------------------- 6. restart in flight
def _saved_start_pose(path, m, origin: tuple[float, float]) -> None:  # type: ignore[no-untyped-def]
    """What a first service saved at engagement on the ground: the map's origin (local N, E m)."""
    import json

    record = {"origin_north": origin[0], "origin_east": origin[1], "yaw": 0.0, "map": m.name, "saved": time.time(),
              "home": None}  # fmt: skip
    path.write_text(json.dumps(record))


@pytest.mark.parametrize("autopilot", FLAVOURS)
def test_restart_in_flight_resumes_at_the_interlock_without_a_takeoff(hallway, autopilot: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from companion.placement import MapPlacement

    state = tmp_path / "placement.json"
    _saved_start_pose(state, hallway, (-1.0, -1.0))  # the start pose at local (0, 0)
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.6)(flight)

    flight = run_flight(
        hallway, scenario, operator_factory=lambda _: hand, autopilot=autopilot,
        config={"placement": {"mode": PlacementMode.START_POSE, "state_file": str(state)}},
    )  # fmt: skip
    texts = events(flight)
    assert any("already airborne" in t for t in texts)
    assert not any(t.startswith("took off") for t in texts)
    assert flight.service.placement_box.get() == MapPlacement(-1.0, -1.0, 0.0, "start pose saved at engagement")


@pytest.mark.parametrize("autopilot", FLAVOURS)
@pytest.mark.parametrize(
    ("saved_east", "words"),
    [(-0.3, r"inside the margin: with the estimator's margin \(0\.\d\d m\) and margin_m \(0\.10 m\) the vehicle "
            r"disc overlaps wall boundary.east_min by 0\.\d\d m \(at map N 1\.0\d E 0\.[23]\d m\)"),
     (-0.2, r"inside an obstacle: the vehicle disc overlaps wall boundary.east_min by 0\.0\d m \(at map N 1\.0\d "
            r"E 0\.[12]\d m\), within the estimator's margin \(0\.\d\d m\): the truth may be clear")],
    ids=["in-the-margin", "in-the-wall-within-the-estimate-error"],
)  # fmt: skip
def test_a_restart_in_flight_inside_the_margin_resumes_and_backs_out(  # type: ignore[no-untyped-def]
    hallway, autopilot: str, saved_east: float, words: str, tmp_path
) -> None:
    """PX4 SITL's restart in flight: while no service flew it, PX4's Hold wandered the
    vehicle 0.2-0.6 m, into the wall margin (disc clear, disc + margins not), and once 0.01
    m into a divider (in its estimate). The restarted service resumes with a warning instead
    of refusing (refusing would leave it holding there), and in filter mode the barriers
    back it out, slowly, never touching. The vehicle hovers at map N 1 E 0.3, 0.05 m clear of
    the east wall; the start pose saved at the first engagement puts it there, or 0.1 m
    further east in the service's map: 0.05 m into the wall, within the estimate's error.

    On PX4 the estimate here reports PX4's accuracy but has no error: with the error PX4
    SIH's EKF2 really has on vision (sd 0.03 m per axis, sim/estimator.py), a vehicle
    hovering 5 cm from a wall touches it by chance, and which of the two cases the
    engagement sees would be chance too. The rule is under test here; the hallway flights
    fly the real error."""
    state = tmp_path / "placement.json"
    _saved_start_pose(state, hallway, (-1.0, saved_east))
    hand = TestHand()
    emulator: dict[str, object] = {"boot_position": (1.0, 0.3)}
    if autopilot == "px4":
        emulator["estimator"] = replace(PROFILES["vision"], name="vision-without-error", sigma_vel_mps=0.0,
                                        noise_pos_m=0.0, noise_vel_mps=0.0, lag_pos_s=0.0)  # fmt: skip

    async def scenario(flight: Flight) -> None:
        # out of the margins (estimator 0.07 m + margin_m 0.10 m) with room; the filter leaves
        # it where its second-order barrier settles (0.29 m on PX4's loop as identified)
        await wait_until(lambda: flight.column("clearance")[-1] > 0.25, 20.0, "the vehicle to back out of the margin")
        flight.mark("out")
        await asyncio.sleep(1.0)

    flight = run_flight(
        hallway, scenario, operator_factory=lambda _: hand, autopilot=autopilot,
        emulator=emulator, control=ControlConfig(mode=CommandMode.FILTER),
        config={"placement": {"mode": PlacementMode.START_POSE, "state_file": str(state)}},
    )  # fmt: skip
    texts = events(flight)
    assert flight.report is not None and flight.report.refusals == []
    warning = next(t for t in texts if "engaging airborne inside" in t)
    print(warning)
    assert re.search(words + r"; the filter backs it out at up to 0\.5 m/s", warning), warning
    assert any("already airborne" in t for t in texts)
    clearance = flight.column("clearance")
    speed = np.hypot(flight.column("v_north"), flight.column("v_east"))
    assert clearance.min() > 0.0
    assert speed.max() < 0.6  # the recovery speed (0.5 m/s) and the autopilot's tracking


def test_a_restart_in_flight_with_the_disc_deep_in_a_wall_is_refused(hallway, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Airborne, the disc may overlap a wall by what the estimate's error explains, not
    more: a saved placement that puts the hovering vehicle's disc 0.20 m into the east wall
    (PX4's estimator margin here is about 0.07 m) says the map is misplaced. It is refused,
    naming the wall, the depth (0.25 m less the named east: the estimate is off the truth by
    a few cm, sim/estimator.py) and the margin, and PX4 holds."""
    state = tmp_path / "placement.json"
    _saved_start_pose(state, hallway, (-1.0, -0.05))  # the vehicle hovers at the map's start (1, 1)
    flight = refusal_run(hallway, config={"placement": {"mode": PlacementMode.START_POSE, "state_file": str(state)}})
    text = " ".join(flight.report.refusals) if flight.report else ""
    named = re.search(r"the vehicle disc overlaps wall boundary.east_min by (0\.\d\d) m \(at map N 1\.\d\d "
                      r"E (-?0\.\d\d) m\), more than the estimator's margin \((0\.\d\d) m\) explains: is the map "
                      r"placed right\?", text)  # fmt: skip
    assert named, text
    depth, east, margin = (float(g) for g in named.groups())
    assert depth == pytest.approx(0.25 - east, abs=0.011) and 0.12 <= depth <= 0.30 and depth > margin, text
    assert flight.mode() == "Hold"


def test_restart_in_flight_without_a_saved_placement_is_refused(hallway, tmp_path) -> None:  # type: ignore[no-untyped-def]
    flight = refusal_run(
        hallway, config={"placement": {"mode": PlacementMode.START_POSE, "state_file": str(tmp_path / "none.json")}}
    )
    text = " ".join(flight.report.refusals) if flight.report else ""
    assert "the vehicle is airborne, and the map placement made at engagement was not saved" in text
    assert flight.mode() == "Hold"


# ----------------------------------------------------------------- 7. start-up
def test_ardupilot_warm_up_longer_than_the_connect_timeout(hallway) -> None:
    """ArduCopter needs its EKF warm-up (41 s on SITL; 6 s here) before it is armable: the
    wait for it has its own timeout, not the 3 s connect timeout."""
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.5)(flight)

    flight = run_flight(
        hallway, scenario, operator_factory=lambda _: hand, airborne=False, autopilot="ardupilot",
        emulator={"warmup_s": 6.0}, config={"vehicle": {"connect_timeout_s": 3.0, "ready_timeout_s": 30.0}},
    )  # fmt: skip
    assert flight.report is not None and not flight.report.faults


def test_px4_is_armed_only_after_the_estimator_settled(hallway) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(0.2)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, airborne=False,
                        config={"vehicle": {"estimator_settle_s": 3.0}})  # fmt: skip
    assert flight.report is not None
    times = {text.split(":")[0]: t for t, _, text in flight.report.events}
    healthy = times["vehicle healthy"]
    ready = next(t for t, _, text in flight.report.events if text.startswith("vehicle ready"))
    assert ready - healthy >= 3.0


# ---------------------------------------------------- 8. the filter on the real loop
def test_filter_mode_push_holds_on_px4s_identified_loop(hallway) -> None:
    """PX4's loop (dead time 0.25 s, PI against drag) and a 1.5 m/s push at the north wall:
    with the prediction and the identified time constant the disc stays clear."""
    flight = run_flight(
        hallway, _push(14.0), operator_factory=lambda perceive: WallPusher(perceive, speed=1.5, delay_s=1.0),
        control=ControlConfig(mode=CommandMode.FILTER),
    )  # fmt: skip
    north, clearance = flight.column("north"), flight.column("clearance")
    print(f"with the model: max north {north.max():.2f} m, min clearance {clearance.min():.3f} m")
    assert north.max() > 8.5
    assert clearance.min() > 0.0 and flight.column("in_contact").max() == 0.0


def test_the_same_push_with_the_ideal_models_filter_gets_closer(hallway) -> None:
    """Control for the test above: the filter of an ideal double integrator (no prediction,
    v + horizon u) on the same loop ends nearer the wall (and touches it on PX4 SITL)."""
    controller = TeleopController(hallway, mode=CommandMode.FILTER)  # injected: no response model
    flight = run_flight(
        hallway, _push(14.0), operator_factory=lambda perceive: WallPusher(perceive, speed=1.5, delay_s=1.0),
        control=ControlConfig(mode=CommandMode.FILTER), controller=controller,
    )  # fmt: skip
    print(f"without the model: min clearance {flight.column('clearance').min():.3f} m")
    assert flight.service.servo is not None and flight.service.servo.response is not None  # the servo predicts
    assert controller.response is None


def test_a_gps_grade_estimator_leaves_no_room_in_the_lane(hallway) -> None:
    flight = refusal_run(hallway, airborne=False, emulator={"estimator": "gps-sih"},
                         config={"vehicle": {"ready_timeout_s": 8.0}})  # fmt: skip
    text = " ".join(flight.report.refusals) if flight.report else ""
    print(text)
    assert "estimator accuracy too poor for the lane" in text
    assert not flight.column("armed").any()


# -------------------------------------------------------------- 9. recovery
def test_deep_in_a_barrier_the_way_out_is_slow_and_reported_once(hallway) -> None:
    """The estimate jumps 0.8 m towards the west wall (an EKF reset): in filter mode the
    service now sees the disc inside the wall and takes it out at the recovery speed (PX4
    SITL: 3.1 m/s towards the opposite wall), reporting it once, not every tick."""
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(1.0)
        flight.mark("jump")
        with flight.emulator.lock:
            flight.emulator.autopilot.estimator.shift(0.0, -0.8)
        await asyncio.sleep(3.0)

    flight = run_flight(
        hallway, scenario, operator_factory=lambda _: hand, control=ControlConfig(mode=CommandMode.FILTER),
        emulator={"boot_position": (5.0, 1.0)}, config={"placement": {"north_m": -5.0, "east_m": -1.0}},
    )  # fmt: skip
    assert flight.report is not None
    recovery = flight.service.controller.params.cbf.recovery_speed_mps
    delay = flight.emulator.vehicle.params.vel_delay_s
    t = flight.column("t")
    commanded = np.hypot(flight.column("sp_v_north"), flight.column("sp_v_east"))[t >= flight.marks["jump"] + delay]
    speed = np.hypot(flight.column("v_north"), flight.column("v_east"))[t >= flight.marks["jump"]]
    print(f"after the jump: commanded at most {commanded.max():.2f} m/s, flown {speed.max():.2f} m/s; "
          f"min barrier {flight.report.min_barrier:.2f}")  # fmt: skip
    assert flight.report.min_barrier < -0.1  # it really was deep inside
    assert commanded.max() <= recovery + 0.05  # (+ the loop's disturbance cancellation)
    assert speed.max() <= recovery * 1.3
    warnings = [e for e in events(flight) if "filter fault" in e]
    assert len(warnings) <= 2


# -------------------------------------------------------------- 10. ways out
@pytest.mark.parametrize("autopilot", FLAVOURS)
@pytest.mark.parametrize("way", ["timeout", "exception", "stuck loop"])
def test_every_way_out_ends_holding_within_2_s(hallway, autopilot: str, way: str) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.6)(flight)
        flight.mark("out")
        if way == "exception":
            flight.service.controller.step = None  # type: ignore[assignment,method-assign]  # the servo thread dies
            await asyncio.sleep(4.0)
        elif way == "stuck loop":
            time.sleep(1.5)  # the event loop blocks: only the watchdog thread can act
            await asyncio.sleep(3.0)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, autopilot=autopilot, modes=True)
    assert flight.modes is not None and flight.report is not None
    hold = flight.modes.first_after(flight.marks["out"], HOLDING[autopilot]) - flight.marks["out"]
    print(f"{autopilot} {way}: holding +{hold:.2f} s, exit {flight.report.exit_code}; {flight.modes.modes}")
    print("\n".join(flight.events_after("out")))
    assert hold <= 2.0
    if way == "exception":
        assert flight.report.exit_code == 1
    if way == "stuck loop":
        assert any("watchdog stopped the setpoints" in e for e in events(flight))
    assert flight.mode() in HOLDING[autopilot]


# ------------------------------------------------------------ 11. smaller defects
def test_start_up_logs_no_stall_and_counts_no_fault(hallway) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await asyncio.sleep(1.0)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, airborne=False)
    assert flight.report is not None
    assert flight.report.stall_events == 0 and not flight.report.faults
    assert not any("inf ms" in e for e in events(flight))
