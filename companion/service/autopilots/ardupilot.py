"""ArduPilot (ArduCopter 4.7) as the service meets it.

Sources: the ArduPilot tree at 90700977 (paths below), MAVSDK's ArduPilot mapping
(``system_impl.cpp``), and the ArduCopter SITL runs of ``../shared/sitl/ardupilot-sitl``
and of this project.

- Modes: HEARTBEAT ``custom_mode`` is the copter mode number (``ArduCopter/mode.h:77-109``).
  MAVSDK's offboard is GUIDED (4). MAVSDK 4.1's ``offboard.stop()`` leaves it for BRAKE
  (17; measured on SITL: HEARTBEAT custom_mode 17), which decelerated from 1 m/s over
  1.5 m and then held position and height. The service holds in BRAKE too, never in
  LOITER: LOITER, POSHOLD and ALT_HOLD fly the RC sticks, and with SITL's throttle stick
  low LOITER descends to the ground (measured). Zero-velocity setpoints in GUIDED stopped
  from 1 m/s in 0.8 m, so the service brakes in GUIDED first, then leaves.
- Nothing streams until asked: every stream rate defaults to 0
  (``libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp:59-69``); EXTENDED_SYS_STATE is in no
  stream group at all. The service requests each message with SET_MESSAGE_INTERVAL.
- GUIDED velocity timeout: ``GUID_TIMEOUT`` (float, s, default 3, ``ArduCopter/Parameters.cpp:
  982-988``): without setpoints the copter keeps the last velocity that long, then stops and
  hovers in GUIDED (``mode_guided.cpp:811-819``). The service wants it short.
- Take-off is refused in the air (``ArduCopter/takeoff.cpp:18-34``: MAV_RESULT_FAILED), so a
  service restarted in flight must not try one.
- The EKF needs about 41 s from boot before it has a position (measured, SITL); ArduPilot
  sends no metric estimator accuracy (no ODOMETRY, no ESTIMATOR_STATUS; EKF_STATUS_REPORT's
  "variances" are square roots of innovation test ratios, 1 at the rejection gate,
  ``AP_NavEKF3_Outputs.cpp:493-506``; GPS_RAW_INT's h_acc is the receiver's, 0.3 m in SITL
  where the EKF was 0.03 m off the truth). So the margin assumes 0.05 m / 0.05 m/s
  (``estimator.position_sigma_m`` / ``velocity_sigma_mps`` override it) as long as
  EKF_STATUS_REPORT shows a healthy horizontal solution: velocity and absolute or relative
  position flags, no constant-position mode, no GPS glitch, test ratios below 1.
- Velocity loop (identified here on SITL, MAVSDK telemetry at 50 Hz): tau 0.46 s, dead time
  0.32 s (a jerk-limited ramp: WPNAV_ACCEL 2.5 m/s^2, PSC_JERK_XY 5 m/s^3).
"""

from __future__ import annotations

from companion.service.autopilots.base import AutopilotQuirks, FailsafeParam, Stream
from companion.vehicle_model import VelocityResponse

__all__ = ["ARDUPILOT", "COPTER_MODES"]

#: ArduCopter mode numbers (ArduCopter/mode.h:77-109)
COPTER_MODES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE",
    9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW",
    19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG",
    25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE",
}  # fmt: skip
_NUMBERS = {name: number for number, name in COPTER_MODES.items()}


def _mode_name(base_mode: int, custom_mode: int) -> str:
    return COPTER_MODES.get(int(custom_mode), f"MODE_{custom_mode}")


def _mode_command(mode: str, armed: bool) -> tuple[float, float, float]:
    # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (1), plus SAFETY_ARMED (128) when armed, as MAVSDK sends it
    return float(1 | (128 if armed else 0)), float(_NUMBERS[mode]), 0.0


ARDUPILOT = AutopilotQuirks(
    name="ardupilot",
    display_name="ArduPilot",
    offboard_mode="GUIDED",
    hold_mode="BRAKE",
    hold_modes=frozenset({"BRAKE", "LOITER", "POSHOLD"}),
    landing_modes=frozenset({"LAND", "RTL", "SMART_RTL", "AUTO_RTL"}),
    velocity=VelocityResponse(tau_s=0.46, delay_s=0.32),
    settle_s=2.0,
    streams=(
        Stream("LOCAL_POSITION_NED", 32, 0.0, why="position and velocity"),
        Stream("ATTITUDE", 30, 0.0, why="heading"),
        Stream("EXTENDED_SYS_STATE", 245, 5.0, why="landed state (in no stream group: only on request)"),
        Stream("HOME_POSITION", 242, 1.0, required=False, why="home (geodetic placement)"),
        Stream("SYS_STATUS", 1, 2.0, why="health"),
        Stream(
            "POSITION_TARGET_LOCAL_NED", 85, 10.0, required=False, why="the setpoint the vehicle flies (uplink check)"
        ),
        Stream("EKF_STATUS_REPORT", 193, 2.0, why="estimator health (flags, test ratios)"),
        Stream("HEARTBEAT", 0, 0.0, why="mode and armed state"),
    ),
    failsafe_params=(
        FailsafeParam(
            "GUID_TIMEOUT",
            True,
            lambda value, t: 0.0 < value <= t + 1e-6,
            lambda t: max(t, 0.1),
            "GUIDED setpoint timeout (s; ArduCopter's default 3 s keeps flying the last velocity that long)",
        ),
    ),
    mode_name=_mode_name,
    mode_command=_mode_command,
    accuracy_stream="EKF_STATUS_REPORT",
    assumed_sigma=(0.05, 0.05),
)
