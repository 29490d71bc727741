"""A hand pushing steadily into a wall under CBF force feedback (sim.haptic_stability):
the force settles and the device port stays passive for grips of 60-600 N/m and 0, 5 and
20 ms of device latency; the paper's bare law buzzes behind 20 ms."""

from __future__ import annotations

import pytest

from sim.haptic_stability import WallPush, run_wall_push


@pytest.mark.parametrize("latency_s", [0.0, 0.005, 0.020])
@pytest.mark.parametrize("grip", [60.0, 150.0, 300.0, 600.0])
def test_the_rendered_force_settles_and_stays_passive(grip: float, latency_s: float) -> None:
    result = run_wall_push(WallPush(grip_stiffness=grip, latency_s=latency_s))
    print(f"{grip:.0f} N/m, {latency_s * 1e3:.0f} ms: force {result.final_force:.2f} N, "
          f"p-p {result.peak_to_peak(0.5):.3f} N, max E {result.max_energy:+.2e} J")  # fmt: skip
    assert result.final_force > 0.3  # the hand still feels the wall
    assert result.peak_to_peak(0.5) < 0.05  # no limit cycle
    assert result.max_energy <= 1e-9  # the port never gave the hand more than it took
    assert result.wall_north - result.north.max() > 0.25  # and the vehicle never touched it


def test_the_bare_law_buzzes_behind_20_ms() -> None:
    """The control case: the paper's F = K_f (u_safe - u_ref) with no coupling damper and
    no passivity controller, a relaxed grip, 20 ms of latency."""
    result = run_wall_push(WallPush(grip_stiffness=60.0, latency_s=0.020, rendering=False))
    assert result.peak_to_peak(0.5) > 1.0  # a limit cycle between no force and the maximum
    assert result.max_energy > 0.05  # the port pumped energy into the hand
    rendered = run_wall_push(WallPush(grip_stiffness=60.0, latency_s=0.020))
    assert rendered.peak_to_peak(0.5) < 0.05
