"""ArduCopter 4.7 (SITL, quad): modes, failsafes and MAVLink personality (pure: no I/O).

Sources are named per behaviour: the ArduPilot tree ``blitzy-public-samples/ardupilot-blitzy``
@ ``90700977`` (path:line, as read in /work/notes/autopilot_facts.md, "facts N"), the
ArduCopter SITL README (/work/shared/sitl/ardupilot-sitl/README.md, "SITL fact N"), or
the probe of this work package ("probe": MAVSDK 4.1 and pymavlink against ArduCopter
4.7 SITL -I 3 through a logging UDP proxy, 2026-12-15; summarised in the tests).

What a companion computer meets, and this flavour does:

* HEARTBEAT type QUADROTOR, autopilot ARDUPILOTMEGA (3), custom_mode = the copter mode
  number (mode.h:77-109); base_mode CUSTOM | STABILIZE | MANUAL_INPUT, + GUIDED_ENABLED
  in modes that run the position controller, + SAFETY_ARMED (GCS_MAVLink_Copter.cpp:29-60;
  probe: 81 in STABILIZE, 89 in GUIDED disarmed, 217 armed in GUIDED / BRAKE / RTL / LAND);
  system_status STANDBY while landed (also armed, before takeoff), ACTIVE in the air,
  CRITICAL in a failsafe, BOOT for the first 2 s (GCS_MAVLink_Copter.cpp:67-83; probe).
* Nothing streams until asked (GCS_MAVLink_Parameters.cpp:59-69, SITL fact 1): HEARTBEAT,
  STATUSTEXT and replies only, per link, until SET_MESSAGE_INTERVAL or a ``MAVn_<group>``
  stream-rate parameter (``MAV1_*`` the first link, ``MAV2_*`` the second; SITL fact 2:
  MAV2_POSITION=10 gave GLOBAL_POSITION_INT at 10 Hz). EXTENDED_SYS_STATE is in no
  stream group. ODOMETRY and ESTIMATOR_STATUS are not sent at all: their
  SET_MESSAGE_INTERVAL is DENIED with "No ap_message for mavlink id (N)" (probe;
  GCS_Common.cpp:1025-1200, facts 13.2). param3 != 0 is DENIED (GCS_Common.cpp:3159-3165).
* Exactly one COMMAND_ACK per command (GCS_Common.cpp:5308-5330, facts 14.1).
* Estimator warm-up (SITL fact 3; probe): GPS found at ~10 s, EKF origin and HOME_POSITION
  at ~20 s, "EKF3 IMU0 is using GPS" and LOCAL_POSITION_NED from ~41 s; "PreArm: Need
  Position Estimate" every 30 s before. Arming is FAILED before ("Arm: Accels
  inconsistent" at 10 s) except, from ~25 s, in STABILIZE (probe; SITL fact 4: a takeoff
  then fails, "Mode change to GUIDED failed: requires position"). ``warmup_s`` scales this
  (GPS, home and STABILIZE arming at 1/4, 1/2 and 0.6 of it).
* Arm: ACCEPTED with "Arming motors"; refused in BRAKE, LAND, RTL ("Arm: BRAKE mode not
  armable", mode.h:844-857, 1267-1280; SITL fact 5); home is reset to the arming position
  (probe: HOME_POSITION moved after arming). Auto-disarm after DISARM_DELAY (10 s) landed.
* Mode changes while armed into a mode that needs a position fail without one ("Mode
  change to GUIDED failed: requires position", SITL fact 4); disarmed they are accepted
  (SITL fact 12, probe: GUIDED at 11 s).
* Takeoff (NAV_TAKEOFF, GUIDED): FAILED unless armed, landed and in GUIDED (takeoff.cpp:18-34,
  probe: FAILED in the air); the climb starts ~3 s after the command (probe: 3.3 s;
  SITL fact 7: 2.5 s after arming) and follows WPNAV_ACCEL_Z / WPNAV_SPEED_UP.
* GUIDED takes SET_POSITION_TARGET_LOCAL_NED only in GUIDED (facts 14.3); a velocity (or
  acceleration) target is flown until GUID_TIMEOUT (3 s) without a new one, then the
  copter decelerates through its shaper and hovers, still in GUIDED (mode_guided.cpp:811-819,
  facts 9; probe: 0.8 m/s held 3.0 s after the last setpoint, stopped 1.2 s later).
* MAVSDK 4.1 maps its "Hold" to BRAKE (17) and decodes BRAKE as HOLD: offboard.stop() and
  the Hold-before-arm send DO_SET_MODE(129, 17) (probe; SITL fact 5. The MAVSDK source read
  in facts 10.1 maps Hold to LOITER: that is not what 4.1.0 sends). BRAKE stops through the
  position controller's shaper (mode_brake.cpp: a zero velocity target; its
  BRAKE_MODE_DECEL_RATE 7.5 m/s^2, config.h:467, is an upper bound the emulator does not
  reach: it stops as from a GUID_TIMEOUT, not measured from speed) and holds (probe: 20 s
  within 3 cm).
  LOITER (and POSHOLD, ALT_HOLD, STABILIZE) fly the pilot's sticks, and the SITL's
  simulated RC holds the throttle at its minimum (RC_CHANNELS chan3 1000): the copter
  descends at the pilot's full rate and lands, then disarms after DISARM_DELAY (probe:
  from 2 m, "SIM Hit ground at 2.42 m/s" 1.5 s after the switch). SIM_RC_THR_PWM 1500
  makes it hold. With no RC at all (SIM_RC_FAIL=1) a landed copter gets "Radio Failsafe -
  Disarming" (probe; not emulated).
* RTL climbs to max(RTL_ALT, current) capped by the cone RTL_CONE_SLOPE * distance (at least
  RTL_ALT_MIN 0.3 m above current ... mode_rtl.cpp:478-513), flies home at WPNAV_SPEED,
  waits RTL_LOIT_TIME, descends at WPNAV_SPEED_DN then LAND_SPEED below LAND_ALT_LOW and
  lands (probe: 15 m from 1.5 m at 6.3 m from home, 5 s over home, landed_state LANDING
  only in the final descent). LAND descends at LAND_SPEED (0.5 m/s) and disarms once
  landed (SITL fact 11).
* GCS failsafe: FS_GCS_ENABLE (default 0 = off) after FS_GCS_TIMEOUT without a HEARTBEAT
  from MAV_GCS_SYSID (255; MAVSDK's default sysid 245 never counts), skipped in LOITER /
  BRAKE with FS_OPTIONS bit 4 (events.cpp:126-226, facts 12).
* Parameters: ArduPilot names and types, values "cast" to float (PARAM_ENCODE_C_CAST),
  stored as sent (no range check over MAVLink); a read by name answers param_index 65535
  (probe: GUID_TIMEOUT REAL32, FS_GCS_ENABLE INT8, MAV_GCS_SYSID INT16, RTL_ALT INT32 ...).
* SIM_STATE (id 108) ground truth on request, as SITL sends it (GCS_Common.cpp:6613-6623).
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import ClassVar

from pymavlink.dialects.v20 import common as mavlink

from sim.autopilot import (
    PARAM_INT8,
    PARAM_INT16,
    PARAM_INT32,
    PARAM_REAL32,
    AutopilotBase,
    CommandResult,
    Outcome,
    ParamSpec,
    Severity,
    VehicleMapping,
)
from sim.vehicle import Setpoint, VehicleParams, wrap_pi

__all__ = [
    "DEFAULT_RATES_HZ",
    "EKF_STATUS_REPORT_ID",
    "FLIGHT_SW_VERSION",
    "MODE_NAMES",
    "PARAM_SPECS",
    "ArduCopterAutopilot",
    "CopterMode",
]

M = mavlink
#: EKF_STATUS_REPORT (ardupilotmega dialect)
EKF_STATUS_REPORT_ID = 193


class CopterMode(IntEnum):
    """ArduCopter ``Mode::Number`` (ArduCopter/mode.h:77-109, facts 11.1)."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28


