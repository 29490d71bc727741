"""PX4 (v1.17, multicopter) as the service meets it.

Sources: the PX4 tree at 02e73e3b (``src/...`` paths below) and the PX4 SITL + SIH runs of
``../shared/sitl/px4-sih`` (measured facts there, and this project's own flights).

- Modes: HEARTBEAT ``custom_mode = main << 16 | sub << 24`` (``commander/px4_custom_mode.h``);
  the service flies in OFFBOARD, holds in AUTO_LOITER ("HOLD").
- Offboard loss: after ``COM_OF_LOSS_T`` (default 1.0 s) PX4 applies ``COM_OBL_RC_ACT``;
  its default 0 (Position) needs RC and without RC falls through to ``NAV_RCL_ACT`` = 2,
  Return: it climbs and flies home through the building
  (``commander/failsafe/failsafe.cpp:280-327, 664-679``). The service wants 5 (Hold).
- When the offboard signal returns after that failsafe, PX4 goes back to OFFBOARD by itself
  (the user's intended mode stays OFFBOARD, ``failsafe/framework.cpp:376-407``); a
  DO_SET_MODE to Hold makes Hold stick. So the service stops MAVSDK's setpoint re-send on a
  loss and commands Hold once the link is back.
- DO_SET_MODE is acked twice: ACCEPTED by the MAVLink module, then the commander's verdict
  (``mavlink/mavlink_receiver.cpp:564-565, 763-764``); MAVSDK's ``offboard.start()`` returns on
  the first, so the service checks the mode the vehicle reports.
- Accuracy: ODOMETRY carries the EKF's position and velocity variances (``pose_covariance[0,
  6]``, ``velocity_covariance[0, 6]``, ``mavlink/streams/ODOMETRY.hpp:114-135``), 30 Hz by
  default on the onboard link; ESTIMATOR_STATUS.pos_horiz_accuracy at 1 Hz.
- Velocity loop (identified here, ``haptic-cbf identify`` on SIH, MAVSDK telemetry at 50 Hz,
  EKF2 on the vision bridge, two flights on 2026-12-25): tau 0.69 s (0.63-0.75 over the
  axes and flights), dead time 0.12 s (0.11-0.15); no shaping of offboard velocity
  setpoints (``mc_pos_control``: velocity PID P 1.8 / I 0.4 / D 0.2). An earlier
  identification gave 0.51 s / 0.19 s, which today's build did not reproduce.
- Arm late: on SIH, arming right after health gave the worst estimator divergence; 15 s of
  settling gave good flights (``../shared/sitl/px4-sih/README.md``, fact 8).
"""

from __future__ import annotations

from companion.service.autopilots.base import AutopilotQuirks, FailsafeParam, Stream
from companion.vehicle_model import VelocityResponse

__all__ = ["PX4"]

_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE",
         10: "TERMINATION", 11: "ALTITUDE_CRUISE"}  # fmt: skip
_AUTO = {1: "READY", 2: "TAKEOFF", 3: "HOLD", 4: "MISSION", 5: "RETURN", 6: "LAND", 8: "FOLLOW_TARGET",
         9: "PRECLAND", 10: "VTOL_TAKEOFF"}  # fmt: skip
_COMMANDS = {"HOLD": (4, 3), "OFFBOARD": (6, 0), "LAND": (4, 6), "RETURN": (4, 5), "TAKEOFF": (4, 2)}


def _mode_name(base_mode: int, custom_mode: int) -> str:
    if not base_mode & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return "UNKNOWN"
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == 4:
        return _AUTO.get(sub, "HOLD" if sub == 0 else f"AUTO_{sub}")
    return _MAIN.get(main, f"MODE_{main}")


def _mode_command(mode: str, armed: bool) -> tuple[float, float, float]:
    main, sub = _COMMANDS[mode]
    return 1.0, float(main), float(sub)


PX4 = AutopilotQuirks(
    name="px4",
    display_name="PX4",
    offboard_mode="OFFBOARD",
    hold_mode="HOLD",
    hold_modes=frozenset({"HOLD"}),
    landing_modes=frozenset({"LAND", "PRECLAND", "RETURN"}),
    velocity=VelocityResponse(tau_s=0.69, delay_s=0.12),
    settle_s=15.0,
    streams=(
        Stream("LOCAL_POSITION_NED", 32, 0.0, why="position and velocity"),
        Stream("ATTITUDE", 30, 0.0, why="heading"),
        Stream("EXTENDED_SYS_STATE", 245, 5.0, why="landed state"),
        Stream("HOME_POSITION", 242, 1.0, required=False, why="home (geodetic placement; PX4 without GNSS has none)"),
        Stream("SYS_STATUS", 1, 2.0, why="health"),
        Stream(
            "POSITION_TARGET_LOCAL_NED", 85, 10.0, required=False, why="the setpoint the vehicle flies (uplink check)"
        ),
        Stream("ODOMETRY", 331, 10.0, why="estimator accuracy (covariances)"),
        Stream("HEARTBEAT", 0, 0.0, why="mode and armed state (PX4 sends 1 Hz and refuses other rates)"),
    ),
    failsafe_params=(
        FailsafeParam(
            "COM_OBL_RC_ACT",
            False,
            lambda value, _t: round(value) == 5,
            lambda _t: 5.0,
            "offboard-loss action (5 = Hold; PX4's default 0 falls through to NAV_RCL_ACT = Return without RC)",
        ),
        FailsafeParam(
            "COM_OF_LOSS_T",
            True,
            lambda value, t: 0.0 < value <= t + 1e-6,
            lambda t: t,
            "offboard-loss timeout (s)",
        ),
    ),
    mode_name=_mode_name,
    mode_command=_mode_command,
    accuracy_stream="ODOMETRY",
)
