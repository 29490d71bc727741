"""Occupancy-grid barriers (issue 13): the distance field, its B-spline's derivatives, the
map_server reader and its errors, and agreement with the analytic barriers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.errors import MapError
from companion.gridmaps import load_grid_map, rasterise, save_grid_map
from companion.maps import load_map
from companion.occupancy import DistanceField, signed_distance


def test_signed_distance_crosses_zero_on_the_cell_boundary() -> None:
    occ = np.zeros((1, 10), dtype=bool)
    occ[0, :3] = True  # cells 0-2 occupied: the boundary is at 3 cells
    d = signed_distance(occ, 0.1)
    np.testing.assert_allclose(d[0], (np.arange(10) + 0.5 - 3.0) * 0.1, atol=1e-12)


def test_a_straight_wall_is_reproduced_exactly_and_flat() -> None:
    occ = np.zeros((100, 40), dtype=bool)
    occ[:, :10] = True  # a wall west of east = 10 cells (the grid's other edges are far)
    field = DistanceField.from_occupancy(occ, 0.05, 0.0, 0.0)
    # the wall's face is at east = 10 cells - half a cell from cell 0's centre
    for north in (2.0, 2.4, 2.8):
        for east in (0.6, 0.9, 1.1):
            b, gx, gy, hxx, hxy, hyy = field.barrier(north, east, 0.25)
            assert b == pytest.approx(east - (0.5 - 0.025) - 0.25, abs=1e-9)
            assert (gx, gy) == pytest.approx((0.0, 1.0), abs=1e-9)
            assert max(abs(hxx), abs(hxy), abs(hyy)) < 1e-7


def test_gradient_and_hessian_are_the_splines_own() -> None:
    rng = np.random.default_rng(3)
    occ = rng.random((30, 30)) < 0.1
    occ[10:20, 10:20] = False
    field = DistanceField.from_occupancy(occ, 0.1, 0.0, 0.0)
    h = 1e-6
    for _ in range(50):
        x, y = rng.uniform(0.5, 2.5, 2)
        _, gx, gy, hxx, hxy, hyy = field.barrier(x, y, 0.2)
        bx = (field.barrier(x + h, y, 0.2)[0] - field.barrier(x - h, y, 0.2)[0]) / (2 * h)
        by = (field.barrier(x, y + h, 0.2)[0] - field.barrier(x, y - h, 0.2)[0]) / (2 * h)
        assert (gx, gy) == pytest.approx((bx, by), abs=1e-5)
        gxp = field.barrier(x + h, y, 0.2)
        gxm = field.barrier(x - h, y, 0.2)
        assert hxx == pytest.approx((gxp[1] - gxm[1]) / (2 * h), abs=1e-3)
        assert hxy == pytest.approx((gxp[2] - gxm[2]) / (2 * h), abs=1e-3)
        gyp = field.barrier(x, y + h, 0.2)
        gym = field.barrier(x, y - h, 0.2)
        assert hyy == pytest.approx((gyp[2] - gym[2]) / (2 * h), abs=1e-3)


def test_curvature_is_continuous_across_cells() -> None:
    """C2: the Hessian does not jump where the spline moves to the next cell."""
    occ = np.zeros((20, 20), dtype=bool)
    occ[8:12, 8:12] = True
    field = DistanceField.from_occupancy(occ, 0.1, 0.0, 0.0)
    for k in range(3, 15):
        edge = k * 0.1
        below = field.barrier(edge - 1e-9, 0.43, 0.0)
        above = field.barrier(edge + 1e-9, 0.43, 0.0)
        np.testing.assert_allclose(below, above, atol=1e-6)


@pytest.fixture(scope="module")
def hallway_grid(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    m = load_map("paper_hallway")
    image, origin = rasterise(m, 0.05)
    path = tmp_path_factory.mktemp("grid") / "paper_hallway_grid.yaml"
    save_grid_map(path, image, 0.05, origin)
    return path, m


def test_the_rasterised_hallway_agrees_with_the_analytic_barriers_within_a_cell(hallway_grid) -> None:
    path, m = hallway_grid
    field = load_grid_map(path).distance_field()
    from companion.geometry import MapGeometry

    geometry = MapGeometry.from_map(m)
    rng = np.random.default_rng(0)
    worst, checked = 0.0, 0
    b = m.boundary
    assert b is not None
    while checked < 2000:
        p = rng.uniform((b.north_min, b.east_min), (b.north_max, b.east_max))
        hit = geometry.nearest(p)
        if not 0.05 <= hit.distance <= 2.0 or _near_a_corner(m, p, 0.3):
            continue
        worst = max(worst, abs(field.distance(*p) - hit.distance))
        checked += 1
    print(f"grid vs analytic distance over {checked} points: worst {worst * 1e3:.1f} mm")
    assert worst <= 0.05  # one 5 cm cell


def _near_a_corner(m, p: np.ndarray, within: float) -> bool:  # type: ignore[no-untyped-def]
    for r in m.rectangles:
        c, s = math.cos(r.yaw), math.sin(r.yaw)
        for sx in (-1, 1):
            for sy in (-1, 1):
                lx, ly = sx * r.size[0] / 2, sy * r.size[1] / 2
                corner = np.array(r.center) + np.array((c * lx - s * ly, s * lx + c * ly))
                if np.hypot(*(p - corner)) < within:
                    return True
    return False


def test_a_grid_map_loads_from_toml_and_the_filter_uses_it(hallway_grid, tmp_path: Path) -> None:
    path, m = hallway_grid
    toml = tmp_path / "grid_hallway.toml"
    toml.write_text(
        f'name = "grid_hallway"\naltitude_m = {m.altitude_m}\nvehicle_radius_m = {m.vehicle_radius_m}\n'
        f'[grid]\nyaml = "{path}"\n[start]\nnorth = {m.start.north}\neast = {m.start.east}\n'
        + "".join(
            f"[[targets]]\nposition = [{t.position[0]}, {t.position[1]}]\nradius = {t.radius}\n" for t in m.targets
        )
    )
    grid_map = load_map(toml)
    from companion.cbf import CBFFilter

    f = CBFFilter(grid_map)
    assert f.names[-1].startswith("grid:")
    # flying fast at the east wall of the first corridor: the filter brakes
    res = f.solve(np.array([1.0, 1.7]), np.array([0.0, 1.5]), np.array([0.0, 5.0]))
    assert res.u[1] < 0.0


@pytest.mark.parametrize(
    ("text", "field"),
    [("image: x.pgm\nresolution: 0.05\n", "origin"),
     ("image: x.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "resolution"),
     ("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0.5]\n", "origin"),
     ("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fuzzy\n", "mode"),
     ("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\ncolour: 1\n", "colour"),
     ("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "image"),
     ("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nfree_thresh: 0.9\n", "free_thresh")],
)  # fmt: skip
def test_a_malformed_grid_map_names_the_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    from PIL import Image

    Image.fromarray(np.full((4, 4), 254, dtype=np.uint8), mode="L").save(tmp_path / "x.pgm")
    yaml_path = tmp_path / "m.yaml"
    yaml_path.write_text(text)
    with pytest.raises(MapError) as err:
        load_grid_map(yaml_path)
    assert err.value.field == field and str(yaml_path) in str(err.value), str(err.value)


def test_an_image_that_is_not_one_is_named(tmp_path: Path) -> None:
    (tmp_path / "x.pgm").write_text("not an image")
    yaml_path = tmp_path / "m.yaml"
    yaml_path.write_text("image: x.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(MapError, match=r"x\.pgm: not a readable PGM/PNG image"):
        load_grid_map(yaml_path)


def test_pixels_map_to_north_and_east_as_map_server_means(tmp_path: Path) -> None:
    """Row 0 of the image is the north edge; x is east, y is north; negate flips."""
    from PIL import Image

    img = np.full((4, 6), 254, dtype=np.uint8)
    img[0, 5] = 0  # top-right pixel: the north-east corner
    Image.fromarray(img, mode="L").save(tmp_path / "x.png")
    yaml_path = tmp_path / "m.yaml"
    yaml_path.write_text("image: x.png\nresolution: 1.0\norigin: [10.0, 20.0, 0.0]\n")
    g = load_grid_map(yaml_path)
    assert g.occupied.shape == (4, 6) and g.occupied[3, 5] and g.occupied.sum() == 1
    assert (g.origin_n, g.origin_e) == (20.5, 10.5)  # lower-left pixel's centre: north 20.5, east 10.5
    assert (g.free_cells, g.occupied_cells, g.unknown_cells) == (23, 1, 0)
    yaml_path.write_text("image: x.png\nresolution: 1.0\norigin: [10.0, 20.0, 0.0]\nnegate: 1\n")
    assert load_grid_map(yaml_path).occupied.sum() == 23
