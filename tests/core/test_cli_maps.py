"""``haptic-cbf maps``: check exits 0 on good maps and 2 with the named error; show draws."""

from __future__ import annotations

from pathlib import Path

from companion.cli import main


def test_maps_check_good_and_bad(tmp_path: Path, capsys) -> None:
    assert main(["maps", "check", "paper_hallway", "pillar_room"]) == 0
    assert "paper_hallway.toml: ok" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("altitude_m = 1.5\nvehicle_radius_m = 0.25\n[start]\nnorth = 0\neast = 0\nwheels = 4\n")
    assert main(["maps", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: start.wheels: unknown key" in err


def test_maps_show_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "hallway.png"
    assert main(["maps", "show", "paper_hallway", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_maps_list_names_the_shipped_maps(capsys) -> None:
    assert main(["maps", "list"]) == 0
    out = capsys.readouterr().out
    assert "paper_hallway" in out and "scatter_10k" in out
