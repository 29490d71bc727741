"""Occupancy-grid maps in ROS map_server's format: read, check, and make from a map.

A SLAM tool saves a building as a YAML file beside a PGM or PNG image::

    image: building.pgm          # relative to the YAML file
    resolution: 0.05             # m per pixel
    origin: [-10.0, -5.0, 0.0]   # x, y (m) of the lower-left pixel, and yaw (rad)
    occupied_thresh: 0.65        # occupancy probability above which a cell is occupied
    free_thresh: 0.196           # ... below which it is free (between: unknown)
    negate: 0                    # 1: white is occupied
    mode: trinary                # trinary | scale | raw

Each pixel's occupancy is p = (255 - v) / 255 (p = v / 255 with ``negate``), for the
image's grey level v (an RGB pixel is its channels' mean; alpha is ignored). ``trinary`` and
``scale`` threshold it as above; ``raw`` reads v as a percentage (0-100 occupied, 101-255
or 205 unknown). Unknown cells are occupied unless the map says ``unknown = "free"``.

Frames: map_server's x and y (z up) are this project's map east and north (z down), so
pixel column c is east = origin_x + (c + 0.5) * resolution and image row r (0 at the top)
is north = origin_y + (H - r - 0.5) * resolution. Only ``yaw = 0`` is accepted (the map
frame is the grid's; map_server itself ignores the yaw in most places).

Every error is a :class:`~companion.errors.MapError` naming the file and field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import MapError
from companion.occupancy import DistanceField

__all__ = ["GridMap", "as_grid_map", "load_grid_map", "rasterise", "save_grid_map"]

_KEYS = {"image", "resolution", "origin", "occupied_thresh", "free_thresh", "negate", "mode"}
_MODES = ("trinary", "scale", "raw")


@dataclass(frozen=True)
class GridMap:
    """A loaded occupancy grid: ``occupied`` (rows north from the south edge, columns east;
    True where occupied or, by default, unknown), cell (0, 0)'s centre at (``origin_n``,
    ``origin_e``) m, ``resolution`` m, and the counts of each class."""

    source: str
    occupied: np.ndarray
    origin_n: float
    origin_e: float
    resolution: float
    free_cells: int
    occupied_cells: int
    unknown_cells: int

    def distance_field(self) -> DistanceField:
        return DistanceField.from_occupancy(self.occupied, self.resolution, self.origin_n, self.origin_e)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(north_min, north_max, east_min, east_max) of the grid's outer edges (m)."""
        rows, cols = self.occupied.shape
        h = 0.5 * self.resolution
        return (self.origin_n - h, self.origin_n - h + rows * self.resolution,
                self.origin_e - h, self.origin_e - h + cols * self.resolution)  # fmt: skip


