"""The servo tick on its own (no network): each fault source zeroes force and command."""

from __future__ import annotations

import numpy as np

from companion.controller import TeleopController
from companion.service.config import ControlConfig, EstimatorConfig, SafetyConfig
from companion.service.servo import ServoLoop
from companion.service.state import CommandBox, LinkStatus, VehicleBox


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Hand:
    def __init__(self) -> None:
        self.target = (0.0, 0.0, 0.0)

    def reset(self) -> None: ...

    def act(self, state):  # type: ignore[no-untyped-def]
        from drivers.sim import HandAction

        if self.target is None:
            return HandAction(position=(0.2, 0.0, 0.0), velocity=(0.0, 0.0, 0.0))  # far outside the workspace
        k = 300.0
        pairs = zip(self.target, state.position, state.velocity, strict=True)
        return HandAction(force=tuple(k * (w - p) - 5.0 * v for w, p, v in pairs))


def make(hallway, **kwargs):  # type: ignore[no-untyped-def]
    from drivers import create_device

    clock = Clock()
    hand = Hand()
    device = create_device("sim", operator=hand, realtime=False)
    device.open()
    box, commands, link = VehicleBox(), CommandBox(), LinkStatus(connected=True, ever_connected=True)
    controller = kwargs.pop("controller", None) or TeleopController(hallway)
    loop = ServoLoop(device, controller, box, commands, link, ControlConfig(), SafetyConfig(), clock=clock, **kwargs)
    return loop, device, hand, box, commands, link, clock


def feed(box: VehicleBox, clock: Clock, position=(5.0, 1.0, -1.5), sigma: float = 0.02) -> None:
    """Telemetry as the link writes it: position/velocity, heading, and the EKF's accuracy."""
    box.update_position_velocity(np.array(position), np.zeros(3), now=clock.t)
    box.update_yaw(0.0, now=clock.t)
    box.update_accuracy(sigma, sigma, "ODOMETRY", now=clock.t)


def run(loop, box, clock, ticks: int, *, fresh_state: bool = True):  # type: ignore[no-untyped-def]
    record = None
    for _ in range(ticks):
        clock.t += 0.001
        if fresh_state:
            feed(box, clock)
        record = loop.tick()
    return record


def test_engages_from_the_dead_zone_then_flies(hallway) -> None:
    loop, device, hand, box, commands, _, clock = make(hallway)
    try:
        record = run(loop, box, clock, 50)
        assert record.fault is None and record.engaged
        hand.target = (0.0, 0.0, -0.03)  # 2 cm past the dead-zone forward: 1 m/s north
        run(loop, box, clock, 400)
        command = commands.get()
        # the device's 15 N/m centring spring holds the 300 N/m hand back to ~2.86 cm: ~0.93 m/s
        assert command.engaged and 0.88 < command.north < 0.97 and abs(command.east) < 0.01
    finally:
        device.close()


def test_out_of_workspace_and_stale_state_are_faults(hallway) -> None:
    loop, device, hand, box, commands, link, clock = make(hallway)
    try:
        run(loop, box, clock, 50)
        hand.target = None  # the stylus reads 20 cm right of centre: outside a Touch's workspace
        record = run(loop, box, clock, 5)
        assert record.fault == "stylus outside the device workspace"
        assert commands.get().north == 0.0 and not commands.get().engaged
        assert record.force_device == (0.0, 0.0, 0.0)
        hand.target = (0.0, 0.0, 0.0)
        run(loop, box, clock, 300)
        # now the vehicle state stops arriving
        record = run(loop, box, clock, 300, fresh_state=False)
        assert record.fault is not None and record.fault.startswith("vehicle state stale")
        assert not commands.get().engaged
        link.connected = False
        feed(box, clock)
        record = run(loop, box, clock, 1, fresh_state=False)
        assert record.fault == "link lost"
        assert loop.stats.faults["stylus outside the device workspace"] == 1
    finally:
        device.close()


def test_a_late_tick_is_a_stall_fault(hallway) -> None:
    loop, device, _, box, commands, _, clock = make(hallway)
    try:
        run(loop, box, clock, 50)
        clock.t += 0.3  # the loop was away for 300 ms
        feed(box, clock)
        record = loop.tick()
        assert record.fault is not None and record.fault.startswith("servo loop stalled")
        assert not commands.get().engaged
    finally:
        device.close()


