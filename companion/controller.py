"""One servo tick of haptic teleoperation, as a pure function of its inputs.

The service's 1 kHz loop and the simulated user study both call
:meth:`TeleopController.step`; neither adds control logic of its own, so the study
measures exactly what the service flies.

    stylus (device frame) --rate control--> v_c --(v_c - v)/horizon--> u_ref
    u_ref --CBF-QP--> u_safe;  force law (N | PRF | CBF) --> F (world) --> device frame
    setpoint: v_c (mode ``feedback``, the paper) or the safe command (``filter``, ``both``):
              v + u_safe*horizon for an ideal vehicle, or v_c + tau (u_safe - u_ref - b) for
              a velocity loop with time constant tau and an estimated disturbance b (the
              command that makes that loop accelerate at u_safe; v_c - tau b when the filter
              does not intervene); inside a barrier limited to the recovery speed.

:class:`Engagement` is the operator interlock: motion commands flow only after the
stylus has been in the dead-zone, and again only after it has returned there following
any fault.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from companion.cbf import CBFFilter, FilterResult, FilterStatus
from companion.feedback import Condition, Force, PRFField, cbf_force, no_force
from companion.geometry import MapGeometry
from companion.maps import Map
from companion.params import CoreParams
from companion.passivity import PortPassivity, coupling_force, latency_gain
from companion.teleop import (
    force_world_to_device,
    reference_acceleration,
    safe_velocity,
    stylus_to_velocity,
    yaw_rate_command,
)
from companion.vehicle_model import VelocityResponse

__all__ = [
    "CommandMode",
    "ControlOutput",
    "Engagement",
    "EngagementState",
    "TeleopController",
    "VehicleSample",
]


class CommandMode(enum.Enum):
    """What goes to the vehicle."""

    FEEDBACK = "feedback"  #: the operator's command unchanged; only the force guides (paper)
    FILTER = "filter"  #: the CBF-safe command v + u_safe*horizon, no force (Xu & Sreenath 2018)
    BOTH = "both"  #: the safe command and the force


class VehicleSample(NamedTuple):
    """Vehicle state in the map frame: position (m, NED x, y[, z]), velocity (m/s), yaw
    (rad), and the velocity loop's disturbance acceleration (m/s^2) if it is estimated
    (:class:`~companion.vehicle_model.DisturbanceObserver`), which the safe command cancels."""

    position: np.ndarray
    velocity: np.ndarray
    yaw: float
    disturbance: tuple[float, float] = (0.0, 0.0)


@dataclass(slots=True)
class ControlOutput:
    """Everything one tick decided (NED m/s, m/s^2, N; device-frame force in N)."""

    velocity_setpoint: np.ndarray  #: the horizontal velocity to send (m/s)
    yaw_rate: float  #: rad/s, NED
    force_device: np.ndarray  #: (3,) N, device frame (x right, y up, z to operator)
    force: Force  #: world-frame force and what produced it
    v_command: np.ndarray  #: the operator's velocity command (m/s)
    u_ref: np.ndarray  #: m/s^2
    u_safe: np.ndarray  #: m/s^2
    filter: FilterResult
    in_dead_zone: bool
    filter_fault: bool  #: the QP could not certify a safe command (relaxed or fallback)
    port_energy_j: float = 0.0  #: the passivity observer's E (J; <= 0 is passive)
    pc_damping: float = 0.0  #: the passivity controller's damping this tick (N s/m)


class TeleopController:
    """The pure per-tick law for one map, condition and command mode."""

    def __init__(
        self,
        map: Map,
        params: CoreParams | None = None,
        condition: Condition = Condition.CBF,
        mode: CommandMode = CommandMode.FEEDBACK,
        response: VelocityResponse | None = None,
        *,
        sensor_capacity: int = 0,
    ) -> None:
        """``response``: the vehicle's identified velocity loop (None: the ideal double
        integrator the horizon assumes, as in the simulated study); ``sensor_capacity``:
        how many range-sensor discs the filter can take (see ``CBFFilter.set_sensor_discs``)."""
        self.map = map
        self.params = params or CoreParams()
        self.condition = condition
        self.mode = mode
        self.response = response
        self.filter = CBFFilter(map, self.params, sensor_capacity=sensor_capacity)
        radius = self.params.vehicle_radius_m or map.vehicle_radius_m
        fp = self.params.force
        self.prf = PRFField(MapGeometry.from_map(map), radius, fp)
        #: the device port's passivity observer and controller (see :meth:`step`)
        self.port = PortPassivity(max_damping=fp.pc_max_damping, reservoir_j=fp.pc_reservoir_j, enabled=fp.passivity)
        #: N/m of stylus travel: what the CBF force law renders near a binding barrier
        self.cbf_stiffness = fp.k_f / (self.params.teleop.horizon_s * self.params.teleop.gain_m_per_mps)

    def warm_up(self) -> None:
        """Compile the numba kernels and set up solvers now (seconds on a fresh install),
        so the first real tick of a time-critical loop does not pay for it."""
        from companion.qp.exact2d import solve_working_set

        start = np.array((self.map.start.north, self.map.start.east))
        self.filter.solve(start, np.zeros(2), np.zeros(2))
        self.filter.solve(start, np.zeros(2), np.array((0.0, -100.0)))  # a constrained solve
        one_row = np.array((1.0, 0.0, 1.0, 0.0))
        solve_working_set(one_row, 1, np.zeros(2), np.empty(2), np.empty(1), np.empty(3), np.empty(1, dtype=np.bool_))
        self.prf.force(start, np.zeros(2))

    def step(
        self,
        stylus_device: Sequence[float] | np.ndarray,
        ccw_pressed: bool,
        cw_pressed: bool,
        vehicle: VehicleSample,
        *,
        stylus_velocity: tuple[float, float, float] | None = None,
        period_s: float | None = None,
        applied_force: tuple[float, float, float] | None = None,
        max_force_step: float | None = None,
    ) -> ControlOutput:
        """One tick: stylus (m, device frame) and buttons, vehicle state -> commands and force.

        With the stylus velocity (m/s, device frame) and the tick's period (s), the force is
        rendered for the device port (:mod:`companion.passivity`): the CBF force scaled for
        the device latency and given its coupling damper, then the passivity controller;
        ``applied_force`` (N) is what the device put on its motors over the last period (its
        report; None: what this returned); ``max_force_step`` (N): the device's slew limit per
        period. Without them, the bare force law (the paper)."""
        p = self.params
        command = stylus_to_velocity(stylus_device, vehicle.yaw, p.teleop)
        v = vehicle.velocity
        u_ref = reference_acceleration(command.velocity, v, p.teleop)
        result = self.filter.solve(vehicle.position, v, u_ref)
        fault = not result.status.safe
        if self.mode is CommandMode.FILTER:
            force = no_force()
        elif self.condition is Condition.CBF and result.status is not FilterStatus.FALLBACK:
            force = cbf_force(result.u, result.u_ref, p.force)
        elif self.condition is Condition.PRF:
            force = self.prf.force(vehicle.position, v)
        else:
            force = no_force()
        if self.mode is CommandMode.FEEDBACK:
            setpoint = command.velocity
        else:
            if self.response is None:
                setpoint = safe_velocity(v, result.u, p.teleop)
            else:
                tau = self.response.tau_s
                bn, be = vehicle.disturbance
                setpoint = np.array((
                    float(command.velocity[0]) + tau * (float(result.u[0]) - float(u_ref[0]) - bn),
                    float(command.velocity[1]) + tau * (float(result.u[1]) - float(u_ref[1]) - be),
                ))  # fmt: skip
            if not (math.isfinite(setpoint[0]) and math.isfinite(setpoint[1])):
                setpoint = np.zeros(2)
            elif result.barrier_count and result.min_barrier < 0.0:
                speed = math.hypot(setpoint[0], setpoint[1])
                limit = p.cbf.recovery_speed_mps
                if speed > limit:
                    setpoint = setpoint * (limit / speed)
        fw = force.vector
        f_device = force_world_to_device(float(fw[0]), float(fw[1]), vehicle.yaw)
        if stylus_velocity is not None and period_s is not None:
            f_device = self._render(f_device, stylus_velocity, period_s, applied_force, max_force_step)
        force_device = np.array(f_device)
        return ControlOutput(
            velocity_setpoint=setpoint,
            yaw_rate=yaw_rate_command(ccw_pressed, cw_pressed, p.teleop),
            force_device=force_device,
            port_energy_j=self.port.energy_j,
            pc_damping=self.port.alpha,
            force=force,
            v_command=command.velocity,
            u_ref=u_ref,
            u_safe=result.u,
            filter=result,
            in_dead_zone=command.in_dead_zone,
            filter_fault=fault,
        )


    def _render(
        self,
        f: tuple[float, float, float],
        velocity: tuple[float, float, float],
        period_s: float,
        applied: tuple[float, float, float] | None,
        max_step: float | None = None,
    ) -> tuple[float, float, float]:
        """The device-port force (N, device frame) for the force law's ``f``: latency scaling
        and coupling damper for the CBF force, then the passivity observer and (with
        ``force.passivity``) controller for any force."""
        fp = self.params.force
        if self.condition is Condition.CBF and self.mode is not CommandMode.FILTER:
            k = latency_gain(self.cbf_stiffness, fp.coupling_damping, fp.device_latency_s, period_s)
            f = coupling_force((f[0] * k, f[1] * k, f[2] * k), velocity, fp.coupling_damping)
        # the observer always books the port's energy; the controller acts only when enabled
        return self.port.step(f, velocity, period_s, applied, max_step)

    def reset_port(self) -> None:
        """At engagement: the port starts from rest (the observer's energy is zeroed)."""
        self.port.reset()

    def stop_command(self, vehicle: VehicleSample) -> np.ndarray:
        """The horizontal velocity setpoint (m/s, map frame) that brings the vehicle to a stop
        under the CBF, whatever the command mode: the operator's command taken as zero and
        filtered as in ``filter`` mode (so near a wall the stop backs off it rather than
        coasting in). What the service flies on the way out, before handing over to the
        autopilot's hold."""
        p = self.params
        v = vehicle.velocity
        zero = np.zeros(2)
        u_ref = reference_acceleration(zero, v, p.teleop)
        result = self.filter.solve(vehicle.position, v, u_ref)
        tau = self.response.tau_s if self.response is not None else p.teleop.horizon_s
        bn, be = vehicle.disturbance
        setpoint = np.array(
            (tau * (float(result.u[0]) - float(u_ref[0]) - bn), tau * (float(result.u[1]) - float(u_ref[1]) - be))
        )
        if not (math.isfinite(setpoint[0]) and math.isfinite(setpoint[1])):
            return zero
        speed = math.hypot(setpoint[0], setpoint[1])
        limit = p.cbf.recovery_speed_mps
        if speed > limit:
            setpoint = setpoint * (limit / speed)
        return setpoint


class EngagementState(enum.Enum):
    """Interlock states."""

    WAITING_FOR_CENTRE = "waiting_for_centre"  #: before first engagement or after a fault
    ENGAGED = "engaged"  #: operator commands flow
    FAULT = "fault"  #: a fault is present; commands are zero


class Engagement:
    """Operator interlock: engage only from the dead-zone; any fault disengages.

    ``update(fault, in_dead_zone)`` returns True when operator commands may flow this
    tick. A fault (stale or invalid device sample, link loss, stale vehicle state, loop
    stall) drops to FAULT; when it clears the state waits for the stylus to be back in
    the dead-zone before flying again.
    """

    def __init__(self) -> None:
        self.state = EngagementState.WAITING_FOR_CENTRE
        self.reason = "not yet centred"

    def update(self, fault: str | None, in_dead_zone: bool) -> bool:
        if fault is not None:
            self.state = EngagementState.FAULT
            self.reason = fault
            return False
        if self.state is EngagementState.ENGAGED:
            return True
        if in_dead_zone:
            self.state = EngagementState.ENGAGED
            self.reason = ""
            return True
        self.state = EngagementState.WAITING_FOR_CENTRE
        return False

    @property
    def engaged(self) -> bool:
        return self.state is EngagementState.ENGAGED

    def require_centre(self, reason: str = "re-centre to engage") -> None:
        """Disengage until the stylus is next seen in the dead-zone (e.g. entering offboard)."""
        if self.state is EngagementState.ENGAGED:
            self.state = EngagementState.WAITING_FOR_CENTRE
            self.reason = reason
