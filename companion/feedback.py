"""Force laws: what the operator's hand feels (paper Sec. III and IV-B).

Every law returns a :class:`Force` in newtons in the map (world, NED) frame, with what
produced it; :func:`companion.teleop.world_force_to_device` rotates it into the device.

- :func:`cbf_force` (condition CBF): F = K_f (u_safe - u_ref), saturated to the device's
  maximum keeping its direction. Zero whenever the operator's command is safe.
- :func:`prf_force` (condition PRF): the parametric risk field of Lam et al. (2009) as the
  paper implemented it. Choices where the paper is vague, following Lam et al.:

  * critical region: the area the vehicle disk sweeps while braking at ``prf_max_decel``
    from its current velocity, i.e. the capsule of radius r around the segment from the
    position to position + v |v| / (2 a_max) (the minimal stopping distance along v).
    An obstacle inside it cannot be avoided any more: risk 1.
  * d: the distance from an obstacle's true surface to that capsule (m). Risk
    p(d/d0) = cos((d/d0) pi/2 + pi/2) + 1 for 0 <= d <= d0, 1 for d < 0, 0 beyond d0;
    d0 = 0.5 m (paper).
  * every wall, box and pillar is an obstacle; the one of highest risk (nearest to the
    capsule on ties) sets the force: magnitude K_PRF p with K_PRF = 3.3 N (risk 1 is the
    device maximum), direction straight away from that obstacle: from its nearest surface
    point to the vehicle centre.
- :func:`no_force` (condition N): zero.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from companion.geometry import MapGeometry
from companion.params import ForceParams
from companion.spatial import ObstacleGrid

__all__ = ["Condition", "Force", "PRFField", "cbf_force", "no_force", "prf_force", "saturate"]


class Condition(enum.Enum):
    """The paper's three feedback conditions."""

    N = "N"
    PRF = "PRF"
    CBF = "CBF"


@dataclass(slots=True)
class Force:
    """A force on the hand: ``vector`` (N, world frame), ``saturated`` if clipped, the
    unclipped magnitude ``raw_norm`` (N), and for PRF the ``risk`` (0..1) and obstacle.
    Treat as read-only."""

    vector: np.ndarray
    saturated: bool = False
    raw_norm: float = 0.0
    risk: float = 0.0
    source: str = ""


_ZERO = np.zeros(2)
_array = np.array
#: PRF over maps with at least this many boxes and pillars uses a grid to skip far ones.
_PRF_GRID_ABOVE = 64


def saturate(vector: np.ndarray, max_norm: float) -> tuple[np.ndarray, bool, float]:
    """Clip ``vector`` to ``max_norm`` keeping its direction: (clipped, was_clipped, raw norm)."""
    norm = math.hypot(float(vector[0]), float(vector[1]))
    if not math.isfinite(norm):
        return np.zeros(2), True, norm
    if norm > max_norm:
        return vector * (max_norm / norm), True, norm
    return vector, False, norm


def cbf_force(u_safe: np.ndarray, u_ref: np.ndarray, params: ForceParams) -> Force:
    """F = K_f (u_safe - u_ref), saturated to ``params.max_force_n`` (N). Runs every servo tick,
    so it works on Python floats (numpy scalar arithmetic costs several times more)."""
    k = params.k_f
    s = u_safe.tolist()
    r = u_ref.tolist()
    fx = k * (s[0] - r[0])
    fy = k * (s[1] - r[1])
    raw = math.hypot(fx, fy)
    limit = params.max_force_n
    if raw <= limit:
        return Force(_array((fx, fy)), False, raw, 0.0, "cbf")
    if not math.isfinite(raw):
        return Force(np.zeros(2), True, raw, 0.0, "cbf: non-finite")
    scale = limit / raw
    return Force(_array((fx * scale, fy * scale)), True, raw, 0.0, "cbf")


def no_force() -> Force:
    """Condition N: no haptic feedback."""
    return Force(_ZERO.copy(), False, 0.0, 0.0, "none")


