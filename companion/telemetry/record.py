"""What the service hands to telemetry: one :class:`TelemetryRecord` per servo tick and an
:class:`Event` for each discrete happening (engage, faults, contacts, crash, target reached).

Frames and units: positions and velocities in the map's NED frame (x north, y east, z down;
m, m/s), accelerations in m/s^2, forces in N (world frame, or the device frame: x right,
y up, z towards the operator), times in seconds of ``time.monotonic()``.

Records are treated as immutable once published: the telemetry thread reads them later,
so the service must not modify the arrays it put in one.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.controller import CommandMode, ControlOutput
from companion.feedback import Condition

__all__ = ["QP_STATUS_CODES", "Event", "EventLevel", "TelemetryRecord"]

#: Numeric code of each QP status for plotting (companion.cbf.FilterStatus values).
QP_STATUS_CODES: dict[str, int] = {"unconstrained": 0, "optimal": 1, "relaxed": 2, "fallback": 3}

_EMPTY_I = np.zeros(0, dtype=np.int64)
_EMPTY_F = np.zeros(0)


class EventLevel(enum.Enum):
    """Severity of an :class:`Event` (mapped onto Rerun's text-log levels)."""

    DEBUG = "DEBUG"
    INFO = "INFO"
    WARN = "WARN"
    ERROR = "ERROR"
    CRITICAL = "CRITICAL"


@dataclass(frozen=True, slots=True)
class Event:
    """A discrete happening: ``t`` (s, monotonic), ``level``, ``kind`` (a short tag such as
    ``engage``, ``fault.stale_device``, ``fault.link_loss``, ``fault.stall``,
    ``fault.infeasible``, ``contact``, ``crash``, ``target_reached``) and free ``text``."""

    t: float
    level: EventLevel
    kind: str
    text: str = ""


@dataclass(slots=True)
class TelemetryRecord:
    """One servo tick as seen by telemetry (NED m, m/s, m/s^2, N, s, rad).

    Build it with :meth:`from_control` from the controller's output, or field by field.
    """

    t: float  #: s, monotonic clock
    position: np.ndarray  #: (3,) m, NED
    velocity: np.ndarray  #: (3,) m/s, NED
    yaw: float  #: rad, from north towards east
    v_command: np.ndarray  #: (2,) m/s, the operator's velocity command
    v_sent: np.ndarray  #: (2,) m/s, the velocity setpoint actually sent to the vehicle
    u_ref: np.ndarray  #: (2,) m/s^2, reference acceleration
    u_safe: np.ndarray  #: (2,) m/s^2, CBF-safe acceleration
    force_world: np.ndarray  #: (2,) N, haptic force in the map frame
    force_device: np.ndarray  #: (3,) N, haptic force in the device frame
    barrier_ids: np.ndarray = field(default_factory=lambda: _EMPTY_I)  #: ids of the evaluated barriers
    barriers: np.ndarray = field(default_factory=lambda: _EMPTY_F)  #: their values (m or dimensionless)
    active: np.ndarray = field(default_factory=lambda: _EMPTY_I)  #: ids of the binding constraints
    qp_status: str = "unconstrained"  #: companion.cbf.FilterStatus value
    qp_solve_time_s: float = 0.0  #: s, wall time of the filter step
    servo_period_s: float = 0.0  #: s, time since the previous servo tick
    link_ok: bool = True  #: the vehicle link is up and fresh
    device_ok: bool = True  #: the haptic device is delivering fresh samples
    engaged: bool = False  #: operator commands flow (the interlock is engaged)
    condition: str = "CBF"  #: N, PRF or CBF
    mode: str = "feedback"  #: feedback, filter or both
    contact: bool = False  #: the vehicle is touching an obstacle (emulator / collision check)

    @property
    def min_barrier(self) -> float:
        """Smallest evaluated barrier value (inf if none)."""
        return float(self.barriers.min()) if self.barriers.size else math.inf

    def to_tuple(self) -> tuple[Any, ...]:
        """Plain Python values in field order (cheap to pickle: ~20x faster than the record)."""
        return (
            self.t, self.position.tolist(), self.velocity.tolist(), self.yaw,
            self.v_command.tolist(), self.v_sent.tolist(), self.u_ref.tolist(), self.u_safe.tolist(),
            self.force_world.tolist(), self.force_device.tolist(),
            self.barrier_ids.tolist(), self.barriers.tolist(), self.active.tolist(),
            self.qp_status, self.qp_solve_time_s, self.servo_period_s,
            self.link_ok, self.device_ok, self.engaged, self.condition, self.mode, self.contact,
        )  # fmt: skip

    @classmethod
    def from_tuple(cls, v: tuple[Any, ...]) -> TelemetryRecord:
        """The inverse of :meth:`to_tuple`."""
        f = np.array
        return cls(
            v[0], f(v[1], dtype=float), f(v[2], dtype=float), v[3],
            f(v[4], dtype=float), f(v[5], dtype=float), f(v[6], dtype=float), f(v[7], dtype=float),
            f(v[8], dtype=float), f(v[9], dtype=float),
            f(v[10], dtype=np.int64), f(v[11], dtype=float), f(v[12], dtype=np.int64),
            *v[13:],
        )  # fmt: skip

    @classmethod
    def from_control(
        cls,
        t: float,
        vehicle_position: np.ndarray,
        vehicle_velocity: np.ndarray,
        yaw: float,
        out: ControlOutput,
        *,
        v_sent: np.ndarray | None = None,
        servo_period_s: float = 0.0,
        link_ok: bool = True,
        device_ok: bool = True,
        engaged: bool = True,
        condition: Condition | str = Condition.CBF,
        mode: CommandMode | str = CommandMode.FEEDBACK,
        contact: bool = False,
    ) -> TelemetryRecord:
        """A record from one :meth:`TeleopController.step` output and the vehicle state.

        Every array is copied (the QP's solution, for one, is a buffer the solver reuses), so
        the record stays valid after later ticks. ``vehicle_position``/``vehicle_velocity``
        have 2 or 3 components (z = 0 if missing); ``v_sent`` defaults to ``out.velocity_setpoint`` (pass zeros when the
        interlock withheld the command). Costs a few microseconds.
        """
        result = out.filter
        table = result.barrier_table
        rows = result.rows
        if rows.shape[1]:  # FilterResult.active, in plain floats (numpy is slower on 1-8 rows)
            gx, gy, h, ids = rows.tolist()
            ux, uy = float(result.u[0]), float(result.u[1])
            s = float(result.slack)
            active = np.array(
                [int(ids[i]) for i in range(len(ids)) if gx[i] * ux + gy[i] * uy + s - h[i] <= 1e-6], dtype=np.int64
            )
        else:
            active = _EMPTY_I
        return cls(
            t=float(t),
            position=_vec3(vehicle_position),
            velocity=_vec3(vehicle_velocity),
            yaw=float(yaw),
            v_command=out.v_command.copy(),
            v_sent=(out.velocity_setpoint if v_sent is None else np.asarray(v_sent, dtype=float)).copy(),
            u_ref=out.u_ref.copy(),
            u_safe=out.u_safe.copy(),  # FilterResult.u may be the QP solver's reused buffer
            force_world=out.force.vector.copy(),
            force_device=out.force_device.copy(),
            barrier_ids=table[:, 1].astype(np.int64),
            barriers=table[:, 0],
            active=active,
            qp_status=result.status.value,
            qp_solve_time_s=result.solve_time_s,
            servo_period_s=float(servo_period_s),
            link_ok=link_ok,
            device_ok=device_ok,
            engaged=engaged,
            condition=condition.value if isinstance(condition, Condition) else str(condition),
            mode=mode.value if isinstance(mode, CommandMode) else str(mode),
            contact=contact,
        )


def _vec3(v: np.ndarray) -> np.ndarray:
    if type(v) is np.ndarray and v.shape == (3,):
        return v.copy()
    a = np.asarray(v, dtype=float)
    out = np.zeros(3)
    out[: min(a.shape[0], 3)] = a[:3]
    return out
