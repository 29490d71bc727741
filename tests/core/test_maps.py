"""Map loader: shipped maps load; every malformed example names its file, entry and field."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from companion.errors import MapError
from companion.maps import available_maps, load_map, scatter_map

GOOD = """
altitude_m = 1.5
vehicle_radius_m = 0.25
[boundary]
north_min = 0.0
north_max = 10.0
east_min = 0.0
east_max = 10.0
[[rectangles]]
center = [5.0, 5.0]
size = [2.0, 1.0]
yaw_deg = 15.0
[[circles]]
center = [2.0, 8.0]
radius = 0.3
[start]
north = 1.0
east = 1.0
yaw_deg = 0.0
[[targets]]
position = [9.0, 9.0]
radius = 0.3
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "case.toml"
    path.write_text(text)
    return path


def test_shipped_maps_load() -> None:
    names = available_maps()
    assert {"paper_hallway", "pillar_room", "scatter_10k"} <= set(names)
    hallway = load_map("paper_hallway")
    assert len(hallway.rectangles) == 3
    assert len(hallway.targets) == 5
    assert hallway.vehicle_radius_m == 0.25
    assert len(hallway.all_walls()) == 4
    assert hallway.start.yaw == 0.0
    assert load_map("scatter_10k").obstacle_count == 10000


def test_paper_hallway_is_two_metres_wide() -> None:
    m = load_map("paper_hallway")
    # the middle of each lane is 1 m from both of its walls
    for point in ((5.0, 1.0), (9.0, 5.0), (5.0, 9.0), (1.0, 5.0), (5.0, 3.5)):
        assert m.clearance(point) == pytest.approx(1.0)


def test_good_file_loads_by_path(tmp_path: Path) -> None:
    m = load_map(write(tmp_path, GOOD))
    assert m.name == "case"
    assert m.rectangles[0].yaw == pytest.approx(math.radians(15.0))


@pytest.mark.parametrize(
    ("change", "entry", "field", "words"),
    [
        (("size = [2.0, 1.0]", "size = [-2.0, 1.0]"), "rectangles[0]", "size", "positive"),
        (("radius = 0.3\n[start]", "radius = 0.0\n[start]"), "circles[0]", "radius", "> 0"),
        (("position = [9.0, 9.0]", "position = [5.0, 5.0]"), "targets[0]", "position", "cannot be reached"),
        (("north = 1.0\neast = 1.0", "north = 5.0\neast = 5.2"), "start", "north", "collision"),
        (("yaw_deg = 15.0", "yaw_deg = 15.0\ncolour = 'red'"), "rectangles[0]", "colour", "unknown key"),
        (("altitude_m = 1.5", "altitude = 1.5"), "", "altitude", "unknown key"),
        (("vehicle_radius_m = 0.25", "vehicle_radius_m = 'big'"), "", "vehicle_radius_m", "number"),
        (("center = [2.0, 8.0]", "center = [2.0]"), "circles[0]", "center", "two numbers"),
        (("east_max = 10.0", "east_max = 0.2"), "boundary", "east_max", "wider"),
        (("north = 1.0\neast = 1.0", "north = -3.0\neast = 1.0"), "start", "north", "collision"),
        (("center = [5.0, 5.0]", "center = [5.0, nan]"), "rectangles[0]", "center", "finite"),
    ],
)
def test_malformed_maps_name_the_entry_and_field(
    tmp_path: Path, change: tuple[str, str], entry: str, field: str, words: str
) -> None:
    assert change[0] in GOOD
    path = write(tmp_path, GOOD.replace(change[0], change[1], 1))
    with pytest.raises(MapError) as info:
        load_map(path)
    err = info.value
    assert err.source == str(path)
    assert err.entry == entry
    assert err.field == field
    assert words in str(err)
    assert str(path) in str(err)


def test_missing_start_and_targets_and_bad_toml(tmp_path: Path) -> None:
    no_start = GOOD.split("[start]")[0] + "[[targets]]\nposition = [9.0, 9.0]\nradius = 0.3\n"
    with pytest.raises(MapError, match="start: required table"):
        load_map(write(tmp_path, no_start))
    no_targets = GOOD.split("[[targets]]")[0]
    with pytest.raises(MapError, match="at least one"):
        load_map(write(tmp_path, no_targets))
    with pytest.raises(MapError, match="not valid TOML"):
        load_map(write(tmp_path, "altitude_m = = 3"))
    with pytest.raises(MapError, match="no shipped map"):
        load_map("no_such_map")
    with pytest.raises(MapError, match="no such map file"):
        load_map(tmp_path / "missing.toml")


def test_generator_is_deterministic_and_keeps_start_clear() -> None:
    a = scatter_map(200, seed=3)
    b = scatter_map(200, seed=3)
    c = scatter_map(200, seed=4)
    assert a.rectangles == b.rectangles and a.circles == b.circles
    assert a.rectangles != c.rectangles
    assert a.obstacle_count == 200
    assert a.clearance(a.start.position) >= 1.0 + a.vehicle_radius_m
