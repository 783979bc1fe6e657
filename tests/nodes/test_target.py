"""wmr-hil target: the SVG page is the board at 1:1, and a rendered photo of it checks against the board file."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
from wmr_hil.sim_backends.planar_textures import board_texture, look_at, warp_texture

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.nodes import target
from wmr_hil.vision.board import Board, load_board

K = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
SVG = "{http://www.w3.org/2000/svg}"


def _config(tmp_path: Path) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text("[camera]\nfx = 600.0\nfy = 600.0\ncx = 320.0\ncy = 240.0\nwidth = 640\nheight = 480\n")
    return path


def _photo(board: Board, path: Path, stretch_y: float = 1.0) -> None:
    """A 640x480 photo of the printed board 1.1 m away, seen from the right and above."""
    tex = board_texture(board, 0.00025)
    if stretch_y != 1.0:  # a print scaled in y only (a printer's fit-to-page of another aspect)
        h = round(tex.image.shape[0] * stretch_y)
        tex = type(tex)(cv2.resize(tex.image, (tex.image.shape[1], h)), tex.texel_m, tex.ids, tex.points)
    w, h = tex.size_m
    R, t = look_at([w / 2 + 0.25, h / 2 - 0.15, -1.1], [w / 2, h / 2, 0.0])
    cv2.imwrite(str(path), warp_texture(tex, K.K, R, t, (640, 480), background=90))


def _write(tmp_path: Path, kind: str) -> tuple[Path, Path]:
    svg, board = tmp_path / f"{kind}.svg", tmp_path / f"{kind}.board.toml"
    assert target.main(["--kind", kind, "--out", str(svg)]) == 0
    return svg, board


@pytest.mark.parametrize("kind", ["dots", "aruco", "apriltag"])
def test_a_written_target_photographed_checks_against_its_board(tmp_path: Path, kind: str, capsys) -> None:
    _, board_path = _write(tmp_path, kind)
    board = load_board(board_path)
    photo = tmp_path / "photo.png"
    _photo(board, photo)
    status = target.main(["--check", str(photo), "--board", str(board_path), "--config", str(_config(tmp_path))])
    out = capsys.readouterr().out
    assert status == 0, out
    n = len(board.point_ids)
    assert f"ids found: {n} of {n}" in out
    assert "print OK" in out


def test_the_svg_is_the_board_at_true_scale(tmp_path: Path) -> None:
    svg, board_path = _write(tmp_path, "dots")
    board = load_board(board_path)
    root = ET.parse(svg).getroot()
    assert root.get("width", "").endswith("mm")
    group = root.find(f"{SVG}g[@id='board']")
    left = float(group.get("data-left-mm"))
    x0, y0, _, _ = board.ink_extent()
    circles = group.findall(f"{SVG}circle")
    assert len(circles) == len(board.points)
    for c, (x, y) in zip(circles, board.points, strict=True):
        # 1 user unit = 1 mm, the page's top-left at the ink's top-left less the margin
        assert float(c.get("cx")) == pytest.approx(left + (x - x0 + board.margin) * 1000, abs=1e-3)
        assert float(c.get("cy")) == pytest.approx((y - y0 + board.margin) * 1000, abs=1e-3)
        assert float(c.get("r")) == pytest.approx(board.dot_radius * 1000, abs=1e-3)
    bar = root.find(f"{SVG}g[@id='scale-bar']")
    line = bar.find(f"{SVG}line")
    assert float(line.get("x2")) - float(line.get("x1")) == pytest.approx(100.0)


def test_marker_cells_are_the_dictionary_bits(tmp_path: Path) -> None:
    """Rasterizing the SVG's rects at one cell per pixel gives cv2.aruco's own marker image."""
    svg, board_path = _write(tmp_path, "aruco")
    board = load_board(board_path)
    root = ET.parse(svg).getroot()
    left = float(root.find(f"{SVG}g[@id='board']").get("data-left-mm"))
    marker = root.find(f".//{SVG}g[@id='marker2']")
    n = 6  # DICT_4X4: 4 bits and the border
    cell = board.marker_size * 1000 / n
    cx, cy = board.points[2]
    x0, y0, _, _ = board.ink_extent()
    mx = left + (cx - board.marker_size / 2 - x0 + board.margin) * 1000
    my = (cy - board.marker_size / 2 - y0 + board.margin) * 1000
    bits = np.full((n, n), 255, np.uint8)
    for r in marker.findall(f"{SVG}rect"):
        row = round((float(r.get("y")) - my) / cell)
        c0 = round((float(r.get("x")) - mx) / cell)
        bits[row, c0 : c0 + round(float(r.get("width")) / cell)] = 0
    dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    assert (bits == cv2.aruco.generateImageMarker(dic, 2, n, borderBits=1)).all()


def test_a_stretched_print_or_a_hidden_dot_fails_the_check(tmp_path: Path, capsys) -> None:
    _, board_path = _write(tmp_path, "aruco")
    board = load_board(board_path)
    photo = tmp_path / "photo.png"
    _photo(board, photo, stretch_y=1.04)
    config = str(_config(tmp_path))
    assert target.main(["--check", str(photo), "--board", str(board_path), "--config", config]) == 1
    out = capsys.readouterr().out
    aspect = float(out.split("print aspect (height/width scale): ")[1].split()[0])
    assert aspect == pytest.approx(1.04, abs=0.005)
    _, dots_path = _write(tmp_path, "dots")
    dots = load_board(dots_path)
    hidden = Board("dots", dots.points[:4], dot_radius=dots.dot_radius, margin=dots.margin)
    _photo(hidden, photo)  # the fifth dot not printed
    assert target.main(["--check", str(photo), "--board", str(dots_path), "--config", config]) == 1
    assert "ids found: 0 of 5" in capsys.readouterr().out


def test_check_needs_a_board(tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as exc:
        target.main(["--check", str(tmp_path / "x.png")])
    assert exc.value.code == 2


def test_a_scenario_places_a_board_file(tmp_path: Path) -> None:
    """[target] board = FILE, distance, centre: the board's points in F* and its [grabber] keys, for the
    scenario loader and every verb's --config alike; teach --from-scenario then sees the board's ids."""
    from wmr_hil.closed_loop.scenario import load_scenario
    from wmr_hil.config import load_toml
    from wmr_hil.nodes.teach import main as teach
    from wmr_hil.teach import load_teach
    from wmr_hil.vision.board import board_facing

    _, board_path = _write(tmp_path, "aruco")
    board = load_board(board_path)
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(f'[target]\nboard = "{board_path.name}"\ndistance = 1.5\ncentre = [0.1, 0.3]\n')
    expected = board_facing(board, 1.5, (0.1, 0.3))
    np.testing.assert_allclose(load_scenario(scenario).target_points, expected)
    data = load_toml(scenario)
    assert data["grabber"]["target"] == "aruco" and data["grabber"]["marker_ids"] == [0, 1, 2, 3]
    out = tmp_path / "teach.json"
    assert teach(["--from-scenario", str(scenario), "--out", str(out)]) == 0
    assert load_teach(out).ids == board.point_ids
    scenario.write_text(f'[target]\nboard = "{board_path.name}"\npoints = [[1, 0, 0]]\n')
    with pytest.raises(ConfigError, match=r"\[target\] with a board takes"):
        load_toml(scenario)
