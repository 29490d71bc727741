"""A simple simulated pilot for the demo and the end-to-end tests.

It flies the map's targets in order along a shortest path that keeps to the middle of
the free space (Dijkstra on a 0.1 m grid, cost = length x (1 + k / clearance)), looking
at the vehicle's position and yaw as a first-person pilot sees them on the camera. It
holds the stylus with a compliant hand (a spring-damper towards the stylus position
that commands the velocity it wants), so the rendered force really moves the stylus and
changes the command, as on a real Touch. It never reads barrier values.

For the paper's human model with reaction delays, lapses and per-subject variation see
``sim/pilot.py``; this one is deterministic and unhurried on purpose.

Implements :class:`drivers.sim.Operator`.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.maps import Map
from companion.params import TeleopParams
from drivers.sim import HandAction, StylusState

__all__ = ["PilotView", "WallPusher", "WaypointPilot", "plan_path"]


@dataclass(frozen=True, slots=True)
class PilotView:
    """What the pilot sees: vehicle position (m, NED), yaw (rad), and whether the status
    display says the vehicle is under hand control (until then the hand keeps the stylus
    centred, as the engagement interlock asks)."""

    position: np.ndarray
    yaw: float
    flying: bool = True


def clearance_grid(m: Map, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Exact distance (m) from each grid point (xs x ys) to the nearest solid surface."""
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    best = np.full(gx.shape, np.inf)
    for wall in m.all_walls():
        best = np.minimum(best, wall.normal[0] * gx + wall.normal[1] * gy - wall.offset)
    for r in m.rectangles:
        c, s = math.cos(r.yaw), math.sin(r.yaw)
        dx, dy = gx - r.center[0], gy - r.center[1]
        qx = np.abs(c * dx + s * dy) - r.size[0] / 2
        qy = np.abs(-s * dx + c * dy) - r.size[1] / 2
        outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        best = np.minimum(best, outside + np.minimum(np.maximum(qx, qy), 0.0))
    for circle in m.circles:
        best = np.minimum(best, np.hypot(gx - circle.center[0], gy - circle.center[1]) - circle.radius)
    if m.grid is not None:  # an occupancy grid: its smoothed distance
        field = m.grid
        grid = np.array([[field.distance(float(x), float(y)) for y in ys] for x in xs])
        best = np.minimum(best, grid)
    return best


def plan_path(m: Map, start: np.ndarray, goal: np.ndarray, *, cell: float = 0.1, keep_out: float = 0.15) -> np.ndarray:
    """Waypoints (k, 2) from ``start`` to ``goal`` through free space, favouring clearance."""
    if m.boundary is not None:
        b = m.boundary
        north_min, north_max, east_min, east_max = b.north_min, b.north_max, b.east_min, b.east_max
    else:
        assert m.grid is not None, "the pilot needs a bounded map (a boundary or an occupancy grid)"
        rows, cols = m.grid.values.shape
        north_min, east_min = m.grid.origin_n, m.grid.origin_e
        north_max = north_min + (rows - 1) * m.grid.resolution
        east_max = east_min + (cols - 1) * m.grid.resolution
    nx = math.ceil((north_max - north_min) / cell) + 1
    ny = math.ceil((east_max - east_min) / cell) + 1
    xs = north_min + np.arange(nx) * cell
    ys = east_min + np.arange(ny) * cell
    clearance = clearance_grid(m, xs, ys) - m.vehicle_radius_m
    free = clearance > keep_out

    def cell_of(p: np.ndarray) -> tuple[int, int]:
        i = round((p[0] - north_min) / cell)
        j = round((p[1] - east_min) / cell)
        return min(max(i, 0), nx - 1), min(max(j, 0), ny - 1)

    s, g = cell_of(start), cell_of(goal)
    free[s] = free[g] = True
    dist = np.full((nx, ny), np.inf)
    prev = -np.ones((nx, ny, 2), dtype=np.int64)
    dist[s] = 0.0
    heap: list[tuple[float, int, int]] = [(0.0, s[0], s[1])]
    steps = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]
    while heap:
        d, i, j = heapq.heappop(heap)
        if (i, j) == g:
            break
        if d > dist[i, j]:
            continue
        for di, dj in steps:
            a, c = i + di, j + dj
            if not (0 <= a < nx and 0 <= c < ny) or not free[a, c]:
                continue
            length = math.hypot(di, dj) * cell
            nd = d + length * (1.0 + 0.5 / max(clearance[a, c], 0.05))
            if nd < dist[a, c]:
                dist[a, c] = nd
                prev[a, c] = (i, j)
                heapq.heappush(heap, (nd, a, c))
    if not math.isfinite(dist[g]):
        return np.array([start, goal], dtype=float)
    path = [g]
    while path[-1] != s:
        i, j = path[-1]
        path.append((int(prev[i, j, 0]), int(prev[i, j, 1])))
    path.reverse()
    points = np.array([[xs[i], ys[j]] for i, j in path])
    points[0], points[-1] = start, goal
    return points[::3] if len(points) > 6 else points