def test_waiting_for_the_first_telemetry_is_held_safe_but_not_counted_as_a_fault(hallway) -> None:
    loop, device, hand, box, commands, link, clock = make(hallway)
    link.connected = link.ever_connected = False
    try:
        hand.target = (0.0, 0.0, -0.03)  # pushing forward while the vehicle is not there yet
        record = run(loop, box, clock, 50, fresh_state=False)
        assert record.fault == "waiting for vehicle telemetry" and not record.engaged
        assert record.force_device == (0.0, 0.0, 0.0) and not commands.get().engaged
        assert not loop.stats.faults
        assert [e for e in loop.events if e[1] == "error"] == []
        assert any("waiting for vehicle telemetry" in e[2] for e in loop.events)
        link.connected = link.ever_connected = True
        record = run(loop, box, clock, 50)
        assert record.fault is None and not record.engaged  # still pushing: no engagement
        hand.target = (0.0, 0.0, 0.0)
        record = run(loop, box, clock, 300)
        assert record.engaged  # back in the dead-zone: flying
    finally:
        device.close()


def test_the_vehicle_is_seen_in_the_map_frame_and_commanded_in_its_own(hallway) -> None:
    """A map placed 10 m north, 20 m east and turned 90 deg in the autopilot's local frame:
    the filter sees the map position, the autopilot gets local setpoints."""
    import math

    from companion.placement import MapPlacement
    from companion.service.state import PlacementBox

    placement = MapPlacement(10.0, 20.0, math.pi / 2)
    box_p = PlacementBox()
    loop, device, hand, box, commands, _, clock = make(hallway, placement_box=box_p)
    local = placement.to_local(5.0, 1.0)  # map (5, 1): the first lane
    try:
        record = run(loop, box, clock, 20)
        assert record.fault == "waiting for the map to be placed (engage)" and not loop.stats.faults
        box_p.set(placement)

        def feed_turned() -> None:
            box.update_position_velocity(np.array((local[0], local[1], -1.5)), np.zeros(3), now=clock.t)
            box.update_yaw(math.pi / 2, now=clock.t)  # facing local east = map north
            box.update_accuracy(0.02, 0.02, "ODOMETRY", now=clock.t)

        for _ in range(50):
            clock.t += 0.001
            feed_turned()
            record = loop.tick()
        assert record.engaged and record.vehicle is not None
        assert np.allclose(record.vehicle.position, (5.0, 1.0), atol=1e-9)
        assert abs(record.vehicle.yaw) < 1e-9
        hand.target = (0.0, 0.0, -0.03)  # forward: map north, i.e. local east
        for _ in range(400):
            clock.t += 0.001
            feed_turned()
            loop.tick()
        command = commands.get()
        assert 0.88 < command.east < 0.97 and abs(command.north) < 1e-6
    finally:
        device.close()


def test_estimator_accuracy_sets_the_margin_and_its_absence_or_excess_is_a_fault(hallway) -> None:
    loop, device, _, box, commands, _, clock = make(hallway, estimator=EstimatorConfig(max_margin_m=0.5))
    try:
        run(loop, box, clock, 2000)  # sigma 0.02 m, 0.02 m/s: 2 (0.02 + 2 * 0.02 / 2) = 0.08 m
        assert abs(loop.controller.filter.extra_margin - 0.08) < 1e-9
        assert commands.get().engaged
        for _ in range(400):  # the EKF now reports 0.3 m, 0.2 m/s: 1.0 m of margin needed
            clock.t += 0.001
            feed(box, clock, sigma=0.3)
            record = loop.tick()
        assert record.fault is not None and record.fault.startswith("estimator accuracy too poor for the lane")
        assert "needs 1.20 m of CBF margin" in record.fault and not commands.get().engaged
        assert loop.controller.filter.extra_margin <= 0.5  # capped while holding
        for _ in range(4000):  # then no accuracy at all for 4 s (stale after 3 s)
            clock.t += 0.001
            box.update_position_velocity(np.array((5.0, 1.0, -1.5)), np.zeros(3), now=clock.t)
            box.update_yaw(0.0, now=clock.t)
            record = loop.tick()
        assert record.fault is not None and record.fault.startswith("estimator accuracy not reported")
        assert loop.stats.faults["estimator accuracy too poor"] == 1
        assert loop.stats.faults["estimator accuracy not reported"] == 1
    finally:
        device.close()


