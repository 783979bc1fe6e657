"""KLT tracking of marker corners through a rendered camera motion, against the true projections."""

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
from wmr_hil.vision.aruco import ArucoSettings, MarkerDetector
from wmr_hil.vision.klt import KltSettings, Tracker, track_points
from wmr_hil.vision.points import ImagePoints

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
TEXTURE = aruco_board_texture("DICT_4X4_50", [[0, 1, 2], [3, 4, 5]], marker_px=100, gap_px=50, texel_m=0.001)


def _motion(n_frames: int, seed: int = 0):
    """Frames and true pixels of a camera sliding 12 cm sideways and 20 cm closer, turning to keep the board."""
    w, h = TEXTURE.size_m
    centre = np.array([w / 2, h / 2, 0.0])
    rng = np.random.default_rng(seed)
    for k in range(n_frames):
        s = k / max(n_frames - 1, 1)
        cam = centre + np.array([-0.06 + 0.12 * s, 0.02, -0.85 + 0.2 * s])
        R, t = look_at(cam, centre + np.array([0.02 * s, 0.0, 0.0]))
        image = add_noise(warp_texture(TEXTURE, K, R, t, SIZE), 2.0, rng)
        yield image, project_board_points(TEXTURE.points, K, R, t)


def test_tracker_follows_the_corners_and_keeps_ids():
    detector = MarkerDetector(ArucoSettings())
    tracker = Tracker(detector.detect, KltSettings(detect_every=8))
    worst_tracked = 0.0
    outputs = []
    for image, truth in _motion(24):
        out = tracker.update(image)
        outputs.append(out.detected)
        assert out.points.ids == TEXTURE.ids
        err = np.linalg.norm(out.points.uv - truth, axis=1).max()
        if not out.detected:
            worst_tracked = max(worst_tracked, err)
    # detections at frames 0, 8, 16 only: tracking kept every point in between
    assert [k for k, d in enumerate(outputs) if d] == [0, 8, 16]
    assert tracker.detections == 3 and tracker.redetections == 0
    assert worst_tracked < 0.3  # measured ~0.1 px after 7 tracked frames


def test_lost_point_is_dropped_and_triggers_a_detection():
    frames = list(_motion(4))
    detector = MarkerDetector(ArucoSettings())
    tracker = Tracker(detector.detect, KltSettings(detect_every=100))
    assert tracker.update(frames[0][0]).detected
    occluded = frames[1][0].copy()
    u, v = frames[1][1][0]  # hide marker 0's top-left corner under a textured occluder
    rng = np.random.default_rng(1)
    occluded[int(v) - 12 : int(v) + 12, int(u) - 12 : int(u) + 12] = rng.integers(0, 256, (24, 24))
    kept = track_points(frames[0][0], occluded, tracker._points, tracker.settings)
    assert 0 not in kept.ids and len(kept) >= len(TEXTURE.ids) - 4
    out = tracker.update(occluded)
    assert out.detected  # a lost point makes the tracker detect at once
    assert (tracker.detections, tracker.redetections) == (2, 1)
    out = tracker.update(frames[2][0])
    assert not out.detected and out.points.ids == tracker._points.ids
    tracker.reset()  # a gap in the frames: the next one is detected, off the schedule
    assert tracker.update(frames[3][0]).detected
    assert (tracker.detections, tracker.redetections) == (3, 2)


def test_nothing_to_track_and_settings_checks():
    image = next(_motion(1))[0]
    assert len(track_points(image, image, ImagePoints.empty(), KltSettings())) == 0
    for bad in ({"detect_every": 0}, {"win_size": 20}, {"min_kept_fraction": 1.5}, {"fb_max_px": 0.0}):
        with pytest.raises(ConfigError):
            KltSettings(**bad)
