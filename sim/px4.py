"""PX4 v1.17 multicopter: commander, navigator and MAVLink personality (pure: no I/O).

Sources are named per behaviour: PX4 tree ``UM-iRaL/PX4-Autopilot-2026`` @ ``02e73e3b``
(path:line, as read in /work/notes/autopilot_facts.md, "facts N"), or measurements on
PX4 SITL + SIH (/work/shared/sitl/px4-sih/README.md, "SITL fact N").

Modes follow PX4's ``custom_mode = main << 16 | sub << 24`` encoding (SITL README,
HEARTBEAT custom_mode). Without RC only modes that need no manual control are available:
Hold (AUTO.LOITER), Takeoff, Land, Return (AUTO.RTL) and Offboard; Position / Altitude /
Manual / Stabilized / Acro / Mission are refused with "Switching to <mode> is currently
not available".

Offboard, as PX4 v1.17:

* the offboard signal is present while the last setpoint is younger than
  ``COM_OF_LOSS_T`` (offboardCheck.cpp:38-66; there is no rate rule: facts 6.2). Any
  SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT with a position, velocity or acceleration
  counts (mavlink_receiver.cpp:1139-1142). Switching into Offboard (or arming in it)
  without it is refused (modeCheck.cpp:144-153);
* the loss action is ``COM_OBL_RC_ACT`` (default 0 "Position", commander_params.c:358);
  0/1/2 need RC, and with none they fall through to ``NAV_RCL_ACT`` (default 2 Return,
  commander_params.c:605; failsafe.cpp:673-679). 3 Return, 4 Land, 5 Hold, 6 Terminate,
  7 Disarm are used as they are (failsafe.cpp:280-327). It is taken as soon as the signal
  is lost, with no extra Hold delay (facts 1.8; measured: "Failsafe activated" 1.0-1.12 s
  after the last setpoint, SITL fact 5);
* during the failsafe the *user's intended mode stays Offboard* (failsafe.cpp:659-666,
  framework.cpp:99-106): when setpoints resume the action is removed at once and the
  vehicle is back in Offboard by itself, even mid-Return or mid-Land (framework.cpp:376-407,
  facts 2.2; measured 60 ms after a link came back, SITL fact 9). A mode change by the
  user (DO_SET_MODE Hold, Land, ...) replaces the intention (Commander.cpp:962): later
  setpoints do not re-enter Offboard (facts 2.3).

Return (RTL_TYPE 0, multicopter) climbs to the cone altitude at the current position,
flies home at that altitude and lands (rtl.cpp:596-641, rtl_direct.cpp:145-253; facts 3).

Home altitude (HomePosition.cpp:349-410): GLOBAL_POSITION_INT.relative_alt is
``alt - home.alt`` (GLOBAL_POSITION_INT.hpp:77), and during the first 120 s after takeoff
commander moves ``home.alt`` whenever the GNSS-baro offset has changed by more than 1 m.
The offset itself is modelled (:class:`HomeAltitudeModel`); LOCAL_POSITION_NED is not
affected.
"""

from __future__ import annotations

import math
import random
from enum import IntEnum
from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink

from sim.autopilot import (
    AutopilotBase,
    CommandResult,
    Outcome,
    ParamSpec,
    Severity,
    VehicleMapping,
)
from sim.vehicle import Setpoint, wrap_pi

__all__ = [
    "DEFAULT_RATES_HZ",
    "FLIGHT_SW_VERSION",
    "MODE_NAMES",
    "PARAM_SPECS",
    "HomeAltitudeModel",
    "Mode",
    "PX4Autopilot",
    "rtl_altitude",
    "setpoint_or_rejection",
]

M = mavlink


class Mode(IntEnum):
    """PX4 flight modes as their custom_mode value (main << 16 | sub << 24)."""

    MANUAL = 1 << 16
    ALTCTL = 2 << 16
    POSCTL = 3 << 16
    AUTO_READY = 4 << 16 | 1 << 24
    AUTO_TAKEOFF = 4 << 16 | 2 << 24
    AUTO_LOITER = 4 << 16 | 3 << 24
    AUTO_MISSION = 4 << 16 | 4 << 24
    AUTO_RTL = 4 << 16 | 5 << 24
    AUTO_LAND = 4 << 16 | 6 << 24
    ACRO = 5 << 16
    OFFBOARD = 6 << 16
    STABILIZED = 7 << 16
    TERMINATION = 10 << 16

    @property
    def main(self) -> int:
        return (self.value >> 16) & 0xFF

    @property
    def sub(self) -> int:
        return (self.value >> 24) & 0xFF

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Mode | None:
        """The mode for PX4 main/sub mode numbers (AUTO without sub mode means Hold)."""
        if main == 4 and sub == 0:
            sub = 3
        if main != 4:
            sub = 0
        try:
            return cls((main & 0xFF) << 16 | (sub & 0xFF) << 24)
        except ValueError:
            return None


