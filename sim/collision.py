"""Fast nearest-surface queries for the vehicle's collision model.

:class:`CollisionMap` answers the same question as
:meth:`companion.geometry.MapGeometry.nearest` (signed distance from a point to the
nearest wall, box or pillar surface, and the unit normal pointing from the surface
towards the point) in about a microsecond, so that one physics step stays cheap:

* a numba kernel evaluates the exact distance functions of ``companion.geometry``
  (same formulas, same tie-breaking: walls, then boxes, then pillars, lowest index first);
* a uniform-grid broad phase lists, per cell, only the boxes and pillars that can come
  within ``cutoff`` metres of some point of the cell (bounding disk test).

Contract: whenever the true nearest distance is below ``cutoff`` the answer is exact
(distance, normal, kind and index agree with ``companion.geometry``); otherwise the
returned distance is >= ``cutoff`` (it is the distance to some real surface, or ``inf``).
Walls (half-planes) are always evaluated. Positions are NED metres, horizontal only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from companion.geometry import MapGeometry
from sim.errors import EmulatorConfigError

if TYPE_CHECKING:
    from companion.maps import Map

__all__ = ["KIND_CIRCLE", "KIND_NONE", "KIND_RECTANGLE", "KIND_WALL", "CollisionMap", "Hit"]

KIND_NONE = 0
KIND_WALL = 1
KIND_RECTANGLE = 2
KIND_CIRCLE = 3
_KIND_NAMES = {KIND_NONE: "none", KIND_WALL: "wall", KIND_RECTANGLE: "rectangle", KIND_CIRCLE: "circle"}

#: Upper bound on grid cells (memory of the broad phase stays below ~10 MB).
_MAX_CELLS = 1_000_000


@njit(cache=True, fastmath=False)
def _nearest_kernel(
    px: float,
    py: float,
    walls: np.ndarray,
    rects: np.ndarray,
    circles: np.ndarray,
    cell_start: np.ndarray,
    cell_items: np.ndarray,
    grid: np.ndarray,
) -> tuple[float, float, float, int, int]:
    """(distance m, normal north, normal east, kind, index) of the nearest surface."""
    best = np.inf
    bnx = 1.0
    bny = 0.0
    bkind = 0
    bidx = -1
    for i in range(walls.shape[0]):
        d = walls[i, 0] * px + walls[i, 1] * py - walls[i, 2]
        if d < best:
            best = d
            bnx = walls[i, 0]
            bny = walls[i, 1]
            bkind = 1
            bidx = i
    x0 = grid[0]
    y0 = grid[1]
    inv = grid[2]
    ncx = int(grid[3])
    ncy = int(grid[4])
    n_rect = rects.shape[0]
    fx = (px - x0) * inv
    fy = (py - y0) * inv
    if fx < 0.0 or fy < 0.0 or fx >= ncx or fy >= ncy:
        return best, bnx, bny, bkind, bidx
    cell = int(fx) * ncy + int(fy)
    for k in range(cell_start[cell], cell_start[cell + 1]):
        item = cell_items[k]
        if item < n_rect:
            cx = rects[item, 0]
            cy = rects[item, 1]
            hx = rects[item, 2]
            hy = rects[item, 3]
            c = rects[item, 4]
            s = rects[item, 5]
            dx = px - cx
            dy = py - cy
            lx = c * dx + s * dy
            ly = -s * dx + c * dy
            ex = abs(lx) - hx
            ey = abs(ly) - hy
            ox = ex if ex > 0.0 else 0.0
            oy = ey if ey > 0.0 else 0.0
            out_norm = math.hypot(ox, oy)
            inside = ex if ex > ey else ey
            if inside > 0.0:
                inside = 0.0
            d = out_norm + inside
            if d < best:
                if out_norm > 0.0:
                    sx = 1.0 if lx > 0.0 else (-1.0 if lx < 0.0 else 0.0)
                    sy = 1.0 if ly > 0.0 else (-1.0 if ly < 0.0 else 0.0)
                    nlx = ox * sx / out_norm
                    nly = oy * sy / out_norm
                elif ex >= ey:
                    nlx = 1.0 if lx >= 0.0 else -1.0
                    nly = 0.0
                else:
                    nlx = 0.0
                    nly = 1.0 if ly >= 0.0 else -1.0
                best = d
                bnx = c * nlx - s * nly
                bny = s * nlx + c * nly
                bkind = 2
                bidx = item
        else:
            j = item - n_rect
            dx = px - circles[j, 0]
            dy = py - circles[j, 1]
            norm = math.hypot(dx, dy)
            d = norm - circles[j, 2]
            if d < best:
                best = d
                if norm > 0.0:
                    bnx = dx / norm
                    bny = dy / norm
                else:
                    bnx = 1.0
                    bny = 0.0
                bkind = 3
                bidx = j
    return best, bnx, bny, bkind, bidx


@njit(cache=True, fastmath=False)
def _march_kernel(
    px: float,
    py: float,
    dx: float,
    dy: float,
    max_range: float,
    step_cap: float,
    hit_m: float,
    max_steps: int,
    walls: np.ndarray,
    rects: np.ndarray,
    circles: np.ndarray,
    cell_start: np.ndarray,
    cell_items: np.ndarray,
    grid: np.ndarray,
) -> float:
    """Sphere tracing from (px, py) along the unit (dx, dy): the free distance (m), see
    :meth:`CollisionMap.march`."""
    s = 0.0
    for _ in range(max_steps):
        d = _nearest_kernel(px + s * dx, py + s * dy, walls, rects, circles, cell_start, cell_items, grid)[0]
        if d < hit_m:
            return s
        s += min(d, step_cap)
        if s >= max_range:
            return max_range
    return min(s, max_range)


@dataclass(frozen=True)
class Hit:
    """A nearest-surface answer: signed distance (m), unit normal (north, east) out of the
    obstacle towards the point, ``kind`` ("wall", "rectangle", "circle", "none"), index and
    a human-readable label."""

    distance: float
    normal: tuple[float, float]
    kind: str
    index: int
    label: str


class CollisionMap:
    """Broad phase + numba narrow phase over a map's obstacles (see module docstring)."""

    def __init__(self, geometry: MapGeometry, *, cutoff: float = 1.5, cell: float | None = None) -> None:
        """Build from ``companion.geometry`` arrays. ``cutoff`` (m): exactness range;
        ``cell`` (m): grid cell size (default: ``max(0.5, cutoff / 2)``, grown if needed)."""
        if not (cutoff > 0.0 and math.isfinite(cutoff)):
            raise EmulatorConfigError(f"collision cutoff must be a positive number of metres, got {cutoff!r}")
        self.cutoff = float(cutoff)
        self.labels = geometry.labels
        self.walls = np.ascontiguousarray(
            np.column_stack([geometry.wall_normals, geometry.wall_offsets]).reshape(-1, 3), dtype=np.float64
        )
        self.rects = np.ascontiguousarray(
            np.column_stack([geometry.rect_centers, geometry.rect_half, geometry.rect_cos, geometry.rect_sin]).reshape(
                -1, 6
            ),
            dtype=np.float64,
        )
        self.circles = np.ascontiguousarray(
            np.column_stack([geometry.circle_centers, geometry.circle_radii]).reshape(-1, 3), dtype=np.float64
        )
        self.n_rect = len(self.rects)
        self._build_grid(cell if cell is not None else max(0.5, self.cutoff / 2.0))
        # Compile (or load from the numba cache) now rather than in the first physics step.
        self.query(0.0, 0.0)

    @classmethod
    def from_map(cls, m: Map, *, cutoff: float | None = None) -> CollisionMap:
        """Collision map of ``m``; default cutoff = vehicle radius + 1 m."""
        return cls(MapGeometry.from_map(m), cutoff=cutoff if cutoff is not None else m.vehicle_radius_m + 1.0)

    def _build_grid(self, cell: float) -> None:
        centers = np.concatenate([self.rects[:, 0:2], self.circles[:, 0:2]]).reshape(-1, 2)
        bound = np.concatenate([np.hypot(self.rects[:, 2], self.rects[:, 3]), self.circles[:, 2]])
        reach = bound + self.cutoff
        if len(centers) == 0:
            self.grid = np.array([0.0, 0.0, 1.0, 0.0, 0.0])
            self.cell_start = np.zeros(1, dtype=np.int64)
            self.cell_items = np.zeros(0, dtype=np.int64)
            return
        lo = np.min(centers - reach[:, None], axis=0)
        hi = np.max(centers + reach[:, None], axis=0)
        span = np.maximum(hi - lo, 1e-9)
        while (math.ceil(span[0] / cell) * math.ceil(span[1] / cell)) > _MAX_CELLS:
            cell *= 1.5
        ncx = max(1, math.ceil(span[0] / cell))
        ncy = max(1, math.ceil(span[1] / cell))
        # Cell range each obstacle's grown bounding disk overlaps (its bounding box).
        i0 = np.clip(np.floor((centers[:, 0] - reach - lo[0]) / cell), 0, ncx - 1).astype(np.int64)
        i1 = np.clip(np.floor((centers[:, 0] + reach - lo[0]) / cell), 0, ncx - 1).astype(np.int64)
        j0 = np.clip(np.floor((centers[:, 1] - reach - lo[1]) / cell), 0, ncy - 1).astype(np.int64)
        j1 = np.clip(np.floor((centers[:, 1] + reach - lo[1]) / cell), 0, ncy - 1).astype(np.int64)
        cells_list: list[np.ndarray] = []
        items_list: list[np.ndarray] = []
        for item in range(len(centers)):
            ii, jj = np.meshgrid(np.arange(i0[item], i1[item] + 1), np.arange(j0[item], j1[item] + 1), indexing="ij")
            ids = (ii * ncy + jj).ravel()
            cells_list.append(ids)
            items_list.append(np.full(len(ids), item, dtype=np.int64))
        cells = np.concatenate(cells_list)
        items = np.concatenate(items_list)
        order = np.lexsort((items, cells))  # by cell, then by item (rects before circles)
        cells = cells[order]
        items = items[order]
        counts = np.bincount(cells, minlength=ncx * ncy)
        self.cell_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.cell_items = np.ascontiguousarray(items, dtype=np.int64)
        self.grid = np.array([lo[0], lo[1], 1.0 / cell, float(ncx), float(ncy)])

    def query(self, north: float, east: float) -> tuple[float, float, float, int, int]:
        """Raw answer: (distance m, normal north, normal east, kind code, index)."""
        return _nearest_kernel(
            north, east, self.walls, self.rects, self.circles, self.cell_start, self.cell_items, self.grid
        )

    def march(
        self, north: float, east: float, d_north: float, d_east: float, max_range: float,
        step_cap: float, hit_m: float = 0.02, max_steps: int = 32,
    ) -> float:  # fmt: skip
        """Free distance (m, at most ``max_range``) from (north, east) along the unit
        direction (d_north, d_east) by sphere tracing: steps of the nearest distance, at
        most ``step_cap`` m each, until a surface is within ``hit_m`` m or ``max_steps``
        steps are taken. One compiled call for the whole march."""
        return _march_kernel(
            north, east, d_north, d_east, max_range, step_cap, hit_m, max_steps,
            self.walls, self.rects, self.circles, self.cell_start, self.cell_items, self.grid,
        )  # fmt: skip

    def nearest(self, north: float, east: float) -> Hit:
        """Nearest surface as a :class:`Hit` (slower than :meth:`query`; for reporting)."""
        d, nx, ny, kind, index = self.query(north, east)
        return Hit(float(d), (float(nx), float(ny)), _KIND_NAMES[kind], int(index), self.label(kind, index))

    def label(self, kind: int, index: int) -> str:
        """Text naming obstacle ``index`` of kind code ``kind`` (as companion.geometry does)."""
        name = _KIND_NAMES.get(kind, "none")
        names = self.labels.get(name, [])
        if index < 0:
            return "nothing"
        return f"{name} {names[index]}" if index < len(names) else f"{name} {index}"
