"""Pure physics of the emulated quadrotor: a double integrator behind a PX4-like
velocity-tracking loop, with the paper's disk collision model.

No clocks, no I/O: :meth:`Vehicle.step` advances simulated time by ``dt`` seconds and
nothing else happens between calls, so the same object runs in lockstep inside the
study harness or behind the real-time MAVLink shell (:mod:`sim.emulator`).

Frames and units: local NED (north, east, down) in metres, m/s, m/s^2; yaw in radians
from north towards east; the ground is ``down = 0`` (the map's origin / home). The map
is a horizontal slice: obstacles are infinite vertical prisms, the vehicle is a
horizontal disk of the map's ``vehicle_radius_m``.

Inner loop (per horizontal / vertical axis group, like PX4's ``mc_pos_control``)::

    v_sp = K_p (p_sp - p) + v_ff           (position set; else v_sp = v_ff; else 0)
    v_sp limited to max_vel_xy (norm) and [-max_vel_up, max_vel_down]
    a    = (v_sp - v) / tau + a_ff          (acceleration-only setpoints: a = a_ff)
    a    limited to max_acc_xy (norm) and [-max_acc_up, max_acc_down]
    v   += a dt ;  p += v dt                (semi-implicit Euler)

Realism, all opt-in (the defaults give exactly the loop above, which the study uses):

* ``vel_delay_s``: a dead time; each setpoint takes effect that long after it was given
  (a ring buffer of timed setpoints: MAVLink uplink, attitude and thrust response);
* ``vel_i_xy`` and ``drag_xy``: a PI horizontal velocity loop, ``a = (v_sp - v)/tau + I``,
  ``I' = vel_i_xy (v_sp - v)``, flying against linear drag ``-drag_xy v`` on the *true*
  velocity: the steady gain is ``1 / (1 + drag_xy tau)`` for a few seconds and creeps to 1
  as the integrator fills (PX4's MPC_XY_VEL_P/I_ACC against SIH's drag);
* ``shape_accel_xy`` / ``shape_jerk_xy``: the horizontal velocity setpoint first goes
  through a jerk- and acceleration-limited shaper (a square-root controller on the
  velocity error, gain jerk/accel, acceleration limited, then its change jerk-limited),
  whose velocity and acceleration the loop then tracks (feed-forward), as ArduCopter's
  position controller shapes a GUIDED velocity step (autopilot_facts 15.1);
* the estimate: :meth:`Vehicle.set_estimate_error` gives the error of the autopilot's
  state estimate (map frame); the loops then track the *estimate* (truth + error), so the
  true vehicle drifts by the error, as a real one does (:mod:`sim.estimator`).

Collisions (the paper's "light contact keeps flying, hard hit loses flight"): after each
integration step the nearest surface is found; if the disk overlaps it (clearance < r)
the normal speed into the surface is checked. Above ``crash_speed`` it is a crash: the
motors stop (disarmed), the vehicle falls to the ground and stays there. Otherwise the
into-surface velocity is removed and the disk is put back onto the surface; the step
counts as contact while the clearance is within ``contact_tolerance`` of ``r``.

Default crash threshold 1.0 m/s (the paper gives no number; V-REP decided). Its operators
commanded velocity through a 3.3 N Touch-class stylus at 2 cm per m/s beyond a 1 cm dead
zone; that device's ~±35 mm of forward travel allows ~1.25 m/s forward and its ~±80 mm of
lateral travel ~3.5 m/s sideways. With 1.0 m/s a head-on hit at nearly full forward
command is a crash ("lost flight"), while pushing slowly against a wall, or grazing it at
up to ~3 m/s and ~20 deg incidence (3 sin 20deg ~ 1.0), is a light contact ("remain in
stable flight"). 1 m/s is also the impact speed of a 5 cm drop, about what a small guarded
quadrotor's attitude loop recovers from. It is a parameter (``SIM_CRASH_SPD`` over MAVLink).
"""

from __future__ import annotations

import math
from array import array
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from sim.collision import CollisionMap, _nearest_kernel
from sim.errors import EmulatorConfigError

if TYPE_CHECKING:
    from companion.maps import Map

__all__ = [
    "GRAVITY",
    "CrashReport",
    "GroundTruth",
    "Setpoint",
    "Vehicle",
    "VehicleParams",
    "VehicleState",
    "wrap_pi",
]

GRAVITY = 9.80665  # m/s^2
_NAN = float("nan")