#: Names PX4 uses in its messages.
MODE_NAMES = {
    Mode.MANUAL: "Manual", Mode.ALTCTL: "Altitude", Mode.POSCTL: "Position", Mode.AUTO_READY: "Ready",
    Mode.AUTO_TAKEOFF: "Takeoff", Mode.AUTO_LOITER: "Hold", Mode.AUTO_MISSION: "Mission",
    Mode.AUTO_RTL: "Return", Mode.AUTO_LAND: "Land", Mode.ACRO: "Acro", Mode.OFFBOARD: "Offboard",
    Mode.STABILIZED: "Stabilized", Mode.TERMINATION: "Termination",
}  # fmt: skip

_NO_RC_MODES = {Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.ACRO, Mode.STABILIZED, Mode.AUTO_MISSION, Mode.AUTO_READY}

#: PX4 v1.17.0 release as AUTOPILOT_VERSION.flight_sw_version (major, minor, patch, type 255).
FLIGHT_SW_VERSION = (1 << 24) | (17 << 16) | (0 << 8) | 255
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)  # fmt: skip

#: Default telemetry rates of PX4's "onboard" link (Hz): mavlink_main.cpp:1487-1543 (facts
#: 5.4), as measured on the SITL's offboard link (SITL fact 12: ATTITUDE 99,
#: ATTITUDE_QUATERNION and GLOBAL_POSITION_INT 49.5, LOCAL_POSITION_NED and ODOMETRY 29.7,
#: VFR_HUD 9.9, GPS_RAW_INT 7.9 (sent on each SIH GNSS update), EXTENDED_SYS_STATE and
#: SYS_STATUS 4.95, HEARTBEAT and ESTIMATOR_STATUS 0.99, BATTERY_STATUS and HOME_POSITION
#: 0.5; the ~1 % shortfall is SIH time running behind the wall clock). Not emulated: HIGHRES_IMU,
#: ALTITUDE, ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED, SERVO_OUTPUT_RAW, CURRENT_MODE, VIBRATION.
DEFAULT_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 8.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
    M.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    # SIH's down-facing rangefinder (sih.cpp, SIH_DISTSNSR_MIN/MAX 0 / 100 m), streamed at
    # the onboard link's 10 Hz (mavlink_main.cpp:1495): seen on the PX4 SIH flight of issue 13
    M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
}

PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_OF_LOSS_T", False, 1.0, 0.0, 60.0, "s", "Offboard loss timeout (commander_params.c:318-329)"),
    ParamSpec(
        "COM_OBL_RC_ACT",
        True,
        0,
        0,
        7,
        "",
        "Offboard loss action: 0 Position, 1 Altitude, 2 Stabilized (no RC: NAV_RCL_ACT), 3 Return, 4 Land, "
        "5 Hold, 6 Terminate, 7 Disarm (commander_params.c:342-358)",
        tuple(range(8)),
    ),
    ParamSpec(
        "NAV_RCL_ACT",
        True,
        2,
        1,
        6,
        "",
        "RC loss action: 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm (commander_params.c:589-605)",
        (1, 2, 3, 5, 6),
    ),
    ParamSpec("COM_DISARM_LAND", False, 2.0, -1.0, 20.0, "s", "Auto-disarm after landing (<0 off)"),
    ParamSpec("COM_DISARM_PRFLT", False, 10.0, -1.0, 20.0, "s", "Auto-disarm if no takeoff (<0 off)"),
    ParamSpec("MIS_TAKEOFF_ALT", False, 2.5, 0.1, 100.0, "m", "Default takeoff altitude above home"),
    ParamSpec("MPC_TKO_SPEED", False, 1.5, 0.1, 5.0, "m/s", "Takeoff climb rate"),
    ParamSpec("MPC_LAND_SPEED", False, 0.7, 0.1, 3.0, "m/s", "Landing descent rate"),
    ParamSpec("MPC_Z_V_AUTO_UP", False, 3.0, 0.1, 8.0, "m/s", "Climb rate in auto modes (Return)"),
    ParamSpec("MPC_XY_CRUISE", False, 5.0, 0.1, 20.0, "m/s", "Horizontal speed in Return"),
    ParamSpec("MPC_XY_VEL_MAX", False, 12.0, 0.1, 20.0, "m/s", "Horizontal velocity limit"),
    ParamSpec("MPC_Z_VEL_MAX_UP", False, 3.0, 0.1, 8.0, "m/s", "Climb rate limit"),
    ParamSpec("MPC_Z_VEL_MAX_DN", False, 1.5, 0.1, 4.0, "m/s", "Descent rate limit"),
    ParamSpec("MPC_ACC_HOR_MAX", False, 5.0, 0.1, 15.0, "m/s^2", "Horizontal acceleration limit"),
    ParamSpec("MPC_ACC_UP_MAX", False, 4.0, 0.1, 15.0, "m/s^2", "Upward acceleration limit"),
    ParamSpec("MPC_ACC_DOWN_MAX", False, 3.0, 0.1, 15.0, "m/s^2", "Downward acceleration limit"),
    ParamSpec("MPC_XY_P", False, 0.95, 0.01, 5.0, "1/s", "Horizontal position gain"),
    ParamSpec("MPC_Z_P", False, 1.0, 0.01, 5.0, "1/s", "Vertical position gain"),
    ParamSpec("MPC_XY_VEL_P_ACC", False, 1.8, 0.1, 20.0, "1/s", "Horizontal velocity gain (1 / time constant)"),
    ParamSpec(
        "MPC_XY_VEL_I_ACC",
        False,
        0.0,
        0.0,
        60.0,
        "1/s^2",
        "Horizontal velocity integral gain (PX4's default is 0.4; 0 here: the emulator's ideal loop has none)",
    ),
    ParamSpec("MPC_Z_VEL_P_ACC", False, 4.0, 0.1, 20.0, "1/s", "Vertical velocity gain (1 / time constant)"),
    ParamSpec("MC_YAW_P", False, 2.8, 0.1, 10.0, "1/s", "Yaw gain"),
    ParamSpec("MC_YAWRATE_MAX", False, 200.0, 1.0, 1800.0, "deg/s", "Yaw rate limit"),
    ParamSpec("NAV_ACC_RAD", False, 2.0, 0.05, 200.0, "m", "Acceptance radius (rc.mc_defaults:18)"),
    ParamSpec("RTL_RETURN_ALT", False, 30.0, 0.0, 150.0, "m", "Return altitude (rc.mc_defaults:20)"),
    ParamSpec("RTL_DESCEND_ALT", False, 10.0, 0.0, 100.0, "m", "Return descend altitude (rc.mc_defaults:21)"),
    ParamSpec("RTL_MIN_DIST", False, 10.0, 0.0, 100.0, "m", "Return cone: full altitude beyond (rtl_params.c:104)"),
    ParamSpec("RTL_CONE_ANG", True, 45, 0, 90, "deg", "Return cone half angle (rtl_params.c:138)"),
    ParamSpec("SIM_CRASH_SPD", False, 1.0, 0.01, 50.0, "m/s", "Emulator: normal impact speed that is a crash"),
    ParamSpec("SIM_DRAG_XY", False, 0.0, 0.0, 10.0, "1/s", "Emulator: linear horizontal drag (SIH-like)"),
    ParamSpec("SIM_SP_DELAY", False, 0.0, 0.0, 2.0, "s", "Emulator: setpoint dead time of the velocity loop"),
)