def prf_risk(d_over_d0: np.ndarray) -> np.ndarray:
    """Lam et al.'s risk p(d/d0) = cos((d/d0) pi/2 + pi/2) + 1 on [0, 1]; 1 below, 0 above."""
    x = np.clip(d_over_d0, 0.0, 1.0)
    return np.cos(x * (math.pi / 2.0) + math.pi / 2.0) + 1.0


class PRFField:
    """The PRF law over a map's true geometry (walls, boxes, pillars)."""

    def __init__(self, geometry: MapGeometry, vehicle_radius_m: float, params: ForceParams) -> None:
        self.geometry = geometry
        self.radius_m = float(vehicle_radius_m)
        self.params = params
        self._corners_local = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
        # Large maps: only obstacles whose centre is within bound + |ab| + r + d0 of the
        # vehicle can come within d0 of the critical region; the rest have risk 0.
        self._all_circles = np.arange(len(geometry.circle_radii), dtype=np.int64)
        self._all_rects = np.arange(len(geometry.rect_cos), dtype=np.int64)
        self._circle_grid = self._rect_grid = None
        if len(self._all_circles) + len(self._all_rects) >= _PRF_GRID_ABOVE:
            ones_c = np.ones(len(self._all_circles))
            ones_r = np.ones(len(self._all_rects))
            self._circle_grid = ObstacleGrid(self._all_circles, geometry.circle_centers, geometry.circle_radii, ones_c)
            rect_bounds = np.hypot(geometry.rect_half[:, 0], geometry.rect_half[:, 1])
            self._rect_grid = ObstacleGrid(self._all_rects, geometry.rect_centers, rect_bounds, ones_r)

    def critical_segment(self, position: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The braking segment (start, end) whose r-capsule is the critical region (m)."""
        start = np.asarray(position, dtype=float)[:2]
        v = np.asarray(velocity, dtype=float)[:2]
        speed = math.hypot(float(v[0]), float(v[1]))
        stop = speed * speed / (2.0 * self.params.prf_max_decel)
        end = start + (v / speed) * stop if speed > 1e-9 else start.copy()
        return start, end

    def distances(self, position: np.ndarray, velocity: np.ndarray) -> dict[str, np.ndarray]:
        """Distance (m) from every obstacle's surface to the critical region, by kind."""
        a, b = self.critical_segment(position, velocity)
        g = self.geometry
        r = self.radius_m
        out: dict[str, np.ndarray] = {}
        # walls: a linear function is smallest at a segment end
        if len(g.wall_offsets):
            out["wall"] = np.minimum(g.wall_distances(a), g.wall_distances(b)) - r
        if len(g.circle_radii):
            out["circle"] = _point_segment_distance(g.circle_centers, a, b) - g.circle_radii - r
        if len(g.rect_half):
            out["rectangle"] = self._segment_box_distance(a, b) - r
        return out

    def _segment_box_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Exact distance (m) from segment ab to each box (0 if they intersect)."""
        g = self.geometry
        cos, sin = g.rect_cos, g.rect_sin

        def to_local(p: np.ndarray) -> np.ndarray:
            d = p - g.rect_centers
            return np.stack([cos * d[:, 0] + sin * d[:, 1], -sin * d[:, 0] + cos * d[:, 1]], axis=1)

        la, lb = to_local(a), to_local(b)
        half = g.rect_half

        def point_box(p: np.ndarray) -> np.ndarray:
            excess = np.maximum(np.abs(p) - half, 0.0)
            return np.hypot(excess[:, 0], excess[:, 1])

        best = np.minimum(point_box(la), point_box(lb))
        # corners of each box against the segment (in the local frame)
        for corner in self._corners_local:
            c = corner * half
            best = np.minimum(best, _point_segment_distance_local(c, la, lb))
        # segment crossing the box (slab test) -> 0
        d = lb - la
        t0 = np.zeros(len(half))
        t1 = np.ones(len(half))
        hit = np.ones(len(half), dtype=bool)
        for axis in (0, 1):
            da = d[:, axis]
            small = np.abs(da) < 1e-12
            inside_slab = np.abs(la[:, axis]) <= half[:, axis]
            hit &= ~small | inside_slab
            with np.errstate(divide="ignore", invalid="ignore"):
                ta = (-half[:, axis] - la[:, axis]) / da
                tb = (half[:, axis] - la[:, axis]) / da
            lo = np.where(small, -np.inf, np.minimum(ta, tb))
            hi = np.where(small, np.inf, np.maximum(ta, tb))
            t0 = np.maximum(t0, lo)
            t1 = np.minimum(t1, hi)
        hit &= t0 <= t1
        return np.where(hit, 0.0, best)

    def force(self, position: np.ndarray, velocity: np.ndarray) -> Force:
        """The PRF force (N, world frame) for the vehicle state (m, m/s). One compiled pass
        over every obstacle (:func:`_prf_nearest`); :meth:`distances` is the vectorised
        equivalent, kept for inspection and as the tests' reference."""
        pos = np.asarray(position, dtype=float)[:2]
        vel = np.asarray(velocity, dtype=float)[:2]
        px, py, vx, vy = float(pos[0]), float(pos[1]), float(vel[0]), float(vel[1])
        if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(vx) and math.isfinite(vy)):
            return Force(_ZERO.copy(), False, 0.0, 0.0, "prf: non-finite state")
        speed = math.hypot(vx, vy)
        stop = speed * speed / (2.0 * self.params.prf_max_decel)
        bx, by = (px + vx / speed * stop, py + vy / speed * stop) if speed > 1e-9 else (px, py)
        g = self.geometry
        d0 = self.params.prf_d0_m
        circles, rects = self._all_circles, self._all_rects
        if self._circle_grid is not None and self._rect_grid is not None:
            margin = self.radius_m + d0 + 1e-6
            circles = np.sort(self._circle_grid.query(px, py, stop, margin))  # ascending: same ties
            rects = np.sort(self._rect_grid.query(px, py, stop, margin))
        nearest = _prf_nearest(
            px, py, bx, by, self.radius_m, g.wall_normals, g.wall_offsets, g.circle_centers, g.circle_radii,
            circles, g.rect_centers, g.rect_cos, g.rect_sin, g.rect_half, rects,
        )  # fmt: skip
        best_risk, best_d, best_kind, best_index = 0.0, math.inf, "", -1
        for kind, i, dist in (
            ("wall", nearest[0], nearest[1]), ("circle", nearest[2], nearest[3]), ("rectangle", nearest[4], nearest[5])
        ):  # fmt: skip
            if i < 0:
                continue
            x = min(max(dist / d0, 0.0), 1.0)
            risk = math.cos(x * (math.pi / 2.0) + math.pi / 2.0) + 1.0 if dist < d0 else 0.0
            if risk > best_risk or (risk == best_risk and risk > 0.0 and dist < best_d):
                best_risk, best_d, best_kind, best_index = risk, dist, kind, int(i)
        if best_risk <= 0.0:
            return Force(_ZERO.copy(), False, 0.0, 0.0, "prf")
        direction = self._away_from(best_kind, best_index, pos)
        magnitude = self.params.prf_gain * best_risk
        vector, clipped, raw = saturate(direction * magnitude, self.params.max_force_n)
        label = self.geometry._label(best_kind, best_index)
        return Force(vector, clipped, raw, best_risk, f"prf: {label}")

    def _away_from(self, kind: str, index: int, pos: np.ndarray) -> np.ndarray:
        """Unit vector from obstacle ``index``'s nearest surface point to ``pos``."""
        g = self.geometry
        if kind == "wall":
            return g.wall_normals[index].copy()
        if kind == "circle":
            d = pos - g.circle_centers[index]
            norm = math.hypot(float(d[0]), float(d[1]))
            return d / norm if norm > 0.0 else np.array([1.0, 0.0])
        return g.rectangle_normal(index, pos)


