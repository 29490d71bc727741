"""Barrier functions with analytic value, gradient and Hessian, and the CBF rows they give.

Three kinds, each b(x) >= 0 on the safe side, x the vehicle centre (m, map NED frame):

- **wall** (half-plane ``n.x >= offset``): b = n.x - offset - r_e, in metres; gradient n,
  Hessian 0.
- **circle** (pillar of radius R at c): b = |x - c| - (R + r_e), in metres: the distance
  form of the paper's example x^2 + y^2 - r^2 (same zero set, but metric, so p means the
  same for walls and pillars). Hessian (I - n n^T)/|x - c|.
- **rectangle** (box of length L, width W, yaw psi at c): the paper's super-ellipse
  around the Minkowski sum of box and vehicle disk, in the box frame q = R(psi)^T (x - c):

      b = (|q1|/A)^(2A/r_e) + (|q2|/B)^(2B/r_e) - 1,   A = L/2 + r_e,  B = W/2 + r_e.

  Choice of semi-axes: the paper's "a is the length of the rectangle plus the diameter
  of the UAV" is read as the *full* axis L + 2 r_e, i.e. the semi-axis A = L/2 + r_e, so
  that b = 0 exactly where the vehicle disk touches the middle of each side (the one
  reading under which the zero set hugs the Minkowski sum). The exponents 2A/r_e >= 2
  make the curve squarer for longer sides. Known approximation: the super-ellipse lies
  inside the box grown by r_e, so it cuts the flat sides near the corners; for the paper's
  hallway the worst penetration of the true grown box is 0.072 r_e - 0.084 r_e (2 cm at
  r = 0.25 m). ``CBFParams.margin_m`` adds clearance where that matters.

  Numerics: the terms are evaluated in the log domain, ln T_i = n_i ln(|q_i|/A_i),
  combined with log-sum-exp, so nothing overflows; it is exact (analytic) while
  T = T_1 + T_2 <= 1e150 and, beyond that (kilometres away from a large box), continues
  as b = T_c (1 + ln(T/T_c)) - 1, which is finite, increasing and C^1 at the seam.
  At q_i = 0 the term and its derivatives are exactly 0 (n_i > 2 because L, W > 0).

- **box** (the same rectangle, ``CBFParams.rectangle_barrier = "distance"``, opt-in):
  b = the signed distance from x to the box, less r_e, in metres: zero exactly on the
  Minkowski sum of box and vehicle disk (its corners rounded by r_e). Gradient the unit
  normal; Hessian 0 beside a side and (I - n n^T)/rho beyond a corner (rho: distance to
  the corner). Why not the super-ellipse: its large exponents make b strongly convex along
  the long axis, and the CBF row credits that curvature (b'' = g.u + v^T H v) as braking.
  Far from the box b'' + 2p b' + p^2 b ~ T (n(n-1) (v/q)^2 - 2pn (v/q) + p^2) with T =
  the sum of the terms, which is negative only for n(n-1) v/q between p(n - sqrt n) and
  p(n + sqrt n): a fast approach passes. In the paper's hallway (central block, n = 19,
  p = 2) a head-on 1.2 m/s approach to a short side is never braked, and an ideal double
  integrator under u_safe goes 0.39 m into the grown box (tests/core/test_barriers.py).

r_e is the vehicle radius plus the safety margin. The rows for the QP (Sec. III-B):

    b'' + 2p b' + p^2 b >= 0,   b' = g.v,   b'' = g.u + v^T H v
    =>  g.u >= -v^T H v - 2p g.v - p^2 b

are divided by |g| so every row is in m/s^2 along a unit normal. The kernels are compiled
with numba and shared by the filter, the tests and the study; they are pure functions.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.occupancy import grid_barrier

__all__ = [
    "KIND_BOX",
    "KIND_CIRCLE",
    "KIND_GRID",
    "KIND_RECTANGLE",
    "KIND_WALL",
    "LOG_T_CAP",
    "NO_FIELD",
    "assemble_rows",
    "box_barrier",
    "circle_barrier",
    "evaluate_barrier",
    "fill_rows",
    "rectangle_barrier",
    "rectangle_zero_set",
    "wall_barrier",
]

KIND_WALL = 0
KIND_RECTANGLE = 1
KIND_CIRCLE = 2
KIND_GRID = 3  #: an occupancy grid's signed distance (:mod:`companion.occupancy`); data = origin n, e, resolution
KIND_BOX = 4  #: a rectangle's signed distance (metres); data as for KIND_RECTANGLE

#: The distance field of a map without an occupancy grid.
NO_FIELD = np.zeros((0, 0))

#: ln of the super-ellipse sum beyond which the barrier continues logarithmically.
LOG_T_CAP = 345.0  # T_c = e^345 ~ 1e150


@njit(cache=True, fastmath=False)
def wall_barrier(
    x: float, y: float, nx: float, ny: float, offset: float, r_e: float
) -> tuple[float, float, float, float, float, float]:
    """Wall: (b, g_x, g_y, H_xx, H_xy, H_yy); b in m."""
    return nx * x + ny * y - offset - r_e, nx, ny, 0.0, 0.0, 0.0


@njit(cache=True, fastmath=False)
def circle_barrier(
    x: float, y: float, cx: float, cy: float, radius: float, r_e: float
) -> tuple[float, float, float, float, float, float]:
    """Pillar: (b, g_x, g_y, H_xx, H_xy, H_yy); b = |x - c| - (R + r_e) in m."""
    dx = x - cx
    dy = y - cy
    d = math.hypot(dx, dy)
    if d < 1e-12:
        # At the centre (deep in collision): any unit direction is a subgradient.
        return -(radius + r_e), 1.0, 0.0, 0.0, 0.0, 0.0
    nx = dx / d
    ny = dy / d
    return d - radius - r_e, nx, ny, (1.0 - nx * nx) / d, -nx * ny / d, (1.0 - ny * ny) / d


@njit(cache=True, fastmath=False)
def _to_box_frame(x: float, y: float, cx: float, cy: float, c: float, s: float) -> tuple[float, float]:
    """The point (m) in a box's frame: q = R(yaw)^T (x - centre)."""
    dx = x - cx
    dy = y - cy
    return c * dx + s * dy, -s * dx + c * dy