VEHICLE_MAPPING: dict[str, VehicleMapping] = {
    "MPC_XY_VEL_MAX": VehicleMapping("max_vel_xy", float, float),
    "MPC_Z_VEL_MAX_UP": VehicleMapping("max_vel_up", float, float),
    "MPC_Z_VEL_MAX_DN": VehicleMapping("max_vel_down", float, float),
    "MPC_ACC_HOR_MAX": VehicleMapping("max_acc_xy", float, float),
    "MPC_ACC_UP_MAX": VehicleMapping("max_acc_up", float, float),
    "MPC_ACC_DOWN_MAX": VehicleMapping("max_acc_down", float, float),
    "MPC_XY_P": VehicleMapping("pos_gain_xy", float, float),
    "MPC_Z_P": VehicleMapping("pos_gain_z", float, float),
    "MPC_XY_VEL_P_ACC": VehicleMapping("vel_tau_xy", lambda v: 1.0 / v, lambda v: 1.0 / v),
    "MPC_XY_VEL_I_ACC": VehicleMapping("vel_i_xy", float, float),
    "MPC_Z_VEL_P_ACC": VehicleMapping("vel_tau_z", lambda v: 1.0 / v, lambda v: 1.0 / v),
    "MC_YAW_P": VehicleMapping("yaw_gain", float, float),
    "MC_YAWRATE_MAX": VehicleMapping("max_yaw_rate", math.radians, math.degrees),
    "SIM_CRASH_SPD": VehicleMapping("crash_speed", float, float),
    "SIM_DRAG_XY": VehicleMapping("drag_xy", float, float),
    "SIM_SP_DELAY": VehicleMapping("vel_delay_s", float, float),
}

#: The closed velocity loop identified on PX4 SITL + SIH through the service
#: (``haptic-cbf identify``'s programme, MAVSDK telemetry vs setpoints, EKF2 on the vision
#: bridge; two flights on 2026-12-25: north tau 0.71-0.75 s, dead time 0.11 s, gain
#: 0.83-0.84; east 0.63-0.64 s, 0.13-0.15 s, 0.79-0.80): a PI loop (P 1.5 1/s, I 0.3 1/s^2;
#: PX4's defaults are 1.8 / 0.4) against drag 0.6 1/s with a 0.17 s dead time, fitted on a
#: grid of the four in lockstep (two seeds each): ``fit_velocity_response`` gives north
#: 0.73 s / 0.12 s / 0.85 and east 0.62 s / 0.15 s / 0.81 on it. The loop before (P 1.9,
#: drag 0.96, 0.25 s: tau 0.51 s, dead time 0.19 s, gain 0.74) was fitted to an earlier
#: SIH flight (/work/runs/px4-sysid1, no longer on this machine) that today's build did not
#: reproduce, on either estimator (a GNSS flight the same day: 0.93 / 0.54 s, 0.06 / 0.17 s).
IDENTIFIED_LOOP: dict[str, float] = {"vel_tau_xy": 1.0 / 1.5, "vel_i_xy": 0.3, "drag_xy": 0.6, "vel_delay_s": 0.17}