MODE_NAMES = {m: m.name for m in CopterMode}

#: modes that run the horizontal position controller (HEARTBEAT GUIDED_ENABLED, facts 11.3)
_POSITION_MODES = {
    CopterMode.AUTO, CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL, CopterMode.CIRCLE, CopterMode.LAND,
    CopterMode.POSHOLD, CopterMode.BRAKE, CopterMode.SMART_RTL, CopterMode.FOLLOW, CopterMode.ZIGZAG,
    CopterMode.AUTO_RTL,
}  # fmt: skip
#: modes whose entry needs a position estimate when armed (SITL fact 4)
_NEEDS_POSITION = _POSITION_MODES - {CopterMode.LAND}
#: modes this emulator flies (others are refused)
_EMULATED = {
    CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL,
    CopterMode.LAND, CopterMode.POSHOLD, CopterMode.BRAKE,
}  # fmt: skip
#: modes flown from the pilot's sticks (the SITL's simulated RC)
_PILOT_MODES = {CopterMode.LOITER, CopterMode.POSHOLD, CopterMode.ALT_HOLD, CopterMode.STABILIZE}
#: not armable (mode.h:844-857 BRAKE, 1267-1280 LAND; RTL and AUTO likewise)
_NOT_ARMABLE = {CopterMode.BRAKE, CopterMode.LAND, CopterMode.RTL, CopterMode.AUTO, CopterMode.SMART_RTL}

#: ArduCopter 4.7.0-dev as AUTOPILOT_VERSION.flight_sw_version (type 0 = dev)
FLIGHT_SW_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 0
CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)  # fmt: skip

#: Nothing but HEARTBEAT by default (GCS_MAVLink_Parameters.cpp:59-69; SITL fact 1).
DEFAULT_RATES_HZ: dict[int, float] = {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0}

#: what SET_MESSAGE_INTERVAL / REQUEST_MESSAGE accept (of what the emulator builds;
#: GCS_Common.cpp:1025-1200, facts 13.2)
STREAMABLE = frozenset(
    {
        M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
        M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_HOME_POSITION,
        M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, M.MAVLINK_MSG_ID_SYSTEM_TIME,
        M.MAVLINK_MSG_ID_SIM_STATE, EKF_STATUS_REPORT_ID, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
        M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    }
)  # fmt: skip


def _p(name: str, ptype: int, default: float, lo: float, hi: float, unit: str, desc: str) -> ParamSpec:
    return ParamSpec(name, ptype != PARAM_REAL32, default, lo, hi, unit, desc, ptype=ptype)


