"""Board files: layouts, their validation, naming dots with no prior pose, and the board's pose from an image."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from wmr_hil.sim_backends.planar_textures import board_texture, look_at, project_board_points, warp_texture

from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.vision.board import (
    Board,
    board_from_table,
    board_pose,
    board_toml,
    default_board,
    find_board_points,
    identify_dots,
    load_board,
)
from wmr_hil.vision.dot_detection import detect_dots

K = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)


def _view(board: Board, eye, down=(0.0, 1.0, 0.0)):
    """A rendered view of the board's page and the true pixels of its points."""
    tex = board_texture(board, 0.00025)
    w, h = tex.size_m
    R, t = look_at(np.array([w / 2, h / 2, 0.0]) + eye, [w / 2, h / 2, 0.0], down=down)
    image = warp_texture(tex, K.K, R, t, (640, 480))
    return image, project_board_points(tex.points, K.K, R, t), R, t


@pytest.mark.parametrize("kind", ["dots", "aruco", "apriltag"])
def test_a_board_file_round_trips(tmp_path: Path, kind: str) -> None:
    board = default_board(kind, 0.3)
    path = tmp_path / "b.toml"
    path.write_text(board_toml(board, "a comment"))
    again = load_board(path)
    assert again.source == str(path)
    assert np.allclose(again.xy, board.xy, atol=1e-9) and again.point_ids == board.point_ids
    assert (again.kind, again.marker_dictionary, again.dot_radius) == (
        board.kind,
        board.marker_dictionary,
        board.dot_radius,
    )
    assert len(again.point_ids) == (5 if kind == "dots" else 16)


def test_bad_boards_are_refused_naming_the_key() -> None:
    with pytest.raises(ConfigError, match="unknown keys"):
        board_from_table({"kind": "dots", "points": [[0, 0]] * 4, "dot_radius": 0.01, "colour": "red"})
    with pytest.raises(ConfigError, match="collinear"):
        Board("dots", ((0, 0), (0.1, 0), (0.2, 0), (0.3, 0)), dot_radius=0.01)
    with pytest.raises(ConfigError, match="merge"):
        Board("dots", ((0, 0), (0.02, 0), (0, 0.2), (0.2, 0.2)), dot_radius=0.01)
    with pytest.raises(ConfigError, match="overlap"):
        Board("aruco", ((0, 0), (0.05, 0)), marker_ids=(0, 1), marker_size=0.08)
    with pytest.raises(ConfigError, match="one marker id per point"):
        Board("aruco", ((0, 0),), marker_ids=(0, 1), marker_size=0.08)


def test_dots_are_named_from_the_layout_in_any_view() -> None:
    board = default_board("dots")
    for eye, down in (([0.3, -0.1, -1.2], (0, 1, 0)), ([-0.2, 0.2, -0.8], (1, 1, 0)), ([0, 0, -1], (0, -1, 0))):
        image, truth, _, _ = _view(board, eye, down)  # the last one upside down
        found = identify_dots(board, detect_dots(image).uv)
        assert found.ids == board.point_ids
        assert np.abs(found.uv - truth).max() < 0.05


def test_a_symmetric_layout_is_read_upright_and_a_mirror_is_refused() -> None:
    square = Board("dots", ((0, 0), (0.1, 0), (0.1, 0.1), (0, 0.1)), dot_radius=0.01, margin=0.02)
    image, truth, _, _ = _view(square, [0.05, 0.0, -0.7], (0.2, 1, 0))  # rolled 11 deg
    found = identify_dots(square, detect_dots(image).uv)
    assert np.abs(found.uv - truth).max() < 0.05  # the four fits of a square: the upright one
    board = default_board("dots")
    image, _, _, _ = _view(board, [0.1, 0.0, -1.0])
    with pytest.raises(GeometryError, match="no view of the board"):
        identify_dots(board, detect_dots(image[:, ::-1].copy()).uv)  # the print seen from behind


def test_the_board_pose_from_its_image() -> None:
    board = default_board("aruco")
    image, _, R, _ = _view(board, [0.25, -0.15, -1.1])
    points = find_board_points(board, image)
    pose = board_pose(board, points.ids, points.uv, K)
    # the texture's origin is the page's corner; the board's is its layout's: compare directions and depth
    assert pose.rms_px < 0.05
    assert math.degrees(abs(pose.tilt - math.acos(abs(R[2, 2])))) < 0.2
    assert np.allclose(pose.R, R, atol=3e-3)
    with pytest.raises(GeometryError, match="needs 4"):
        board_pose(board, points.ids[:3], points.uv[:3], K)