# COM_OBL_RC_ACT 3..7 and NAV_RCL_ACT values -> the mode (or pseudo-mode) they give
_ACTION_TERMINATE = -1
_ACTION_DISARM = -2
_OBL_ACTIONS = {3: Mode.AUTO_RTL, 4: Mode.AUTO_LAND, 5: Mode.AUTO_LOITER, 6: _ACTION_TERMINATE, 7: _ACTION_DISARM}
_RCL_ACTIONS = {1: Mode.AUTO_LOITER, 2: Mode.AUTO_RTL, 3: Mode.AUTO_LAND, 5: _ACTION_TERMINATE, 6: _ACTION_DISARM}


def rtl_altitude(distance: float, current: float, params: dict[str, float] | object) -> float:
    """PX4's Return altitude above home (m) for a multicopter ``distance`` m from home that
    is ``current`` m above home (rtl.cpp:596-641, facts 3.2): inside NAV_ACC_RAD 2 d; up to
    RTL_MIN_DIST the cone (d / tan(RTL_CONE_ANG)), at least 2 NAV_ACC_RAD; beyond it
    RTL_RETURN_ALT; never below the current altitude, never above RTL_RETURN_ALT."""
    p = params  # a Params or a dict
    acc_rad = p["NAV_ACC_RAD"]  # type: ignore[index]
    ret = p["RTL_RETURN_ALT"]  # type: ignore[index]
    min_dist = p["RTL_MIN_DIST"]  # type: ignore[index]
    cone = p["RTL_CONE_ANG"]  # type: ignore[index]
    if cone > 0 and distance <= acc_rad:
        alt = 2.0 * distance
    elif cone > 0 and distance <= min_dist:
        alt = min(distance / math.tan(math.radians(cone)), ret)
        alt = max(alt, 2.0 * acc_rad)
    else:
        alt = max(ret, 2.0 * acc_rad)
    return min(max(alt, current), max(ret, current))


def _finite_or_nan(xs: tuple[float, float, float]) -> tuple[float, float, float]:
    """The three components as floats, NaN where not finite (NaN = "not set")."""
    a, b, c = xs
    isfinite = math.isfinite
    return (
        float(a) if isfinite(a) else math.nan,
        float(b) if isfinite(b) else math.nan,
        float(c) if isfinite(c) else math.nan,
    )


def setpoint_or_rejection(
    name: str, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float],
    acc: tuple[float, float, float], yaw: float, yaw_rate: float,
) -> Setpoint | str:  # fmt: skip
    """PX4's checks common to the local and global setpoint messages: FORCE with an
    acceleration and setpoints with nothing set are rejected (a STATUSTEXT, no signal)."""
    p, v, a = _finite_or_nan(pos), _finite_or_nan(vel), _finite_or_nan(acc)
    has_acc = a[0] == a[0] or a[1] == a[1] or a[2] == a[2]
    if has_acc and mask & 512:
        return f"{name} force not supported"
    if not (has_acc or p[0] == p[0] or p[1] == p[1] or p[2] == p[2] or v[0] == v[0] or v[1] == v[1] or v[2] == v[2]):
        return f"{name} invalid"
    y = math.nan if mask & 1024 or not math.isfinite(yaw) else wrap_pi(yaw)
    r = math.nan if mask & 2048 or not math.isfinite(yaw_rate) else float(yaw_rate)
    return Setpoint(p, v, a, y, r)


class HomeAltitudeModel:
    """PX4's home-altitude correction against GNSS (HomePosition.cpp:369-402, facts 4).

    The GNSS-minus-baro altitude offset is modelled as an Ornstein-Uhlenbeck process
    (``sigma_m``, ``tau_s``; seeded), an assumption that reproduces what the SITL showed
    (home z alternating between -1.15 and +2.01 m, SITL fact 6). While armed, in the
    first 120 s after takeoff, whenever the offset has moved more than 1 m from the one
    last applied, home.alt moves by the difference (home.alt -= d, home.z += d).
    """

    THRESHOLD_M = 1.0  # kAltitudeDifferenceThreshold, HomePosition.hpp:57
    WINDOW_S = 120.0  # kHomePositionCorrectionTimeWindow, HomePosition.hpp:58

    def __init__(self, seed: int, sigma_m: float = 1.5, tau_s: float = 8.0) -> None:
        self._rng = random.Random(seed ^ 0x4F4D45)
        self.sigma_m = sigma_m
        self.tau_s = tau_s
        self.offset = 0.0
        self.applied = 0.0
        self.corrections = 0

    def step(self, dt: float) -> None:
        decay = math.exp(-dt / self.tau_s)
        self.offset = self.offset * decay + self.sigma_m * math.sqrt(1.0 - decay * decay) * self._rng.gauss(0.0, 1.0)

    def correction(self) -> float:
        """The home-altitude change due now (m, added to the offset applied), or 0."""
        delta = self.offset - self.applied
        if abs(delta) > self.THRESHOLD_M:
            self.applied = self.offset
            self.corrections += 1
            return delta
        return 0.0


