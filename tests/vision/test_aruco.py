"""ArUco / AprilTag corners on rendered boards against the exact projections of the printed corners."""

from __future__ import annotations

import numpy as np
import pytest
from wmr_hil.sim_backends.planar_textures import (
    add_noise,
    aruco_board_texture,
    look_at,
    project_board_points,
    warp_texture,
)

from wmr_hil.errors import ConfigError
from wmr_hil.vision.aruco import ArucoSettings, MarkerDetector, corner_point_ids

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def _views(dictionary: str, n_views: int, noise: float, blur: float, seed: int = 0):
    """(image, texture, true pixels) for oblique views of a 3 x 2 board of 10 cm markers from 0.5-0.9 m."""
    tex = aruco_board_texture(dictionary, [[0, 1, 2], [3, 4, 5]], marker_px=100, gap_px=50, texel_m=0.001)
    w, h = tex.size_m
    centre = np.array([w / 2, h / 2, 0.0])
    rng = np.random.default_rng(seed)
    for _ in range(n_views):
        cam = centre + np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1), -rng.uniform(0.5, 0.9)])
        R, t = look_at(cam, centre)
        image = add_noise(warp_texture(tex, K, R, t, SIZE), noise, rng, blur_sigma=blur)
        yield image, tex, project_board_points(tex.points, K, R, t)


def _errors(dictionary: str, refine: str, noise: float, blur: float) -> np.ndarray:
    detector = MarkerDetector(ArucoSettings(dictionary=dictionary, refine=refine))
    errors = []
    for image, tex, truth in _views(dictionary, 4, noise, blur):
        points = detector.detect(image)
        assert points.ids == tex.ids  # all 6 markers, sorted by point id
        errors.append(np.linalg.norm(points.uv - truth, axis=1))
    return np.concatenate(errors)


@pytest.mark.parametrize("dictionary", ["DICT_4X4_50", "DICT_APRILTAG_36h11"])
@pytest.mark.parametrize(
    ("noise", "blur", "rms_max", "max_max"),
    [
        # measured (both dictionaries): rms 0.004 / 0.021 / 0.014 / 0.033 px, max 0.017 / 0.066 / 0.032 / 0.079
        (0.0, 0.0, 0.02, 0.05),
        (3.0, 0.0, 0.05, 0.15),
        (0.0, 1.0, 0.04, 0.08),
        (3.0, 1.0, 0.07, 0.2),
    ],
)
def test_corners_are_subpixel_accurate(dictionary: str, noise: float, blur: float, rms_max: float, max_max: float):
    e = _errors(dictionary, "edges", noise, blur)
    assert np.sqrt(np.mean(e**2)) < rms_max
    assert e.max() < max_max


def test_edge_refinement_beats_opencv_subpix():
    # cornerSubPix at an L-shaped corner is pulled into the marker: ~0.16 px rms here, 0.28 with blur.
    edges = _errors("DICT_4X4_50", "edges", 0.0, 1.0)
    subpix = _errors("DICT_4X4_50", "subpix", 0.0, 1.0)
    assert np.sqrt(np.mean(edges**2)) < 0.25 * np.sqrt(np.mean(subpix**2))


def test_unwanted_markers_are_ignored_and_ids_follow_the_corner_rule():
    image, tex, truth = next(_views("DICT_4X4_50", 1, 0.0, 0.0))
    points = MarkerDetector(ArucoSettings(marker_ids=(4, 1))).detect(image)
    assert points.ids == (4, 5, 6, 7, 16, 17, 18, 19)
    assert tuple(corner_point_ids(np.array([1, 4]))) == points.ids
    found, _ = points.lookup(tex.ids)
    np.testing.assert_allclose(points.uv, truth[np.isin(tex.ids, points.ids)], atol=0.05)
    assert found.sum() == 8


def test_wrong_dictionary_finds_nothing_and_bad_names_are_refused():
    image, _, _ = next(_views("DICT_APRILTAG_36h11", 1, 0.0, 0.0))
    assert len(MarkerDetector(ArucoSettings(dictionary="DICT_6X6_50")).detect(image)) == 0
    assert len(MarkerDetector(ArucoSettings()).detect(np.full((480, 640), 200, np.uint8))) == 0
    with pytest.raises(ConfigError, match="DICT_"):
        ArucoSettings(dictionary="DICT_NOPE")
    with pytest.raises(ConfigError, match="refine"):
        ArucoSettings(refine="magic")


def test_small_markers_are_refined_where_opencv_leaves_a_corner_off() -> None:
    """29 px markers (64 mm at 1.33 m), noise 1.5 grey levels: OpenCV's own corner is sometimes 1-2 px
    off on the pixel grid; the edge fit moves it back (a corner's std over 30 frames was 0.57 px)."""
    from wmr_hil.sim_backends.board_renderer import MarkerBoardRenderer
    from wmr_hil.sim_backends.planar_textures import add_noise

    from wmr_hil.geometry.camera import Intrinsics
    from wmr_hil.kinematics.unicycle import Pose2D
    from wmr_hil.vision.aruco import ArucoSettings, MarkerDetector
    from wmr_hil.vision.board import board_facing, default_board

    board = default_board("aruco")
    k = Intrinsics(610.0, 610.0, 318.0, 243.0, 640, 480)
    renderer = MarkerBoardRenderer(k, board_facing(board, 1.3, (0.06, 0.2)), "DICT_4X4_50", (0, 1, 2, 3), board.margin)
    clean = renderer.render(Pose2D(0.0, 0.0, 0.0))
    rng = np.random.default_rng(7)
    detector = MarkerDetector(ArucoSettings("DICT_4X4_50", (0, 1, 2, 3)))
    uv = np.array([detector.detect(add_noise(clean, 1.5, rng, blur_sigma=0.6)).uv for _ in range(30)])
    assert uv.shape == (30, 16, 2)
    assert np.linalg.norm(uv.std(axis=0), axis=1).max() < 0.1
