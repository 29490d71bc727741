"""Maps: the environment the CBF keeps the vehicle inside, loaded from TOML.

Frame: every map is a horizontal slice at a fixed flight altitude in the local NED frame
of the vehicle (x = north, y = east, metres; yaw in the file in degrees from north
towards east, in memory in radians). The map's origin is the vehicle's local-position
origin (EKF origin / home), so LOCAL_POSITION_NED feeds the filter unchanged.

File format (every key is checked; unknown keys are errors)::

    name = "paper_hallway"            # optional, defaults to the file stem
    description = "..."               # optional
    altitude_m = 1.5                  # flight altitude above the origin, m (> 0)
    vehicle_radius_m = 0.25           # the vehicle as a horizontal disk, m (> 0)

    [boundary]                        # optional outer rectangle: four inward walls
    north_min = 0.0                   # m
    north_max = 10.0
    east_min = 0.0
    east_max = 10.0

    [[walls]]                         # optional extra half-planes (any number)
    name = "glass"                    # optional
    point = [5.0, 0.0]                # [north, east] of a point on the wall, m
    normal = [0.0, 1.0]               # towards the safe side (normalised on load)

    [[rectangles]]                    # solid boxes (any number)
    name = "divider"                  # optional
    center = [4.0, 2.25]              # [north, east], m
    size = [8.0, 0.5]                 # [length along the box's own x, width], m (> 0)
    yaw_deg = 0.0                     # rotation of the box's x axis from north, deg

    [[circles]]                       # pillars
    center = [3.0, 3.0]
    radius = 0.3                      # m (> 0)

    [start]                           # required
    north = 1.0
    east = 1.0
    yaw_deg = 0.0

    [[targets]]                       # ordered; at least one
    position = [5.0, 1.0]             # [north, east], m
    radius = 0.3                      # reached when the centre is within this, m

    [generator]                       # optional: procedural obstacles added on load
    kind = "scatter"                  # the only kind so far
    seed = 1
    rectangles = 5000                 # how many boxes
    circles = 5000                    # how many pillars
    size_min = 0.2                    # m, smallest box side / pillar diameter
    size_max = 0.8                    # m
    keep_clear_m = 1.0                # free radius kept around start and targets

Validation: sizes and radii positive, numbers finite, the boundary non-empty, the start
disk free of every obstacle and inside the boundary, every target reachable (its centre
outside every obstacle grown by the vehicle radius) and inside the boundary.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.errors import MapError

if TYPE_CHECKING:
    from companion.geometry import Contact

__all__ = [
    "Boundary",
    "Circle",
    "HalfPlane",
    "Map",
    "Rectangle",
    "StartPose",
    "Target",
    "available_maps",
    "load_map",
    "parse_map",
    "scatter_map",
]


@dataclass(frozen=True)
class HalfPlane:
    """Safe side ``normal . p >= offset`` of a straight wall (normal is a unit vector)."""

    normal: tuple[float, float]
    offset: float
    name: str = ""


@dataclass(frozen=True)
class Boundary:
    """The outer rectangle, NED metres."""

    north_min: float
    north_max: float
    east_min: float
    east_max: float

    def walls(self) -> tuple[HalfPlane, ...]:
        """Four inward-facing walls: south, north, west, east."""
        return (
            HalfPlane((1.0, 0.0), self.north_min, "boundary.north_min"),
            HalfPlane((-1.0, 0.0), -self.north_max, "boundary.north_max"),
            HalfPlane((0.0, 1.0), self.east_min, "boundary.east_min"),
            HalfPlane((0.0, -1.0), -self.east_max, "boundary.east_max"),
        )

    def contains(self, point: np.ndarray, margin: float = 0.0) -> bool:
        """True if ``point`` lies inside the rectangle shrunk by ``margin`` (m)."""
        return bool(
            self.north_min + margin <= point[0] <= self.north_max - margin
            and self.east_min + margin <= point[1] <= self.east_max - margin
        )


@dataclass(frozen=True)
class Rectangle:
    """A solid box: centre (m, NED), size (length along its x, width; m), yaw (rad)."""

    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0
    name: str = ""


@dataclass(frozen=True)
class Circle:
    """A solid pillar: centre (m, NED) and radius (m)."""

    center: tuple[float, float]
    radius: float
    name: str = ""


@dataclass(frozen=True)
class StartPose:
    """Where the vehicle starts: north, east (m) and yaw (rad)."""

    north: float
    east: float
    yaw: float

    @property
    def position(self) -> np.ndarray:
        return np.array([self.north, self.east])


@dataclass(frozen=True)
class Target:
    """An inspection target: position (m, NED) and the radius that counts as over it (m)."""

    position: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class Map:
    """A validated environment. Immutable; obstacles in NED metres."""

    name: str
    source: str
    altitude_m: float
    vehicle_radius_m: float
    start: StartPose
    targets: tuple[Target, ...]
    boundary: Boundary | None = None
    walls: tuple[HalfPlane, ...] = ()
    rectangles: tuple[Rectangle, ...] = ()
    circles: tuple[Circle, ...] = ()
    description: str = ""
    grid: Any = None  #: an occupancy grid's :class:`~companion.occupancy.DistanceField` (``[grid]``), or None
    grid_source: str = ""  #: the grid's YAML file
    _cache: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def all_walls(self) -> tuple[HalfPlane, ...]:
        """Boundary walls followed by the extra half-planes."""
        boundary = self.boundary.walls() if self.boundary is not None else ()
        return boundary + self.walls

    def without_obstacles(self) -> Map:
        """This map's frame, start, altitude and targets with none of its walls, boxes,
        pillars or grid (what the service knows in ``sensors`` mode)."""
        return replace(
            self, name=f"{self.name} (obstacles withheld)", boundary=None, walls=(), rectangles=(), circles=(),
            grid=None, grid_source="", _cache={},
        )  # fmt: skip

    @property
    def obstacle_count(self) -> int:
        """Rectangles plus circles (walls not counted)."""
        return len(self.rectangles) + len(self.circles)

    def clearance(self, point: Sequence[float] | np.ndarray) -> float:
        """Distance (m) from ``point`` to the nearest solid surface; negative inside one."""
        return float(self.nearest(point).distance)

    def nearest(self, point: Sequence[float] | np.ndarray) -> Contact:
        """The nearest solid surface to ``point`` (exact geometry): distance, normal, label."""
        from companion.geometry import MapGeometry

        geometry = self._cache.get("geometry")
        if geometry is None:
            geometry = MapGeometry.from_map(self)
            self._cache["geometry"] = geometry
        return geometry.nearest(np.asarray(point, dtype=float))


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------

_TOP_KEYS = {
    "name",
    "description",
    "altitude_m",
    "vehicle_radius_m",
    "boundary",
    "walls",
    "rectangles",
    "circles",
    "start",
    "targets",
    "generator",
    "grid",
}


def _shipped_dir() -> Path:
    return Path(str(resources.files("hallway_maps")))


def available_maps() -> list[str]:
    """Names of the maps shipped in the ``hallway_maps`` package."""
    root = resources.files("hallway_maps")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def load_map(name_or_path: str | Path) -> Map:
    """Load and validate a map by shipped name (``paper_hallway``) or by file path.

    Raises :class:`~companion.errors.MapError` naming the file, entry and field.
    """
    text: str
    source: str
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists() or "/" in str(name_or_path):
        if not candidate.is_file():
            raise MapError(str(candidate), "", "", "no such map file")
        text = candidate.read_text(encoding="utf-8")
        source = str(candidate)
        default_name = candidate.stem
    else:
        name = str(name_or_path)
        resource = resources.files("hallway_maps") / f"{name}.toml"
        if not resource.is_file():
            known = ", ".join(available_maps())
            raise MapError(name, "", "", f"no shipped map of that name (known: {known})")
        text = resource.read_text(encoding="utf-8")
        source = f"hallway_maps/{name}.toml"
        default_name = name
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MapError(source, "", "", f"not valid TOML: {exc}") from None
    return parse_map(data, source=source, default_name=default_name)


class _Reader:
    """Typed, located access to one TOML table; every key must be consumed or known."""

    def __init__(self, source: str, entry: str, table: Any, allowed: set[str]) -> None:
        self.source = source
        self.entry = entry
        if not isinstance(table, Mapping):
            raise MapError(source, entry, "", f"must be a table, got {type(table).__name__}")
        self.table = table
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise MapError(
                source, entry, unknown[0], f"unknown key (allowed: {', '.join(sorted(allowed))})"
            )

    def fail(self, key: str, message: str) -> MapError:
        return MapError(self.source, self.entry, key, message)

    def number(
        self,
        key: str,
        default: float | None = None,
        *,
        positive: bool = False,
        non_negative: bool = False,
    ) -> float:
        if key not in self.table:
            if default is None:
                raise self.fail(key, "required key is missing")
            return default
        value = self.table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"must be a number, got {value!r}")
        out = float(value)
        if not math.isfinite(out):
            raise self.fail(key, f"must be finite, got {value!r}")
        if positive and out <= 0.0:
            raise self.fail(key, f"must be > 0, got {value!r}")
        if non_negative and out < 0.0:
            raise self.fail(key, f"must be >= 0, got {value!r}")
        return out

    def integer(self, key: str, default: int) -> int:
        value = self.table.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise self.fail(key, f"must be a non-negative integer, got {value!r}")
        return int(value)

    def pair(self, key: str, *, positive: bool = False) -> tuple[float, float]:
        if key not in self.table:
            raise self.fail(key, "required key is missing")
        value = self.table[key]
        if (
            not isinstance(value, list)
            or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, int | float) for v in value)
        ):
            raise self.fail(key, f"must be a list of two numbers [north, east], got {value!r}")
        a, b = float(value[0]), float(value[1])
        if not (math.isfinite(a) and math.isfinite(b)):
            raise self.fail(key, f"must be finite, got {value!r}")
        if positive and (a <= 0.0 or b <= 0.0):
            raise self.fail(key, f"must be two positive numbers, got {value!r}")
        return a, b

    def text(self, key: str, default: str = "") -> str:
        value = self.table.get(key, default)
        if not isinstance(value, str):
            raise self.fail(key, f"must be a string, got {value!r}")
        return value

    def tables(self, key: str) -> list[Any]:
        value = self.table.get(key, [])
        if not isinstance(value, list):
            raise self.fail(key, "must be an array of tables ([[...]])")
        return value


def parse_map(data: Mapping[str, Any], *, source: str = "<map>", default_name: str = "map") -> Map:
    """Validate a parsed TOML document and build a :class:`Map` (see module docstring)."""
    top = _Reader(source, "", data, _TOP_KEYS)
    name = top.text("name", default_name)
    description = top.text("description")
    altitude = top.number("altitude_m", positive=True)
    radius = top.number("vehicle_radius_m", positive=True)

    boundary: Boundary | None = None
    if "boundary" in data:
        rb = _Reader(source, "boundary", data["boundary"], {"north_min", "north_max", "east_min", "east_max"})
        boundary = Boundary(
            rb.number("north_min"), rb.number("north_max"), rb.number("east_min"), rb.number("east_max")
        )
        if boundary.north_max - boundary.north_min <= 2.0 * radius:
            raise rb.fail("north_max", "boundary must be wider than the vehicle (north_max - north_min > 2 r)")
        if boundary.east_max - boundary.east_min <= 2.0 * radius:
            raise rb.fail("east_max", "boundary must be wider than the vehicle (east_max - east_min > 2 r)")

    walls: list[HalfPlane] = []
    for i, raw in enumerate(top.tables("walls")):
        rw = _Reader(source, f"walls[{i}]", raw, {"name", "point", "normal"})
        point = np.array(rw.pair("point"))
        normal = np.array(rw.pair("normal"))
        norm = float(np.hypot(*normal))
        if norm < 1e-9:
            raise rw.fail("normal", "must not be the zero vector")
        normal = normal / norm
        walls.append(HalfPlane((float(normal[0]), float(normal[1])), float(normal @ point), rw.text("name")))

    rectangles: list[Rectangle] = []
    for i, raw in enumerate(top.tables("rectangles")):
        rr = _Reader(source, f"rectangles[{i}]", raw, {"name", "center", "size", "yaw_deg"})
        rectangles.append(
            Rectangle(
                rr.pair("center"),
                rr.pair("size", positive=True),
                math.radians(rr.number("yaw_deg", 0.0)),
                rr.text("name"),
            )
        )

    circles: list[Circle] = []
    for i, raw in enumerate(top.tables("circles")):
        rc = _Reader(source, f"circles[{i}]", raw, {"name", "center", "radius"})
        circles.append(Circle(rc.pair("center"), rc.number("radius", positive=True), rc.text("name")))

    if "start" not in data:
        raise MapError(source, "start", "", "required table is missing")
    rs = _Reader(source, "start", data["start"], {"north", "east", "yaw_deg"})
    start = StartPose(rs.number("north"), rs.number("east"), math.radians(rs.number("yaw_deg", 0.0)))

    targets: list[Target] = []
    for i, raw in enumerate(top.tables("targets")):
        rt = _Reader(source, f"targets[{i}]", raw, {"position", "radius"})
        targets.append(Target(rt.pair("position"), rt.number("radius", positive=True)))
    if not targets:
        raise MapError(source, "targets", "", "at least one [[targets]] entry is required")

    if "generator" in data:
        rg = _Reader(
            source,
            "generator",
            data["generator"],
            {"kind", "seed", "rectangles", "circles", "size_min", "size_max", "keep_clear_m"},
        )
        kind = rg.text("kind", "scatter")
        if kind != "scatter":
            raise rg.fail("kind", f"unknown generator {kind!r} (known: scatter)")
        if boundary is None:
            raise rg.fail("kind", "the scatter generator needs a [boundary] to scatter in")
        size_min = rg.number("size_min", 0.2, positive=True)
        size_max = rg.number("size_max", 0.8, positive=True)
        if size_max < size_min:
            raise rg.fail("size_max", f"must be >= size_min ({size_min}), got {size_max}")
        keep = [start.position] + [np.array(t.position) for t in targets]
        new_rects, new_circles = _scatter(
            boundary,
            seed=rg.integer("seed", 0),
            n_rectangles=rg.integer("rectangles", 0),
            n_circles=rg.integer("circles", 0),
            size_min=size_min,
            size_max=size_max,
            keep_points=keep,
            keep_clear=rg.number("keep_clear_m", 1.0, non_negative=True) + radius,
        )
        rectangles.extend(new_rects)
        circles.extend(new_circles)

    grid = None
    grid_source = ""
    if "grid" in data:
        from companion.gridmaps import load_grid_map

        rgd = _Reader(source, "grid", data["grid"], {"yaml", "unknown"})
        relative = rgd.text("yaml")
        if not relative:
            raise rgd.fail("yaml", "the occupancy grid's YAML file is required")
        grid_path = Path(relative)
        if not grid_path.is_absolute():
            grid_path = (Path(source).parent if Path(source).is_file() else _shipped_dir()) / grid_path
        loaded = load_grid_map(grid_path, unknown=rgd.text("unknown", "occupied"))
        try:
            grid = loaded.distance_field()
        except ValueError as exc:
            raise MapError(str(grid_path), "", "image", str(exc)) from None
        grid_source = str(grid_path)

    result = Map(
        name=name,
        source=source,
        altitude_m=altitude,
        vehicle_radius_m=radius,
        start=start,
        targets=tuple(targets),
        boundary=boundary,
        walls=tuple(walls),
        rectangles=tuple(rectangles),
        circles=tuple(circles),
        description=description,
        grid=grid,
        grid_source=grid_source,
    )
    _check_placement(result)
    return result


def _check_placement(m: Map) -> None:
    """Start must be collision-free, targets reachable, both inside every wall."""
    from companion.geometry import MapGeometry

    geometry = MapGeometry.from_map(m)
    m._cache["geometry"] = geometry
    r = m.vehicle_radius_m
    start = m.start.position
    hit = geometry.nearest(start)
    if hit.distance < r:
        raise MapError(
            m.source,
            "start",
            "north",
            f"start ({start[0]:g}, {start[1]:g}) is in collision with {hit.label} "
            f"(clearance {hit.distance:.3f} m < vehicle radius {r:g} m)",
        )
    for i, target in enumerate(m.targets):
        point = np.array(target.position)
        hit = geometry.nearest(point)
        if hit.distance < r:
            raise MapError(
                m.source,
                f"targets[{i}]",
                "position",
                f"target ({point[0]:g}, {point[1]:g}) cannot be reached: it is within "
                f"{r:g} m of {hit.label} (clearance {hit.distance:.3f} m)",
            )


def _scatter(
    boundary: Boundary,
    *,
    seed: int,
    n_rectangles: int,
    n_circles: int,
    size_min: float,
    size_max: float,
    keep_points: list[np.ndarray],
    keep_clear: float,
) -> tuple[list[Rectangle], list[Circle]]:
    """Deterministic random boxes and pillars inside ``boundary``, away from keep points."""
    rng = np.random.default_rng(seed)
    keep = np.array(keep_points).reshape(-1, 2)
    lo = np.array([boundary.north_min, boundary.east_min]) + size_max
    hi = np.array([boundary.north_max, boundary.east_max]) - size_max

    def place(count: int) -> tuple[np.ndarray, np.ndarray]:
        centers = np.empty((0, 2))
        sizes = np.empty((0, 2))
        for _ in range(50):
            need = count - len(centers)
            if need <= 0:
                break
            c = rng.uniform(lo, hi, size=(2 * need, 2))
            s = rng.uniform(size_min, size_max, size=(2 * need, 2))
            reach = np.hypot(s[:, 0], s[:, 1]) / 2.0 + keep_clear
            far = np.min(np.linalg.norm(c[:, None, :] - keep[None, :, :], axis=2), axis=1) > reach
            centers = np.vstack([centers, c[far]])[:count]
            sizes = np.vstack([sizes, s[far]])[:count]
        return centers, sizes

    rect_c, rect_s = place(n_rectangles)
    rect_yaw = rng.uniform(-math.pi, math.pi, size=len(rect_c))
    circ_c, circ_s = place(n_circles)
    rects = [
        Rectangle((float(c[0]), float(c[1])), (float(s[0]), float(s[1])), float(y), f"scatter_box_{i}")
        for i, (c, s, y) in enumerate(zip(rect_c, rect_s, rect_yaw, strict=True))
    ]
    circles = [
        Circle((float(c[0]), float(c[1])), float(s[0]) / 2.0, f"scatter_pillar_{i}")
        for i, (c, s) in enumerate(zip(circ_c, circ_s, strict=True))
    ]
    return rects, circles


def scatter_map(obstacles: int, *, seed: int = 0, spacing_m: float = 4.0) -> Map:
    """A square map with ``obstacles`` random boxes and pillars (half each), for scale tests.

    The side grows with the count so the density (one obstacle per ``spacing_m``^2) stays
    fixed; the vehicle starts at the centre.
    """
    side = max(8.0, math.sqrt(max(obstacles, 1)) * spacing_m)
    data: dict[str, Any] = {
        "name": f"scatter_{obstacles}",
        "altitude_m": 1.5,
        "vehicle_radius_m": 0.25,
        "boundary": {"north_min": 0.0, "north_max": side, "east_min": 0.0, "east_max": side},
        "start": {"north": side / 2, "east": side / 2, "yaw_deg": 0.0},
        "targets": [{"position": [side / 2 + 2.0, side / 2], "radius": 0.3}],
        "generator": {
            "kind": "scatter",
            "seed": seed,
            "rectangles": obstacles - obstacles // 2,
            "circles": obstacles // 2,
            "size_min": 0.3,
            "size_max": 1.0,
            "keep_clear_m": 1.0,
        },
    }
    return parse_map(data, source=f"<scatter_map({obstacles})>", default_name=data["name"])