class PX4Autopilot(AutopilotBase):
    """PX4 v1.17 commander + navigator (see module docstring)."""

    mode: Mode
    user_mode: Mode

    name: ClassVar[str] = "px4"
    mav_autopilot: ClassVar[int] = M.MAV_AUTOPILOT_PX4
    default_rates_hz: ClassVar[dict[int, float]] = DEFAULT_RATES_HZ
    streamable: ClassVar[frozenset[int] | None] = None
    flight_sw_version: ClassVar[int] = FLIGHT_SW_VERSION
    capabilities: ClassVar[int] = CAPABILITIES
    param_specs: ClassVar[tuple[ParamSpec, ...]] = PARAM_SPECS
    param_encoding: ClassVar[str] = "bytewise"
    param_strict_wire: ClassVar[bool] = True
    vehicle_mapping: ClassVar[dict[str, VehicleMapping]] = VEHICLE_MAPPING
    identified_loop: ClassVar[dict[str, float]] = IDENTIFIED_LOOP
    default_estimator: ClassVar[str] = "vision"
    default_warmup_s: ClassVar[float] = 0.0
    mode_names: ClassVar[dict[int, str]] = {int(k): v for k, v in MODE_NAMES.items()}

    #: the DO_SET_MODE verdict follows the mavlink module's own ACK after this long (s);
    #: measured +8-12 ms after the first (+2-4 ms), SITL fact 3
    SECOND_ACK_DELAY_S = 0.010

    home_alt_corrections: bool = False

    def _init_modes(self) -> None:
        v = self.vehicle
        self.mode = Mode.AUTO_LOITER
        self.user_mode = Mode.AUTO_LOITER
        self.home_yaw = self.yaw
        self._takeoff_target = 0.0
        self._hold = self._hold_here()
        self._landing = False
        self._rtl_phase = ""
        self._rtl_down = 0.0
        self._home_model = HomeAltitudeModel(self.seed)
        self.takeoff_time = math.nan
        if v.armed and not v.on_ground:
            self._enter_hold()

    # ------------------------------------------------------------------ state
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 on ground, 2 in air, 3 taking off, 4 landing."""
        if self.vehicle.on_ground:
            return 1
        if self.mode == Mode.AUTO_TAKEOFF:
            return 3
        if self.mode == Mode.AUTO_LAND or (self.mode == Mode.AUTO_RTL and self._landing):
            return 4
        return 2

    def base_mode(self) -> int:
        """HEARTBEAT.base_mode as PX4 fills it."""
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.vehicle.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode.main == 4:
            base |= M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif self.mode == Mode.OFFBOARD:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        return base

    def system_status(self) -> int:
        """MAV_STATE: EMERGENCY when crashed, CRITICAL in failsafe (measured in Return,
        SITL fact 5), ACTIVE armed, STANDBY."""
        v = self.vehicle
        if v.crashed:
            return M.MAV_STATE_EMERGENCY
        if self.failsafe and v.armed:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if v.armed else M.MAV_STATE_STANDBY

    def heartbeat(self) -> tuple[int, int, int, int, int]:
        return (self.mav_type, self.mav_autopilot, self.base_mode(), int(self.mode), self.system_status())

    def sys_status_sensors(self) -> tuple[int, int, int]:
        sensors = (
            M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS
            | M.MAV_SYS_STATUS_SENSOR_BATTERY
        )  # fmt: skip
        control = (
            M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        )  # fmt: skip
        v = self.vehicle
        present = sensors | control | M.MAV_SYS_STATUS_PREARM_CHECK
        enabled = sensors | (control if v.armed else 0) | M.MAV_SYS_STATUS_PREARM_CHECK
        health = present
        if not self.warm:
            health &= ~(M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_PREARM_CHECK)
        if v.crashed:
            health &= ~(M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_PREARM_CHECK)
        return present, enabled, health

    def _enter_hold(self) -> None:
        self._hold = self._hold_here()
        self.mode = Mode.AUTO_LOITER
        self._fly(self._hold)

    def offboard_signal(self) -> bool:
        """True while the last setpoint is younger than COM_OF_LOSS_T (module docstring)."""
        return self.time < self._last_sp_time + self.params["COM_OF_LOSS_T"]

    def _loss_action(self) -> int:
        """The offboard-loss action (a Mode or a pseudo-mode), module docstring."""
        act = int(self.params["COM_OBL_RC_ACT"])
        if act in (0, 1, 2):  # Position / Altitude / Stabilized need RC: there is none
            return _RCL_ACTIONS.get(int(self.params["NAV_RCL_ACT"]), Mode.AUTO_RTL)
        return _OBL_ACTIONS[act]

    # ------------------------------------------------------------- commands
    def arm(self, force: bool = False) -> Outcome:
        """MAV_CMD_COMPONENT_ARM_DISARM(1)."""
        v = self.vehicle
        if v.armed:
            return Outcome(CommandResult.ACCEPTED)
        if v.crashed:
            return self._deny_arm("vehicle crashed, reboot to reset")
        if not force:
            if not self.warm:
                return self._deny_arm("local position estimate not valid yet")
            if v.clearance < 0.0:
                return self._deny_arm("vehicle overlaps an obstacle")
            if self.mode == Mode.OFFBOARD and not self.offboard_signal():
                return self._deny_arm("no offboard signal")
            if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL):
                return self._deny_arm(f"{MODE_NAMES[self.mode]} mode not armable")
            if not v.on_ground:
                return self._deny_arm("not landed")
        v.arm()
        self.armed_at = self.time
        self.landed_at = math.nan
        self.took_off = False
        self.failsafe = False
        if self.mode == Mode.AUTO_LOITER:
            self._enter_hold()
        self.say(Severity.INFO, "Armed by external command")
        return Outcome(CommandResult.ACCEPTED)

    def _deny_arm(self, reason: str) -> Outcome:
        text = f"Arming denied: {reason}"
        self.say(Severity.CRITICAL, text)
        return Outcome(CommandResult.TEMPORARILY_REJECTED, text)  # PX4's verdict for a denied transition

    def disarm(self, force: bool = False) -> Outcome:
        """MAV_CMD_COMPONENT_ARM_DISARM(0); refused in the air unless forced."""
        v = self.vehicle
        if not v.armed:
            return Outcome(CommandResult.ACCEPTED)
        if self.in_air and not force:
            text = "Disarming denied: not landed"
            self.say(Severity.CRITICAL, text)
            return Outcome(CommandResult.TEMPORARILY_REJECTED, text)
        self._disarm("Disarmed by external command")
        return Outcome(CommandResult.ACCEPTED)

    def _disarm(self, text: str) -> None:
        self.vehicle.disarm()
        self.armed_at = math.nan
        self.failsafe = False
        self.say(Severity.INFO, text)
        if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.AUTO_TAKEOFF, Mode.TERMINATION):
            self.mode = self.user_mode = Mode.AUTO_LOITER

    def takeoff(self, altitude: float | None = None) -> Outcome:
        """MAV_CMD_NAV_TAKEOFF to ``altitude`` m above home (None: MIS_TAKEOFF_ALT)."""
        v = self.vehicle
        if v.crashed:
            return self._deny("Takeoff denied: vehicle crashed", CommandResult.TEMPORARILY_REJECTED)
        if not v.armed:
            return self._deny("Takeoff denied: disarmed, arm first", CommandResult.TEMPORARILY_REJECTED)
        alt = self.params["MIS_TAKEOFF_ALT"] if altitude is None or not math.isfinite(altitude) else altitude
        if v.params.fixed_altitude is not None:
            alt = v.params.fixed_altitude
        if alt <= 0.0:
            return self._deny("Takeoff denied: altitude must be above home")
        self._takeoff_target = self.home[2] - alt
        self.mode = self.user_mode = Mode.AUTO_TAKEOFF
        n, e, *_ = self.estimate_local()
        self._hold = Setpoint.hold(n, e, self._takeoff_target, self.yaw)
        return Outcome(CommandResult.ACCEPTED)

    def _deny(self, text: str, result: CommandResult = CommandResult.DENIED) -> Outcome:
        self.say(Severity.CRITICAL, text)
        return Outcome(result, text)

    def land(self) -> Outcome:
        """MAV_CMD_NAV_LAND at the current position."""
        return self.set_mode(Mode.AUTO_LAND)

    def return_to_launch(self) -> Outcome:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return self.set_mode(Mode.AUTO_RTL)

    def set_mode_command(
        self, base_mode: float, custom_mode: float, custom_sub_mode: float
    ) -> list[tuple[float, Outcome]]:
        """DO_SET_MODE gets two COMMAND_ACKs: ACCEPTED from the mavlink module at once
        (mavlink_receiver.cpp:564-565, 627-628, 763-764), then commander's own verdict
        (SITL fact 3: +8-12 ms, e.g. TEMPORARILY_REJECTED for Offboard without a stream)."""
        verdict = self._mode_from(base_mode, custom_mode, custom_sub_mode)
        return [(0.0, Outcome(CommandResult.ACCEPTED)), (self.SECOND_ACK_DELAY_S, verdict)]

    def set_mode_message(self, base_mode: int, custom_mode: int) -> Outcome:
        return self._mode_from(float(base_mode), float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF))

    def _mode_from(self, base: float, main: float, sub: float) -> Outcome:
        if not (math.isfinite(base) and math.isfinite(main)):
            return Outcome(CommandResult.DENIED, "bad mode")
        if not int(base) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Outcome(CommandResult.UNSUPPORTED, "only PX4 custom modes")
        mode = Mode.from_main_sub(int(main), int(sub) if math.isfinite(sub) else 0)
        if mode is None or mode == Mode.TERMINATION:
            return Outcome(CommandResult.UNSUPPORTED, "unknown mode")
        return self.set_mode(mode)

    def set_mode(self, mode: Mode) -> Outcome:
        """A user mode change (DO_SET_MODE's verdict); it becomes the intended mode."""
        v = self.vehicle
        if mode in _NO_RC_MODES:
            return self._deny(
                f"Switching to {MODE_NAMES[mode]} is currently not available", CommandResult.TEMPORARILY_REJECTED
            )
        if mode == self.mode and mode == self.user_mode:
            return Outcome(CommandResult.ACCEPTED)
        if mode == Mode.OFFBOARD:
            if not self.offboard_signal():
                return self._deny(
                    "Switching to Offboard is currently not available", CommandResult.TEMPORARILY_REJECTED
                )
            self.mode = self.user_mode = Mode.OFFBOARD
            self.failsafe = False
            if self._offboard_sp is not None:
                self._fly_offboard(self._offboard_sp)
            return Outcome(CommandResult.ACCEPTED)
        if mode == Mode.AUTO_TAKEOFF:
            return self.takeoff(None)
        self.failsafe = False  # a user mode change takes over from a failsafe (framework.cpp:503-520)
        if mode == Mode.AUTO_LOITER:
            self.user_mode = Mode.AUTO_LOITER
            self._enter_hold()
            return Outcome(CommandResult.ACCEPTED)
        if mode in (Mode.AUTO_LAND, Mode.AUTO_RTL):
            if v.crashed:
                return self._deny(f"Switching to {MODE_NAMES[mode]} is currently not available")
            self.user_mode = mode
            self._start_auto(mode)
            return Outcome(CommandResult.ACCEPTED)
        return self._deny(f"Switching to {MODE_NAMES[mode]} is currently not available", CommandResult.UNSUPPORTED)

    def _start_auto(self, mode: Mode) -> None:
        """Enter Land or Return (as nav state; the intention is the caller's business)."""
        self.mode = mode
        self._landing = mode == Mode.AUTO_LAND
        self._hold = self._hold_here()
        if mode == Mode.AUTO_RTL:
            self._start_return()

    def _start_return(self) -> None:
        n, e, d, *_ = self.estimate_local()
        if self.vehicle.on_ground:
            self._rtl_phase = "idle"
            return
        dist = math.hypot(n - self.home[0], e - self.home[1])
        current = self.home[2] - d
        alt = rtl_altitude(dist, current, self.params)
        if self.vehicle.params.fixed_altitude is not None:
            alt = current  # the vertical axis is pinned (emulator option): no climb
        self._rtl_down = self.home[2] - alt
        self._rtl_phase = "climb" if alt > current + 0.1 else "return"
        self.say(
            Severity.INFO,
            f"RTL: start return at {self.home_alt + alt:.0f} m ({alt:.0f} m above destination)",
        )

    def offboard_setpoint(self, setpoint: Setpoint) -> None:
        """A setpoint arrived (local frame): feeds the signal; flown in Offboard. With the
        signal back during an offboard-loss failsafe, Offboard resumes (module docstring)."""
        self._last_sp_time = self.time
        self._offboard_sp = setpoint
        if self.failsafe and self.user_mode == Mode.OFFBOARD and self.vehicle.armed:
            self.failsafe = False
            self.mode = Mode.OFFBOARD
            self._landing = False
        if self.mode == Mode.OFFBOARD:
            self._fly_offboard(setpoint)
        else:
            self.vehicle.setpoint_count += 1  # received (ground truth), not flown

    def setpoint_from_local_ned(
        self, frame: int, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float],
        acc: tuple[float, float, float], yaw: float, yaw_rate: float,
    ) -> Setpoint | str | None:  # fmt: skip
        """As PX4 v1.17's receiver (mavlink_receiver.cpp:1040-1159, facts 6.3): LOCAL_NED as
        given (per-component ignore bits); BODY_NED velocity (all three or none) and
        acceleration rotated by the heading, position ignored; other frames, FORCE and
        empty setpoints are rejected with a STATUSTEXT and do not count as signal."""
        nan = math.nan
        if frame == M.MAV_FRAME_LOCAL_NED:
            p = (nan if mask & 1 else pos[0], nan if mask & 2 else pos[1], nan if mask & 4 else pos[2])
            v = (nan if mask & 8 else vel[0], nan if mask & 16 else vel[1], nan if mask & 32 else vel[2])
            a = (nan if mask & 64 else acc[0], nan if mask & 128 else acc[1], nan if mask & 256 else acc[2])
        elif frame == M.MAV_FRAME_BODY_NED:
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            p = (nan, nan, nan)
            v = (nan, nan, nan) if mask & (8 | 16 | 32) else (c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2])
            a = (
                (nan, nan, nan)
                if mask & (64 | 128 | 256)
                else (c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2])
            )
        else:
            return f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported"
        return setpoint_or_rejection("SET_POSITION_TARGET_LOCAL_NED", mask, p, v, a, yaw, yaw_rate)

    def _failsafe(self) -> None:
        self.failsafe = True
        self.say(Severity.CRITICAL, "Failsafe activated")
        action = self._loss_action()
        if action == _ACTION_TERMINATE:
            self.say(Severity.WARNING, "Offboard signal lost: flight termination")
            self.mode = Mode.TERMINATION
            self.vehicle.disarm()
            return
        if action == _ACTION_DISARM:
            self.say(Severity.WARNING, "Offboard signal lost: disarming")
            self._disarm("Disarmed by failsafe")
            return
        mode = Mode(action)
        self.say(Severity.WARNING, f"Offboard signal lost: switching to {MODE_NAMES[mode]}")
        if mode == Mode.AUTO_LOITER:
            self._enter_hold()
        else:
            self._start_auto(mode)

    # ----------------------------------------------------------------- step
    def _step_modes(self, dt: float) -> None:
        v = self.vehicle
        if self.home_alt_corrections and v.armed and self.took_off:
            self._home_model.step(dt)
            if self.time - self.takeoff_time <= HomeAltitudeModel.WINDOW_S:
                delta = self._home_model.correction()
                if delta:  # home.alt -= offset_new; home.z += offset_new (HomePosition.cpp:390-402)
                    self.home_alt -= delta
                    self.home = (self.home[0], self.home[1], self.home[2] + delta)
        if v.armed:
            if self.mode == Mode.OFFBOARD:
                if not self.offboard_signal():
                    self._failsafe()
            elif self.mode == Mode.AUTO_TAKEOFF:
                self._fly_takeoff()
            elif self.mode == Mode.AUTO_LAND:
                self._fly_land()
            elif self.mode == Mode.AUTO_RTL:
                self._fly_return()
        elif self.mode == Mode.OFFBOARD and not self.offboard_signal():
            self.mode = self.user_mode = Mode.AUTO_LOITER

    def _after_physics(self, was_on_ground: bool) -> None:
        v = self.vehicle
        if v.armed:
            if was_on_ground and not v.on_ground and not self.took_off:
                self.took_off = True
                self.takeoff_time = v.t
                self.say(Severity.INFO, "Takeoff detected")
            if not was_on_ground and v.on_ground:
                self.landed_at = v.t
                self.say(Severity.INFO, "Landing detected")
            if v.on_ground:
                self._auto_disarm()
            else:
                self.landed_at = math.nan

    def _auto_disarm(self) -> None:
        v, p = self.vehicle, self.params
        if self.took_off or self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL):
            if math.isnan(self.landed_at):
                self.landed_at = v.t
            if p["COM_DISARM_LAND"] >= 0 and v.t - self.landed_at >= p["COM_DISARM_LAND"]:
                self._disarm("Disarmed by landing")
        elif (
            self.mode != Mode.AUTO_TAKEOFF
            and p["COM_DISARM_PRFLT"] >= 0
            and v.t - self.armed_at >= p["COM_DISARM_PRFLT"]
        ):
            self._disarm("Disarmed by auto preflight disarming")

    def _fly_takeoff(self) -> None:
        p = self.params
        hold = self._hold
        d = self.estimate_local()[2]
        remaining = self._takeoff_target - d  # < 0: still below the target
        if abs(remaining) < 0.05:
            self.mode = self.user_mode = Mode.AUTO_LOITER
            self._hold = Setpoint.hold(hold.position[0], hold.position[1], self._takeoff_target, hold.yaw)
            self._fly(self._hold)
            return
        speed = min(p["MPC_TKO_SPEED"], self.vehicle.params.pos_gain_z * abs(remaining) + 0.1)
        self._fly(
            Setpoint(
                position=(hold.position[0], hold.position[1], math.nan),
                velocity=(0.0, 0.0, -speed if remaining < 0 else speed),
                yaw=hold.yaw,
            )
        )

    def _fly_land(self) -> None:
        hold = self._hold
        self._fly(
            Setpoint(
                position=(hold.position[0], hold.position[1], math.nan),
                velocity=(0.0, 0.0, self.params["MPC_LAND_SPEED"]),
                yaw=hold.yaw,
            )
        )

    def _fly_return(self) -> None:
        """RtlDirect: CLIMBING at the current position, MOVE_TO_LOITER home at the return
        altitude, then (RTL_LAND_DELAY 0) LAND directly (rtl_direct.cpp:145-253)."""
        p = self.params
        if self._landing or self._rtl_phase == "idle":
            if self._rtl_phase != "idle":
                self._fly_land()
            return
        n, e, d, *_ = self.estimate_local()
        hold = self._hold
        if self._rtl_phase == "climb":
            if d <= self._rtl_down + 0.1:
                self._rtl_phase = "return"
            else:
                speed = min(p["MPC_Z_V_AUTO_UP"], self.vehicle.params.pos_gain_z * (d - self._rtl_down) + 0.1)
                self._fly(
                    Setpoint(position=(hold.position[0], hold.position[1], math.nan), velocity=(0.0, 0.0, -speed),
                             yaw=hold.yaw)
                )  # fmt: skip
                return
        dn, de = self.home[0] - n, self.home[1] - e
        dist = math.hypot(dn, de)
        if dist < 0.3:
            self._landing = True
            self._hold = Setpoint.hold(self.home[0], self.home[1], d, hold.yaw)
            self._fly_land()
            return
        speed = min(p["MPC_XY_CRUISE"], self.vehicle.params.max_vel_xy, self.vehicle.params.pos_gain_xy * dist)
        self._fly(
            Setpoint(
                position=(math.nan, math.nan, self._rtl_down),
                velocity=(speed * dn / dist, speed * de / dist, math.nan),
                yaw=hold.yaw,
            )
        )

    # --------------------------------------------------------------- PX4 quirks
    @staticmethod
    def message_interval_result(msg_id: int) -> CommandResult | None:
        """PX4 refuses to change the HEARTBEAT rate (SET_MESSAGE_INTERVAL id 0 -> FAILED,
        SITL fact 12); None: no special case."""
        return CommandResult.FAILED if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT else None
