"""``haptic-cbf maps list|check|show``: inspect and validate maps."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from companion.errors import MapError
from companion.maps import Map, available_maps, load_map


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser("maps", help="list, validate or draw maps")
    sub = parser.add_subparsers(dest="maps_command", required=True, metavar="ACTION")
    p_list = sub.add_parser("list", help="names of the shipped maps")
    p_list.set_defaults(func=_list)
    p_check = sub.add_parser("check", help="validate a map (TOML, or a map_server YAML occupancy grid)")
    p_check.add_argument("map", nargs="+", help="file path, shipped map name, or occupancy-grid .yaml")
    p_check.set_defaults(func=_check)
    p_show = sub.add_parser("show", help="draw a map, its barrier zero sets, start and targets")
    p_show.add_argument("map", help="file path or shipped map name")
    p_show.add_argument("--out", required=True, type=Path, help="output image (PNG, SVG or PDF)")
    p_show.set_defaults(func=_show)
    p_raster = sub.add_parser("rasterise", help="write a map as a map_server occupancy grid (YAML + PGM)")
    p_raster.add_argument("map", help="file path or shipped map name")
    p_raster.add_argument("--resolution", type=float, default=0.05, help="cell size (m), default 0.05")
    p_raster.add_argument("--out", required=True, type=Path, help="the YAML file to write (the PGM goes beside it)")
    p_raster.set_defaults(func=_rasterise)


def _list(args: argparse.Namespace) -> int:
    for name in available_maps():
        m = load_map(name)
        print(f"{name:16s} {m.obstacle_count:6d} obstacles  {len(m.targets)} targets  {m.description}")
    return 0


def _check(args: argparse.Namespace) -> int:
    for item in args.map:
        if str(item).endswith((".yaml", ".yml")):
            from companion.gridmaps import load_grid_map

            g = load_grid_map(item)
            rows, cols = g.occupied.shape
            try:
                g.distance_field()
            except ValueError as exc:
                raise MapError(str(item), "", "image", str(exc)) from None
            n0, n1, e0, e1 = g.extent
            print(
                f"{g.source}: ok ({cols} x {rows} cells of {g.resolution:g} m: north {n0:g}..{n1:g}, east "
                f"{e0:g}..{e1:g} m; {g.free_cells} free, {g.occupied_cells} occupied, {g.unknown_cells} unknown)"
            )
            continue
        m = load_map(item)
        print(
            f"{m.source}: ok ({len(m.all_walls())} walls, {len(m.rectangles)} boxes, {len(m.circles)} pillars, "
            f"{len(m.targets)} targets, vehicle radius {m.vehicle_radius_m:g} m, altitude {m.altitude_m:g} m"
            + (f", occupancy grid {m.grid_source})" if m.grid is not None else ")")
        )
    return 0


def _rasterise(args: argparse.Namespace) -> int:
    from companion.gridmaps import rasterise, save_grid_map

    m = load_map(args.map)
    image, origin = rasterise(m, args.resolution)
    save_grid_map(args.out, image, args.resolution, origin)
    print(f"wrote {args.out} and {args.out.with_suffix('.pgm')} ({image.shape[1]} x {image.shape[0]} cells)")
    return 0


def _show(args: argparse.Namespace) -> int:
    m = load_map(args.map)
    draw_map(m, args.out)
    print(f"wrote {args.out}")
    return 0


def draw_map(m: Map, out: Path) -> None:
    """Overhead view, north up and east right: obstacles, barrier zero sets, start, targets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle as CirclePatch
    from matplotlib.patches import Polygon

    from companion.barriers import rectangle_zero_set

    fig, ax = plt.subplots(figsize=(8, 8))
    r = m.vehicle_radius_m
    if m.boundary is not None:
        b = m.boundary
        ax.add_patch(
            Polygon(
                [(b.east_min, b.north_min), (b.east_max, b.north_min),
                 (b.east_max, b.north_max), (b.east_min, b.north_max)],
                closed=True, fill=False, edgecolor="black", linewidth=2,
            )
        )  # fmt: skip
        ax.add_patch(
            Polygon(
                [(b.east_min + r, b.north_min + r), (b.east_max - r, b.north_min + r),
                 (b.east_max - r, b.north_max - r), (b.east_min + r, b.north_max - r)],
                closed=True, fill=False, edgecolor="tab:red", linestyle="--", linewidth=1,
            )
        )  # fmt: skip
    if m.grid is not None:  # the grid's obstacles, and the barrier's zero set (distance = r)
        import numpy as np

        field = m.grid
        rows, cols = field.values.shape
        east = field.origin_e + np.arange(cols) * field.resolution
        north = field.origin_n + np.arange(rows) * field.resolution
        ax.contourf(east, north, field.values, levels=[-1e9, 0.0], colors=["0.6"])
        ax.contour(east, north, field.values, levels=[r], colors=["tab:red"], linestyles="--", linewidths=1)
        if m.boundary is None:
            ax.set_xlim(east[0], east[-1])
            ax.set_ylim(north[0], north[-1])
    many = m.obstacle_count > 500
    for rect in m.rectangles:
        c, s = math.cos(rect.yaw), math.sin(rect.yaw)
        hl, hw = rect.size[0] / 2, rect.size[1] / 2
        corners = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw)]
        pts = [(rect.center[1] + s * x + c * y, rect.center[0] + c * x - s * y) for x, y in corners]
        ax.add_patch(Polygon(pts, closed=True, facecolor="0.6", edgecolor="black", linewidth=0.5))
        if not many:
            zero_set = rectangle_zero_set(rect.center, rect.size, rect.yaw, r)
            outline = [(east, north) for north, east in zero_set]
            ax.add_patch(Polygon(outline, closed=True, fill=False, edgecolor="tab:red", linestyle="--", linewidth=1))
    for circle in m.circles:
        east, north = circle.center[1], circle.center[0]
        ax.add_patch(CirclePatch((east, north), circle.radius, facecolor="0.6", edgecolor="black", linewidth=0.5))
        if not many:
            grown = CirclePatch((east, north), circle.radius + r, fill=False, edgecolor="tab:red", linestyle="--")
            ax.add_patch(grown)
    for i, target in enumerate(m.targets):
        ax.add_patch(CirclePatch((target.position[1], target.position[0]), target.radius, color="tab:green", alpha=0.6))
        ax.annotate(str(i + 1), (target.position[1], target.position[0]), ha="center", va="center", fontsize=10)
    st = m.start
    ax.add_patch(CirclePatch((st.east, st.north), r, color="tab:blue", alpha=0.7))
    ax.arrow(st.east, st.north, 0.6 * math.sin(st.yaw), 0.6 * math.cos(st.yaw), width=0.05, color="tab:blue")
    if m.boundary is not None:
        b = m.boundary
        pad = 0.5
        ax.set_xlim(b.east_min - pad, b.east_max + pad)
        ax.set_ylim(b.north_min - pad, b.north_max + pad)
    elif m.grid is None:
        ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"{m.name}: obstacles (grey), barrier zero sets (red dashed), start (blue), targets (green)")
    ax.title.set_fontsize(9)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
