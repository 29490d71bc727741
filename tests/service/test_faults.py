"""Every safety behaviour of the service, injected as a fault, checked on the emulator's side."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
from conftest import FaultyDevice, Flight, TestHand, run_flight, wait_until

from companion.cbf import FilterResult, FilterStatus
from companion.controller import CommandMode, TeleopController
from companion.service.app import FlightPhase
from companion.service.config import ControlConfig

SETPOINT_DT = 0.02  # s, the emulator records ground truth at 50 Hz


def setpoint_speed(flight: Flight, since: float) -> np.ndarray:
    """Horizontal speed (m/s) of the setpoints the emulator received from its time ``since``
    on. Its ground truth records the setpoint its velocity loop flies, which comes the
    loop's dead time (PX4: 0.25 s, identified on SITL) after it arrived."""
    delay = flight.emulator.vehicle.params.vel_delay_s
    t = flight.column("t")
    sp = np.hypot(flight.column("sp_v_north"), flight.column("sp_v_east"))
    return sp[t >= since + delay]


def emulator_time(flight: Flight) -> float:
    with flight.emulator.lock:
        return float(flight.emulator.vehicle.t)


def flying_forward(hand: TestHand, speed: float = 1.0):
    async def start(flight: Flight) -> None:
        hand.command(forward_mps=speed)
        await wait_until(lambda: np.linalg.norm(flight.velocity()) > 0.6 * speed, 10.0, "the vehicle to move")

    return start


def test_device_stale_zeroes_force_and_velocity_and_needs_recentring(hallway) -> None:
    hand = TestHand()
    marks: dict[str, float] = {}

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.8)(flight)
        marks["fault"] = emulator_time(flight)
        flight.device.fault = "stale"
        await asyncio.sleep(1.0)
        marks["applied_force"] = float(np.linalg.norm(flight.device.inner.applied_force))
        flight.device.fault = None  # samples flow again, stylus still pushed forward
        await asyncio.sleep(1.0)
        marks["after_clear"] = emulator_time(flight)
        marks["engaged_off_centre"] = float(flight.service.servo.engaged)
        hand.command()  # back to the dead-zone: engagement returns
        await wait_until(lambda: flight.service.servo.engaged, 5.0, "re-engagement")
        hand.command(forward_mps=0.8)
        await wait_until(lambda: np.linalg.norm(flight.velocity()) > 0.4, 10.0, "flying again")

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, wrap_device=FaultyDevice)
    assert flight.report is not None
    assert "device stale" in flight.report.faults
    # within 0.1 s of the fault the emulator receives zero-velocity setpoints, and keeps getting them
    stopped = setpoint_speed(flight, marks["fault"] + 0.1)
    window = stopped[: int(1.8 / SETPOINT_DT)]
    assert np.all(window < 1e-6), window.max()
    assert marks["applied_force"] == 0.0
    assert marks["engaged_off_centre"] == 0.0  # not flying again while the stylus is off-centre
    assert setpoint_speed(flight, marks["after_clear"]).max() > 0.5  # and it did fly after re-centring


def test_nan_sample_is_a_fault_never_a_command(hallway) -> None:
    hand = TestHand()
    marks: dict[str, float] = {}

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 1.0)(flight)
        marks["fault"] = emulator_time(flight)
        hand.nan = True
        await asyncio.sleep(1.0)
        marks["end"] = emulator_time(flight)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand)
    assert flight.report is not None
    assert "invalid device sample" in flight.report.faults
    speeds = setpoint_speed(flight, marks["fault"] + 0.1)
    assert np.all(speeds[: int(0.8 / SETPOINT_DT)] < 1e-6)
    assert np.all(np.isfinite(flight.truth()))


def test_stalled_servo_loop_brakes_the_vehicle_within_250_ms(hallway, tmp_path, monkeypatch) -> None:
    import socket

    sock_path = tmp_path / "notify.sock"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(sock_path))
    notify.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", str(sock_path))
    monkeypatch.setenv("WATCHDOG_USEC", "600000")
    hand = TestHand()
    marks: dict[str, float] = {}
    pings: list[float] = []

    async def drain() -> None:
        while True:
            try:
                while True:
                    if b"WATCHDOG=1" in notify.recv(4096):
                        pings.append(time.monotonic())
            except BlockingIOError:
                pass
            await asyncio.sleep(0.005)

    async def scenario(flight: Flight) -> None:
        drainer = asyncio.create_task(drain())
        await flying_forward(hand, 1.0)(flight)
        flight.device.hang_s = 1.0
        marks["hang_wall"] = time.monotonic()
        marks["hang"] = emulator_time(flight)
        flight.device.fault = "hang"
        await asyncio.sleep(1.6)
        drainer.cancel()

    try:
        flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, wrap_device=FaultyDevice)
    finally:
        notify.close()
    assert flight.report is not None
    delay = flight.emulator.vehicle.params.vel_delay_s
    t = flight.column("t")
    after = (t >= marks["hang"] + delay + 0.25) & (t <= marks["hang"] + delay + 0.9)
    sp_north = flight.column("sp_v_north")[after]
    v_north = flight.column("v_north")[after]
    # 0.25 s after the loop hung, every setpoint the emulator received brakes (v_sp = -v):
    # none goes on north at the operator's 1 m/s, none faster than the recovery speed. Once
    # the vehicle overshoots south (the velocity loop's lag), -v points north, but only as
    # fast as the vehicle goes south: CI saw 0.052 m/s against a -0.05 m/s overshoot. v is
    # the estimate's, which is off the truth's (v_north here) by PX4's velocity error on
    # vision (sd 0.07 m/s, sim/estimator.py): 0.15 m/s allows two of those
    assert np.all(sp_north <= np.maximum(0.05, -v_north.min()) + 0.15), sp_north[:50]
    assert sp_north.max() < 0.5  # far below the operator's 1 m/s
    assert sp_north.max() < 0.2, sp_north  # the operator asked 1 m/s north
    assert np.all(setpoint_speed(flight, marks["hang"] + 0.25)[: int(0.65 / SETPOINT_DT)] <= 0.5 + 1e-6)
    speed = np.hypot(flight.column("v_north"), flight.column("v_east"))
    assert speed[(t >= marks["hang"] + 0.9) & (t <= marks["hang"] + 1.0)].max() < 0.5  # from 1 m/s
    assert flight.report.stall_events >= 1
    # the watchdog is pinged by the loop itself: no WATCHDOG=1 during the hang
    during = [p for p in pings if marks["hang_wall"] + 0.05 < p < marks["hang_wall"] + 0.95]
    assert pings and not during


