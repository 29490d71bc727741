"""The CBF safety filter: the safe acceleration nearest the operator's (paper Sec. III-B).

    u* = argmin_u 1/2 |u - u_ref|^2   s.t.   b_i'' + 2p b_i' + p^2 b_i >= 0  for all i
                                             (|u_k| <= accel_limit, optional)

for the double integrator x'' = u, one row per barrier (see :mod:`companion.barriers`).

**Culling without changing the answer.** A row g_hat.u >= h cannot bind at any u with
|u| <= a when h <= -a, so such rows are left out (exact test, per barrier, in the numba
kernel). ``a`` starts at max(cull_accel, |u_ref|); if the solution is larger, ``a`` is
raised and the step repeated, so the culled QP always has the full QP's solution.
Before that exact test a KD-tree query keeps only obstacles whose centre lies within
``bound + n (a + 2 p |v|) / p^2 + 0.5 m`` (n: the super-ellipse exponent, 1 for
pillars), the distance at which the row's normalised right-hand side, ~ -p^2 |q| / n
along the box axes, falls below -a. Cost then grows with the obstacles *near* the
vehicle, not with the map.

**Solvers.** The QP over the CBF rows alone (no acceleration box, up to ``_DIRECT_ROWS``
rows, and each working-set subset above that) is solved exactly by
:func:`companion.qp.exact2d.solve_record` (KKT enumeration for 2 variables, ~1 us). piqp
(persistent instances) solves the QP with the acceleration box, re-solves any QP the
exact solver reports infeasible, and solves the slack QP below.

**Failures are results, not exceptions.** Status ``relaxed``: the rows conflict
(possible with the acceleration box or in tight corners); a second QP with one shared
slack s >= 0 on every normalised row, min 1/2|u - u_ref|^2 + w/2 s^2, returns the
least-violating command. Status ``fallback``: the solver failed or the input was not
finite; u is the braking command -p v (clipped), never NaN.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass

import numpy as np

from companion.barriers import (
    KIND_BOX,
    KIND_CIRCLE,
    KIND_GRID,
    KIND_RECTANGLE,
    KIND_WALL,
    NO_FIELD,
    assemble_rows,
    fill_rows,
)
from companion.maps import Map
from companion.params import CBFParams, CoreParams
from companion.qp.exact2d import solve_record, solve_working_set
from companion.qp.piqp_adapter import PiqpDense
from companion.qp.problem import Problem
from companion.spatial import ObstacleGrid

__all__ = ["BarrierSet", "CBFFilter", "FilterResult", "FilterStatus"]

#: Obstacle counts up to this are evaluated exhaustively (cheaper than a tree query).
_EXHAUSTIVE_BELOW = 64
#: Row residual (m/s^2) below which a constraint counts as active.
_ACTIVE_TOL = 1e-6
_REACH_MARGIN_M = 0.5
#: Up to this many rows the QP is solved whole; above it, over a working set of rows.
_DIRECT_ROWS = 16


class FilterStatus(enum.Enum):
    """How the filter produced ``u``."""

    UNCONSTRAINED = "unconstrained"  #: u_ref already satisfies every constraint: u = u_ref
    OPTIMAL = "optimal"  #: the CBF-QP's solution
    RELAXED = "relaxed"  #: rows infeasible together: least-violating command (slack > 0)
    FALLBACK = "fallback"  #: solver failure or non-finite input: braking command

    @property
    def safe(self) -> bool:
        """True when ``u`` satisfies every CBF constraint."""
        return self is FilterStatus.UNCONSTRAINED or self is FilterStatus.OPTIMAL


@dataclass(slots=True)
class FilterResult:
    """One filter step (arrays in the map frame, m/s^2 for accelerations). Read-only.

    ``barriers``/``barrier_ids``: every barrier evaluated this step and its value b
    (m for walls and pillars, dimensionless for super-ellipses); ``constrained``: ids
    whose row reached the QP (``G``, ``h``: those rows, G u >= h, unit normals);
    ``active``: ids whose row binds at ``u``; ``slack``: the shared slack (m/s^2) of a
    relaxed solve; ``solve_time_s``: wall time of the whole step (reporting only).
    ``record`` is the kernel's output (see :func:`companion.barriers.fill_rows`), owned by
    this result; ``rows`` and ``barrier_table`` are views of it.
    """

    u: np.ndarray
    u_ref: np.ndarray
    status: FilterStatus
    record: np.ndarray  #: flat output of fill_rows: rows (4, m) first, table (2, k) at 4k
    row_count: int  #: m, the rows that reached the QP
    barrier_count: int  #: k, the barriers evaluated
    slack: float = 0.0
    solve_time_s: float = 0.0
    detail: str = ""

    @property
    def rows(self) -> np.ndarray:
        """(4, m): g_hat_x, g_hat_y, h, id of each QP row."""
        m = self.row_count
        return self.record[: 4 * m].reshape(4, m)

    @property
    def barrier_table(self) -> np.ndarray:
        """(k, 2): value, id of each evaluated barrier."""
        k = self.barrier_count
        return self.record[4 * k : 6 * k].reshape(2, k).T

    @property
    def G(self) -> np.ndarray:  # noqa: N802 - the QP's conventional name
        """(m, 2) unit row normals of G u >= h."""
        return self.rows[:2].T

    @property
    def h(self) -> np.ndarray:
        """(m,) right-hand sides of G u >= h (m/s^2)."""
        return self.rows[2]

    @property
    def constrained(self) -> np.ndarray:
        """Ids of the barriers whose row reached the QP."""
        return self.rows[3].astype(np.int64)

    @property
    def active(self) -> np.ndarray:
        """Ids of the barriers whose row is tight at ``u`` (within 1e-6 m/s^2)."""
        residual = self.G @ self.u + self.slack - self.h
        return self.constrained[residual <= _ACTIVE_TOL]

    @property
    def barriers(self) -> np.ndarray:
        """Values of the evaluated barriers."""
        k = self.barrier_count
        return self.record[4 * k : 5 * k]

    @property
    def barrier_ids(self) -> np.ndarray:
        """Ids of the evaluated barriers."""
        k = self.barrier_count
        return self.record[5 * k : 6 * k].astype(np.int64)

    @property
    def min_barrier(self) -> float:
        """Smallest evaluated barrier value (inf if none was near)."""
        k = self.barrier_count
        return float(self.record[4 * k : 5 * k].min()) if k else math.inf


_EMPTY_RECORD = np.zeros(0)


class BarrierSet:
    """A map's walls, boxes and pillars packed for the kernels, with a spatial index.

    Ids: walls first, then rectangles, then circles, in map order; ``names[id]``.
    """

    def __init__(
        self, m: Map, radius_m: float, *, sensor_capacity: int = 0, rectangle_barrier: str = "super_ellipse"
    ) -> None:
        """``rectangle_barrier``: "distance" (KIND_BOX) or "super_ellipse" (KIND_RECTANGLE)."""
        walls = m.all_walls()
        self.radius_m = float(radius_m)
        grid = m.grid
        #: the occupancy grid's distance field (kernels read it for the grid row), or an empty one
        self.field = grid.values if grid is not None else NO_FIELD
        n_g = 1 if grid is not None else 0
        n_w, n_r, n_c = len(walls) + n_g, len(m.rectangles), len(m.circles)
        count = n_w + n_r + n_c
        #: map barriers; sensor discs (pillars, KIND_CIRCLE) follow at ids count, count + 1, ...
        self.map_count = count
        self.sensor_capacity = int(sensor_capacity)
        self.kinds = np.full(count + self.sensor_capacity, KIND_CIRCLE, dtype=np.int64)
        self.data = np.zeros((count + self.sensor_capacity, 6))
        self.names: list[str] = []
        for i, w in enumerate(walls):
            self.kinds[i] = KIND_WALL
            self.data[i, :3] = (w.normal[0], w.normal[1], w.offset)
            self.names.append(f"wall:{w.name or i}")
        if grid is not None:  # one barrier, always evaluated, as a wall is
            i = len(walls)
            self.kinds[i] = KIND_GRID
            self.data[i, :3] = grid.meta
            self.names.append(f"grid:{m.grid_source or 'occupancy'}")
        for j, r in enumerate(m.rectangles):
            i = n_w + j
            self.kinds[i] = KIND_BOX if rectangle_barrier == "distance" else KIND_RECTANGLE
            self.data[i] = (r.center[0], r.center[1], math.cos(r.yaw), math.sin(r.yaw), r.size[0] / 2, r.size[1] / 2)
            self.names.append(f"rectangle:{r.name or j}")
        for j, c in enumerate(m.circles):
            i = n_w + n_r + j
            self.kinds[i] = KIND_CIRCLE
            self.data[i, :3] = (c.center[0], c.center[1], c.radius)
            self.names.append(f"circle:{c.name or j}")
        self.names.extend(f"sensor:{k}" for k in range(self.sensor_capacity))
        self.wall_ids = np.arange(n_w, dtype=np.int64)
        self.obstacle_ids = np.arange(n_w, count, dtype=np.int64)
        self.all_ids = np.arange(count, dtype=np.int64)
        # Spatial index over obstacle centres: bound radius and super-ellipse exponent.
        r_e = self.radius_m
        centers = np.zeros((count - n_w, 2))
        bound = np.zeros(count - n_w)
        exponent = np.ones(count - n_w)
        for k, i in enumerate(self.obstacle_ids.tolist()):
            centers[k] = self.data[i, :2]
            if self.kinds[i] in (KIND_RECTANGLE, KIND_BOX):
                a1 = self.data[i, 4] + r_e
                a2 = self.data[i, 5] + r_e
                bound[k] = math.hypot(a1, a2)
                # the super-ellipse's b grows like its exponent times the reach; a distance by 1
                exponent[k] = 2.0 * max(a1, a2) / r_e if self.kinds[i] == KIND_RECTANGLE else 1.0
            else:
                bound[k] = self.data[i, 2] + r_e
        #: True when every barrier is evaluated every step (small maps).
        self.exhaustive = len(centers) < _EXHAUSTIVE_BELOW
        self._grid = None if self.exhaustive else ObstacleGrid(self.obstacle_ids, centers, bound, exponent)
        # candidates() answers in this buffer: all wall ids, then the obstacles found
        self._candidates = np.empty(count, dtype=np.int64)
        self._candidates[:n_w] = self.wall_ids
        self._n_walls = n_w

    def __len__(self) -> int:
        return self.map_count

    def candidates(self, px: float, py: float, reach: float, margin: float = 0.0) -> np.ndarray:
        """Ids that may bind: all walls plus each obstacle whose centre is within
        ``bound + n * reach + 0.5 m + margin`` (n: its super-ellipse exponent, 1 for pillars;
        margin: the CBF margin, m). A view of a buffer the next call overwrites: use it
        before calling again."""
        if self._grid is None:
            return self.all_ids
        n_w = self._n_walls
        found = self._grid.query_into(px, py, reach, _REACH_MARGIN_M + margin, self._candidates, n_w)
        return self._candidates[: n_w + found]


class CBFFilter:
    """Second-order CBF filter over a map: ``solve(position, velocity, u_ref)``.

    Arrays are in the map frame (NED x, y), metres and seconds; only the first two
    components of position and velocity are used (fixed flight altitude).
    """

    def __init__(
        self, map: Map, params: CoreParams | CBFParams | None = None, *, sensor_capacity: int = 0
    ) -> None:
        if isinstance(params, CoreParams):
            cbf, radius = params.cbf, params.vehicle_radius_m
        else:
            cbf, radius = (params or CBFParams()), None
        self.map = map
        self.params: CBFParams = cbf
        self.radius_m = float(radius if radius is not None else map.vehicle_radius_m)
        self.barriers = BarrierSet(
            map, self.radius_m, sensor_capacity=sensor_capacity, rectangle_barrier=cbf.rectangle_barrier
        )
        self._r_e = self.radius_m + cbf.margin_m
        self._extra_margin = 0.0
        self._settings = np.array((cbf.p, cbf.cull_accel, self._r_e))
        # The kernel's staging area: -u_ref, then G (Fortran (m, 2)) and h for m <= _DIRECT_ROWS
        # (read by the benchmark's solver stand-ins; the exact solver reads the record).
        self._stage = np.zeros(2 + 3 * _DIRECT_ROWS)
        # the exact solver's multipliers (scratch: FilterResult derives its active set from u)
        self._z = np.zeros(_DIRECT_ROWS + 1)
        self._kinds = self.barriers.kinds
        self._data = self.barriers.data
        self._field = self.barriers.field
        self._exhaustive = self.barriers.exhaustive
        self._all_ids = self.barriers.all_ids
        n_map = self.barriers.map_count
        #: ids of the map's barriers and every sensor slot; the live ones are a prefix
        self._id_range = np.arange(n_map + self.barriers.sensor_capacity, dtype=np.int64)
        self._sensor_ids = self._id_range[n_map:n_map]
        self.sensor_overflow = 0  #: sensor discs left out because they exceeded the capacity
        # the working-set solver's work space (grown on demand)
        self._ws_in = np.empty(0, dtype=np.bool_)
        self._ws_scratch = np.empty(0)
        self._ws_z = np.empty(0)
        self._qp: dict[int, PiqpDense] = {}
        self._qp_slack: dict[int, PiqpDense] = {}
        self._eye = np.eye(2)
        self._slack_P = np.diag([1.0, 1.0, cbf.slack_weight])
        self._lb: np.ndarray | None = None
        self._ub: np.ndarray | None = None
        self._lb3 = np.array([-np.inf, -np.inf, 0.0])
        self._ub3: np.ndarray | None = None
        if cbf.accel_limit is not None:
            lim = cbf.accel_limit
            self._lb = np.array([-lim, -lim])
            self._ub = np.array([lim, lim])
            self._lb3 = np.array([-lim, -lim, 0.0])
            self._ub3 = np.array([lim, lim, np.inf])
        # Direct solves (no acceleration box, 0 < m < _direct_rows): the exact solver on the record.
        total = n_map + self.barriers.sensor_capacity
        self._direct_rows = min(_DIRECT_ROWS, total) + 1 if self._lb is None else 0

    @property
    def extra_margin(self) -> float:
        """Margin (m) added to ``margin_m`` at run time (e.g. from the estimator's accuracy)."""
        return self._extra_margin

    def set_extra_margin(self, margin_m: float) -> None:
        """Add ``margin_m`` (>= 0, finite) to every barrier's margin from the next solve on."""
        if not (math.isfinite(margin_m) and margin_m >= 0.0):
            raise ValueError(f"extra margin must be finite and >= 0 m, got {margin_m!r}")
        self._extra_margin = float(margin_m)
        self._settings[2] = self._r_e + self._extra_margin

    @property
    def sensor_count(self) -> int:
        """Sensor discs in force (see :meth:`set_sensor_discs`)."""
        return int(self._sensor_ids.shape[0])

    def set_sensor_discs(self, discs: np.ndarray) -> None:
        """Replace the sensor barriers with ``discs`` (k, 3): north, east, radius (m, map
        frame), each a pillar. Beyond ``sensor_capacity``, the discs nearest the end of the
        array are left out and counted in :attr:`sensor_overflow` (give the nearest first)."""
        capacity = self.barriers.sensor_capacity
        arr = np.asarray(discs, dtype=np.float64).reshape(-1, 3)
        keep = arr[np.isfinite(arr).all(axis=1) & (arr[:, 2] >= 0.0)]
        if keep.shape[0] > capacity:
            self.sensor_overflow += keep.shape[0] - capacity
            keep = keep[:capacity]
        n_map = self.barriers.map_count
        k = keep.shape[0]
        self._data[n_map : n_map + k, :3] = keep
        self._sensor_ids = self._id_range[n_map : n_map + k]
        self._all_ids = self._id_range[: n_map + k]

    @property
    def names(self) -> list[str]:
        """Barrier names by id."""
        return self.barriers.names

    def barrier_values(self, position: np.ndarray) -> np.ndarray:
        """Every barrier's value at ``position`` (m), indexed by id (no culling)."""
        pos = np.asarray(position, dtype=np.float64)
        zero = np.zeros(2)
        ids = self._all_ids
        _, _, _, table = assemble_rows(
            pos, zero, zero, self._settings, self._kinds, self._data, ids, math.inf, self._field
        )
        values: np.ndarray = table[:, 0]
        return values

    def _candidates(self, position: np.ndarray, velocity: np.ndarray, u_ref: np.ndarray, a_min: float) -> np.ndarray:
        if self._exhaustive:
            return self._all_ids
        p = self.params.p
        a = max(self.params.cull_accel, math.hypot(u_ref[0], u_ref[1]), a_min)
        speed = math.hypot(velocity[0], velocity[1])
        if not (math.isfinite(a) and math.isfinite(speed)):
            return self.barriers.wall_ids  # the kernel reports the bad input
        reach = (a + 2.0 * p * speed) / (p * p)
        margin = self._settings[2] - self.radius_m
        ids = self.barriers.candidates(float(position[0]), float(position[1]), reach, margin)
        if self._sensor_ids.shape[0]:
            return np.concatenate((ids, self._sensor_ids))
        return ids

    def problem(
        self, position: np.ndarray, velocity: np.ndarray, u_ref: np.ndarray, *, cull: bool = True
    ) -> tuple[Problem, np.ndarray]:
        """The QP this filter solves (G u >= h), and the barrier id of each row.

        With ``cull=False`` every barrier of the map gets a row (for independent checks).
        """
        position, velocity, u_ref = _as_vectors(position, velocity, u_ref)
        if cull:
            ids, a_min = self._candidates(position, velocity, u_ref, 0.0), 0.0
        else:
            ids, a_min = self._all_ids, math.inf
        code, _, rows, _ = assemble_rows(
            position, velocity, u_ref, self._settings, self._kinds, self._data, ids, a_min, self._field
        )
        if code < 0:
            raise ValueError("position, velocity and u_ref must be finite")
        problem = Problem(self._eye, -u_ref[:2], rows[:2].T.copy(), rows[2].copy(), self._lb, self._ub)
        return problem, rows[3].astype(np.int64)

    # ----------------------------------------------------------------- solve
    def solve(self, position: np.ndarray, velocity: np.ndarray, u_ref: np.ndarray) -> FilterResult:
        """Safe acceleration (m/s^2) nearest ``u_ref`` for the state (m, m/s). Never raises.

        This is the 1 kHz hot path: kept flat on purpose (each Python-level call, attribute
        lookup or small numpy operation here costs a measurable fraction of the QP itself).
        """
        t0 = _perf_counter()
        if not (
            type(position) is _NDARRAY and type(velocity) is _NDARRAY and type(u_ref) is _NDARRAY
            and position.dtype is _F64 and velocity.dtype is _F64 and u_ref.dtype is _F64
            and position.ndim == 1 and velocity.ndim == 1 and u_ref.ndim == 1
        ):  # fmt: skip
            try:
                position, velocity, u_ref = _as_vectors(position, velocity, u_ref)
            except (TypeError, ValueError) as exc:
                return self._fallback(None, None, t0, f"bad input: {exc}")
        elif position.shape[0] < 2 or velocity.shape[0] < 2 or u_ref.shape[0] < 2:
            return self._fallback(None, None, t0, "bad input: vectors need 2 or 3 components")
        ids = self._all_ids if self._exhaustive else self._candidates(position, velocity, u_ref, 0.0)
        k = ids.shape[0]
        record = _empty(6 * k)
        violated, m, a_bind = fill_rows(
            position, velocity, u_ref, self._settings, self._kinds, self._data, ids, 0.0, record, self._stage,
            self._field,
        )
        if violated == 0 and self._lb is None:
            # u_ref satisfies every row: it is the QP's solution, no solve needed.
            ref = u_ref[:2]
            return FilterResult(ref, ref, _UNCONSTRAINED, record, m, k, 0.0, _perf_counter() - t0)
        if violated < 0:
            return self._fallback(velocity, u_ref, t0, "non-finite position, velocity or u_ref")
        if m > 0 and self._lb is None:  # the common case, inlined: one exact solve
            x = _empty(2)
            if m < self._direct_rows:  # over all rows
                code = _solve_record(record, m, u_ref, x, self._z)
            else:  # many rows (sensor discs): over a working set
                if self._ws_in.shape[0] < m:
                    self._grow_work_space(m)
                code = _solve_working_set(record, m, u_ref, x, self._ws_z, self._ws_scratch, self._ws_in)
            if code >= 0:  # else: piqp below, as infeasible
                x0, x1 = x.tolist()
                if x0 * x0 + x1 * x1 <= a_bind * a_bind:
                    return FilterResult(x, u_ref[:2], _OPTIMAL, record, m, k, 0.0, _perf_counter() - t0)
                if math.isfinite(x0) and math.isfinite(x1):  # |u| beyond the culling bound
                    result = self._solve_widened(position, velocity, u_ref, math.hypot(x0, x1))
                    result.solve_time_s = _perf_counter() - t0
                    return result
        result = self._solve_working_set(u_ref, record, m, k, violated, velocity)
        u = result.u
        norm_u = math.hypot(u[0], u[1])
        if norm_u > a_bind and result.status is not FilterStatus.FALLBACK:
            result = self._solve_widened(position, velocity, u_ref, norm_u)
        result.solve_time_s = _perf_counter() - t0
        return result

    def _solve_working_set(
        self, u_ref: np.ndarray, record: np.ndarray, m: int, k: int, violated: int, velocity: np.ndarray
    ) -> FilterResult:
        """Solve over the rows u_ref violates, add any row the answer violates, repeat.

        Exact: the final u satisfies every row and is optimal for a subset of them, hence
        for all. Usually one exact solve of one or two rows; piqp when a subset is infeasible.
        """
        ref = np.array(u_ref[:2], dtype=np.float64)
        if self._lb is not None or m <= _DIRECT_ROWS or violated >= m:
            return self._solve_rows(ref, record, m, k, velocity)
        if self._ws_in.shape[0] < m:
            self._grow_work_space(m)
        x = np.empty(2)
        code = solve_working_set(record, m, ref, x, self._ws_z, self._ws_scratch, self._ws_in)
        if code >= 0 and math.isfinite(x[0]) and math.isfinite(x[1]):
            return FilterResult(x, ref, FilterStatus.OPTIMAL, record, m, k)
        return self._solve_rows(ref, record, m, k, velocity)

    def _grow_work_space(self, m: int) -> None:
        self._ws_in = np.empty(m, dtype=np.bool_)
        self._ws_scratch = np.empty(3 * m)
        self._ws_z = np.empty(m)

    def _instance(self, m: int) -> PiqpDense:
        qp = self._qp.get(m)
        if qp is None:
            qp = self._qp[m] = PiqpDense(self._eye, m)
        return qp

    def _solve_widened(
        self, position: np.ndarray, velocity: np.ndarray, u_ref: np.ndarray, norm_u: float
    ) -> FilterResult:
        """Redo a step whose |u| exceeded the culling acceleration, with a wider reach."""
        for _ in range(3):
            a_min = 2.0 * norm_u
            ids = self._candidates(position, velocity, u_ref, a_min)
            k = ids.shape[0]
            record = np.empty(6 * k)
            violated, m, a_bind = fill_rows(
                position, velocity, u_ref, self._settings, self._kinds, self._data, ids, a_min, record, self._stage,
                self._field,
            )
            if violated == 0 and self._within_bounds(u_ref):
                result = FilterResult(u_ref[:2], u_ref[:2], FilterStatus.UNCONSTRAINED, record, m, k)
                break
            result = self._solve_working_set(u_ref, record, m, k, violated, velocity)
            norm_u = math.hypot(result.u[0], result.u[1])
            if norm_u <= a_bind or result.status is FilterStatus.FALLBACK:
                break
        return result

    def _within_bounds(self, u: np.ndarray) -> bool:
        lim = self.params.accel_limit
        return lim is None or (abs(u[0]) <= lim and abs(u[1]) <= lim)

    def _solve_rows(self, u_ref: np.ndarray, record: np.ndarray, m: int, k: int, velocity: np.ndarray) -> FilterResult:
        if m == 0:  # only the acceleration box is active
            return FilterResult(np.clip(u_ref, self._lb, self._ub), u_ref, FilterStatus.OPTIMAL, record, m, k)
        if self._lb is None and m <= _DIRECT_ROWS:
            x = np.empty(2)
            if _solve_record(record, m, u_ref, x, self._z) >= 0 and math.isfinite(x[0]) and math.isfinite(x[1]):
                return FilterResult(x, u_ref, FilterStatus.OPTIMAL, record, m, k)
        rows = record[: 4 * m].reshape(4, m)
        G = rows[:2].T
        h = rows[2]
        qp = self._instance(m)
        found, status, x, _, _ = qp.solve(-u_ref, G, h, self._lb, self._ub)
        if found and math.isfinite(x[0]) and math.isfinite(x[1]):
            return FilterResult(x, u_ref, FilterStatus.OPTIMAL, record, m, k)
        # Infeasible or failed: least-violating command with one shared slack.
        qps = self._qp_slack.get(m)
        if qps is None:
            qps = self._qp_slack[m] = PiqpDense(self._slack_P, m, max_iter=200, equilibrate=True)
        Gs = np.empty((m, 3))
        Gs[:, :2] = G
        Gs[:, 2] = 1.0
        found2, status2, xs, _, _ = qps.solve(np.array((-u_ref[0], -u_ref[1], 0.0)), Gs, h, self._lb3, self._ub3)
        if found2 and all(math.isfinite(v) for v in xs):
            slack = float(max(xs[2], 0.0))
            detail = f"primary QP {status}"
            return FilterResult(xs[:2].copy(), u_ref, FilterStatus.RELAXED, record, m, k, slack, 0.0, detail)
        return self._fallback(velocity, u_ref, 0.0, f"QP {status}, slack QP {status2}")

    def _fallback(self, velocity: np.ndarray | None, u_ref: np.ndarray | None, t0: float, why: str) -> FilterResult:
        """Braking command -p v (clipped to the acceleration limit); zero if v is unusable."""
        p = self.params.p
        brake = np.zeros(2)
        if velocity is not None and math.isfinite(velocity[0]) and math.isfinite(velocity[1]):
            brake = np.array((-p * velocity[0], -p * velocity[1]))
        limit = self.params.accel_limit if self.params.accel_limit is not None else self.params.cull_accel
        norm = math.hypot(brake[0], brake[1])
        if norm > limit:
            brake *= limit / norm
        ref = np.zeros(2)
        if u_ref is not None and math.isfinite(u_ref[0]) and math.isfinite(u_ref[1]):
            ref = np.array(u_ref[:2], dtype=float)
        elapsed = _perf_counter() - t0 if t0 else 0.0
        return FilterResult(brake, ref, FilterStatus.FALLBACK, _EMPTY_RECORD, 0, 0, 0.0, elapsed, why)


_F64 = np.dtype(np.float64)
_NDARRAY = np.ndarray
_UNCONSTRAINED = FilterStatus.UNCONSTRAINED
_OPTIMAL = FilterStatus.OPTIMAL
_empty = np.empty
_perf_counter = time.perf_counter
_solve_record = solve_record  # module-level for the hot path (the benchmark swaps it)
_solve_working_set = solve_working_set


def _as_vectors(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """float64 views of the inputs, each with at least two components."""
    out = []
    for a in arrays:
        v = a if (type(a) is np.ndarray and a.dtype == np.float64) else np.asarray(a, dtype=np.float64)
        if v.ndim != 1 or v.shape[0] < 2:
            raise ValueError(f"expected a vector of 2 or 3 components, got shape {v.shape}")
        out.append(v)
    return tuple(out)