@njit(cache=True, fastmath=False)
def _to_map_frame(
    c: float, s: float, g1: float, g2: float, h1: float, h12: float, h2: float
) -> tuple[float, float, float, float, float]:
    """A box-frame gradient and Hessian back to the map frame: g_w = R g, H_w = R H R^T with
    R = [[c, -s], [s, c]]; returns (g_x, g_y, H_xx, H_xy, H_yy)."""
    gx = c * g1 - s * g2
    gy = s * g1 + c * g2
    hxx = c * c * h1 - 2.0 * c * s * h12 + s * s * h2
    hyy = s * s * h1 + 2.0 * c * s * h12 + c * c * h2
    hxy = c * s * (h1 - h2) + (c * c - s * s) * h12
    return gx, gy, hxx, hxy, hyy


@njit(cache=True, fastmath=False)
def rectangle_barrier(
    x: float,
    y: float,
    cx: float,
    cy: float,
    cos_yaw: float,
    sin_yaw: float,
    half_length: float,
    half_width: float,
    r_e: float,
) -> tuple[float, float, float, float, float, float]:
    """Box as the paper's super-ellipse: (b, g_x, g_y, H_xx, H_xy, H_yy), b dimensionless."""
    q1, q2 = _to_box_frame(x, y, cx, cy, cos_yaw, sin_yaw)
    a1 = half_length + r_e
    a2 = half_width + r_e
    n1 = 2.0 * a1 / r_e
    n2 = 2.0 * a2 / r_e
    s1 = abs(q1) / a1
    s2 = abs(q2) / a2
    # log-terms; -inf marks an exactly-zero term
    l1 = n1 * math.log(s1) if s1 > 0.0 else -math.inf
    l2 = n2 * math.log(s2) if s2 > 0.0 else -math.inf
    m = max(l1, l2)
    if m == -math.inf:
        # At the box centre: T = 0, b = -1, all derivatives vanish.
        return -1.0, 0.0, 0.0, 0.0, 0.0, 0.0
    w1 = math.exp(l1 - m) if l1 > -math.inf else 0.0
    w2 = math.exp(l2 - m) if l2 > -math.inf else 0.0
    log_t = m + math.log(w1 + w2)
    # normalised weights T_i / T
    w1 = math.exp(l1 - log_t) if l1 > -math.inf else 0.0
    w2 = math.exp(l2 - log_t) if l2 > -math.inf else 0.0
    # (grad T)/T and (diag Hess T)/T in the box frame
    g1 = n1 * w1 / q1 if w1 > 0.0 else 0.0
    g2 = n2 * w2 / q2 if w2 > 0.0 else 0.0
    h1 = n1 * (n1 - 1.0) * w1 / (q1 * q1) if w1 > 0.0 else 0.0
    h2 = n2 * (n2 - 1.0) * w2 / (q2 * q2) if w2 > 0.0 else 0.0
    if log_t <= LOG_T_CAP:
        t = math.exp(log_t)
        b = t - 1.0
        scale = t
        h12 = 0.0
    else:
        t_cap = math.exp(LOG_T_CAP)
        b = t_cap * (1.0 + log_t - LOG_T_CAP) - 1.0
        scale = t_cap
        h12 = -g1 * g2
        h1 = h1 - g1 * g1
        h2 = h2 - g2 * g2
    g1 *= scale
    g2 *= scale
    h1 *= scale
    h2 *= scale
    h12 *= scale
    gx, gy, hxx, hxy, hyy = _to_map_frame(cos_yaw, sin_yaw, g1, g2, h1, h12, h2)
    return b, gx, gy, hxx, hxy, hyy


