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
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from sim.collision import CollisionMap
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
        self.t = 0.0
        self.n, self.e, self.d = self._start
        if self._start_airborne and self.params.fixed_altitude is not None:
            self.d = -self.params.fixed_altitude
        if not self._start_airborne:
            self.d = 0.0
        self.vn = self.ve = self.vd = 0.0
        self.an = self.ae = self.ad = 0.0
        self.yaw = wrap_pi(self._start_yaw)
        self.yaw_rate = 0.0
        self.armed = self._start_airborne
        self.on_ground = not self._start_airborne
        self.crash: CrashReport | None = None
        self.in_contact = False
        self.contact_time = 0.0
        self.contact_events = 0
        self.clearance = math.inf
        self.setpoint = Setpoint.hold(self.n, self.e, self.d, self.yaw)
        self.setpoint_count = 0
        self._setpoints_at_last_row = 0
        self._sp_v = (0.0, 0.0, 0.0)
        self._sp_yaw_rate = 0.0
        self.ground_truth = GroundTruth(self._record_interval)
        self._update_clearance()
        self._record()  # row at t = 0, then every record_interval
        self._next_record = self._record_interval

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
        if not self.armed or self.on_ground:
            return 0.0, 0.0
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd = c * self.an + s * self.ae
        right = -s * self.an + c * self.ae
        lift = GRAVITY - self.ad
        return math.atan2(right, lift), -math.atan2(fwd, lift)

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
        p = self.params
        if self.armed:
            self._control(p, dt)
        else:
            self.an = self.ae = 0.0
            self.ad = 0.0 if self.on_ground else GRAVITY
        self.vn += self.an * dt
        self.ve += self.ae * dt
        self.vd += self.ad * dt
        self.n += self.vn * dt
        self.e += self.ve * dt
        self.d += self.vd * dt
        self.yaw = wrap_pi(self.yaw + self.yaw_rate * dt)
        # ground
        if self.d >= 0.0:
            self.d = 0.0
            if self.vd > 0.0:
                self.vd = 0.0
            if not self.armed or self.ad >= 0.0:
                self.on_ground = True
        elif self.d < -0.05:
            self.on_ground = False
        if self.on_ground:
            self.vn = self.ve = 0.0
            self.yaw_rate = 0.0 if not self.armed else self.yaw_rate
        self.t += dt
        contact = self._collide()
        if contact:
            self.contact_time += dt
            if not self.in_contact:
                self.contact_events += 1
        self.in_contact = contact
        if self.t + 1e-12 >= self._next_record:
            self._record()
            self._next_record += self._record_interval
            if self._next_record <= self.t:
                self._next_record = self.t + self._record_interval

    def _control(self, p: VehicleParams, dt: float) -> None:
        sp = self.setpoint
        (pn, pe, pd), (vn_ff, ve_ff, vd_ff), (an_ff, ae_ff, ad_ff) = sp.position, sp.velocity, sp.acceleration
        if p.fixed_altitude is not None and not self.on_ground:
            pd, vd_ff, ad_ff = -p.fixed_altitude, 0.0, 0.0
        # horizontal
        acc_only_xy = False
        if pn == pn and pe == pe:
            vn_sp = p.pos_gain_xy * (pn - self.n) + (vn_ff if vn_ff == vn_ff else 0.0)
            ve_sp = p.pos_gain_xy * (pe - self.e) + (ve_ff if ve_ff == ve_ff else 0.0)
        elif vn_ff == vn_ff and ve_ff == ve_ff:
            vn_sp, ve_sp = vn_ff, ve_ff
        elif an_ff == an_ff and ae_ff == ae_ff:
            vn_sp = ve_sp = 0.0
            acc_only_xy = True
        else:
            vn_sp = ve_sp = 0.0
        speed = math.hypot(vn_sp, ve_sp)
        if speed > p.max_vel_xy:
            k = p.max_vel_xy / speed
            vn_sp *= k
            ve_sp *= k
        if acc_only_xy:
            an, ae = an_ff, ae_ff
        else:
            an = (vn_sp - self.vn) / max(p.vel_tau_xy, dt) + (an_ff if an_ff == an_ff else 0.0)
            ae = (ve_sp - self.ve) / max(p.vel_tau_xy, dt) + (ae_ff if ae_ff == ae_ff else 0.0)
        acc = math.hypot(an, ae)
        if acc > p.max_acc_xy:
            k = p.max_acc_xy / acc
            an *= k
            ae *= k
        # vertical
        if pd == pd:
            vd_sp = p.pos_gain_z * (pd - self.d) + (vd_ff if vd_ff == vd_ff else 0.0)
        elif vd_ff == vd_ff:
            vd_sp = vd_ff
        else:
            vd_sp = 0.0
        vd_sp = min(max(vd_sp, -p.max_vel_up), p.max_vel_down)
        if pd != pd and vd_ff != vd_ff and ad_ff == ad_ff:
            ad = ad_ff
        else:
            ad = (vd_sp - self.vd) / max(p.vel_tau_z, dt) + (ad_ff if ad_ff == ad_ff else 0.0)
        ad = min(max(ad, -p.max_acc_up), p.max_acc_down)
        # yaw
        if sp.yaw == sp.yaw:
            rate = p.yaw_gain * wrap_pi(sp.yaw - self.yaw) + (sp.yaw_rate if sp.yaw_rate == sp.yaw_rate else 0.0)
        elif sp.yaw_rate == sp.yaw_rate:
            rate = sp.yaw_rate
        else:
            rate = 0.0
        if self.on_ground and ad >= 0.0:
            rate = 0.0
        self.yaw_rate = min(max(rate, -p.max_yaw_rate), p.max_yaw_rate)
        self.an, self.ae, self.ad = an, ae, ad
        self._sp_v = (vn_sp, ve_sp, vd_sp)
        self._sp_yaw_rate = self.yaw_rate

    def _update_clearance(self) -> float:
        if self.collision is None:
            self.clearance = math.inf
            return math.inf
        d = self.collision.query(self.n, self.e)[0]
        self.clearance = d - self.radius
        return d

    def _collide(self) -> bool:
        """Resolve overlaps; returns True if the disk touches a surface after this step."""
        col = self.collision
        if col is None:
            self.clearance = math.inf
            return False
        r = self.radius
        touching = False
        d = math.inf
        for _ in range(4):  # corners need more than one push
            d, nx, ny, kind, index = col.query(self.n, self.e)
            if d >= r:
                break
            touching = True
            vn = self.vn * nx + self.ve * ny  # < 0: moving into the surface
            if self.crash is None and -vn > self.params.crash_speed and self.armed:
                at = (self.n + (r - d) * nx, self.e + (r - d) * ny)  # disk on the surface
                self.crash = CrashReport(self.t, at, -vn, col.label(kind, index))
                self.armed = False
                if self.on_crash is not None:
                    self.on_crash(self.crash)
            if vn < 0.0:
                self.vn -= vn * nx
                self.ve -= vn * ny
            if self.crash is not None:  # lost flight: the wall stops it dead
                self.vn = self.ve = 0.0
            push = r - d
            self.n += push * nx
            self.e += push * ny
        else:
            d = col.query(self.n, self.e)[0]
        self.clearance = d - r
        return touching or self.clearance <= self.params.contact_tolerance

    def _record(self) -> None:
        fresh = 1.0 if self.setpoint_count != self._setpoints_at_last_row else 0.0
        self._setpoints_at_last_row = self.setpoint_count
        svn, sve, svd = self._sp_v
        self.ground_truth.rows.append(
            (
                self.t,
                self.n,
                self.e,
                self.d,
                self.vn,
                self.ve,
                self.vd,
                self.yaw,
                self.yaw_rate,
                self.clearance,
                1.0 if self.in_contact else 0.0,
                self.contact_time,
                1.0 if self.armed else 0.0,
                1.0 if self.crash is not None else 0.0,
                svn,
                sve,
                svd,
                self._sp_yaw_rate,
                float(self.setpoint_count),
                fresh,
            )
        )