class WaypointPilot:
    """Flies the targets of ``map`` in order, as seen through ``perceive`` (None: no picture)."""

    def __init__(
        self,
        m: Map,
        perceive: Callable[[], PilotView | None],
        *,
        speed: float = 0.8,
        lookahead: float = 0.6,
        hand_stiffness: float = 150.0,
        hand_damping: float = 4.0,
        teleop: TeleopParams | None = None,
    ) -> None:
        self.map = m
        self.perceive = perceive
        self.speed = speed
        self.lookahead = lookahead
        self.hand_stiffness = hand_stiffness
        self.hand_damping = hand_damping
        self.teleop = teleop or TeleopParams()
        self.reset()

        # plan every leg now: planning inside act() would stall the 1 kHz device loop
        starts = [self.map.start.position] + [np.array(t.position) for t in self.map.targets[:-1]]
        goals = [np.array(t.position) for t in self.map.targets]
        self.legs = [plan_path(self.map, a, g) for a, g in zip(starts, goals, strict=True)]

    def reset(self) -> None:
        self.target_index = 0
        self.path: np.ndarray | None = None
        self.reached: list[int] = []

    @property
    def done(self) -> bool:
        return self.target_index >= len(self.map.targets)

    def desired_velocity(self, view: PilotView) -> np.ndarray:
        """The world velocity (m/s) the pilot wants now."""
        if self.done:
            return np.zeros(2)
        position = view.position[:2]
        target = self.map.targets[self.target_index]
        goal = np.array(target.position)
        if np.linalg.norm(position - goal) < 0.5 * target.radius:
            self.reached.append(self.target_index)
            self.target_index += 1
            self.path = None
            return self.desired_velocity(view)
        if self.path is None:
            self.path = self.legs[self.target_index]
        # pure pursuit: the first path point at least `lookahead` ahead of the nearest one
        d = np.linalg.norm(self.path - position, axis=1)
        k = int(np.argmin(d))
        ahead = k
        while ahead < len(self.path) - 1 and np.linalg.norm(self.path[ahead] - position) < self.lookahead:
            ahead += 1
        aim = self.path[ahead] - position
        distance_to_goal = float(np.linalg.norm(goal - position))
        speed = min(self.speed, 0.8 * distance_to_goal + 0.1)
        norm = float(np.linalg.norm(aim))
        return aim / norm * speed if norm > 1e-9 else np.zeros(2)

    def stylus_for(self, v_world: np.ndarray, yaw: float) -> tuple[float, float, float]:
        """Device-frame stylus position (m) that commands ``v_world`` (m/s)."""
        c, s = math.cos(yaw), math.sin(yaw)
        forward = c * v_world[0] + s * v_world[1]
        right = -s * v_world[0] + c * v_world[1]
        speed = math.hypot(forward, right)
        if speed < 1e-6:
            return (0.0, 0.0, 0.0)
        travel = self.teleop.dead_zone_m + self.teleop.gain_m_per_mps * speed
        return (travel * right / speed, 0.0, -travel * forward / speed)

    def act(self, state: StylusState) -> HandAction:
        view = self.perceive()
        if view is None or not view.flying or not np.all(np.isfinite(view.position[:2])):
            want = (0.0, 0.0, 0.0)
        else:
            want = self.stylus_for(self.desired_velocity(view), view.yaw)
        k, c = self.hand_stiffness, self.hand_damping
        force = tuple(k * (w - p) - c * v for w, p, v in zip(want, state.position, state.velocity, strict=True))
        return HandAction(force=(force[0], force[1], force[2]))


class WallPusher:
    """A hand that pushes the stylus straight forward at ``speed`` m/s (into whatever is
    ahead), ``delay_s`` after the status display shows hand control; for the wall tests."""

    def __init__(
        self,
        perceive: Callable[[], PilotView | None] | None = None,
        speed: float = 1.5,
        delay_s: float = 1.0,
        hand_stiffness: float = 150.0,
    ) -> None:
        self.perceive = perceive
        self.speed = speed
        self.delay_s = delay_s
        self.hand_stiffness = hand_stiffness
        self._t0: float | None = None

    def reset(self) -> None:
        self._t0 = None

    def act(self, state: StylusState) -> HandAction:
        view = self.perceive() if self.perceive is not None else None
        flying = view is not None and view.flying if self.perceive is not None else True
        if not flying:
            self._t0 = None
        elif self._t0 is None:
            self._t0 = state.t
        if self._t0 is None:
            return HandAction(force=tuple(-self.hand_stiffness * p for p in state.position))  # type: ignore[arg-type]
        teleop = TeleopParams()
        travel = 0.0 if state.t - self._t0 < self.delay_s else teleop.dead_zone_m + teleop.gain_m_per_mps * self.speed
        want = (0.0, 0.0, -travel)
        k = self.hand_stiffness
        force = tuple(k * (w - p) - 4.0 * v for w, p, v in zip(want, state.position, state.velocity, strict=True))
        return HandAction(force=(force[0], force[1], force[2]))
