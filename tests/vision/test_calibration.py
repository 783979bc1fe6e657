"""Calibration recovering known intrinsics from rendered chessboard / ChArUco views and projected points."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from wmr_hil.sim_backends.planar_textures import (
    add_noise,
    charuco_board_texture,
    chessboard_texture,
    look_at,
    warp_texture,
)

from wmr_hil.config import intrinsics_from_config, load_toml
from wmr_hil.nodes.calibrate import main, replace_camera_table
from wmr_hil.vision.calibration import BoardSpec, CalibrationError, View, calibrate, find_corners

K = np.array([[610.0, 0.0, 331.0], [0.0, 604.0, 236.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def _poses(n: int, centre: np.ndarray, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        cam = centre + np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), -rng.uniform(0.35, 0.6)])
        yield look_at(cam, centre + np.r_[rng.uniform(-0.04, 0.04, 2), 0.0], down=(rng.uniform(-0.3, 0.3), 1, 0))


def _rendered(texture, n: int, noise: float = 1.0):
    w, h = texture.size_m
    rng = np.random.default_rng(1)
    return [
        add_noise(warp_texture(texture, K, R, t, SIZE), noise, rng) for R, t in _poses(n, np.array([w / 2, h / 2, 0.0]))
    ]


def _check(result, tol: float = 0.01):
    i = result.intrinsics
    assert abs(i.fx / K[0, 0] - 1) < tol and abs(i.fy / K[1, 1] - 1) < tol
    assert abs(i.cx - K[0, 2]) < tol * K[0, 0] and abs(i.cy - K[1, 2]) < tol * K[1, 1]


def test_chessboard_views_recover_the_intrinsics():
    tex = chessboard_texture(9, 7, square_px=25, margin_px=25, texel_m=0.001)  # 2.5 cm squares
    board = BoardSpec("chessboard", 9, 7, 0.025)
    views = [v for img in _rendered(tex, 12) if (v := find_corners(img, board)) is not None]
    assert len(views) >= 10
    result = calibrate(views, SIZE, min_views=8)
    _check(result)  # measured: fx, fy +0.43 %, cx +1.2 px, cy -0.5 px, rms 0.09 px
    assert result.rms_px < 0.2
    assert np.abs(result.intrinsics.dist[:4]).max() < 0.02  # k3 (0.06 here) is weakly determined
    fixed = calibrate(views, SIZE, min_views=8, fix_k3=True)
    _check(fixed)


def test_charuco_views_recover_the_intrinsics():
    tex = charuco_board_texture(7, 5, square_px=40, marker_px=30, margin_px=20, texel_m=0.001)
    board = BoardSpec("charuco", 7, 5, 0.04, 0.03, "DICT_4X4_50")
    views = [v for img in _rendered(tex, 10) if (v := find_corners(img, board)) is not None]
    assert len(views) >= 8
    _check(calibrate(views, SIZE, min_views=8))


def test_distortion_is_recovered_from_projected_points():
    board = BoardSpec("chessboard", 10, 8, 0.03)
    obj = board.object_points()
    dist = np.array([-0.12, 0.03, 0.001, -0.0005, 0.0])
    rng = np.random.default_rng(3)
    views = []
    for R, t in _poses(15, obj.mean(axis=0), seed=4):
        uv, _ = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K, dist)
        views.append(View(obj, uv.reshape(-1, 2) + rng.normal(0, 0.05, (len(obj), 2))))
    result = calibrate(views, SIZE, fix_k3=True)
    _check(result, 0.005)
    np.testing.assert_allclose(result.intrinsics.dist[:4], dist[:4], atol=0.01)


def test_too_few_views_and_bad_fits_are_refused():
    board = BoardSpec("chessboard", 10, 8, 0.03)
    obj = board.object_points()
    views = []
    rng = np.random.default_rng(5)
    for R, t in _poses(10, obj.mean(axis=0)):
        uv, _ = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K, None)
        views.append(View(obj, uv.reshape(-1, 2) + rng.normal(0, 3.0, (len(obj), 2))))
    with pytest.raises(CalibrationError, match="3 views with the board found, at least 8"):
        calibrate(views[:3], SIZE)
    with pytest.raises(CalibrationError, match="RMS reprojection error"):
        calibrate(views, SIZE, max_rms_px=1.0)


def test_camera_table_is_replaced_keeping_the_rest():
    text = (
        '# robot\n[robot]\nname = "r2"  # kept\n\n[camera]  # pinhole\nfx = 1.0\nbackend = "v4l2"\n\n'
        '[zenoh]\nmode = "client"\n'
    )
    out = replace_camera_table(text, {"fx": 600.5, "dist": [0.1, 0.0, 0.0, 0.0, 0.0]})
    assert out.startswith('# robot\n[robot]\nname = "r2"  # kept\n\n[camera]  # pinhole\n')
    assert out.endswith('\n\n[zenoh]\nmode = "client"\n')
    assert "fx = 600.5" in out and 'backend = "v4l2"' in out and "fx = 1.0" not in out
    assert replace_camera_table("", {"fx": 2.0}) == "[camera]\nfx = 2.0\n"
    assert replace_camera_table('[robot]\nname = "a"\n', {"fx": 2.0}) == '[robot]\nname = "a"\n\n[camera]\nfx = 2.0\n'


def test_the_camera_tables_comments_are_kept():
    """Each value is replaced on its line: the table's comment lines and each line's comment stay."""
    text = "[camera]\n# calibrated 2026-12-01\nfx = 1.0   # px\ndist = []  # k1 k2 p1 p2\n\n[grabber]\nfps = 30.0\n"
    out = replace_camera_table(text, {"fx": 600.5, "dist": [0.1, 0.0, 0.0, 0.0, 0.0], "width": 640})
    assert out == (
        "[camera]\n# calibrated 2026-12-01\nfx = 600.5   # px\ndist = [0.1, 0.0, 0.0, 0.0, 0.0]  # k1 k2 p1 p2\n"
        "width = 640\n\n[grabber]\nfps = 30.0\n"
    )


def test_calibrate_command_writes_the_camera_table(tmp_path: Path, capsys):
    tex = chessboard_texture(9, 7, square_px=25, margin_px=25, texel_m=0.001)
    for k, img in enumerate(_rendered(tex, 10)):
        cv2.imwrite(str(tmp_path / f"view{k:02d}.png"), img)
    config = tmp_path / "robot.toml"
    config.write_text('[robot]\nname = "r9"\n\n[camera]\nfx = 1.0\nfy = 1.0\n')
    args = ["--images", str(tmp_path / "*.png"), "--cols", "9", "--rows", "7", "--square", "0.025"]
    assert main([*args, "--config", str(config)]) == 0
    assert "RMS reprojection error" in capsys.readouterr().out
    data = load_toml(config)
    assert data["robot"] == {"name": "r9"}
    camera = intrinsics_from_config(data)
    assert abs(camera.fx / K[0, 0] - 1) < 0.01 and (camera.width, camera.height) == SIZE and len(camera.dist) == 5
    assert main([*args, "--min-views", "20"]) == 1
    assert "at least 20 are needed" in capsys.readouterr().err
    assert main(["--images", str(tmp_path / "none*.png")]) == 2
