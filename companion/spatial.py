"""A uniform-grid spatial index over obstacle centres, queried inside numba.

Each obstacle has a bound radius (its extent including the vehicle) and a reach factor
(the super-ellipse exponent n, 1 for pillars): it is a candidate for the CBF-QP when its
centre lies within ``bound + factor * reach + margin`` of the vehicle. The grid makes
that per-obstacle test cost O(cells + nearby obstacles) instead of O(map size).
Pure: build once from arrays, query with a position and a reach (m).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["ObstacleGrid"]


class ObstacleGrid:
    """Obstacles bucketed by centre into square cells of ``cell_m`` metres."""

    def __init__(
        self, ids: np.ndarray, centers: np.ndarray, bounds: np.ndarray, factors: np.ndarray, cell_m: float | None = None
    ) -> None:
        self.ids = np.ascontiguousarray(ids, dtype=np.int64)
        self.centers = np.ascontiguousarray(centers, dtype=np.float64).reshape(-1, 2)
        self.bounds = np.ascontiguousarray(bounds, dtype=np.float64)
        self.factors = np.ascontiguousarray(factors, dtype=np.float64)
        count = len(self.ids)
        lo = self.centers.min(axis=0) if count else np.zeros(2)
        hi = self.centers.max(axis=0) if count else np.ones(2)
        if cell_m is None:
            area = max(float(np.prod(hi - lo)), 1.0)
            cell_m = max(1.0, math.sqrt(area / max(count, 1)) * 2.0)  # ~4 obstacles a cell
        self.cell_m = float(cell_m)
        self.origin = lo - 1e-9
        self._ox, self._oy = float(self.origin[0]), float(self.origin[1])
        self.shape = (int((hi[0] - lo[0]) // self.cell_m) + 1, int((hi[1] - lo[1]) // self.cell_m) + 1)
        cells = ((self.centers - self.origin) // self.cell_m).astype(np.int64)
        flat = cells[:, 0] * self.shape[1] + cells[:, 1]
        order = np.argsort(flat, kind="stable")
        self.items = order.astype(np.int64)
        counts = np.bincount(flat, minlength=self.shape[0] * self.shape[1])
        self.starts = np.concatenate(([0], np.cumsum(counts))).astype(np.int64)
        self.bound_max = float(self.bounds.max(initial=0.0))
        self.factor_max = float(self.factors.max(initial=1.0))
        self._out = np.empty(count, dtype=np.int64)

    def query(self, x: float, y: float, reach: float, margin: float) -> np.ndarray:
        """Ids of obstacles whose centre is within ``bound + factor * reach + margin`` (m)."""
        n = self.query_into(x, y, reach, margin, self._out, 0)
        return self._out[:n].copy()

    def query_into(self, x: float, y: float, reach: float, margin: float, out: np.ndarray, offset: int) -> int:
        """:meth:`query` writing the ids into ``out[offset:]`` (int64, room for every
        obstacle); returns how many."""
        return int(
            _query(
                x, y, reach, margin, self._ox, self._oy, self.cell_m, self.shape[0], self.shape[1],
                self.bound_max + self.factor_max * reach + margin, self.starts, self.items, self.centers,
                self.bounds, self.factors, self.ids, out, offset,
            )
        )  # fmt: skip


@njit(cache=True)
def _query(
    x: float,
    y: float,
    reach: float,
    margin: float,
    ox: float,
    oy: float,
    cell: float,
    nx: int,
    ny: int,
    radius: float,
    starts: np.ndarray,
    items: np.ndarray,
    centers: np.ndarray,
    bounds: np.ndarray,
    factors: np.ndarray,
    ids: np.ndarray,
    out: np.ndarray,
    offset: int,
) -> int:
    i0 = max(int((x - radius - ox) // cell), 0)
    i1 = min(int((x + radius - ox) // cell), nx - 1)
    j0 = max(int((y - radius - oy) // cell), 0)
    j1 = min(int((y + radius - oy) // cell), ny - 1)
    n = 0
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            c = i * ny + j
            for k in range(starts[c], starts[c + 1]):
                item = items[k]
                dx = centers[item, 0] - x
                dy = centers[item, 1] - y
                limit = bounds[item] + factors[item] * reach + margin
                if dx * dx + dy * dy <= limit * limit:
                    out[offset + n] = ids[item]
                    n += 1
    return n