@njit(cache=True, fastmath=False)
def box_barrier(
    x: float,
    y: float,
    cx: float,
    cy: float,
    cos_yaw: float,
    sin_yaw: float,
    half_length: float,
    half_width: float,
    r_e: float,
) -> tuple[float, float, float, float, float, float]:
    """Box as its signed distance less r_e: (b, g_x, g_y, H_xx, H_xy, H_yy), b in m."""
    q1, q2 = _to_box_frame(x, y, cx, cy, cos_yaw, sin_yaw)
    s1 = 1.0 if q1 >= 0.0 else -1.0
    s2 = 1.0 if q2 >= 0.0 else -1.0
    d1 = abs(q1) - half_length
    d2 = abs(q2) - half_width
    h1 = 0.0
    h2 = 0.0
    h12 = 0.0
    if d1 > 0.0 and d2 > 0.0:  # beyond a corner: distance to the corner point
        rho = math.hypot(d1, d2)
        n1 = s1 * d1 / rho
        n2 = s2 * d2 / rho
        b = rho - r_e
        h1 = (1.0 - n1 * n1) / rho
        h2 = (1.0 - n2 * n2) / rho
        h12 = -n1 * n2 / rho
    elif d1 >= d2:  # beside an end (or inside, nearer to it): the end's plane
        b = d1 - r_e
        n1, n2 = s1, 0.0
    else:
        b = d2 - r_e
        n1, n2 = 0.0, s2
    gx, gy, hxx, hxy, hyy = _to_map_frame(cos_yaw, sin_yaw, n1, n2, h1, h12, h2)
    return b, gx, gy, hxx, hxy, hyy


@njit(cache=True)
def evaluate_barrier(
    kind: int, x: float, y: float, data: np.ndarray, r_e: float, field: np.ndarray
) -> tuple[float, float, float, float, float, float]:
    """Dispatch on kind; ``data`` is one row of the packed obstacle table (see BarrierSet),
    ``field`` the map's distance field (a (0, 0) array when it has none)."""
    if kind == KIND_WALL:
        return wall_barrier(x, y, data[0], data[1], data[2], r_e)
    if kind == KIND_CIRCLE:
        return circle_barrier(x, y, data[0], data[1], data[2], r_e)
    if kind == KIND_GRID:
        return grid_barrier(x, y, field, data[0], data[1], data[2], r_e)
    if kind == KIND_BOX:
        return box_barrier(x, y, data[0], data[1], data[2], data[3], data[4], data[5], r_e)
    return rectangle_barrier(x, y, data[0], data[1], data[2], data[3], data[4], data[5], r_e)


