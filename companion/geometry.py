"""True map geometry: exact signed distances to walls, boxes and pillars.

This is the ground truth that the emulator's collision model and the map validator use
(the CBF's super-ellipses only approximate the boxes). Pure numpy, vectorised over all
obstacles of a map; positions in NED metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from companion.maps import Map

__all__ = ["Contact", "MapGeometry"]


@dataclass(frozen=True)
class Contact:
    """The nearest solid surface to a point.

    ``distance``: signed distance to the surface (m, negative inside); ``normal``: unit
    vector from the surface towards the point (out of the obstacle); ``kind`` and
    ``index``: which obstacle (``"wall"``, ``"rectangle"``, ``"circle"``); ``label``: text.
    """

    distance: float
    normal: np.ndarray
    kind: str
    index: int
    label: str


class MapGeometry:
    """Arrays of a map's obstacles for fast exact distance queries."""

    def __init__(
        self,
        wall_normals: np.ndarray,
        wall_offsets: np.ndarray,
        rect_centers: np.ndarray,
        rect_half: np.ndarray,
        rect_yaw: np.ndarray,
        circle_centers: np.ndarray,
        circle_radii: np.ndarray,
        labels: dict[str, list[str]] | None = None,
    ) -> None:
        self.grid: Any = None  #: an occupancy grid's DistanceField (its smoothed distance counts too)
        self.grid_label = ""
        self.wall_normals = wall_normals.reshape(-1, 2)
        self.wall_offsets = wall_offsets.reshape(-1)
        self.rect_centers = rect_centers.reshape(-1, 2)
        self.rect_half = rect_half.reshape(-1, 2)
        self.rect_cos = np.cos(rect_yaw).reshape(-1)
        self.rect_sin = np.sin(rect_yaw).reshape(-1)
        self.circle_centers = circle_centers.reshape(-1, 2)
        self.circle_radii = circle_radii.reshape(-1)
        self.labels = labels or {}

    @classmethod
    def from_map(cls, m: Map) -> MapGeometry:
        walls = m.all_walls()
        geometry = cls(
            np.array([w.normal for w in walls], dtype=float),
            np.array([w.offset for w in walls], dtype=float),
            np.array([r.center for r in m.rectangles], dtype=float),
            np.array([r.size for r in m.rectangles], dtype=float) / 2.0,
            np.array([r.yaw for r in m.rectangles], dtype=float),
            np.array([c.center for c in m.circles], dtype=float),
            np.array([c.radius for c in m.circles], dtype=float),
            {
                "wall": [w.name or f"walls[{i}]" for i, w in enumerate(walls)],
                "rectangle": [r.name or f"rectangles[{i}]" for i, r in enumerate(m.rectangles)],
                "circle": [c.name or f"circles[{i}]" for i, c in enumerate(m.circles)],
            },
        )
        geometry.grid = m.grid
        geometry.grid_label = f"occupancy grid {m.grid_source}" if m.grid is not None else ""
        return geometry

    def wall_distances(self, point: np.ndarray) -> np.ndarray:
        """Signed distance to each wall (m, positive on the safe side)."""
        return self.wall_normals @ point - self.wall_offsets

    def rectangle_distances(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (m) to each box and the outward unit normal at the nearest point."""
        centers, cos, sin, half = self.rect_centers, self.rect_cos, self.rect_sin, self.rect_half
        d = point - centers
        local = np.stack([cos * d[:, 0] + sin * d[:, 1], -sin * d[:, 0] + cos * d[:, 1]], axis=1)
        excess = np.abs(local) - half
        outside = np.maximum(excess, 0.0)
        out_norm = np.hypot(outside[:, 0], outside[:, 1])
        inside = np.minimum(np.max(excess, axis=1), 0.0)
        dist = out_norm + inside
        # Outward normal in the box frame: along the outside vector, or the nearest face inside.
        face = np.where(excess[:, 0] >= excess[:, 1], 0, 1)
        n_local = np.zeros_like(local)
        is_out = out_norm > 0.0
        safe_norm = np.where(is_out, out_norm, 1.0)
        n_local[is_out] = (outside * np.sign(local))[is_out] / safe_norm[is_out, None]
        rows = np.nonzero(~is_out)[0]
        n_local[rows, face[rows]] = np.where(local[rows, face[rows]] >= 0.0, 1.0, -1.0)
        c, s = cos, sin
        normal = np.stack([c * n_local[:, 0] - s * n_local[:, 1], s * n_local[:, 0] + c * n_local[:, 1]], axis=1)
        return dist, normal

    def rectangle_normal(self, index: int, point: np.ndarray) -> np.ndarray:
        """Outward unit normal of box ``index`` at its surface point nearest ``point``
        (the normal of :meth:`rectangle_distances` for one box, in scalar arithmetic)."""
        c, s = float(self.rect_cos[index]), float(self.rect_sin[index])
        dx = float(point[0]) - float(self.rect_centers[index, 0])
        dy = float(point[1]) - float(self.rect_centers[index, 1])
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        ex, ey = abs(lx) - float(self.rect_half[index, 0]), abs(ly) - float(self.rect_half[index, 1])
        ox, oy = max(ex, 0.0), max(ey, 0.0)
        out_norm = math.hypot(ox, oy)
        if out_norm > 0.0:
            nx, ny = ox * float(np.sign(lx)) / out_norm, oy * float(np.sign(ly)) / out_norm
        elif ex >= ey:
            nx, ny = (1.0 if lx >= 0.0 else -1.0), 0.0
        else:
            nx, ny = 0.0, (1.0 if ly >= 0.0 else -1.0)
        return np.array((c * nx - s * ny, s * nx + c * ny))

    def circle_distances(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (m) to each pillar and the outward unit normal."""
        d = point - self.circle_centers
        norm = np.hypot(d[:, 0], d[:, 1])
        safe = np.where(norm > 0.0, norm, 1.0)
        normal = np.where(norm[:, None] > 0.0, d / safe[:, None], np.array([1.0, 0.0]))
        return norm - self.circle_radii, normal

    def nearest(self, point: np.ndarray) -> Contact:
        """The nearest surface of any obstacle or wall to ``point`` (NED m)."""
        point = np.asarray(point, dtype=float)[:2]
        best = Contact(np.inf, np.array([1.0, 0.0]), "none", -1, "nothing")
        if len(self.wall_offsets):
            dist = self.wall_distances(point)
            i = int(np.argmin(dist))
            if dist[i] < best.distance:
                best = Contact(float(dist[i]), self.wall_normals[i].copy(), "wall", i, self._label("wall", i))
        for kind, fn in (("rectangle", self.rectangle_distances), ("circle", self.circle_distances)):
            count = len(self.rect_half) if kind == "rectangle" else len(self.circle_radii)
            if count == 0:
                continue
            dist, normal = fn(point)
            i = int(np.argmin(dist))
            if dist[i] < best.distance:
                best = Contact(float(dist[i]), normal[i].copy(), kind, i, self._label(kind, i))
        if self.grid is not None:
            d, gx, gy, _, _, _ = self.grid.barrier(float(point[0]), float(point[1]), 0.0)
            if d < best.distance:
                g = float(np.hypot(gx, gy))
                normal = np.array((gx / g, gy / g)) if g > 1e-12 else np.array([1.0, 0.0])
                best = Contact(float(d), normal, "grid", 0, self.grid_label)
        return best

    def _label(self, kind: str, index: int) -> str:
        names = self.labels.get(kind, [])
        return f"{kind} {names[index]}" if index < len(names) else f"{kind} {index}"