def test_an_unhealthy_estimator_is_a_fault_even_with_an_assumed_sigma(hallway) -> None:
    """ArduPilot: no metric accuracy, a configured sigma, and EKF_STATUS_REPORT's health."""
    est = EstimatorConfig(position_sigma_m=0.05, velocity_sigma_mps=0.05)
    loop, device, _, box, commands, _, clock = make(hallway, estimator=est)
    try:
        for _ in range(200):
            clock.t += 0.001
            feed(box, clock, sigma=float("nan"))
            record = loop.tick()
        assert record.fault is None and record.engaged
        assert abs(loop.controller.filter.extra_margin - 0.2) < 1e-9  # 2 (0.05 + 2 * 0.05 / 2)
        box.update_accuracy(float("nan"), float("nan"), "EKF_STATUS_REPORT", now=clock.t, healthy=False,
                            problem="GPS glitching (EKF_STATUS_REPORT flags 0x833f)")  # fmt: skip
        clock.t += 0.001
        feed_pv = np.array((5.0, 1.0, -1.5))
        box.update_position_velocity(feed_pv, np.zeros(3), now=clock.t)
        box.update_yaw(0.0, now=clock.t)
        record = loop.tick()
        assert record.fault == "estimator unhealthy: GPS glitching (EKF_STATUS_REPORT flags 0x833f)"
        assert not commands.get().engaged
    finally:
        device.close()


def test_filter_faults_are_reported_once_per_episode_not_every_tick(hallway) -> None:
    from companion.cbf import FilterResult
    from companion.controller import CommandMode

    controller = TeleopController(hallway, mode=CommandMode.FILTER)
    real_solve = controller.filter.solve

    def failing(position, velocity, u_ref) -> FilterResult:  # type: ignore[no-untyped-def]
        return controller.filter._fallback(np.asarray(velocity), np.asarray(u_ref), 0.0, "injected")

    loop, device, _, box, _, _, clock = make(hallway, controller=controller)
    try:
        run(loop, box, clock, 100)
        controller.filter.solve = failing  # type: ignore[method-assign]
        run(loop, box, clock, 1500)  # 1.5 s of failing solves
        controller.filter.solve = real_solve  # type: ignore[method-assign]
        run(loop, box, clock, 100)
        warnings = [e for e in loop.events if "filter fault" in e[2]]
        ended = [e for e in loop.events if e[2].startswith("filter: fallback for")]
        assert len(warnings) == 1 and len(ended) == 1
        assert "for 1500 ticks" in ended[0][2]
        assert loop.stats.faults["filter fallback"] == 1
    finally:
        device.close()


def test_deep_inside_a_barrier_filter_mode_recovers_slowly(hallway) -> None:
    """The vehicle 0.05 m from the west wall (inside the 0.1 m margin); the hand pushes hard
    east, towards the divider. The way out is slow: at most the recovery speed."""
    from companion.controller import CommandMode
    from companion.vehicle_model import VelocityResponse

    controller = TeleopController(hallway, mode=CommandMode.FILTER, response=VelocityResponse(0.5, 0.2))
    loop, device, hand, box, commands, _, clock = make(hallway, controller=controller)
    position = (5.0, 0.3, -1.5)  # the disc is 0.05 m from the wall at east 0
    try:
        run(loop, box, clock, 100, fresh_state=True)
        for _ in range(100):
            clock.t += 0.001
            feed(box, clock, position)
            record = loop.tick()
        assert record.engaged and record.output is not None and record.output.filter.min_barrier < 0.0
        hand.target = (0.07, 0.0, 0.0)  # 7 cm right: a 3 m/s command east
        speeds = []
        for _ in range(300):
            clock.t += 0.001
            feed(box, clock, position)
            loop.tick()
            c = commands.get()
            speeds.append(float(np.hypot(c.north, c.east)))
        assert max(speeds) <= controller.params.cbf.recovery_speed_mps + 1e-9
        assert commands.get().east > 0.0  # out of the wall, towards the lane
    finally:
        device.close()