@njit(cache=True)
def fill_rows(
    position: np.ndarray,
    velocity: np.ndarray,
    u_ref: np.ndarray,
    settings: np.ndarray,
    kinds: np.ndarray,
    data: np.ndarray,
    candidates: np.ndarray,
    a_min: float,
    record: np.ndarray,
    stage: np.ndarray,
    field: np.ndarray,
) -> tuple[int, int, float]:
    """Evaluate the candidate barriers and build the CBF rows that can bind, in place (numba).

    The filter's hot path: it allocates nothing and returns only scalars (returning new
    arrays from numba costs more than evaluating the barriers). ``settings`` = (p,
    cull_accel, r_e); ``a_min`` raises the binding bound (0 normally). With n the number
    of candidates, ``record`` (at least 6n floats) receives:

    - ``record[:4m]``: the rows as a C-ordered (4, m) block: g_hat_x, g_hat_y, h, id of each
      normalised row g_hat.u >= h (m/s^2), rows that u_ref violates first. Its first two
      rows transposed are the Fortran-ordered G piqp wants, its third row is h;
    - ``record[4n:6n]``: the (2, n) barrier table: value b and id of every candidate.

    ``stage`` receives what piqp reads, at fixed places so the caller can keep views of it:
    ``stage[0:2]`` = -u_ref (the QP's linear term) and, when m <= (len(stage) - 2) // 3,
    ``stage[2:2+2m]`` = G as a Fortran-ordered (m, 2) block and ``stage[2+2m:2+3m]`` = h.
    Returns ``(code, m, a_bind)``: code
    is -1 if position, velocity or u_ref is not finite (nothing else is valid), otherwise
    the number of rows u_ref violates (0: u_ref is the QP's solution);
    ``a_bind`` = max(cull_accel, |u_ref|, a_min): rows with h <= -a_bind cannot bind for
    any |u| <= a_bind, cannot change the solution, and are left out.
    """
    n = candidates.shape[0]
    px = position[0]
    py = position[1]
    vx = velocity[0]
    vy = velocity[1]
    ux = u_ref[0]
    uy = u_ref[1]
    if not (
        math.isfinite(px) and math.isfinite(py) and math.isfinite(vx)
        and math.isfinite(vy) and math.isfinite(ux) and math.isfinite(uy)
    ):  # fmt: skip
        return -1, 0, 0.0
    stage[0] = -ux
    stage[1] = -uy
    p = settings[0]
    r_e = settings[2]
    a_bind = max(settings[1], math.hypot(ux, uy), a_min)
    # Pass 1: rows in blocks of stride n (gx | gy | h | id), table at 4n.
    m = 0
    for k in range(n):
        i = candidates[k]
        if kinds[i] == KIND_CIRCLE:  # pillars and sensor discs, many: no row view
            b, gx, gy, hxx, hxy, hyy = circle_barrier(px, py, data[i, 0], data[i, 1], data[i, 2], r_e)
        else:
            b, gx, gy, hxx, hxy, hyy = evaluate_barrier(kinds[i], px, py, data[i], r_e, field)
        record[4 * n + k] = b
        record[5 * n + k] = i
        gn = math.hypot(gx, gy)
        if gn < 1e-300:
            continue
        vhv = hxx * vx * vx + 2.0 * hxy * vx * vy + hyy * vy * vy
        rhs = (-vhv - 2.0 * p * (gx * vx + gy * vy) - p * p * b) / gn
        if rhs > -a_bind:
            record[m] = gx / gn
            record[n + m] = gy / gn
            record[2 * n + m] = rhs
            record[3 * n + m] = i
            m += 1
    # Pass 2: violated rows to the front (swap columns).
    violated = 0
    for j in range(m):
        if record[j] * ux + record[n + j] * uy < record[2 * n + j]:
            if j != violated:
                for blk in range(4):
                    a = blk * n + j
                    c = blk * n + violated
                    record[a], record[c] = record[c], record[a]
            violated += 1
    # Pass 3: compact the blocks from stride n to stride m (destinations never pass sources).
    if m < n:
        for blk in range(1, 4):
            for j in range(m):
                record[blk * m + j] = record[blk * n + j]
    if 3 * m + 2 <= stage.shape[0]:
        for j in range(3 * m):
            stage[2 + j] = record[j]
    return violated, m, a_bind


def assemble_rows(
    position: np.ndarray,
    velocity: np.ndarray,
    u_ref: np.ndarray,
    settings: np.ndarray,
    kinds: np.ndarray,
    data: np.ndarray,
    candidates: np.ndarray,
    a_min: float = 0.0,
    field: np.ndarray | None = None,
) -> tuple[int, float, np.ndarray, np.ndarray]:
    """:func:`fill_rows` with its results as new arrays: ``(code, a_bind, rows, barriers)``,
    rows (4, m) as in ``fill_rows``, barriers (k, 2): value and id of each candidate."""
    n = candidates.shape[0]
    record = np.empty(6 * n)
    code, m, a_bind = fill_rows(
        position, velocity, u_ref, settings, kinds, data, candidates, a_min, record, np.empty(2),
        NO_FIELD if field is None else field,
    )  # fmt: skip
    if code < 0:
        return code, a_bind, np.empty((4, 0)), np.empty((0, 2))
    return code, a_bind, record[: 4 * m].reshape(4, m).copy(), record[4 * n : 6 * n].reshape(2, n).T.copy()


def rectangle_zero_set(
    center: tuple[float, float],
    size: tuple[float, float],
    yaw: float,
    r_e: float,
    rays: int = 240,
    form: str = "super_ellipse",
) -> np.ndarray:
    """Points (rays + 1, 2) in the map frame on the zero level set (b = 0) of the rectangle's
    barrier (``form``: "super_ellipse" or "distance", see ``CBFParams.rectangle_barrier``),
    found by bisection along rays from the box centre (for drawing; closed: last = first)."""
    barrier = box_barrier if form == "distance" else rectangle_barrier
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = size[0] / 2, size[1] / 2
    out = np.empty((rays + 1, 2))
    for k, theta in enumerate(np.linspace(0.0, 2.0 * math.pi, rays + 1)):
        dx, dy = math.cos(theta), math.sin(theta)
        lo, hi = 0.0, 2.0 * math.hypot(hl + r_e, hw + r_e)
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if barrier(mid * dx, mid * dy, 0.0, 0.0, 1.0, 0.0, hl, hw, r_e)[0] < 0.0:
                lo = mid
            else:
                hi = mid
        x, y = hi * dx, hi * dy
        out[k] = (center[0] + c * x - s * y, center[1] + s * x + c * y)
    return out