def load_grid_map(path: str | Path, *, unknown: str = "occupied") -> GridMap:
    """Read a map_server YAML file and its image (see the module docstring)."""
    import yaml

    yaml_path = Path(path)
    source = str(yaml_path)
    if not yaml_path.is_file():
        raise MapError(source, "", "", "no such occupancy-grid YAML file")
    if unknown not in ("occupied", "free"):
        raise MapError(source, "grid", "unknown", f"must be 'occupied' or 'free', got {unknown!r}")
    try:
        data = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise MapError(source, "", "", f"not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise MapError(source, "", "", f"expected a mapping of keys, got {type(data).__name__}")
    extra = sorted(set(data) - _KEYS)
    if extra:
        raise MapError(source, "", extra[0], f"unknown key (allowed: {', '.join(sorted(_KEYS))})")
    for key in ("image", "resolution", "origin"):
        if key not in data:
            raise MapError(source, "", key, "required key is missing")
    image_name = data["image"]
    if not isinstance(image_name, str) or not image_name:
        raise MapError(source, "", "image", f"expected a file name, got {image_name!r}")
    resolution = _number(source, "resolution", data["resolution"], positive=True)
    origin = data["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise MapError(source, "", "origin", f"expected [x, y, yaw], got {origin!r}")
    ox, oy, yaw = (_number(source, "origin", v) for v in origin)
    if abs(yaw) > 1e-9:
        raise MapError(source, "", "origin", f"only yaw 0 is supported, got {yaw!r} rad")
    occupied_thresh = _number(source, "occupied_thresh", data.get("occupied_thresh", 0.65))
    free_thresh = _number(source, "free_thresh", data.get("free_thresh", 0.196))
    if not 0.0 <= free_thresh < occupied_thresh <= 1.0:
        why = f"need 0 <= free_thresh < occupied_thresh <= 1, got {free_thresh} and {occupied_thresh}"
        raise MapError(source, "", "free_thresh", why)
    negate = data.get("negate", 0)
    if negate not in (0, 1):
        raise MapError(source, "", "negate", f"must be 0 or 1, got {negate!r}")
    mode = data.get("mode", "trinary")
    if mode not in _MODES:
        raise MapError(source, "", "mode", f"must be one of {', '.join(_MODES)}, got {mode!r}")
    image_path = (yaml_path.parent / image_name) if not Path(image_name).is_absolute() else Path(image_name)
    grey = _read_image(image_path, source)
    if mode == "raw":
        occ = grey <= 100
        is_unknown = grey > 100
        occ = occ & (grey / 100.0 > occupied_thresh)
        free = ~is_unknown & (grey / 100.0 < free_thresh)
    else:
        p = grey / 255.0 if negate else (255.0 - grey) / 255.0
        occ = p > occupied_thresh
        free = p < free_thresh
        is_unknown = ~occ & ~free  # "scale" keeps these as grey levels; a barrier cannot: unknown
    blocked = occ | (is_unknown if unknown == "occupied" else np.zeros_like(occ))
    # image row 0 is the north edge: flip so that row 0 is the southernmost
    blocked = np.ascontiguousarray(blocked[::-1])
    origin_n = oy + 0.5 * resolution  # the lower-left pixel's centre
    origin_e = ox + 0.5 * resolution
    return GridMap(
        source, blocked, origin_n, origin_e, resolution,
        int(free.sum()), int(occ.sum()), int(is_unknown.sum()),
    )  # fmt: skip


def _number(source: str, key: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise MapError(source, "", key, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise MapError(source, "", key, f"must be > 0, got {value!r}")
    return float(value)


def _read_image(path: Path, source: str) -> np.ndarray:
    """Grey levels 0-255 (float) of a PGM or PNG (Pillow reads both)."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise MapError(source, "", "image", f"image file {str(path)!r} not found")
    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            if mode in ("RGB", "RGBA", "P", "LA", "PA", "CMYK", "YCbCr"):
                arr = np.asarray(img.convert("RGB"), dtype=float).mean(axis=2)
            elif mode in ("L", "1"):
                arr = np.asarray(img.convert("L"), dtype=float)
            elif mode in ("I;16", "I;16B", "I;16L", "I"):
                raw = np.asarray(img, dtype=float)
                arr = raw * 255.0 / max(float(raw.max()), 1.0)
            else:
                raise MapError(source, "", "image", f"{path.name}: unsupported image mode {mode}")
    except (UnidentifiedImageError, OSError) as exc:
        raise MapError(source, "", "image", f"{path.name}: not a readable PGM/PNG image ({exc})") from None
    if arr.ndim != 2 or arr.size == 0:
        raise MapError(source, "", "image", f"{path.name}: empty image")
    return arr


def rasterise(m: Any, resolution: float, margin_m: float = 0.5) -> tuple[np.ndarray, tuple[float, float]]:
    """A map's walls and obstacles as an occupancy image (uint8, 0 occupied, 254 free, row 0
    north) at ``resolution`` m, over its targets' and start's extent grown by ``margin_m``
    and clipped to its boundary; returns the image and the (x, y) = (east, north) of its
    lower-left corner, as map_server's ``origin`` wants it."""
    from companion.geometry import MapGeometry

    geometry = MapGeometry.from_map(m)
    points = np.array([m.start.position] + [t.position for t in m.targets], dtype=float)
    n0, e0 = points.min(axis=0) - margin_m - 2.0
    n1, e1 = points.max(axis=0) + margin_m + 2.0
    if m.boundary is not None:
        b = m.boundary
        n0, n1 = b.north_min - margin_m, b.north_max + margin_m
        e0, e1 = b.east_min - margin_m, b.east_max + margin_m
    rows = math.ceil((n1 - n0) / resolution)
    cols = math.ceil((e1 - e0) / resolution)
    north = n0 + (np.arange(rows) + 0.5) * resolution
    east = e0 + (np.arange(cols) + 0.5) * resolution
    occupied = np.zeros((rows, cols), dtype=bool)
    for i, n in enumerate(north):
        for j, e in enumerate(east):
            occupied[i, j] = geometry.nearest(np.array((n, e))).distance <= 0.0
    image = np.where(occupied, 0, 254).astype(np.uint8)[::-1]  # row 0 is the north edge
    return np.ascontiguousarray(image), (float(e0), float(n0))


def save_grid_map(yaml_path: str | Path, image: np.ndarray, resolution: float, origin_xy: tuple[float, float]) -> None:
    """Write ``image`` (uint8, row 0 north) as a PGM beside a map_server YAML file."""
    from PIL import Image

    yaml_path = Path(yaml_path)
    yaml_path.parent.mkdir(parents=True, exist_ok=True)
    image_path = yaml_path.with_suffix(".pgm")
    Image.fromarray(image, mode="L").save(image_path)
    yaml_path.write_text(
        f"image: {image_path.name}\nresolution: {resolution!r}\norigin: [{origin_xy[0]!r}, {origin_xy[1]!r}, 0.0]\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nnegate: 0\nmode: trinary\n",
        encoding="utf-8",
    )


def as_grid_map(m: Any, resolution: float) -> Any:
    """``m`` with its walls and obstacles replaced by their occupancy grid at ``resolution``
    m (in memory; what :func:`rasterise` then :func:`load_grid_map` would give)."""
    import dataclasses

    image, (x0, y0) = rasterise(m, resolution)
    occupied = np.ascontiguousarray(image[::-1] < 128)
    field = DistanceField.from_occupancy(occupied, resolution, y0 + 0.5 * resolution, x0 + 0.5 * resolution)
    return dataclasses.replace(
        m, boundary=None, walls=(), rectangles=(), circles=(), grid=field,
        grid_source=f"{m.name} rasterised at {resolution:g} m", _cache={},
    )  # fmt: skip