@njit(cache=True)
def _segment_point_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance (m) from point p to the segment ab."""
    abx = bx - ax
    aby = by - ay
    denom = abx * abx + aby * aby
    if denom < 1e-18:
        return math.hypot(px - ax, py - ay)
    t = ((px - ax) * abx + (py - ay) * aby) / denom
    t = min(max(t, 0.0), 1.0)
    return math.hypot(px - (ax + t * abx), py - (ay + t * aby))


@njit(cache=True)
def _prf_nearest(
    ax: float,
    ay: float,
    bx: float,
    by: float,
    r: float,
    wall_normals: np.ndarray,
    wall_offsets: np.ndarray,
    circle_centers: np.ndarray,
    circle_radii: np.ndarray,
    circle_ids: np.ndarray,
    rect_centers: np.ndarray,
    rect_cos: np.ndarray,
    rect_sin: np.ndarray,
    rect_half: np.ndarray,
    rect_ids: np.ndarray,
) -> tuple[int, float, int, float, int, float]:
    """Per kind (walls, pillars, boxes), the obstacle nearest the critical region (the
    r-capsule of segment ab) and that distance (m): (index, distance) x 3, index -1 if
    none of the kind was given. Pillars and boxes: only those in ``circle_ids`` /
    ``rect_ids`` (ascending). Same formulas and tie-breaking as ``distances``."""
    wi, wd = -1, math.inf
    for i in range(wall_offsets.shape[0]):
        da = wall_normals[i, 0] * ax + wall_normals[i, 1] * ay - wall_offsets[i]
        db = wall_normals[i, 0] * bx + wall_normals[i, 1] * by - wall_offsets[i]
        d = min(da, db) - r
        if d < wd:
            wi, wd = i, d
    ci, cd = -1, math.inf
    for i in circle_ids:
        d = _segment_point_distance(circle_centers[i, 0], circle_centers[i, 1], ax, ay, bx, by) - circle_radii[i] - r
        if d < cd:
            ci, cd = i, d
    ri, rd = -1, math.inf
    for i in rect_ids:
        c = rect_cos[i]
        s = rect_sin[i]
        hx = rect_half[i, 0]
        hy = rect_half[i, 1]
        dxa = ax - rect_centers[i, 0]
        dya = ay - rect_centers[i, 1]
        dxb = bx - rect_centers[i, 0]
        dyb = by - rect_centers[i, 1]
        lax = c * dxa + s * dya
        lay = -s * dxa + c * dya
        lbx = c * dxb + s * dyb
        lby = -s * dxb + c * dyb
        best = min(
            math.hypot(max(abs(lax) - hx, 0.0), max(abs(lay) - hy, 0.0)),
            math.hypot(max(abs(lbx) - hx, 0.0), max(abs(lby) - hy, 0.0)),
        )
        for sx, sy in ((1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)):
            best = min(best, _segment_point_distance(sx * hx, sy * hy, lax, lay, lbx, lby))
        # the segment crossing the box (slab test): distance 0
        t0, t1, hit = 0.0, 1.0, True
        for axis in range(2):
            la = lax if axis == 0 else lay
            dl = (lbx - lax) if axis == 0 else (lby - lay)
            h = hx if axis == 0 else hy
            if abs(dl) < 1e-12:
                if abs(la) > h:
                    hit = False
            else:
                ta = (-h - la) / dl
                tb = (h - la) / dl
                t0 = max(t0, min(ta, tb))
                t1 = min(t1, max(ta, tb))
        if hit and t0 <= t1:
            best = 0.0
        d = best - r
        if d < rd:
            ri, rd = i, d
    return wi, wd, ci, cd, ri, rd


def prf_force(position: np.ndarray, velocity: np.ndarray, field: PRFField) -> Force:
    """Condition PRF: see :class:`PRFField` and the module docstring."""
    return field.force(position, velocity)


def _point_segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` (k, 2) to the segment ab (m)."""
    ab = b - a
    denom = float(ab @ ab)
    if denom < 1e-18:
        diff = points - a
        return np.hypot(diff[:, 0], diff[:, 1])
    t = np.clip(((points - a) @ ab) / denom, 0.0, 1.0)
    closest = a + t[:, None] * ab
    diff = points - closest
    return np.hypot(diff[:, 0], diff[:, 1])


def _point_segment_distance_local(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from per-row points (k, 2) to per-row segments a[k] b[k] (m)."""
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    safe = np.where(denom < 1e-18, 1.0, denom)
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / safe, 0.0, 1.0)
    t = np.where(denom < 1e-18, 0.0, t)
    closest = a + t[:, None] * ab
    diff = point - closest
    return np.hypot(diff[:, 0], diff[:, 1])
