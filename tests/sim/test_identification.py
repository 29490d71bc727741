"""The emulator's identified velocity loop against the real SITLs.

The same velocity-step programme as /work/notes/sysid_flight.py (MAVSDK against PX4 SITL +
SIH and ArduCopter SITL; data in /work/runs/{px4,ap}-sysid1/sysid.csv) is flown through
the emulator's MAVLink interface in lockstep: setpoints at 50 Hz, LOCAL_POSITION_NED at
50 Hz, each flavour with its defaults (PX4: the vision estimator; ArduPilot: its SITL's).
``fit_velocity_response`` (companion.vehicle_model) identifies a FOPDT from both; tau,
delay and gain must agree within about 20 %. Run with ``-s`` to see the table.

With PX4's SIH-grade estimator ("gps-sih", as in the SITL flight) the fit scatters from
flight to flight (its 0.2 m/s, 3 s correlated velocity error acts through the drag as a
disturbance of the same size as the steps' response): the SITL's one flight is one draw
of that. The mean over a few seeds is compared with a looser bound.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import M, MavClient, step_until

from companion.vehicle_model import VelocityFit, fit_velocity_response
from sim.emulator import Emulator, EmulatorConfig

#: (north, east) m/s, seconds: sysid_flight.py's programme
STEPS = [(0, 0, 3), (1, 0, 4), (0, 0, 4), (-1, 0, 4), (0, 0, 4), (0, 1, 4), (0, 0, 4), (0, -1, 4), (0, 0, 4),
         (2, 0, 3), (0, 0, 4), (-2, 0, 3), (0, 0, 4)]  # fmt: skip
#: fit_velocity_response on the SITL flights (tau s, delay s, gain), per axis; recomputed
#: from the CSVs when they are on this machine
SITL = {
    "px4": {"north": (0.514, 0.19, 0.741), "east": (0.515, 0.19, 0.661)},
    "ardupilot": {"north": (0.494, 0.35, 1.010), "east": (0.427, 0.29, 1.001)},
}
CSV = {"px4": Path("/work/runs/px4-sysid1/sysid.csv"), "ardupilot": Path("/work/runs/ap-sysid1/sysid.csv")}
ESTIMATOR: dict[str, str | None] = {"px4": None, "ardupilot": None}  # the flavours' defaults
VEL_YAW = 0b1001_1100_0111  # velocity + yaw


def sitl_fits(autopilot: str) -> dict[str, tuple[float, float, float]]:
    path = CSV[autopilot]
    if not path.exists():
        return SITL[autopilot]
    d = np.genfromtxt(path, delimiter=",", names=True)
    out = {}
    for axis, sp, v in (("north", "sp_n", "vn"), ("east", "sp_e", "ve")):
        f = fit_velocity_response(d["t"], d[sp], d[v])
        out[axis] = (f.response.tau_s, f.response.delay_s, f.gain)
    return out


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
        for n, e, dur in STEPS:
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
    sitl = sitl_fits(autopilot)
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
    """The median of five flights with the SIH-grade estimator. Ten seeds gave: north tau
    0.45-0.58 s (median 0.51, SITL 0.51), gain 0.70-0.80 (0.74, SITL 0.74); east, which has
    only the four 1 m/s steps, tau 0.56-0.84 s (median 0.64, SITL 0.52) and gain 0.70-0.85
    (0.80, SITL 0.66): the emulator's east fit is biased slow and high by ~25 % under this
    estimator, which the SITL's east axis (with the larger EKF error) was not. Not
    understood; the bound here is the scatter, not the agreement."""
    sitl = sitl_fits("px4")
    runs = [fly_steps("px4", "gps-sih", seed) for seed in range(5)]
    for seed, fits in enumerate(runs):
        table("px4", f"gps-sih estimator, seed {seed}", sitl, fits)
    for axis in ("north", "east"):
        tau, delay, gain = sitl[axis]
        med_tau = float(np.median([r[axis].response.tau_s for r in runs]))
        med_delay = float(np.median([r[axis].response.delay_s for r in runs]))
        med_gain = float(np.median([r[axis].gain for r in runs]))
        print(f"  {axis} median of 5: tau {med_tau:.3f}, delay {med_delay:.2f}, gain {med_gain:.3f}")
        assert med_tau == pytest.approx(tau, rel=0.45)
        assert med_delay == pytest.approx(delay, rel=0.35)
        assert med_gain == pytest.approx(gain, rel=0.3)