def test_link_loss_stops_commands_and_offboard_is_not_reentered(hallway) -> None:
    hand = TestHand()
    marks: dict[str, object] = {}

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.8)(flight)
        assert flight.relay is not None
        flight.relay.drop_down = flight.relay.drop_up = True
        await wait_until(lambda: not flight.service.link_status.connected, 3.0, "the service to see the loss")
        marks["force_during"] = float(np.linalg.norm(flight.device.applied_force))
        await asyncio.sleep(2.0)  # beyond COM_OF_LOSS_T = 0.5 s (the service set it): PX4's failsafe acts
        marks["mode_during"] = flight.mode()
        flight.relay.drop_down = flight.relay.drop_up = False
        await wait_until(lambda: flight.service.link_status.connected, 5.0, "the link to return")
        await asyncio.sleep(2.0)
        marks["mode_after"] = flight.mode()
        marks["phase_after"] = flight.service.phase

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, use_proxy=True)
    assert flight.report is not None
    assert "link lost" in flight.report.faults
    assert marks["force_during"] == 0.0
    assert marks["mode_during"] == "Hold"
    assert marks["mode_after"] == "Hold"  # no automatic re-entry
    assert marks["phase_after"] is FlightPhase.HOLD


def test_filter_fault_brakes_never_the_raw_command(hallway) -> None:
    hand = TestHand()
    marks: dict[str, float] = {}

    class FailingController(TeleopController):
        fail = False

        def step(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            if self.fail:
                fallback = self.filter._fallback

                def broken(position, velocity, u_ref) -> FilterResult:  # the solver fails every time
                    return fallback(np.asarray(velocity), np.asarray(u_ref), 0.0, "injected solver failure")

                self.filter.solve = broken  # type: ignore[method-assign]
                self.fail = False
            return super().step(*args, **kwargs)

    controller = FailingController(hallway, mode=CommandMode.FILTER)

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 1.2)(flight)
        marks["fault"] = emulator_time(flight)
        controller.fail = True
        await asyncio.sleep(1.5)

    flight = run_flight(
        hallway, scenario, operator_factory=lambda _: hand, control=ControlConfig(mode=CommandMode.FILTER),
        controller=controller,
    )
    assert flight.report is not None
    out = flight.service.servo.last_output
    assert out is not None and out.filter.status is FilterStatus.FALLBACK
    speeds = setpoint_speed(flight, marks["fault"] + 0.1)
    # braking: v + tau (-p v - u_ref) + v_c ~ 0 for p = 2, tau 0.51 -- never the operator's 1.2 m/s
    assert speeds.max() < 0.3
    assert any("filter fault" in text for _, _, text in flight.report.events)


def test_unexpected_exception_fails_safe_and_exits_nonzero(hallway) -> None:
    hand = TestHand()
    marks: dict[str, float] = {}

    class Exploding(FaultyDevice):
        boom = False

        def read(self, timeout=None):  # type: ignore[no-untyped-def]
            if self.boom:
                raise RuntimeError("injected bug in a driver")
            return super().read(timeout)

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 1.0)(flight)
        marks["boom"] = emulator_time(flight)
        flight.device.boom = True
        await wait_until(lambda: not flight.service.servo.alive, 3.0, "the servo thread to die")
        await asyncio.sleep(1.0)

    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, wrap_device=Exploding)
    assert flight.report is not None
    assert flight.report.exit_code == 1
    assert "injected bug" in flight.report.reason
    assert flight.mode() == "Hold"  # left offboard to hold on the way out
    assert float(np.linalg.norm(flight.velocity())) < 0.15  # and stopped (hold brakes to a point)
    assert math.isfinite(flight.report.min_barrier)


def test_land_on_request_lands_and_disarms(hallway) -> None:
    hand = TestHand()

    async def scenario(flight: Flight) -> None:
        await flying_forward(hand, 0.5)(flight)
        hand.command()
        flight.service.request_land()

        def landed() -> bool:
            with flight.emulator.lock:
                return not flight.emulator.vehicle.armed

        await wait_until(landed, 30.0, "touchdown and disarm")

    # free altitude: the service holds 1.5 m itself until it lands
    flight = run_flight(hallway, scenario, operator_factory=lambda _: hand, fixed_altitude=False)
    assert flight.report is not None and flight.report.exit_code == 0
    assert any("landing on request" in text for _, _, text in flight.report.events)
    assert flight.column("down")[-1] > -0.1  # on the ground
