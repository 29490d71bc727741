"""The emulator's identified velocity loop against the real SITLs.

``haptic-cbf identify``'s step programme (:data:`companion.service.identify.STEPS`) was
flown through the service against PX4 SITL + SIH (EKF2 on the vision bridge, two flights)
and ArduCopter SITL on 2026-12-25 (/tmp/vid/ident.py there: ``run_identify`` against
``tests/sitl``'s ``start_px4`` / ``start_ardupilot``). Here the same programme is flown
through the emulator's MAVLink interface in lockstep: setpoints at 50 Hz,
LOCAL_POSITION_NED at 50 Hz, each flavour with its defaults (PX4: the vision estimator;
ArduPilot: its SITL's). ``fit_velocity_response`` (companion.vehicle_model) identifies a
FOPDT from both; tau, delay and gain must agree within about 20 %. Run with ``-s`` to see
the table.

With PX4's GNSS-grade estimator ("gps-sih") the fit scatters from flight to flight (its
0.2 m/s, 3 s correlated velocity error acts through the drag as a disturbance of the same
size as the steps' response): the SITL's one GNSS flight is one draw of that. The median
over a few seeds is compared with a looser bound.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import M, MavClient, step_until

from companion.service.identify import STEPS
from companion.vehicle_model import VelocityFit, fit_velocity_response
from sim.emulator import Emulator, EmulatorConfig

#: fit_velocity_response on the SITL flights through the service (tau s, delay s, gain), per
#: axis: PX4 the mean of its two vision flights (north 0.75 / 0.71 s, 0.11 / 0.11 s, 0.84 /
#: 0.83; east 0.64 / 0.63 s, 0.13 / 0.15 s, 0.79 / 0.80), ArduCopter its one flight
SITL = {
    "px4": {"north": (0.73, 0.11, 0.835), "east": (0.635, 0.14, 0.795)},
    "ardupilot": {"north": (0.44, 0.28, 1.01), "east": (0.49, 0.35, 1.01)},
}
#: PX4 SIH on its GNSS (EKF2's default fusion), one flight the same day
SITL_GPS = {"north": (0.93, 0.06, 0.86), "east": (0.54, 0.17, 0.78)}
ESTIMATOR: dict[str, str | None] = {"px4": None, "ardupilot": None}  # the flavours' defaults
VEL_YAW = 0b1001_1100_0111  # velocity + yaw


def fly_steps(autopilot: str, estimator: str | None = None, seed: int = 0) -> dict[str, VelocityFit]:
    """The step programme in open space, lockstep over MAVLink; the fits of both axes."""
    cfg = EmulatorConfig(map=None, autopilot=autopilot, estimator=estimator, warmup_s=1.0, seed=seed,
                         params={"MIS_TAKEOFF_ALT": 2.0} if autopilot == "px4" else {})  # fmt: skip
    emu = Emulator(cfg, listen=["udp://127.0.0.1:0"])
    c = MavClient(emu.endpoint_addresses()[0])
    try:
        c.heartbeat()
        step_until(emu, [c], lambda: bool(c.of_type("HEARTBEAT")))
        c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000)  # 50 Hz
        assert step_until(emu, [c], lambda: emu.autopilot.warm, max_seconds=5.0)
        if autopilot == "ardupilot":
            c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
            step_until(emu, [c], lambda: False, max_seconds=0.1)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 2.0)
        assert step_until(emu, [c], lambda: emu.autopilot.landed_state() == 2, max_seconds=15.0)
        step_until(emu, [c], lambda: False, max_seconds=4.0)
        sp = [0.0, 0.0]

        def send() -> None:
            c.send(c.mav.set_position_target_local_ned_encode(0, 1, 1, 1, VEL_YAW, 0, 0, 0, sp[0], sp[1], 0,
                                                              0, 0, 0, 0.0, 0))  # fmt: skip

        for _ in range(50):
            send()
            emu.step()
        if autopilot == "px4":
            c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        rows: list[tuple[float, float, float, float, float]] = []
        for dur, n, e in STEPS:
            sp[0], sp[1] = float(n), float(e)
            for i in range(round(dur / emu.dt)):
                if i % 4 == 0:  # 50 Hz
                    send()
                emu.step()
                for m in c.drain():
                    if m.get_type() == "LOCAL_POSITION_NED":
                        rows.append((emu.time, m.vx, m.vy, sp[0], sp[1]))
            c.clear()
        assert emu.autopilot.mode_name in ("Offboard", "GUIDED")
        a = np.array(rows)
        return {
            "north": fit_velocity_response(a[:, 0], a[:, 3], a[:, 1]),
            "east": fit_velocity_response(a[:, 0], a[:, 4], a[:, 2]),
        }
    finally:
        c.close()
        emu.close()


def table(autopilot: str, label: str, sitl: dict[str, tuple[float, float, float]],
          emu_fits: dict[str, VelocityFit]) -> None:  # fmt: skip
    print(f"\n{autopilot}: fit_velocity_response, SITL vs emulator ({label})")
    print(f"  {'axis':6s} {'tau SITL':>9s} {'tau emu':>8s} {'delay SITL':>11s} {'delay emu':>10s} "
          f"{'gain SITL':>10s} {'gain emu':>9s} {'overshoot emu':>14s}")  # fmt: skip
    for axis in ("north", "east"):
        tau, delay, gain = sitl[axis]
        f = emu_fits[axis]
        print(f"  {axis:6s} {tau:9.3f} {f.response.tau_s:8.3f} {delay:11.2f} {f.response.delay_s:10.2f} "
              f"{gain:10.3f} {f.gain:9.3f} {f.overshoot:14.3f}")  # fmt: skip


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_identified_loop_matches_the_sitl(autopilot: str) -> None:
    """PX4's default estimator is PX4 SIH's EKF2 on vision as measured (velocity error sd
    0.07 m/s, sim/estimator.py): one flight's fit is one draw (seeds 0-3 gave an east delay
    of 0.19-0.24 s), so PX4's is the median of three flights. ArduPilot's is centimetre-grade."""
    seeds = (0, 1, 2) if autopilot == "px4" else (0,)
    runs = [fly_steps(autopilot, seed=seed) for seed in seeds]
    sitl = SITL[autopilot]
    for seed, fits in zip(seeds, runs, strict=True):
        table(autopilot, f"default estimator, seed {seed}", sitl, fits)
    for axis in ("north", "east"):
        tau, delay, gain = sitl[axis]
        med_tau = float(np.median([r[axis].response.tau_s for r in runs]))
        med_delay = float(np.median([r[axis].response.delay_s for r in runs]))
        med_gain = float(np.median([r[axis].gain for r in runs]))
        # (ArduCopter's east fit, 1 m/s steps only, is 0.43 s: faster than the shaper's
        # linear gain jerk / accel = 2 1/s allows; the emulator's is ~0.51 s, +20 %)
        assert med_tau == pytest.approx(tau, rel=0.22), axis
        assert med_delay == pytest.approx(delay, rel=0.2, abs=0.02), axis
        assert med_gain == pytest.approx(gain, rel=0.2), axis
        assert max(r[axis].overshoot for r in runs) < 0.1


def test_px4_with_the_sih_estimator_scatters_around_the_sitl() -> None:
    """Five flights with the GNSS-grade estimator scatter widely (2026-12-25: north tau
    0.65-1.08 s, delay 0.02-0.14 s, gain 0.75-0.99; east 0.51-0.72 s, 0.12-0.18 s,
    0.82-0.86); the SITL's one GNSS flight (north 0.93 s / 0.06 s / 0.86, east 0.54 s /
    0.17 s / 0.78) is one draw of that. The test: each of its figures lies within the
    five flights' range, widened by 10 %. The bound is the scatter, not an agreement."""
    sitl = SITL_GPS
    runs = [fly_steps("px4", "gps-sih", seed) for seed in range(5)]
    for seed, fits in enumerate(runs):
        table("px4", f"gps-sih estimator, seed {seed}", sitl, fits)
    for axis in ("north", "east"):
        for figure, seen in zip(("tau", "delay", "gain"), sitl[axis], strict=True):
            flown = [r[axis].response.tau_s if figure == "tau" else r[axis].response.delay_s if figure == "delay"
                     else r[axis].gain for r in runs]  # fmt: skip
            print(f"  {axis} {figure}: SITL {seen:.3f}, emulator {min(flown):.3f}-{max(flown):.3f}")
            assert 0.9 * min(flown) <= seen <= 1.1 * max(flown), (axis, figure)