#: The stream groups of the ``MAVn_*`` rate parameters (Hz) with the messages the emulator
#: builds (GCS_MAVLink_Parameters.cpp:239-373, facts 13.3; EXTENDED_SYS_STATE is in none).
STREAM_GROUPS: dict[str, tuple[int, ...]] = {
    "EXT_STAT": (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT),
    "POSITION": (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    "EXTRA1": (M.MAVLINK_MSG_ID_ATTITUDE,),
    "EXTRA2": (M.MAVLINK_MSG_ID_VFR_HUD,),
    "EXTRA3": (EKF_STATUS_REPORT_ID,),
}
#: ``MAVn_*`` for the first this many links (MAV1 = the first link; SITL fact 2)
STREAM_LINKS = 3


def stream_param(name: str) -> tuple[int, tuple[int, ...]] | None:
    """(link index, message ids) of a ``MAVn_<GROUP>`` parameter, else None."""
    if len(name) > 5 and name.startswith("MAV") and name[3].isdigit() and name[4] == "_":
        group = STREAM_GROUPS.get(name[5:])
        if group is not None:
            return int(name[3]) - 1, group
    return None


#: Names, MAVLink types and defaults as the 4.7 SITL reports them (probe), ranges from
#: the parameter docs (Parameters.cpp); SIM_* are the emulator's own.
PARAM_SPECS: tuple[ParamSpec, ...] = (
    _p("GUID_TIMEOUT", PARAM_REAL32, 3.0, 0.1, 5.0, "s", "Guided velocity timeout (Parameters.cpp:982-988)"),
    _p("GUID_OPTIONS", PARAM_INT32, 0, 0, 2**31 - 1, "", "Guided options"),
    _p("FS_GCS_ENABLE", PARAM_INT8, 0, 0, 7, "", "GCS failsafe: 0 off, 1 RTL, 3/6 RTL, 4/5 Land, 7 Brake"),
    _p("FS_GCS_TIMEOUT", PARAM_REAL32, 5.0, 2.0, 120.0, "s", "GCS failsafe timeout (Parameters.cpp:944-951)"),
    _p("FS_OPTIONS", PARAM_INT32, 16, 0, 2**31 - 1, "", "Failsafe options (bit 4: continue if pilot control)"),
    _p("MAV_GCS_SYSID", PARAM_INT16, 255, 1, 255, "", "System id of the GCS whose heartbeats count"),
    _p("WPNAV_SPEED", PARAM_REAL32, 1000.0, 10.0, 2000.0, "cm/s", "Horizontal speed"),
    _p("WPNAV_ACCEL", PARAM_REAL32, 250.0, 50.0, 500.0, "cm/s^2", "Horizontal acceleration (shaper)"),
    _p("WPNAV_SPEED_UP", PARAM_REAL32, 250.0, 10.0, 1000.0, "cm/s", "Climb speed"),
    _p("WPNAV_SPEED_DN", PARAM_REAL32, 150.0, 10.0, 500.0, "cm/s", "Descent speed"),
    _p("WPNAV_ACCEL_Z", PARAM_REAL32, 100.0, 50.0, 500.0, "cm/s^2", "Vertical acceleration"),
    _p("PSC_JERK_XY", PARAM_REAL32, 5.0, 1.0, 20.0, "m/s^3", "Horizontal jerk (shaper)"),
    _p("PSC_JERK_Z", PARAM_REAL32, 5.0, 1.0, 50.0, "m/s^3", "Vertical jerk"),
    _p("PSC_VELXY_P", PARAM_REAL32, 2.0, 0.1, 6.0, "1/s", "Horizontal velocity P"),
    _p("PSC_VELXY_I", PARAM_REAL32, 1.0, 0.0, 10.0, "1/s^2", "Horizontal velocity I"),
    _p("PSC_VELXY_D", PARAM_REAL32, 0.25, 0.0, 1.0, "", "Horizontal velocity D (not emulated)"),
    _p("PSC_POSXY_P", PARAM_REAL32, 1.0, 0.5, 2.0, "1/s", "Horizontal position P"),
    _p("PSC_POSZ_P", PARAM_REAL32, 1.0, 1.0, 3.0, "1/s", "Vertical position P"),
    _p("PSC_VELZ_P", PARAM_REAL32, 5.0, 1.0, 8.0, "1/s", "Vertical velocity P"),
    _p("LAND_SPEED", PARAM_INT16, 50, 30, 200, "cm/s", "Final landing speed"),
    _p("LAND_SPEED_HIGH", PARAM_INT16, 0, 0, 2500, "cm/s", "Landing speed above LAND_ALT_LOW (0: WPNAV_SPEED_DN)"),
    _p("LAND_ALT_LOW", PARAM_INT16, 1000, 100, 10000, "cm", "Altitude of the final landing stage"),
    _p("RTL_ALT", PARAM_INT32, 1500, 0, 300000, "cm", "RTL altitude (0: current)"),
    _p("RTL_ALT_FINAL", PARAM_INT16, 0, 0, 1000, "cm", "RTL final altitude (0: land)"),
    _p("RTL_CONE_SLOPE", PARAM_REAL32, 3.0, 0.0, 10.0, "", "RTL cone slope (0: no cone)"),
    _p("RTL_SPEED", PARAM_INT16, 0, 0, 2000, "cm/s", "RTL speed (0: WPNAV_SPEED)"),
    _p("RTL_LOIT_TIME", PARAM_INT32, 5000, 0, 60000, "ms", "RTL loiter time above home"),
    _p("RTL_CLIMB_MIN", PARAM_INT16, 0, 0, 3000, "cm", "RTL minimum climb"),
    _p("DISARM_DELAY", PARAM_INT8, 10, 0, 127, "s", "Auto-disarm delay when landed (0: off)"),
    _p("PILOT_SPEED_UP", PARAM_INT16, 250, 50, 500, "cm/s", "Pilot climb speed"),
    _p("PILOT_SPEED_DN", PARAM_INT16, 0, 0, 500, "cm/s", "Pilot descent speed (0: PILOT_SPEED_UP)"),
    _p("SIM_RC_THR_PWM", PARAM_INT16, 1000, 900, 2100, "us", "Emulator: the RC throttle stick (SITL's RC: 1000)"),
    *(
        _p(f"MAV{n}_{group}", PARAM_INT16, 0, 0, 50, "Hz", f"Stream rate of the {group} group on MAVLink port {n}")
        for n in range(1, STREAM_LINKS + 1)
        for group in STREAM_GROUPS
    ),
    _p("SIM_CRASH_SPD", PARAM_REAL32, 1.0, 0.01, 50.0, "m/s", "Emulator: normal impact speed that is a crash"),
    _p("SIM_SHAPE_ENA", PARAM_INT8, 1, 0, 1, "", "Emulator: 1 shape velocity targets (WPNAV_ACCEL, PSC_JERK_XY)"),
    _p("SIM_SP_DELAY", PARAM_REAL32, 0.0, 0.0, 2.0, "s", "Emulator: setpoint dead time of the velocity loop"),
)

VEHICLE_MAPPING: dict[str, VehicleMapping] = {
    "WPNAV_SPEED": VehicleMapping("max_vel_xy", lambda v: v / 100.0, lambda v: v * 100.0),
    "WPNAV_SPEED_UP": VehicleMapping("max_vel_up", lambda v: v / 100.0, lambda v: v * 100.0),
    "WPNAV_SPEED_DN": VehicleMapping("max_vel_down", lambda v: v / 100.0, lambda v: v * 100.0),
    "PSC_VELXY_P": VehicleMapping("vel_tau_xy", lambda v: 1.0 / v, lambda v: 1.0 / v),
    "PSC_VELXY_I": VehicleMapping("vel_i_xy", float, float),
    "PSC_POSXY_P": VehicleMapping("pos_gain_xy", float, float),
    "PSC_POSZ_P": VehicleMapping("pos_gain_z", float, float),
    "PSC_VELZ_P": VehicleMapping("vel_tau_z", lambda v: 1.0 / v, lambda v: 1.0 / v),
    "SIM_CRASH_SPD": VehicleMapping("crash_speed", float, float),
    "SIM_SP_DELAY": VehicleMapping("vel_delay_s", float, float),
}

#: The copter's own vehicle defaults (WPNAV_SPEED 10 m/s, WPNAV_SPEED_UP/DN 2.5/1.5 m/s,
#: PSC_VELZ_P 5, PSC_POSXY_P 1; AC_WPNav.cpp / AC_PosControl.cpp:51-70, facts 15).
FLAVOUR_VEHICLE: dict[str, float] = {
    "max_vel_xy": 10.0, "max_vel_up": 2.5, "max_vel_down": 1.5, "vel_tau_z": 0.2, "pos_gain_xy": 1.0,
    "vel_tau_xy": 0.5,
}  # fmt: skip

#: The loop identified against ArduCopter 4.7 SITL (/work/runs/ap-sysid1): the GUIDED
#: shaper (WPNAV_ACCEL 2.5 m/s^2, PSC_JERK_XY 5 m/s^3), PSC_VELXY_P/I 2 / 1, and a 0.15 s
#: dead time; ``fit_velocity_response`` gives tau ~0.5 s, delay ~0.3 s, gain 1.0, no
#: overshoot on it, as on the SITL (tests/sim/test_identification.py).
IDENTIFIED_LOOP: dict[str, float] = {
    "vel_tau_xy": 0.5, "vel_i_xy": 1.0, "shape_accel_xy": 2.5, "shape_jerk_xy": 5.0, "vel_delay_s": 0.15,
}  # fmt: skip

TAKEOFF_DELAY_S = 3.0  # takeoff command to climb (probe 3.3 s; SITL fact 7: 2.5 s after arming)
LAND_DETECT_S = 1.0  # LAND_DETECTOR_TRIGGER_SEC (config.h:341)
PREARM_INTERVAL_S = 30.0  # "PreArm: ..." repeats (probe: first at 30 s)
#: share of the warm-up before arming in STABILIZE works (probe: FAILED at 10 s, ACCEPTED at 25 s of 41)
IMU_READY = 0.6
BOOT_S = 2.0  # system_status BOOT (probe: BOOT at 1 s, STANDBY at 3 s)
RTL_ALT_MIN = 0.3  # m (config.h:418)


class ArduCopterAutopilot(AutopilotBase):
    """ArduCopter 4.7 (see module docstring)."""

    mode: CopterMode

    name: ClassVar[str] = "ardupilot"
    mav_autopilot: ClassVar[int] = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    default_rates_hz: ClassVar[dict[int, float]] = DEFAULT_RATES_HZ
    streamable: ClassVar[frozenset[int] | None] = STREAMABLE
    flight_sw_version: ClassVar[int] = FLIGHT_SW_VERSION
    capabilities: ClassVar[int] = CAPABILITIES
    param_specs: ClassVar[tuple[ParamSpec, ...]] = PARAM_SPECS
    param_encoding: ClassVar[str] = "cast"
    param_strict_wire: ClassVar[bool] = False
    vehicle_mapping: ClassVar[dict[str, VehicleMapping]] = VEHICLE_MAPPING
    identified_loop: ClassVar[dict[str, float]] = IDENTIFIED_LOOP
    flavour_vehicle: ClassVar[dict[str, float]] = FLAVOUR_VEHICLE
    default_estimator: ClassVar[str] = "ardupilot-sitl"
    default_warmup_s: ClassVar[float] = 41.0
    mode_names: ClassVar[dict[int, str]] = {int(k): v for k, v in MODE_NAMES.items()}

    @classmethod
    def params_from_vehicle(cls, vp: VehicleParams) -> dict[str, float]:
        out = super().params_from_vehicle(vp)
        out["SIM_SHAPE_ENA"] = 1.0 if vp.shape_accel_xy > 0.0 else 0.0
        if vp.shape_accel_xy > 0.0:
            out["WPNAV_ACCEL"] = vp.shape_accel_xy * 100.0
            out["PSC_JERK_XY"] = vp.shape_jerk_xy
        return out

    def _param_changed(self, name: str, value: float) -> None:
        super()._param_changed(name, value)
        if name in ("SIM_SHAPE_ENA", "WPNAV_ACCEL", "PSC_JERK_XY") and "SIM_SHAPE_ENA" in self.params:
            self._apply_shaper()

    def _apply_shaper(self) -> None:
        """The vehicle's shaper from WPNAV_ACCEL / PSC_JERK_XY (SIM_SHAPE_ENA 0: none)."""
        from dataclasses import replace

        p = self.params
        on = p["SIM_SHAPE_ENA"] >= 0.5
        a = max(p["WPNAV_ACCEL"], 50.0) / 100.0
        vp = self.vehicle.params
        new_a, new_j = (a, max(p["PSC_JERK_XY"], 0.1)) if on else (0.0, 0.0)
        if (vp.shape_accel_xy, vp.shape_jerk_xy) != (new_a, new_j):
            self.vehicle.params = replace(vp, shape_accel_xy=new_a, shape_jerk_xy=new_j)

    # -------------------------------------------------------------- state
    def _init_modes(self) -> None:
        v = self.vehicle
        self._apply_shaper()
        airborne = v.armed and not v.on_ground
        self.mode = CopterMode.GUIDED if airborne else CopterMode.STABILIZE
        self.land_complete = not airborne
        self.gps_found = self.warm
        self._next_prearm = self.boot_time + PREARM_INTERVAL_S
        self._submode = "velaccel"
        self._guided_sp: Setpoint | None = None
        self._guided_stopped = False
        self._takeoff_start = math.nan
        self._takeoff_target = 0.0
        self._takeoff_from = 0.0
        self._hold = self._hold_here()
        self._ground_since = math.nan
        self._rtl_phase = ""
        self._rtl_down = 0.0
        self._rtl_loiter_until = math.nan
        self._brake_stopped = False
        self.gcs_last_seen = math.nan
        self.gcs_failsafe = False
        if airborne:
            self._guided_stop()

    @property
    def is_landing(self) -> bool:
        return self.mode == CopterMode.LAND or (self.mode == CopterMode.RTL and self._rtl_phase == "land")

    def landed_state(self) -> int:
        """ON_GROUND if land_complete, LANDING while landing, TAKEOFF while taking off,
        else IN_AIR (GCS_MAVLink_Copter.cpp:1319-1331)."""
        if self.land_complete:
            return 1
        if self.is_landing:
            return 4
        if self.mode == CopterMode.GUIDED and self._submode == "takeoff":
            return 3
        return 2

    def heartbeat(self) -> tuple[int, int, int, int, int]:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        base |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in _POSITION_MODES:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.vehicle.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return (self.mav_type, self.mav_autopilot, base, int(self.mode), self.system_status())

    def system_status(self) -> int:
        v = self.vehicle
        if v.crashed:
            return M.MAV_STATE_EMERGENCY
        if self.gcs_failsafe and v.armed:
            return M.MAV_STATE_CRITICAL
        if self.time - self.boot_time < BOOT_S and not v.armed:
            return M.MAV_STATE_BOOT
        return M.MAV_STATE_STANDBY if self.land_complete else M.MAV_STATE_ACTIVE

    def sys_status_sensors(self) -> tuple[int, int, int]:
        """As the SITL's (probe): present 0x5371fc2f; GPS healthy once found; the
        pre-arm bit healthy once the EKF uses GPS."""
        present = 0x5371FC2F
        enabled = 0x5261FC2F | (0x01000000 if self.vehicle.armed else 0)
        health = 0x4771FC0F
        if self.gps_found:
            health |= M.MAV_SYS_STATUS_SENSOR_GPS
        if self.warm and not self.vehicle.crashed:
            health |= M.MAV_SYS_STATUS_PREARM_CHECK
        return present, enabled, health

    def ekf_status(self) -> tuple[int, float, float, float, float]:
        """EKF_STATUS_REPORT (flags, velocity, pos_horiz, pos_vert, compass test ratios):
        the SITL's flags 1024 / 167 / 831 (probe: uninitialised, attitude + velocity +
        vertical, then horizontal position too); the ratios are dimensionless innovation
        test ratios, not variances (AP_NavEKF3_Outputs.cpp:493-506, facts 13.4)."""
        if self.time - self.boot_time < 1.0 and not self.warm:
            return 1024, 0.0, 0.0, 0.0, 0.0
        if not self.warm:
            return 167, 0.0, 0.0, 0.005, 0.0
        return 831, 0.02, 0.01, 0.005, 0.01

    # ------------------------------------------------------------ helpers
    def _say_mode_fail(self, mode: int, reason: str) -> Outcome:
        name = MODE_NAMES[CopterMode(mode)] if mode in CopterMode._value2member_map_ else str(mode)
        text = f"Mode change to {name} failed: {reason}"
        self.say(Severity.WARNING, text)
        return Outcome(CommandResult.FAILED, text)

    def _enter(self, mode: CopterMode) -> None:
        """Switch to ``mode`` (checks done) and initialise it."""
        self.mode = mode
        if mode == CopterMode.GUIDED:
            self._guided_stop()  # ModeGuided::init(): velaccel with zero velocity (mode_guided.cpp:42-54)
        elif mode in (CopterMode.LOITER, CopterMode.POSHOLD, CopterMode.ALT_HOLD, CopterMode.STABILIZE):
            self._hold = self._hold_here()
            if not self.land_complete:
                self._fly(self._hold)
        elif mode == CopterMode.BRAKE:
            self._brake_stopped = False
        elif mode == CopterMode.LAND:
            self._hold = self._hold_here()
        elif mode == CopterMode.RTL:
            self._start_rtl()

    def _guided_stop(self) -> None:
        self._submode = "velaccel"
        self._guided_sp = None
        self._guided_stopped = True
        n, e, d, *_ = self.estimate_local()
        self._hold = Setpoint.hold(n, e, d, self.yaw)
        if not self.land_complete:
            self._fly(Setpoint(position=(math.nan, math.nan, d), velocity=(0.0, 0.0, math.nan), yaw=self.yaw))

    # ----------------------------------------------------------- commands
    def set_mode_command(
        self, base_mode: float, custom_mode: float, custom_sub_mode: float
    ) -> list[tuple[float, Outcome]]:
        """One ACK: the mode change's own result (facts 14.1)."""
        if not (math.isfinite(base_mode) and math.isfinite(custom_mode)):
            return [(0.0, Outcome(CommandResult.DENIED))]
        if not int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return [(0.0, Outcome(CommandResult.DENIED))]
        return [(0.0, self.set_mode(int(custom_mode)))]

    def set_mode_message(self, base_mode: int, custom_mode: int) -> Outcome:
        return self.set_mode(int(custom_mode))

    def set_mode(self, number: int) -> Outcome:
        """A mode change by number (DO_SET_MODE / SET_MODE)."""
        if number not in CopterMode._value2member_map_:
            return Outcome(CommandResult.FAILED)
        mode = CopterMode(number)
        if mode == self.mode:
            return Outcome(CommandResult.ACCEPTED)
        if mode not in _EMULATED:
            return self._say_mode_fail(mode, "not emulated")
        if self.vehicle.crashed:
            return self._say_mode_fail(mode, "vehicle crashed")
        if self.vehicle.armed and mode in _NEEDS_POSITION and not self.warm:
            return self._say_mode_fail(mode, "requires position")
        self._enter(mode)
        return Outcome(CommandResult.ACCEPTED)

    def arm(self, force: bool = False) -> Outcome:
        v = self.vehicle
        if v.armed:
            return Outcome(CommandResult.ACCEPTED)
        if v.crashed:
            return self._deny_arm("vehicle crashed, reboot to reset")
        if not force:
            since = self.time - self.boot_time
            if not self.warm and since < IMU_READY * self.warmup_s:
                return self._deny_arm("Accels inconsistent")  # probe, 10 s after boot
            if not self.warm and self.mode in _NEEDS_POSITION:
                return self._deny_arm("Need Position Estimate")
            if self.mode in _NOT_ARMABLE:
                return self._deny_arm(f"{MODE_NAMES[self.mode]} mode not armable")
            if v.clearance < 0.0:
                return self._deny_arm("vehicle overlaps an obstacle")
            if not v.on_ground:
                return self._deny_arm("not landed")
        v.arm()
        self.armed_at = self.time
        self.took_off = False
        self.land_complete = True
        self._ground_since = self.time
        n, e, d, *_ = self.estimate_local()
        self.home = (n, e, d)  # home follows the arming position (probe)
        self.home_alt = self.origin_alt - d
        self.home_set = True
        self.say(Severity.INFO, "Arming motors")
        return Outcome(CommandResult.ACCEPTED)

    def _deny_arm(self, reason: str) -> Outcome:
        text = f"Arm: {reason}"
        self.say(Severity.CRITICAL, text)
        return Outcome(CommandResult.FAILED, text)

    def disarm(self, force: bool = False) -> Outcome:
        v = self.vehicle
        if not v.armed:
            return Outcome(CommandResult.ACCEPTED)
        if not self.land_complete and not force:
            return Outcome(CommandResult.FAILED)
        self._disarm()
        return Outcome(CommandResult.ACCEPTED)

    def _disarm(self) -> None:
        self.vehicle.disarm()
        self.armed_at = math.nan
        self.say(Severity.INFO, "Disarming motors")

    def takeoff(self, altitude: float | None = None) -> Outcome:
        """NAV_TAKEOFF to ``altitude`` m above home (takeoff.cpp:18-34)."""
        v = self.vehicle
        if not v.armed or not self.land_complete or self.mode != CopterMode.GUIDED or v.crashed:
            return Outcome(CommandResult.FAILED)
        alt = 0.0 if altitude is None or not math.isfinite(altitude) else altitude
        if v.params.fixed_altitude is not None:
            alt = v.params.fixed_altitude
        d = self.estimate_local()[2]
        target = self.home[2] - alt
        if target >= d:  # not above the current altitude
            return Outcome(CommandResult.FAILED)
        self._submode = "takeoff"
        self._takeoff_start = self.time + TAKEOFF_DELAY_S
        self._takeoff_target = target
        self._takeoff_from = d
        n, e, *_ = self.estimate_local()
        self._hold = Setpoint.hold(n, e, target, self.yaw)
        return Outcome(CommandResult.ACCEPTED)

    def land(self) -> Outcome:
        """NAV_LAND is set_mode(LAND) (GCS_MAVLink_Copter.cpp:576-580)."""
        return self.set_mode(CopterMode.LAND)

    def return_to_launch(self) -> Outcome:
        return self.set_mode(CopterMode.RTL)

    def gcs_heartbeat(self, sysid: int) -> None:
        """A HEARTBEAT arrived from ``sysid`` (counts for the GCS failsafe if it is MAV_GCS_SYSID)."""
        if sysid == int(self.params["MAV_GCS_SYSID"]):
            self.gcs_last_seen = self.time
            if self.gcs_failsafe:
                self.gcs_failsafe = False
                self.say(Severity.INFO, "GCS Failsafe Cleared")

    def setpoint_from_local_ned(
        self, frame: int, mask: int, pos: tuple[float, float, float], vel: tuple[float, float, float],
        acc: tuple[float, float, float], yaw: float, yaw_rate: float,
    ) -> Setpoint | None:  # fmt: skip
        """ArduCopter's SET_POSITION_TARGET_LOCAL_NED (GCS_MAVLink_Copter.cpp:1030-1142,
        facts 14.3): a group is ignored if any of its bits is set; LOCAL_NED and
        LOCAL_OFFSET_NED velocity as NED, BODY_NED / BODY_OFFSET_NED rotated by the heading;
        an unusable target (other frame, FORCE with acceleration, non-finite or > 1000)
        stops the copter (None)."""
        nan = math.nan
        if frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                         M.MAV_FRAME_BODY_OFFSET_NED):  # fmt: skip
            return None
        pos_ignore = bool(mask & 0b111)
        vel_ignore = bool(mask & 0b111000)
        acc_ignore = bool(mask & 0b111000000)
        force = bool(mask & 512)
        if force and not acc_ignore:
            return None
        yaw_ignore = bool(mask & 1024)
        rate_ignore = bool(mask & 2048)
        body = frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED)
        heading = self.yaw
        c, s = math.cos(heading), math.sin(heading)

        def rot(v: tuple[float, float, float]) -> tuple[float, float, float]:
            return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]) if body else v

        for group, ignored in ((pos, pos_ignore), (vel, vel_ignore), (acc, acc_ignore)):
            if not ignored and not all(math.isfinite(x) and abs(x) <= 1000.0 for x in group):
                return None
        p = (nan, nan, nan)
        if not pos_ignore:
            if frame == M.MAV_FRAME_LOCAL_NED:
                p = pos
            else:  # offsets from the current position
                n, e, d, *_ = self.estimate_local()
                off = rot(pos)
                p = (n + off[0], e + off[1], d + off[2])
        v = (nan, nan, nan) if vel_ignore else rot(vel)
        a = (nan, nan, nan) if acc_ignore else rot(acc)
        if pos_ignore and vel_ignore and acc_ignore:
            return None
        y = nan if yaw_ignore or not math.isfinite(yaw) else (wrap_pi(yaw + heading) if body else wrap_pi(yaw))
        r = nan if rate_ignore or not math.isfinite(yaw_rate) else float(yaw_rate)
        return Setpoint(p, v, a, y, r)

    def _guided_active(self) -> bool:
        return self.mode == CopterMode.GUIDED and self.vehicle.armed and not self.land_complete

    def offboard_setpoint(self, setpoint: Setpoint) -> None:
        """A target arrived: used only in GUIDED, in flight (facts 14.3)."""
        self._last_sp_time = self.time
        if not self._guided_active():
            self.vehicle.setpoint_count += 1  # received, ignored
            return
        self._submode = "velaccel" if setpoint.position[0] != setpoint.position[0] else "pos"
        self._guided_sp = setpoint
        self._guided_stopped = False
        self._fly_offboard(setpoint)

    def unusable_setpoint(self) -> None:
        """An unusable target stops the copter (mode_guided.init(true), facts 9.3)."""
        self._last_sp_time = self.time
        self.vehicle.setpoint_count += 1
        if self._guided_active():
            self._guided_stop()

    # ------------------------------------------------------------- step
    def _became_warm(self) -> None:
        self.home_set = True
        self.gps_found = True
        self.say(Severity.INFO, "EKF3 IMU0 is using GPS")

    def _step_modes(self, dt: float) -> None:
        v = self.vehicle
        t = self.time
        if not self.warm:
            since = t - self.boot_time
            if not self.gps_found and since >= 0.25 * self.warmup_s:
                self.gps_found = True
                self.say(Severity.INFO, "GPS 1: detected u-blox")
            if not self.home_set and since >= 0.5 * self.warmup_s:
                self.home_set = True
                self.say(Severity.INFO, "EKF3 IMU0 origin set")
            if t >= self._next_prearm:
                self._next_prearm += PREARM_INTERVAL_S
                self.say(Severity.CRITICAL, "PreArm: Need Position Estimate")
        self._check_gcs_failsafe()
        if not v.armed:
            return
        if self.land_complete:
            if self.mode == CopterMode.GUIDED and self._submode == "takeoff" and t >= self._takeoff_start:
                self.land_complete = False  # the climb starts
                self.took_off = True
            else:
                self._ground_idle()
                return
        mode = self.mode
        if mode == CopterMode.GUIDED:
            self._run_guided()
        elif mode == CopterMode.BRAKE:
            self._run_brake()
        elif mode == CopterMode.LAND:
            self._run_land()
        elif mode == CopterMode.RTL:
            self._run_rtl()
        elif mode in _PILOT_MODES:
            self._run_pilot_mode()

    def _run_pilot_mode(self) -> None:
        """LOITER / POSHOLD / ALT_HOLD / STABILIZE fly the pilot's sticks: the SITL's
        simulated RC holds the sticks centred and the throttle at SIM_RC_THR_PWM (1000,
        minimum): the climb rate follows the throttle outside its dead zone (about 1450-1550),
        so with the SITL's RC the copter descends at the pilot's full rate and lands (probe:
        LOITER from 2 m, on the ground 1.5 s later at 2.4 m/s, disarmed DISARM_DELAY later).
        Horizontally it holds position."""
        p = self.params
        pwm = p["SIM_RC_THR_PWM"]
        up = max(p["PILOT_SPEED_UP"], 50.0) / 100.0
        down = (p["PILOT_SPEED_DN"] if p["PILOT_SPEED_DN"] > 0 else p["PILOT_SPEED_UP"]) / 100.0
        if pwm < 1450.0:
            rate = down * min(1.0, (1450.0 - pwm) / 450.0)  # down is positive
        elif pwm > 1550.0:
            rate = -up * min(1.0, (pwm - 1550.0) / 450.0)
        else:
            rate = 0.0
        hold = self._hold
        if rate == 0.0:
            self._fly(hold)
            return
        self._fly(Setpoint(position=(hold.position[0], hold.position[1], math.nan), velocity=(0.0, 0.0, rate),
                           yaw=hold.yaw))  # fmt: skip

    def _ground_idle(self) -> None:
        """Armed and landed: motors idle, auto-disarm after DISARM_DELAY."""
        delay = self.params["DISARM_DELAY"]
        if delay > 0 and self.time - self._ground_since >= delay:
            self._disarm()

    def _run_guided(self) -> None:
        if self._submode == "takeoff":
            self._run_takeoff()
            return
        if self._submode == "velaccel" and not self._guided_stopped:
            timeout = max(self.params["GUID_TIMEOUT"], 0.1)
            if self.time - self._last_sp_time > timeout:  # mode_guided.cpp:811-819
                self._guided_stop()

    def _run_takeoff(self) -> None:
        """Vertical trapezoid to the target (WPNAV_ACCEL_Z, WPNAV_SPEED_UP)."""
        p = self.params
        acc = max(p["WPNAV_ACCEL_Z"], 50.0) / 100.0
        vmax = max(p["WPNAV_SPEED_UP"], 10.0) / 100.0
        tt = self.time - self._takeoff_start
        total = self._takeoff_from - self._takeoff_target  # m to climb
        t_acc = vmax / acc
        if total < acc * t_acc * t_acc:  # triangular
            t_acc = math.sqrt(total / acc)
            vmax = acc * t_acc
        t_flat = (total - acc * t_acc * t_acc) / vmax
        t_end = 2.0 * t_acc + t_flat
        if tt <= t_acc:
            climbed, speed = 0.5 * acc * tt * tt, acc * tt
        elif tt <= t_acc + t_flat:
            climbed, speed = 0.5 * acc * t_acc * t_acc + vmax * (tt - t_acc), vmax
        elif tt <= t_end:
            rem = t_end - tt
            climbed, speed = total - 0.5 * acc * rem * rem, acc * rem
        else:
            climbed, speed = total, 0.0
        hold = self._hold
        self._fly(
            Setpoint(position=(hold.position[0], hold.position[1], self._takeoff_from - climbed),
                     velocity=(0.0, 0.0, -speed), yaw=hold.yaw)
        )  # fmt: skip
        if tt > t_end and abs(self.estimate_local()[2] - self._takeoff_target) < 0.1:
            self._submode = "pos"  # takeoff complete: holds until a new target (mode_guided.cpp:690-703)
            self._fly(self._hold)

    def _run_brake(self) -> None:
        if self._brake_stopped:
            return
        n, e, d, vn, ve, _ = self.estimate_local()
        if math.hypot(vn, ve) < 0.05:
            self._brake_stopped = True
            self._hold = Setpoint.hold(n, e, d, self.yaw)
            self._fly(self._hold)
        else:
            self._fly(Setpoint(position=(math.nan, math.nan, self._hold.position[2]), velocity=(0.0, 0.0, math.nan),
                               yaw=self._hold.yaw))  # fmt: skip

    def _descent_speed(self, d: float) -> float:
        p = self.params
        above_home = self.home[2] - d
        if above_home > p["LAND_ALT_LOW"] / 100.0:
            high = p["LAND_SPEED_HIGH"] if p["LAND_SPEED_HIGH"] > 0 else p["WPNAV_SPEED_DN"]
            return high / 100.0
        return max(p["LAND_SPEED"], 30.0) / 100.0

    def _run_land(self) -> None:
        d = self.estimate_local()[2]
        hold = self._hold
        self._fly(Setpoint(position=(hold.position[0], hold.position[1], math.nan),
                           velocity=(0.0, 0.0, self._descent_speed(d)), yaw=hold.yaw))  # fmt: skip

    def _start_rtl(self) -> None:
        """Return target altitude (mode_rtl.cpp:478-513): at least RTL_ALT (and RTL_ALT_MIN,
        current + RTL_CLIMB_MIN), capped by the cone slope * distance, never below current."""
        p = self.params
        n, e, d, *_ = self.estimate_local()
        current = self.home[2] - d
        dist = math.hypot(n - self.home[0], e - self.home[1])
        min_alt = max(RTL_ALT_MIN, current + max(0.0, p["RTL_CLIMB_MIN"] / 100.0))
        target = max(p["RTL_ALT"] / 100.0, min_alt)
        if p["RTL_CONE_SLOPE"] >= 0.5:
            target = min(target, max(dist * p["RTL_CONE_SLOPE"], min_alt))
        target = max(target, current)
        if self.vehicle.params.fixed_altitude is not None:
            target = current
        self._rtl_down = self.home[2] - target
        self._rtl_phase = "climb"
        self._hold = Setpoint.hold(n, e, d, self.yaw)

    def _run_rtl(self) -> None:
        p = self.params
        n, e, d, *_ = self.estimate_local()
        hold = self._hold
        if self._rtl_phase == "climb":
            if d <= self._rtl_down + 0.1:
                self._rtl_phase = "return"
            else:
                climb = max(p["WPNAV_SPEED_UP"], 10.0) / 100.0
                speed = min(climb, self.vehicle.params.pos_gain_z * (d - self._rtl_down) + 0.1)
                self._fly(Setpoint(position=(hold.position[0], hold.position[1], math.nan),
                                   velocity=(0.0, 0.0, -speed), yaw=hold.yaw))  # fmt: skip
                return
        if self._rtl_phase == "return":
            dn, de = self.home[0] - n, self.home[1] - e
            dist = math.hypot(dn, de)
            if dist < 0.2:
                self._rtl_phase = "loiter"
                self._rtl_loiter_until = self.time + p["RTL_LOIT_TIME"] / 1000.0
                self._hold = Setpoint.hold(self.home[0], self.home[1], self._rtl_down, hold.yaw)
                self._fly(self._hold)
                return
            vmax = (p["RTL_SPEED"] if p["RTL_SPEED"] > 0 else p["WPNAV_SPEED"]) / 100.0
            # WPNav stops at the waypoint: slow down within the stopping distance of half
            # WPNAV_ACCEL (the loop's shaper and dead time lag behind the request)
            brake = 0.5 * max(p["WPNAV_ACCEL"], 50.0) / 100.0
            speed = min(vmax, math.sqrt(2.0 * brake * dist), 0.5 * self.vehicle.params.pos_gain_xy * dist)
            self._fly(Setpoint(position=(math.nan, math.nan, self._rtl_down),
                               velocity=(speed * dn / dist, speed * de / dist, math.nan), yaw=hold.yaw))  # fmt: skip
            return
        if self._rtl_phase == "loiter":
            if self.time >= self._rtl_loiter_until:
                self._rtl_phase = "land"
            return
        self._fly(Setpoint(position=(self.home[0], self.home[1], math.nan),
                           velocity=(0.0, 0.0, self._descent_speed(d)), yaw=hold.yaw))  # fmt: skip

    def _check_gcs_failsafe(self) -> None:
        p = self.params
        if p["FS_GCS_ENABLE"] == 0 or self.gcs_last_seen != self.gcs_last_seen or self.gcs_failsafe:
            return  # off, or the GCS was never seen (events.cpp:126-136)
        if self.time - self.gcs_last_seen <= p["FS_GCS_TIMEOUT"] or not self.vehicle.armed:
            return
        self.gcs_failsafe = True
        self.say(Severity.CRITICAL, "GCS Failsafe")
        if self.land_complete:
            self._disarm()
            return
        pilot_modes = (CopterMode.LOITER, CopterMode.BRAKE, CopterMode.POSHOLD, CopterMode.ALT_HOLD,
                       CopterMode.STABILIZE)  # fmt: skip
        if int(p["FS_OPTIONS"]) & 16 and self.mode in pilot_modes:
            self.say(Severity.CRITICAL, "GCS Failsafe - Continuing Pilot Control")
            return
        action = int(p["FS_GCS_ENABLE"])
        target = {1: CopterMode.RTL, 2: CopterMode.RTL, 3: CopterMode.RTL, 4: CopterMode.LAND, 5: CopterMode.LAND,
                  6: CopterMode.RTL, 7: CopterMode.BRAKE}.get(action, CopterMode.RTL)  # fmt: skip
        if target != self.mode:
            self._enter(target)

    def _after_physics(self, was_on_ground: bool) -> None:
        """The land detector: on the ground for LAND_DETECT_S is land_complete; LAND
        (and RTL's final descent) then disarms (SITL fact 11), other modes wait for
        DISARM_DELAY."""
        v = self.vehicle
        if not v.armed:
            return
        if not v.on_ground:
            self._ground_since = math.nan
            if self.land_complete and not (self.mode == CopterMode.GUIDED and self._submode == "takeoff"):
                self.land_complete = False  # off the ground (the climb of a takeoff clears it itself)
            return
        if self.land_complete:
            return
        if self._ground_since != self._ground_since:
            self._ground_since = self.time
        if self.time - self._ground_since >= LAND_DETECT_S:
            self.land_complete = True
            self._ground_since = self.time
            if self.is_landing:
                self._disarm()

    # ---------------------------------------------------------- protocol
    def position_valid(self) -> bool:
        return self.warm