def wrap_pi(angle: float) -> float:
    """Angle wrapped into [-pi, pi) (rad)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class VehicleParams:
    """Inner-loop and collision parameters (defaults: PX4 v1.17 multicopter defaults).

    Time constants in s, gains in 1/s, speeds in m/s, accelerations in m/s^2, yaw rate in
    rad/s, distances in m. ``fixed_altitude`` (m above the origin, > 0) pins the height:
    when airborne the vertical axis holds it and ignores vertical setpoints.
    """

    vel_tau_xy: float = 1.0 / 1.8  # 1 / MPC_XY_VEL_P_ACC
    vel_tau_z: float = 1.0 / 4.0  # 1 / MPC_Z_VEL_P_ACC
    pos_gain_xy: float = 0.95  # MPC_XY_P
    pos_gain_z: float = 1.0  # MPC_Z_P
    max_vel_xy: float = 12.0  # MPC_XY_VEL_MAX
    max_vel_up: float = 3.0  # MPC_Z_VEL_MAX_UP
    max_vel_down: float = 1.5  # MPC_Z_VEL_MAX_DN
    max_acc_xy: float = 5.0  # MPC_ACC_HOR_MAX
    max_acc_up: float = 4.0  # MPC_ACC_UP_MAX
    max_acc_down: float = 3.0  # MPC_ACC_DOWN_MAX
    yaw_gain: float = 2.8  # MC_YAW_P
    max_yaw_rate: float = math.radians(200.0)  # MC_YAWRATE_MAX
    crash_speed: float = 1.0  # SIM_CRASH_SPD, see module docstring
    contact_tolerance: float = 1e-3
    fixed_altitude: float | None = None
    vel_delay_s: float = 0.0  # setpoint dead time (s), 0: none
    vel_i_xy: float = 0.0  # horizontal velocity-loop integral gain (1/s^2), 0: P only
    drag_xy: float = 0.0  # linear horizontal drag on the true velocity (1/s), 0: none
    shape_accel_xy: float = 0.0  # velocity-setpoint shaper: max acceleration (m/s^2), 0: off
    shape_jerk_xy: float = 0.0  # velocity-setpoint shaper: max jerk (m/s^3)

    def __post_init__(self) -> None:
        for name in (
            "vel_tau_xy", "vel_tau_z", "pos_gain_xy", "pos_gain_z", "max_vel_xy", "max_vel_up",
            "max_vel_down", "max_acc_xy", "max_acc_up", "max_acc_down", "yaw_gain", "max_yaw_rate",
            "crash_speed",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise EmulatorConfigError(f"VehicleParams.{name} must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.contact_tolerance) and self.contact_tolerance >= 0.0):
            raise EmulatorConfigError(f"VehicleParams.contact_tolerance must be >= 0, got {self.contact_tolerance!r}")
        if self.fixed_altitude is not None and not (math.isfinite(self.fixed_altitude) and self.fixed_altitude > 0.0):
            raise EmulatorConfigError(
                f"VehicleParams.fixed_altitude must be None or > 0 m, got {self.fixed_altitude!r}"
            )
        for name in ("vel_delay_s", "vel_i_xy", "drag_xy", "shape_accel_xy", "shape_jerk_xy"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                raise EmulatorConfigError(f"VehicleParams.{name} must be a finite number >= 0, got {value!r}")
        if self.vel_delay_s > 2.0:
            raise EmulatorConfigError(f"VehicleParams.vel_delay_s must be <= 2 s, got {self.vel_delay_s!r}")
        if self.shape_accel_xy > 0.0 and not self.shape_jerk_xy > 0.0:
            raise EmulatorConfigError("VehicleParams.shape_jerk_xy must be > 0 when shape_accel_xy is set")


@dataclass(frozen=True)
class Setpoint:
    """A trajectory setpoint in local NED; NaN components are not set.

    ``position`` (m), ``velocity`` (m/s, feed-forward when a position is set),
    ``acceleration`` (m/s^2, feed-forward), ``yaw`` (rad), ``yaw_rate`` (rad/s,
    feed-forward when a yaw is set).
    """

    position: tuple[float, float, float] = (_NAN, _NAN, _NAN)
    velocity: tuple[float, float, float] = (_NAN, _NAN, _NAN)
    acceleration: tuple[float, float, float] = (_NAN, _NAN, _NAN)
    yaw: float = _NAN
    yaw_rate: float = _NAN

    @classmethod
    def velocity_ned(cls, north: float, east: float, down: float = 0.0, yaw_rate: float = _NAN) -> Setpoint:
        """Velocity setpoint (m/s) with optional yaw rate (rad/s)."""
        return cls(velocity=(north, east, down), yaw_rate=yaw_rate)

    @classmethod
    def hold(cls, north: float, east: float, down: float, yaw: float) -> Setpoint:
        """Position hold at (north, east, down) m with heading ``yaw`` rad."""
        return cls(position=(north, east, down), yaw=yaw)


@dataclass(frozen=True)
class VehicleState:
    """Snapshot of the vehicle. Position m, velocity m/s, acceleration m/s^2 (NED), yaw
    rad, yaw rate rad/s, attitude (roll, pitch) rad implied by the acceleration, time s."""

    time: float
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    acceleration: tuple[float, float, float]
    yaw: float
    yaw_rate: float
    roll: float
    pitch: float
    armed: bool
    on_ground: bool
    crashed: bool
    in_contact: bool
    contact_time: float
    clearance: float


@dataclass(frozen=True)
class CrashReport:
    """Where and how hard the vehicle hit: time s, position (north, east) m of the disk
    centre at impact, normal impact speed m/s, obstacle label."""

    time: float
    position: tuple[float, float]
    impact_speed: float
    obstacle: str


#: Field names of :meth:`GroundTruth.as_array` / CSV columns.
GROUND_TRUTH_FIELDS = (
    "t", "north", "east", "down", "v_north", "v_east", "v_down", "yaw", "yaw_rate",
    "clearance", "in_contact", "contact_time", "armed", "crashed",
    "sp_v_north", "sp_v_east", "sp_v_down", "sp_yaw_rate", "setpoints", "setpoint_fresh",
)  # fmt: skip


@dataclass
class GroundTruth:
    """Ground-truth samples at a fixed simulated-time interval (s). Each row follows
    :data:`GROUND_TRUTH_FIELDS`; ``setpoints`` counts setpoints received so far and
    ``setpoint_fresh`` is 1 when at least one arrived since the previous row."""

    interval: float
    rows: list[tuple[float, ...]] = field(default_factory=list)

    def as_array(self) -> np.ndarray:
        """Rows as an (N, len(GROUND_TRUTH_FIELDS)) float array."""
        if not self.rows:
            return np.zeros((0, len(GROUND_TRUTH_FIELDS)))
        return np.array(self.rows, dtype=float)

    def column(self, name: str) -> np.ndarray:
        """One column by name."""
        return self.as_array()[:, GROUND_TRUTH_FIELDS.index(name)]

    def to_csv(self, path: str) -> None:
        """Write the samples as CSV with a header line."""
        np.savetxt(path, self.as_array(), delimiter=",", header=",".join(GROUND_TRUTH_FIELDS), comments="")


# ----------------------------------------------------------------------------- kernel
# The vehicle's state lives in one float array (a Python ``array('d')``: numba reads it
# in place, Python reads its items as plain floats). Slot indices:
_T, _N, _E, _D, _VN, _VE, _VD, _AN, _AE, _AD, _YAW, _YAW_RATE = range(12)
_ARMED, _ON_GROUND, _IN_CONTACT, _CRASHED, _CONTACT_TIME, _CONTACT_EVENTS, _CLEARANCE = range(12, 19)
_SP_VN, _SP_VE, _SP_VD, _SP_YAW_RATE = range(19, 23)
_CRASH_N, _CRASH_E, _CRASH_SPEED, _CRASH_KIND, _CRASH_INDEX = range(23, 28)
# estimate error (estimate - truth, map frame): position, velocity
_EPN, _EPE, _EPD, _EVN, _EVE, _EVD = range(28, 34)
# velocity-loop integrator (m/s^2) and the shaper's velocity (m/s) and acceleration (m/s^2)
_I_N, _I_E, _VDES_N, _VDES_E, _ADES_N, _ADES_E = range(34, 40)
_STATE_SIZE = 40
#: What the kernels take for state, setpoint and parameters (numba reads both in place).
FloatBuffer = np.ndarray | array
# Setpoint slots: position (3), velocity (3), acceleration (3), yaw, yaw rate; NaN = unset.
_SETPOINT_SIZE = 11
# Parameter slots (VehicleParams; fixed_altitude NaN when None; then the disk radius).
_PARAM_FIELDS = (
    "vel_tau_xy", "vel_tau_z", "pos_gain_xy", "pos_gain_z", "max_vel_xy", "max_vel_up", "max_vel_down",
    "max_acc_xy", "max_acc_up", "max_acc_down", "yaw_gain", "max_yaw_rate", "crash_speed", "contact_tolerance",
    "fixed_altitude", "vel_i_xy", "drag_xy", "shape_accel_xy", "shape_jerk_xy",
)  # fmt: skip
(
    _P_TAU_XY, _P_TAU_Z, _P_KP_XY, _P_KP_Z, _P_VMAX_XY, _P_VMAX_UP, _P_VMAX_DN, _P_AMAX_XY, _P_AMAX_UP,
    _P_AMAX_DN, _P_YAW_GAIN, _P_YAW_RATE_MAX, _P_CRASH_SPEED, _P_CONTACT_TOL, _P_FIXED_ALT, _P_KI_XY,
    _P_DRAG_XY, _P_SHAPE_ACC, _P_SHAPE_JERK, _P_RADIUS,
) = range(20)  # fmt: skip
_PARAM_SIZE = 20
#: step() result: the vehicle crashed in this step (details in the _CRASH_* slots)
STEP_CRASHED = 1


@njit(cache=True)
def _wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _shape(x: FloatBuffer, vn_sp: float, ve_sp: float, amax: float, jmax: float, dt: float) -> None:
    """Advance the velocity shaper (module docstring) one step towards (vn_sp, ve_sp)."""
    en = vn_sp - x[_VDES_N]
    ee = ve_sp - x[_VDES_E]
    err = math.hypot(en, ee)
    tn = te = 0.0
    if err > 0.0:
        k = jmax / amax  # 1/s: the linear gain near the target
        linear = jmax / (k * k)  # m/s: below this error the controller is linear
        mag = k * err if err <= linear else math.sqrt(2.0 * jmax * (err - 0.5 * linear))
        mag = min(mag, amax, err / dt)
        tn = en / err * mag
        te = ee / err * mag
    dn = tn - x[_ADES_N]
    de = te - x[_ADES_E]
    d = math.hypot(dn, de)
    lim = jmax * dt
    if d > lim:
        dn *= lim / d
        de *= lim / d
    x[_ADES_N] += dn
    x[_ADES_E] += de
    x[_VDES_N] += x[_ADES_N] * dt
    x[_VDES_E] += x[_ADES_E] * dt


@njit(cache=True)
def _reset_loop(x: FloatBuffer) -> None:
    """Integrator and shaper back to rest at the current (estimated) velocity."""
    x[_I_N] = 0.0
    x[_I_E] = 0.0
    x[_VDES_N] = x[_VN] + x[_EVN]
    x[_VDES_E] = x[_VE] + x[_EVE]
    x[_ADES_N] = 0.0
    x[_ADES_E] = 0.0


@njit(cache=True)
def _control(x: FloatBuffer, sp: FloatBuffer, prm: FloatBuffer, dt: float) -> None:
    """The inner loop (module docstring): setpoint -> acceleration and yaw rate, in x.
    The loop sees the estimate (truth + the _EP*/_EV* slots) where those are non-zero."""
    pn, pe, pd = sp[0], sp[1], sp[2]
    vn_ff, ve_ff, vd_ff = sp[3], sp[4], sp[5]
    an_ff, ae_ff, ad_ff = sp[6], sp[7], sp[8]
    on_ground = x[_ON_GROUND] != 0.0
    fixed = prm[_P_FIXED_ALT]
    if fixed == fixed and not on_ground:
        pd, vd_ff, ad_ff = -fixed, 0.0, 0.0
    # the estimate (written so that zero error leaves the truth exactly as it is)
    n_est = x[_N] if x[_EPN] == 0.0 else x[_N] + x[_EPN]
    e_est = x[_E] if x[_EPE] == 0.0 else x[_E] + x[_EPE]
    d_est = x[_D] if x[_EPD] == 0.0 else x[_D] + x[_EPD]
    vn_est = x[_VN] if x[_EVN] == 0.0 else x[_VN] + x[_EVN]
    ve_est = x[_VE] if x[_EVE] == 0.0 else x[_VE] + x[_EVE]
    vd_est = x[_VD] if x[_EVD] == 0.0 else x[_VD] + x[_EVD]
    # horizontal
    acc_only_xy = False
    if pn == pn and pe == pe:
        vn_sp = prm[_P_KP_XY] * (pn - n_est) + (vn_ff if vn_ff == vn_ff else 0.0)
        ve_sp = prm[_P_KP_XY] * (pe - e_est) + (ve_ff if ve_ff == ve_ff else 0.0)
    elif vn_ff == vn_ff and ve_ff == ve_ff:
        vn_sp, ve_sp = vn_ff, ve_ff
    elif an_ff == an_ff and ae_ff == ae_ff:
        vn_sp = ve_sp = 0.0
        acc_only_xy = True
    else:
        vn_sp = ve_sp = 0.0
    speed = math.hypot(vn_sp, ve_sp)
    if speed > prm[_P_VMAX_XY]:
        k = prm[_P_VMAX_XY] / speed
        vn_sp *= k
        ve_sp *= k
    shaping = prm[_P_SHAPE_ACC] > 0.0
    realistic = shaping or prm[_P_KI_XY] > 0.0
    if realistic and on_ground:
        _reset_loop(x)
    if acc_only_xy:
        an, ae = an_ff, ae_ff
    elif not realistic:
        tau = max(prm[_P_TAU_XY], dt)
        an = (vn_sp - vn_est) / tau + (an_ff if an_ff == an_ff else 0.0)
        ae = (ve_sp - ve_est) / tau + (ae_ff if ae_ff == ae_ff else 0.0)
    else:
        tau = max(prm[_P_TAU_XY], dt)
        tn, te, ffn, ffe = vn_sp, ve_sp, 0.0, 0.0
        if shaping and not on_ground:
            _shape(x, vn_sp, ve_sp, prm[_P_SHAPE_ACC], prm[_P_SHAPE_JERK], dt)
            tn, te, ffn, ffe = x[_VDES_N], x[_VDES_E], x[_ADES_N], x[_ADES_E]
        errn = tn - vn_est
        erre = te - ve_est
        an = errn / tau + x[_I_N] + ffn + (an_ff if an_ff == an_ff else 0.0)
        ae = erre / tau + x[_I_E] + ffe + (ae_ff if ae_ff == ae_ff else 0.0)
        ki = prm[_P_KI_XY]
        if ki > 0.0 and not on_ground and math.hypot(an, ae) < prm[_P_AMAX_XY]:  # no wind-up when saturated
            x[_I_N] += ki * errn * dt
            x[_I_E] += ki * erre * dt
    acc = math.hypot(an, ae)
    if acc > prm[_P_AMAX_XY]:
        k = prm[_P_AMAX_XY] / acc
        an *= k
        ae *= k
    drag = prm[_P_DRAG_XY]
    if drag > 0.0:
        an -= drag * x[_VN]
        ae -= drag * x[_VE]
    # vertical
    if pd == pd:
        vd_sp = prm[_P_KP_Z] * (pd - d_est) + (vd_ff if vd_ff == vd_ff else 0.0)
    elif vd_ff == vd_ff:
        vd_sp = vd_ff
    else:
        vd_sp = 0.0
    vd_sp = min(max(vd_sp, -prm[_P_VMAX_UP]), prm[_P_VMAX_DN])
    if pd != pd and vd_ff != vd_ff and ad_ff == ad_ff:
        ad = ad_ff
    else:
        ad = (vd_sp - vd_est) / max(prm[_P_TAU_Z], dt) + (ad_ff if ad_ff == ad_ff else 0.0)
    ad = min(max(ad, -prm[_P_AMAX_UP]), prm[_P_AMAX_DN])
    # yaw
    yaw_sp, yaw_rate_sp = sp[9], sp[10]
    if yaw_sp == yaw_sp:
        rate = prm[_P_YAW_GAIN] * _wrap_pi(yaw_sp - x[_YAW]) + (yaw_rate_sp if yaw_rate_sp == yaw_rate_sp else 0.0)
    elif yaw_rate_sp == yaw_rate_sp:
        rate = yaw_rate_sp
    else:
        rate = 0.0
    if on_ground and ad >= 0.0:
        rate = 0.0
    x[_YAW_RATE] = min(max(rate, -prm[_P_YAW_RATE_MAX]), prm[_P_YAW_RATE_MAX])
    x[_AN] = an
    x[_AE] = ae
    x[_AD] = ad
    x[_SP_VN] = vn_sp
    x[_SP_VE] = ve_sp
    x[_SP_VD] = vd_sp
    x[_SP_YAW_RATE] = x[_YAW_RATE]


@njit(cache=True)
def _step_kernel(
    x: FloatBuffer,
    sp: FloatBuffer,
    prm: FloatBuffer,
    dt: float,
    has_map: bool,
    walls: np.ndarray,
    rects: np.ndarray,
    circles: np.ndarray,
    cell_start: np.ndarray,
    cell_items: np.ndarray,
    grid: np.ndarray,
) -> int:
    """One physics step of ``dt`` s on the state ``x`` in place (numba). Returns
    STEP_CRASHED if the vehicle crashed in this step, else 0."""
    if x[_ARMED] != 0.0:
        _control(x, sp, prm, dt)
    else:
        x[_AN] = 0.0
        x[_AE] = 0.0
        x[_AD] = 0.0 if x[_ON_GROUND] != 0.0 else GRAVITY
        if prm[_P_SHAPE_ACC] > 0.0 or prm[_P_KI_XY] > 0.0:
            _reset_loop(x)
    x[_VN] += x[_AN] * dt
    x[_VE] += x[_AE] * dt
    x[_VD] += x[_AD] * dt
    x[_N] += x[_VN] * dt
    x[_E] += x[_VE] * dt
    x[_D] += x[_VD] * dt
    x[_YAW] = _wrap_pi(x[_YAW] + x[_YAW_RATE] * dt)
    # ground
    armed = x[_ARMED] != 0.0
    if x[_D] >= 0.0:
        x[_D] = 0.0
        if x[_VD] > 0.0:
            x[_VD] = 0.0
        if not armed or x[_AD] >= 0.0:
            x[_ON_GROUND] = 1.0
    elif x[_D] < -0.05:
        x[_ON_GROUND] = 0.0
    if x[_ON_GROUND] != 0.0:
        x[_VN] = 0.0
        x[_VE] = 0.0
        if not armed:
            x[_YAW_RATE] = 0.0
    x[_T] += dt
    # collisions: resolve overlaps; contact if the disk touches a surface after the step
    result = 0
    contact = False
    if not has_map:
        x[_CLEARANCE] = math.inf
    else:
        r = prm[_P_RADIUS]
        touching = False
        d = math.inf
        resolved = False
        for _ in range(4):  # corners need more than one push
            d, nx, ny, kind, index = _nearest_kernel(x[_N], x[_E], walls, rects, circles, cell_start, cell_items, grid)
            if d >= r:
                resolved = True
                break
            touching = True
            vnorm = x[_VN] * nx + x[_VE] * ny  # < 0: moving into the surface
            if x[_CRASHED] == 0.0 and -vnorm > prm[_P_CRASH_SPEED] and x[_ARMED] != 0.0:
                x[_CRASH_N] = x[_N] + (r - d) * nx  # disk on the surface
                x[_CRASH_E] = x[_E] + (r - d) * ny
                x[_CRASH_SPEED] = -vnorm
                x[_CRASH_KIND] = kind
                x[_CRASH_INDEX] = index
                x[_CRASHED] = 1.0
                x[_ARMED] = 0.0
                result = STEP_CRASHED
            if vnorm < 0.0:
                x[_VN] -= vnorm * nx
                x[_VE] -= vnorm * ny
            if x[_CRASHED] != 0.0:  # lost flight: the wall stops it dead
                x[_VN] = 0.0
                x[_VE] = 0.0
            push = r - d
            x[_N] += push * nx
            x[_E] += push * ny
        if not resolved:
            d = _nearest_kernel(x[_N], x[_E], walls, rects, circles, cell_start, cell_items, grid)[0]
        x[_CLEARANCE] = d - r
        contact = touching or x[_CLEARANCE] <= prm[_P_CONTACT_TOL]
    if contact:
        x[_CONTACT_TIME] += dt
        if x[_IN_CONTACT] == 0.0:
            x[_CONTACT_EVENTS] += 1.0
    x[_IN_CONTACT] = 1.0 if contact else 0.0
    return result


def _state_slot(index: int, doc: str) -> property:
    def get(self: Vehicle) -> float:
        return self._x[index]

    def put(self: Vehicle, value: float) -> None:
        self._x[index] = value

    return property(get, put, doc=doc)


def _flag_slot(index: int, doc: str) -> property:
    def get(self: Vehicle) -> bool:
        return self._x[index] != 0.0

    def put(self: Vehicle, value: bool) -> None:
        self._x[index] = 1.0 if value else 0.0

    return property(get, put, doc=doc)


_EMPTY_F = np.zeros((0, 3))
_EMPTY_I = np.zeros(1, dtype=np.int64)


class Vehicle:
    """The emulated quadrotor (see module docstring). Not thread-safe; the caller steps it.

    Typical in-process use (the study harness)::

        v = Vehicle.from_map(load_map("paper_hallway"), airborne=True)
        v.set_setpoint(Setpoint.velocity_ned(1.0, 0.0))
        for _ in range(200):
            v.step(0.005)
        v.state(), v.ground_truth.rows, v.crash
    """

    def __init__(
        self,
        collision: CollisionMap | None,
        radius: float,
        *,
        params: VehicleParams | None = None,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw: float = 0.0,
        airborne: bool = False,
        record_interval: float = 0.02,
    ) -> None:
        """``collision``: obstacles (None: free space); ``radius`` (m): the disk;
        ``start`` NED (m) and ``yaw`` (rad); ``airborne``: start armed and hovering at
        ``start`` (or at the fixed altitude); ``record_interval`` (s, <= 0.05)."""
        if not (radius > 0.0 and math.isfinite(radius)):
            raise EmulatorConfigError(f"vehicle radius must be > 0 m, got {radius!r}")
        if not (0.0 < record_interval <= 0.05):
            raise EmulatorConfigError(f"record_interval must be in (0, 0.05] s (>= 20 Hz), got {record_interval!r}")
        self.collision = collision
        self.radius = float(radius)
        self._x = array("d", bytes(8 * _STATE_SIZE))
        self._sp = array("d", [_NAN] * _SETPOINT_SIZE)
        self._prm = array("d", bytes(8 * _PARAM_SIZE))
        #: setpoints given but not yet in force (vel_delay_s > 0): (due time s, setpoint)
        self._delayed: deque[tuple[float, Setpoint]] = deque()
        self._map_arrays = (
            (True, collision.walls, collision.rects, collision.circles, collision.cell_start,
             collision.cell_items, collision.grid)
            if collision is not None
            else (False, _EMPTY_F, _EMPTY_F, _EMPTY_F, _EMPTY_I, _EMPTY_I, np.zeros(5))
        )  # fmt: skip
        self.params = params or VehicleParams()
        self._record_interval = float(record_interval)
        self._start = (float(start[0]), float(start[1]), float(start[2]))
        self._start_yaw = float(yaw)
        self._start_airborne = airborne
        self.on_crash: Callable[[CrashReport], None] | None = None
        self.reset()

    @classmethod
    def from_map(
        cls,
        m: Map,
        *,
        params: VehicleParams | None = None,
        airborne: bool = False,
        fixed_altitude: bool = False,
        record_interval: float = 0.02,
    ) -> Vehicle:
        """A vehicle at the map's start pose; ``airborne`` puts it at the map altitude,
        armed; ``fixed_altitude`` pins the flight height to the map altitude."""
        p = params or VehicleParams()
        if fixed_altitude:
            p = replace(p, fixed_altitude=m.altitude_m)
        down = -m.altitude_m if airborne else 0.0
        return cls(
            CollisionMap.from_map(m),
            m.vehicle_radius_m,
            params=p,
            start=(m.start.north, m.start.east, down),
            yaw=m.start.yaw,
            airborne=airborne,
            record_interval=record_interval,
        )

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the start pose (as after a reboot); clears crash, contact and records."""
        x = self._x
        for i in range(_STATE_SIZE):
            x[i] = 0.0
        self.n, self.e, self.d = self._start
        if self._start_airborne and self.params.fixed_altitude is not None:
            self.d = -self.params.fixed_altitude
        if not self._start_airborne:
            self.d = 0.0
        self.yaw = wrap_pi(self._start_yaw)
        self.armed = self._start_airborne
        self.on_ground = not self._start_airborne
        self.crash: CrashReport | None = None
        self.clearance = math.inf
        self._delayed.clear()
        self._apply_setpoint(Setpoint.hold(self.n, self.e, self.d, self.yaw))
        self.setpoint_count = 0
        self._setpoints_at_last_row = 0
        self.ground_truth = GroundTruth(self._record_interval)
        self._update_clearance()
        self._record()  # row at t = 0, then every record_interval
        self._next_record = self._record_interval

    # The state, as attributes (stored in one array the numba step works on in place).
    t = _state_slot(_T, "simulated time (s)")
    n = _state_slot(_N, "north (m)")
    e = _state_slot(_E, "east (m)")
    d = _state_slot(_D, "down (m; 0 is the ground)")
    vn = _state_slot(_VN, "north velocity (m/s)")
    ve = _state_slot(_VE, "east velocity (m/s)")
    vd = _state_slot(_VD, "down velocity (m/s)")
    an = _state_slot(_AN, "north acceleration (m/s^2)")
    ae = _state_slot(_AE, "east acceleration (m/s^2)")
    ad = _state_slot(_AD, "down acceleration (m/s^2)")
    yaw = _state_slot(_YAW, "heading (rad)")
    yaw_rate = _state_slot(_YAW_RATE, "yaw rate (rad/s)")
    contact_time = _state_slot(_CONTACT_TIME, "time spent touching a surface (s)")
    clearance = _state_slot(_CLEARANCE, "distance from the disk to the nearest surface (m)")
    armed = _flag_slot(_ARMED, "motors running")
    on_ground = _flag_slot(_ON_GROUND, "resting on the ground")
    in_contact = _flag_slot(_IN_CONTACT, "touching a surface after the last step")

    @property
    def contact_events(self) -> int:
        """Number of separate contacts so far."""
        return int(self._x[_CONTACT_EVENTS])

    @property
    def params(self) -> VehicleParams:
        """Inner-loop and collision parameters (assign a new VehicleParams to change them)."""
        return self._params

    @params.setter
    def params(self, value: VehicleParams) -> None:
        self._params = value
        if value.vel_delay_s <= 0.0 and getattr(self, "_delayed", None):
            latest = self._setpoint
            self._delayed.clear()
            self._apply_setpoint(latest)  # no dead time any more: the last one holds now
        prm = self._prm
        for i, name in enumerate(_PARAM_FIELDS):
            v = getattr(value, name)
            prm[i] = _NAN if v is None else float(v)
        prm[_P_RADIUS] = self.radius

    @property
    def setpoint(self) -> Setpoint:
        """The setpoint last given (in force now, or after ``params.vel_delay_s``)."""
        return self._setpoint

    @setpoint.setter
    def setpoint(self, value: Setpoint) -> None:
        delay = self._params.vel_delay_s
        if delay > 0.0:
            self._setpoint = value
            self._delayed.append((self._x[_T] + delay, value))
            if len(self._delayed) > 65536:  # bounded: the oldest take effect early
                self._apply_setpoint(self._delayed.popleft()[1])
                self._setpoint = value
        else:
            self._apply_setpoint(value)

    @property
    def active_setpoint(self) -> Setpoint:
        """The setpoint the inner loop tracks now."""
        return self._active

    def _apply_setpoint(self, value: Setpoint) -> None:
        self._setpoint = value
        self._active = value
        sp = self._sp  # element stores: no temporary array (this runs at the servo rate)
        sp[0], sp[1], sp[2] = value.position
        sp[3], sp[4], sp[5] = value.velocity
        sp[6], sp[7], sp[8] = value.acceleration
        sp[9] = value.yaw
        sp[10] = value.yaw_rate

    def set_estimate_error(self, position: tuple[float, float, float], velocity: tuple[float, float, float]) -> None:
        """The state estimate's error (estimate - truth; map frame, m and m/s) that the
        loops fly on from the next step (see module docstring)."""
        x = self._x
        x[_EPN], x[_EPE], x[_EPD] = position
        x[_EVN], x[_EVE], x[_EVD] = velocity

    def estimate(self) -> tuple[float, float, float, float, float, float]:
        """The loops' view: (north, east, down) m and (v_north, v_east, v_down) m/s of the
        estimate, in the map frame (truth + :meth:`set_estimate_error`)."""
        x = self._x
        return (
            x[_N] + x[_EPN], x[_E] + x[_EPE], x[_D] + x[_EPD],
            x[_VN] + x[_EVN], x[_VE] + x[_EVE], x[_VD] + x[_EVD],
        )  # fmt: skip

    @property
    def crashed(self) -> bool:
        return self.crash is not None

    def state(self) -> VehicleState:
        """Snapshot of the current state."""
        roll, pitch = self.attitude()
        return VehicleState(
            self.t, (self.n, self.e, self.d), (self.vn, self.ve, self.vd), (self.an, self.ae, self.ad),
            self.yaw, self.yaw_rate, roll, pitch, self.armed, self.on_ground, self.crashed,
            self.in_contact, self.contact_time, self.clearance,
        )  # fmt: skip

    def attitude(self) -> tuple[float, float]:
        """(roll, pitch) in rad that a quadrotor needs for the current horizontal acceleration."""
        x = self._x  # (slots read directly: telemetry calls this at 100 Hz)
        if x[_ARMED] == 0.0 or x[_ON_GROUND] != 0.0:
            return 0.0, 0.0
        yaw, an, ae = x[_YAW], x[_AN], x[_AE]
        c, s = math.cos(yaw), math.sin(yaw)
        fwd = c * an + s * ae
        right = -s * an + c * ae
        lift = GRAVITY - x[_AD]
        return math.atan2(right, lift), -math.atan2(fwd, lift)

    def kinematics(self) -> tuple[float, float, float, float, float, float]:
        """(north, east, down) m and (v_north, v_east, v_down) m/s in one call."""
        x = self._x
        return x[_N], x[_E], x[_D], x[_VN], x[_VE], x[_VD]

    # --------------------------------------------------------------- commands
    def set_setpoint(self, setpoint: Setpoint) -> None:
        """Replace the setpoint the inner loop tracks; counted for the ground truth."""
        self.setpoint = setpoint
        self.setpoint_count += 1

    def arm(self) -> None:
        """Start the motors (no checks here: :mod:`sim.autopilot` decides). No-op after a crash."""
        if self.crash is None:
            self.armed = True

    def disarm(self) -> None:
        """Stop the motors; in the air the vehicle falls."""
        self.armed = False

    # ------------------------------------------------------------------- step
    def step(self, dt: float) -> None:
        """Advance the physics by ``dt`` seconds (> 0)."""
        delayed = self._delayed
        if delayed and delayed[0][0] <= self._x[_T] + 1e-12:
            now = self._x[_T] + 1e-12
            latest = self._setpoint
            while delayed and delayed[0][0] <= now:
                self._apply_setpoint(delayed.popleft()[1])
            self._setpoint = latest
        if _step_kernel(self._x, self._sp, self._prm, dt, *self._map_arrays) == STEP_CRASHED:
            x = self._x
            assert self.collision is not None
            label = self.collision.label(int(x[_CRASH_KIND]), int(x[_CRASH_INDEX]))
            self.crash = CrashReport(x[_T], (x[_CRASH_N], x[_CRASH_E]), x[_CRASH_SPEED], label)
            if self.on_crash is not None:
                self.on_crash(self.crash)
        if self._x[_T] + 1e-12 >= self._next_record:
            self._record()
            self._next_record += self._record_interval
            if self._next_record <= self._x[_T]:
                self._next_record = self._x[_T] + self._record_interval

    def _update_clearance(self) -> float:
        if self.collision is None:
            self.clearance = math.inf
            return math.inf
        d = self.collision.query(self.n, self.e)[0]
        self.clearance = d - self.radius
        return d

    def _record(self) -> None:
        x = self._x
        fresh = 1.0 if self.setpoint_count != self._setpoints_at_last_row else 0.0
        self._setpoints_at_last_row = self.setpoint_count
        self.ground_truth.rows.append(
            (
                x[_T], x[_N], x[_E], x[_D], x[_VN], x[_VE], x[_VD], x[_YAW], x[_YAW_RATE], x[_CLEARANCE],
                x[_IN_CONTACT], x[_CONTACT_TIME], x[_ARMED], 1.0 if self.crash is not None else 0.0,
                x[_SP_VN], x[_SP_VE], x[_SP_VD], x[_SP_YAW_RATE], float(self.setpoint_count), fresh,
            )
        )  # fmt: skip
