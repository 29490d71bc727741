"""Occupancy-grid barriers: a signed distance field under a cubic B-spline (pure).

A building map saved by a SLAM tool is an occupancy grid (ROS map_server's format, read
by :func:`companion.maps.load_grid_map`). Its barrier is the grid's signed distance minus
the vehicle radius, b(x) = d(x) - r_e (m), made smooth enough for a second-order CBF:

- **Signed distance** (:func:`signed_distance`): for each cell centre, the exact Euclidean
  distance to the nearest cell of the other class (scipy's EDT), less half a cell, so that
  the zero crossing lies on the cell boundary; positive in free space, negative inside
  obstacles. Unknown cells count as occupied unless told otherwise (a vehicle must not fly
  where nobody has looked), and so does everything beyond the image: the grid is padded
  with :data:`PAD_CELLS` occupied cells.
- **Interpolant** (:func:`grid_barrier`): the uniform cubic B-spline whose control points
  are the distances at the cell centres. It is C2 (continuous curvature, so b'' and the
  Hessian in the CBF row exist everywhere), it reproduces linear functions exactly (a
  straight wall is flat: no ripple), and it smooths the distance field's kinks (the ridge
  midway between two walls, an obstacle's corner) over about two cells. It approximates,
  not interpolates: away from kinks its error is O(h^2 |Hessian of d|), a few mm at 5 cm
  cells and 0.25 m from a corner. Gradient and Hessian are the spline's own, analytic.

Frames: the grid's cell (row i, column j) is at map north ``origin_n + i * resolution``
and east ``origin_e + j * resolution`` (its centre), i.e. row 0 is the southernmost row.
:func:`companion.maps.load_grid_map` turns an image (row 0 at the top, ROS x east, y north)
into this layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["PAD_CELLS", "DistanceField", "grid_barrier", "signed_distance"]

#: Occupied cells added around the image: beyond the map is not free space.
PAD_CELLS = 3


def signed_distance(occupied: np.ndarray, resolution: float) -> np.ndarray:
    """Signed distance (m) at each cell centre of a boolean grid (True: occupied), positive
    in free space; zero crossings on the cell boundaries."""
    from scipy.ndimage import distance_transform_edt

    occ = np.asarray(occupied, dtype=bool)
    if occ.ndim != 2 or occ.size == 0:
        raise ValueError(f"occupancy grid: expected a non-empty 2-D array, got shape {occ.shape}")
    if occ.all():
        return np.full(occ.shape, -math.inf)
    if not occ.any():
        return np.full(occ.shape, math.inf)
    outside = distance_transform_edt(~occ) * resolution  # free cells: distance to the nearest occupied one
    inside = distance_transform_edt(occ) * resolution  # occupied cells: distance to the nearest free one
    half = 0.5 * resolution
    return np.where(occ, -(inside - half), outside - half)


@dataclass(frozen=True)
class DistanceField:
    """A padded signed distance field ready for :func:`grid_barrier`.

    ``values`` (rows north, columns east; m) at cell centres ``origin + (i, j) * resolution``
    (m, map frame). Build it with :meth:`from_occupancy`."""

    values: np.ndarray
    origin_n: float
    origin_e: float
    resolution: float

    @classmethod
    def from_occupancy(
        cls, occupied: np.ndarray, resolution: float, origin_n: float, origin_e: float
    ) -> DistanceField:
        """From a boolean grid (True: occupied; row 0 southernmost) with cell (0, 0)'s centre
        at (``origin_n``, ``origin_e``) m; pads it with :data:`PAD_CELLS` occupied cells."""
        if not (math.isfinite(resolution) and resolution > 0.0):
            raise ValueError(f"occupancy grid: resolution must be > 0 m, got {resolution!r}")
        padded = np.pad(np.asarray(occupied, dtype=bool), PAD_CELLS, constant_values=True)
        sdf = signed_distance(padded, resolution)
        if not np.isfinite(sdf).all():
            raise ValueError("occupancy grid: no free cell (every cell is occupied or unknown)")
        return cls(
            np.ascontiguousarray(sdf, dtype=float),
            origin_n - PAD_CELLS * resolution,
            origin_e - PAD_CELLS * resolution,
            float(resolution),
        )

    @property
    def meta(self) -> tuple[float, float, float]:
        """(origin_n, origin_e, resolution) as the kernels take them."""
        return (self.origin_n, self.origin_e, self.resolution)

    def barrier(self, north: float, east: float, r_e: float) -> tuple[float, float, float, float, float, float]:
        """(b, db/dn, db/de, d2b/dn2, d2b/dn de, d2b/de2) at a point (m), r_e the vehicle radius (m)."""
        return grid_barrier(north, east, self.values, self.origin_n, self.origin_e, self.resolution, r_e)

    def distance(self, north: float, east: float) -> float:
        """The smoothed signed distance (m) at a point."""
        return self.barrier(north, east, 0.0)[0]


@njit(cache=True, fastmath=False)
def grid_barrier(
    x: float, y: float, values: np.ndarray, origin_n: float, origin_e: float, resolution: float, r_e: float
) -> tuple[float, float, float, float, float, float]:
    """b = d(x) - r_e with d the cubic B-spline over ``values`` (see the module docstring):
    value (m), gradient (1) and Hessian (1/m) in the map frame. Beyond the grid, d keeps
    falling by the distance outside (the grid ends in occupied cells anyway)."""
    rows, cols = values.shape
    u = (x - origin_n) / resolution
    v = (y - origin_e) / resolution
    # the spline is defined for 1 <= u < rows - 2 (it needs a cell either side)
    uc = min(max(u, 1.0), rows - 2.0 - 1e-9)
    vc = min(max(v, 1.0), cols - 2.0 - 1e-9)
    i = int(math.floor(uc))  # noqa: RUF046  (numba: an int for the index)
    j = int(math.floor(vc))  # noqa: RUF046
    t = uc - i
    s = vc - j
    bu0, bu1, bu2, bu3, du0, du1, du2, du3, ddu0, ddu1, ddu2, ddu3 = _basis(t)
    bv0, bv1, bv2, bv3, dv0, dv1, dv2, dv3, ddv0, ddv1, ddv2, ddv3 = _basis(s)
    bu = (bu0, bu1, bu2, bu3)
    du = (du0, du1, du2, du3)
    ddu = (ddu0, ddu1, ddu2, ddu3)
    bv = (bv0, bv1, bv2, bv3)
    dv = (dv0, dv1, dv2, dv3)
    ddv = (ddv0, ddv1, ddv2, ddv3)
    f = fu = fv = fuu = fuv = fvv = 0.0
    for a in range(4):
        for b in range(4):
            c = values[i - 1 + a, j - 1 + b]
            f += bu[a] * bv[b] * c
            fu += du[a] * bv[b] * c
            fv += bu[a] * dv[b] * c
            fuu += ddu[a] * bv[b] * c
            fuv += du[a] * dv[b] * c
            fvv += bu[a] * ddv[b] * c
    inv = 1.0 / resolution
    gx = fu * inv
    gy = fv * inv
    hxx = fuu * inv * inv
    hxy = fuv * inv * inv
    hyy = fvv * inv * inv
    outside = math.hypot((u - uc) * resolution, (v - vc) * resolution)
    if outside > 0.0:  # off the grid: continue downhill, away from it
        nx = -(u - uc) * resolution / outside
        ny = -(v - vc) * resolution / outside
        return f - outside - r_e, nx, ny, 0.0, 0.0, 0.0
    return f - r_e, gx, gy, hxx, hxy, hyy


@njit(cache=True, inline="always")
def _basis(t: float) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float]:
    """Uniform cubic B-spline weights at t in [0, 1), with first and second derivatives."""
    t2 = t * t
    t3 = t2 * t
    m = 1.0 - t
    return (
        m * m * m / 6.0, (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0, (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0, t3 / 6.0,
        -0.5 * m * m, 0.5 * (3.0 * t2 - 4.0 * t), 0.5 * (-3.0 * t2 + 2.0 * t + 1.0), 0.5 * t2,
        m, 3.0 * t - 2.0, 1.0 - 3.0 * t, t,
    )  # fmt: skip
