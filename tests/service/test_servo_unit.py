"""The servo tick on its own (no network): each fault source zeroes force and command."""

from __future__ import annotations

import numpy as np

from companion.controller import TeleopController
from companion.service.config import ControlConfig, SafetyConfig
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


def make(hallway):  # type: ignore[no-untyped-def]
    from drivers import create_device

    clock = Clock()
    hand = Hand()
    device = create_device("sim", operator=hand, realtime=False)
    device.open()
    box, commands, link = VehicleBox(), CommandBox(), LinkStatus(connected=True, ever_connected=True)
    loop = ServoLoop(
        device, TeleopController(hallway), box, commands, link, ControlConfig(), SafetyConfig(), clock=clock
    )
    return loop, device, hand, box, commands, link, clock


def feed(box: VehicleBox, clock: Clock, position=(5.0, 1.0, -1.5)) -> None:
    box.update_position_velocity(np.array(position), np.zeros(3), now=clock.t)
    box.update_yaw(0.0, now=clock.t)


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
        assert record.fault == "no telemetry yet" and not record.engaged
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
