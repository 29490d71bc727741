"""The one typed, validated parameter set of the control core.

Defaults are the paper's values where the paper gives one (dead-zone 1 cm, 2 cm per m/s,
0.038 rad/s yaw rate, 3.3 N device maximum, PRF boundary width d0 = 0.5 m, vehicle radius
from the map). The paper does not state p, K_f or its dt; the defaults here are chosen and
justified field by field.

Build from a mapping (a TOML table) with :meth:`CoreParams.from_mapping`; unknown or
invalid keys raise :class:`~companion.errors.ConfigError` naming the key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from companion.errors import ConfigError

__all__ = ["RECTANGLE_BARRIERS", "CBFParams", "CoreParams", "ForceParams", "TeleopParams"]


def _check(cls_name: str, name: str, value: Any, *, positive: bool = True, allow_zero: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{cls_name}.{name}: must be a finite number, got {value!r}")
    if positive and (value < 0 or (value == 0 and not allow_zero)):
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"{cls_name}.{name}: must be {bound}, got {value!r}")


#: The forms of a rectangle's barrier (``CBFParams.rectangle_barrier``).
RECTANGLE_BARRIERS = ("distance", "super_ellipse")


@dataclass(frozen=True)
class CBFParams:
    """Second-order CBF and QP settings.

    - ``p`` (1/s): the CBF gain in b'' + 2p b' + p^2 b >= 0 (a double root at -p, i.e. a
      critically damped approach). 2.0 lets the vehicle close on a wall at about
      p*b m/s when b m away (1 m/s at 0.5 m), which suits a 2 m hallway.
    - ``margin_m`` (m): added to the vehicle radius in every barrier. The paper has none;
      0.1 m covers what the double-integrator model leaves out on a real link: the velocity
      loop's lag and acceleration limit, 20-50 ms of setpoint and telemetry latency, and
      the super-ellipse cutting box corners by up to 2 cm (see :mod:`companion.barriers`).
    - ``accel_limit`` (m/s^2 per axis) or None: optional box bounds on u in the QP.
    - ``cull_accel`` (m/s^2): acceleration the vehicle is assumed able to apply when
      deciding that a barrier cannot bind; the filter raises it when u_ref or the solution
      is larger, so culling never changes the QP's answer (see :mod:`companion.cbf`).
    - ``slack_weight``: penalty on the shared slack of the infeasible fallback QP.
    - ``rectangle_barrier``: "super_ellipse" (default, the paper's, Sec. IV) or "distance"
      (the signed distance to the box less r_e, zero on the exact Minkowski sum, in metres
      like walls and pillars). The super-ellipse's curvature lets a fast approach along a
      long box's axis pass the CBF row unbraked (see :mod:`companion.barriers`); the
      distance form is not the default yet: its Hessian jumps where a rounded corner meets
      a side, and at 1 kHz a vehicle leaving a corner at 2.7 m/s overshot the zero set by
      0.8 mm (``tests/core/test_closed_loop.py`` found it).
    - ``recovery_speed_mps`` (m/s): in ``filter``/``both`` mode, while the vehicle is inside
      a barrier (b < 0), the safe command is limited to this speed: the QP's way out of a
      deep violation asks for large accelerations (p^2 |b|), which v + tau u turns into a
      dash towards the opposite wall; the autopilot's own acceleration limit then bounds
      the rest.
    """

    p: float = 2.0
    margin_m: float = 0.1
    accel_limit: float | None = None
    cull_accel: float = 10.0
    slack_weight: float = 1.0e6
    recovery_speed_mps: float = 0.5
    rectangle_barrier: str = "super_ellipse"

    def __post_init__(self) -> None:
        if self.rectangle_barrier not in RECTANGLE_BARRIERS:
            raise ConfigError(
                f"cbf.rectangle_barrier: {self.rectangle_barrier!r} is not one of {', '.join(RECTANGLE_BARRIERS)}"
            )
        _check("cbf", "p", self.p)
        _check("cbf", "margin_m", self.margin_m, allow_zero=True)
        if self.accel_limit is not None:
            _check("cbf", "accel_limit", self.accel_limit)
        _check("cbf", "cull_accel", self.cull_accel)
        _check("cbf", "slack_weight", self.slack_weight)
        _check("cbf", "recovery_speed_mps", self.recovery_speed_mps)


@dataclass(frozen=True)
class ForceParams:
    """Force laws (newtons, world frame until rotated into the device).

    - ``k_f`` (N per m/s^2): CBF gain in F = K_f (u_safe - u_ref). With the 0.5 s horizon
      and 2 cm per m/s, a correction of du m/s^2 is a velocity-command error of 0.5 du
      m/s, i.e. a stylus offset of 0.01 du m; K_f = 1.5 renders that as a 150 N/m spring
      (firm on a Touch, well below its stable stiffness), reaching the 3.3 N maximum at a
      2.2 m/s^2 correction.
    - ``max_force_n`` (N): saturation, the 3D Systems Touch's 3.3 N.
    - ``prf_d0_m`` (m): PRF boundary width d0 (paper: 0.5 m).
    - ``prf_max_decel`` (m/s^2): deceleration that sizes the PRF critical region.
    - ``prf_k`` (N) or None: K_PRF; None maps risk 1 to ``max_force_n`` (the paper).
    - ``coupling_damping`` (N s/m): a damper along the CBF force while it acts (Colgate's
      virtual coupling): the 150 N/m spring alone leaves a light grip ringing for a
      second, and behind device latency it buzzes. Fades in over the first 0.2 N so that
      free motion feels no viscosity. 0 turns it off (the paper's law).
    - ``device_latency_s`` (s): pure delay from the servo's force to the motors (the
      Touch on USB about 1 ms; a CAN device or a remote link more). The CBF force's
      stiffness k is scaled so that k (latency + period/2) <= coupling_damping: a spring
      behind a delay T acts as a negative damping of up to k T, which the coupling's
      damping must outweigh (:func:`companion.passivity.latency_gain`).
    - ``passivity`` (bool): the time-domain passivity observer and controller on the
      device port (:mod:`companion.passivity`); ``pc_max_damping`` (N s/m) caps its
      damping, ``pc_reservoir_j`` (J) bounds the energy it may count as stored.
    """

    k_f: float = 1.5
    max_force_n: float = 3.3
    prf_d0_m: float = 0.5
    prf_max_decel: float = 3.0
    prf_k: float | None = None
    coupling_damping: float = 2.0
    device_latency_s: float = 0.001
    passivity: bool = True
    pc_max_damping: float = 5.0
    pc_reservoir_j: float = 0.05

    def __post_init__(self) -> None:
        _check("force", "k_f", self.k_f, allow_zero=True)
        _check("force", "max_force_n", self.max_force_n)
        _check("force", "prf_d0_m", self.prf_d0_m)
        _check("force", "prf_max_decel", self.prf_max_decel)
        if self.prf_k is not None:
            _check("force", "prf_k", self.prf_k, allow_zero=True)
        _check("force", "coupling_damping", self.coupling_damping, allow_zero=True)
        _check("force", "device_latency_s", self.device_latency_s, allow_zero=True)
        if self.device_latency_s > 0.5:
            raise ConfigError(f"force.device_latency_s: must be <= 0.5 s, got {self.device_latency_s!r}")
        if not isinstance(self.passivity, bool):
            raise ConfigError(f"force.passivity: must be true or false, got {self.passivity!r}")
        _check("force", "pc_max_damping", self.pc_max_damping, allow_zero=True)
        _check("force", "pc_reservoir_j", self.pc_reservoir_j, allow_zero=True)

    @property
    def prf_gain(self) -> float:
        """K_PRF in N (risk 1 -> this force)."""
        return self.max_force_n if self.prf_k is None else self.prf_k


@dataclass(frozen=True)
class TeleopParams:
    """Rate-control mapping from stylus to velocity command (paper Sec. IV-A).

    - ``dead_zone_m`` (m): radius of the planar dead-zone (paper: 1 cm).
    - ``gain_m_per_mps`` (m per m/s): stylus travel beyond the dead-zone per m/s of
      command (paper: 2 cm per m/s).
    - ``max_speed`` (m/s): command saturation (a Touch reaches ~8 cm -> 3.5 m/s).
    - ``yaw_rate`` (rad/s): yaw rate while a yaw button is held (paper: 0.038 rad/s).
    - ``horizon_s`` (s): the dt of u_ref = (v_c - v)/dt. The paper calls it "the rate of
      the control loop"; at a 1 kHz servo rate that literal reading makes u_ref a
      1000x-amplified velocity error (1 m/s -> 1000 m/s^2), so K_f and the QP would scale
      with the loop rate and amplify device noise. An explicit horizon of 0.5 s, about
      the time a PX4-class velocity loop takes to follow a step (MPC_ACC_HOR 3-5 m/s^2),
      makes u_ref the acceleration the vehicle would really apply (a full-stick 3 m/s
      step from hover: 6 m/s^2), independent of the servo rate.
    """

    dead_zone_m: float = 0.01
    gain_m_per_mps: float = 0.02
    max_speed: float = 3.0
    yaw_rate: float = 0.038
    horizon_s: float = 0.5

    def __post_init__(self) -> None:
        _check("teleop", "dead_zone_m", self.dead_zone_m, allow_zero=True)
        _check("teleop", "gain_m_per_mps", self.gain_m_per_mps)
        _check("teleop", "max_speed", self.max_speed)
        _check("teleop", "yaw_rate", self.yaw_rate, allow_zero=True)
        _check("teleop", "horizon_s", self.horizon_s)


@dataclass(frozen=True)
class CoreParams:
    """All core parameters. ``vehicle_radius_m`` None means "take it from the map"."""

    cbf: CBFParams = field(default_factory=CBFParams)
    force: ForceParams = field(default_factory=ForceParams)
    teleop: TeleopParams = field(default_factory=TeleopParams)
    vehicle_radius_m: float | None = None

    def __post_init__(self) -> None:
        if self.vehicle_radius_m is not None:
            _check("core", "vehicle_radius_m", self.vehicle_radius_m)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, where: str = "params") -> CoreParams:
        """Build from ``{"cbf": {...}, "force": {...}, "teleop": {...}, "vehicle_radius_m": r}``.

        Unknown sections or keys raise ConfigError naming ``where.section.key``.
        """
        sections: dict[str, type[Any]] = {"cbf": CBFParams, "force": ForceParams, "teleop": TeleopParams}
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key == "vehicle_radius_m":
                kwargs[key] = value
                continue
            if key not in sections:
                allowed = ", ".join([*sections, "vehicle_radius_m"])
                raise ConfigError(f"{where}.{key}: unknown key (allowed: {allowed})")
            if not isinstance(value, Mapping):
                raise ConfigError(f"{where}.{key}: must be a table")
            section_cls = sections[key]
            names = {f.name for f in fields(section_cls)}
            for sub in value:
                if sub not in names:
                    raise ConfigError(
                        f"{where}.{key}.{sub}: unknown key (allowed: {', '.join(sorted(names))})"
                    )
            try:
                kwargs[key] = section_cls(**value)
            except ConfigError as exc:
                raise ConfigError(f"{where}.{exc}") from None
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise ConfigError(f"{where}.{exc}") from None

    def with_updates(self, **sections: Mapping[str, Any]) -> CoreParams:
        """A copy with some fields of some sections replaced, e.g. ``cbf={"p": 3.0}``."""
        out = self
        for name, values in sections.items():
            out = replace(out, **{name: replace(getattr(out, name), **values)})
        return out
