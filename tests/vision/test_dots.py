"""Dot detection, identification and tracking on rendered images, against the exact projections.

Reference: ``project_target`` (eq. 5 through the pinhole model). The detector's error against it
includes the projective bias of a disc's centroid (up to ~0.1 px here, see test_sim_camera.py).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from wmr_hil.sim_backends.board_renderer import DotBoardRenderer

from tests.sim_backends.scenes import POINTS, POINTS_9, RADIUS, SMALL, VGA
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.geometry.camera import inside_image
from wmr_hil.geometry.planar import (
    euclidean_homography,
    normalized_points,
    plane_from_points,
    points_in_current_frame,
    q_from_pose,
)
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact
from wmr_hil.vision.dot_blobs import DotDetectorSettings, dark_level
from wmr_hil.vision.dot_detection import detect_dots
from wmr_hil.vision.dot_identification import identify_dots, minimal_models
from wmr_hil.vision.dot_measurement import dots_near
from wmr_hil.vision.dot_tracking import DotTracker

GOAL = Pose2D(0.0, 0.0, 0.0)


def _poses(n: int, seed: int) -> list[Pose2D]:
    rng = np.random.default_rng(seed)
    return [Pose2D(rng.uniform(-1.2, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3)) for _ in range(n)]


def _degrade(img: np.ndarray, noise: float, blur: float, rng: np.random.Generator) -> np.ndarray:
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise:
        img = np.clip(np.rint(img + rng.normal(0.0, noise, img.shape)), 0, 255).astype(np.uint8)
    return img


@pytest.mark.parametrize("camera", [VGA, SMALL], ids=["640x480", "260x260"])
@pytest.mark.parametrize(("noise", "blur"), [(0.0, 0.0), (3.0, 0.0), (0.0, 1.0), (3.0, 1.0), (8.0, 1.5)])
def test_detected_centroids_against_true_projections(camera, noise, blur) -> None:
    rng = np.random.default_rng(1)
    renderer = DotBoardRenderer(camera, POINTS_9, RADIUS)
    errors = []
    for pose in _poses(12, seed=2):
        img = _degrade(renderer.render(pose), noise, blur, rng)
        dots = detect_dots(img)
        true = project_target(POINTS_9, pose, camera)
        expected = true.uv[true.visible & inside_image(true.uv, camera, margin=8)]
        for uv in expected:  # every dot well inside the image is found, near its projection
            d = np.linalg.norm(dots.uv - uv, axis=1)
            assert d.size and d.min() < 1.0, f"dot at {uv} not detected from {pose}"
            errors.append(dots.uv[np.argmin(d)] - uv)
    errors = np.array(errors)
    rms, worst = float(np.sqrt((errors**2).sum(axis=1).mean())), float(np.linalg.norm(errors, axis=1).max())
    print(
        f"\n{camera.width}x{camera.height} noise {noise} blur {blur}: {len(errors)} dots, "
        f"rms {rms:.4f} px, max {worst:.4f} px"
    )
    # measured: noise-free rms 0.02-0.03 / max 0.12 px; noise 3: rms 0.03-0.04; noise 8 + blur 1.5: rms < 0.1
    assert rms < (0.06 if noise == 0 else 0.15)
    assert worst < (0.2 if noise == 0 else 0.5)


def test_gates_drop_clipped_elongated_and_tiny_blobs() -> None:
    img = np.full((120, 160), 220, np.uint8)
    cv2.circle(img, (40, 40), 6, 20, -1)  # a dot
    cv2.circle(img, (0, 80), 8, 20, -1)  # clipped by the border
    cv2.line(img, (80, 20), (150, 30), 20, 3)  # a line
    img[100, 100] = 20  # a speck
    dots = detect_dots(img)
    assert len(dots) == 1
    assert np.allclose(dots.uv[0], (40.0, 40.0), atol=0.05)


def _reference_dots(img: np.ndarray, s: DotDetectorSettings) -> list[tuple[float, float, int, int]]:
    """The detection as the module docstring states it, one blob at a time with np.median: (u, v,
    area, side) per dot, in contour order (the reference for the batched centroids of detect_dots)."""
    h, w = img.shape
    level = dark_level(img, s)
    binary = np.where(img <= level, 255, 0).astype(np.uint8)
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    max_area = s.max_area_fraction * h * w
    found = []
    for contour, parent in zip(contours, hierarchy[0, :, 3] if contours else (), strict=True):
        x, y, bw, bh = cv2.boundingRect(contour)
        if parent >= 0 or bw * bh < s.min_area or bw * bh * s.min_fill > max_area:
            continue
        if max(bw, bh) > s.max_aspect * min(bw, bh) or min(x, y, w - x - bw, h - y - bh) < s.border:
            continue
        x0, y0 = max(x - s.pad, 0), max(y - s.pad, 0)
        x1, y1 = min(x + bw + s.pad, w), min(y + bh + s.pad, h)
        mine = np.zeros(binary.shape, np.uint8)
        cv2.drawContours(mine, [contour], 0, 255, thickness=cv2.FILLED)
        mine, dark = mine[y0:y1, x0:x1] > 0, binary[y0:y1, x0:x1] > 0
        area = int((mine & dark).sum())
        if area < s.min_area or area > max_area or area < s.min_fill * bw * bh:
            continue
        patch = img[y0:y1, x0:x1].astype(float)
        board = patch[~dark]
        b = float(np.median(board)) if board.size >= 8 else float(patch.max())
        sigma = 1.4826 * float(np.median(np.abs(board - b))) if board.size >= 8 else 0.0
        weights = np.maximum(float(np.float32(b - 3.0 * sigma)) - patch, 0.0)
        weights[dark & ~mine] = 0.0
        if weights.sum() > 0.0:
            yy, xx = np.mgrid[y0:y1, x0:x1]
            total = weights.sum()
            found.append(((weights * xx).sum() / total, (weights * yy).sum() / total, area, max(bw, bh)))
    return found


def _clutter(seed: int) -> np.ndarray:
    """Dots touching, overlapping, inside rings and holes, on a dark field (fewer than 8 board pixels
    around), odd and even board counts, blurred and noisy: every branch of the centroid weighting."""
    rng = np.random.default_rng(seed)
    img = np.full((160, 200), 220, np.uint8)
    img[:, 150:] = 15  # dark field: dots there see no board
    cv2.circle(img, (175, 80), 4, 240, -1)  # a bright disc on it, a dark dot inside
    cv2.circle(img, (175, 80), 1, 30, -1)
    for _ in range(25):
        c = (int(rng.integers(5, 145)), int(rng.integers(5, 155)))
        cv2.circle(img, c, int(rng.integers(2, 7)), int(rng.integers(0, 90)), -1)
    cv2.circle(img, (60, 60), 9, 30, 2)  # a ring with a dot in its hole
    cv2.circle(img, (60, 60), 3, 30, -1)
    img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.2)))
    return np.clip(np.rint(img + rng.normal(0.0, 4.0, img.shape)), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("camera", [VGA, SMALL], ids=["640x480", "260x260"])
def test_batched_centroids_are_the_one_blob_at_a_time_reference(camera) -> None:
    """detect_dots weighs every blob in one stacked array; the reference, one blob at a time (np.median,
    a full-image mask per blob drawn from every boundary pixel, CHAIN_APPROX_NONE, where detect_dots
    traces CHAIN_APPROX_SIMPLE), gives the same dots, areas, sides and centroids (to rounding)."""
    images = _approach(camera, 6, 3.0, 0.8, seed=11) + [_clutter(seed) for seed in range(6)]
    settings = [
        DotDetectorSettings(),
        DotDetectorSettings(threshold=100, pad=3, min_fill=0.2),
        DotDetectorSettings(pad=0),  # patches with fewer than 8 board pixels
    ]
    compared = 0
    for img in images:
        for s in settings:
            dots = detect_dots(img, s)
            reference = _reference_dots(img, s)
            assert len(dots) == len(reference)
            if reference:
                expected = np.array(reference)
                np.testing.assert_allclose(dots.uv, expected[:, :2], rtol=0, atol=1e-9)
                np.testing.assert_array_equal(dots.area, expected[:, 2])
                np.testing.assert_array_equal(dots.side, expected[:, 3])
            compared += len(dots)
    assert compared > 150


def _approach(camera, n: int, noise: float, blur: float, seed: int) -> list[np.ndarray]:
    """Frames of a slow approach with a turn (a few tenths of a pixel per frame), degraded."""
    renderer = DotBoardRenderer(camera, POINTS_9, RADIUS)
    rng = np.random.default_rng(seed)
    poses = [Pose2D(-1.1 + 0.004 * k, 0.15 - 0.002 * k, 0.12 - 0.002 * k) for k in range(n)]
    return [_degrade(renderer.render(p), noise, blur, rng) for p in poses]


@pytest.mark.parametrize("camera", [VGA, SMALL], ids=["640x480", "260x260"])
@pytest.mark.parametrize(("noise", "blur"), [(0.0, 0.0), (3.0, 0.8), (8.0, 1.5)])
def test_dots_near_their_predictions_are_the_full_detections(camera, noise, blur) -> None:
    """Windows around last frame's dots give this frame's full-detection centroids (same level, same
    pixels: identical up to rounding), also with noise specks and the dark surroundings in a window."""
    frames = _approach(camera, 30, noise, blur, seed=7)
    previous = detect_dots(frames[0])
    worst, compared = 0.0, 0
    for image in frames[1:]:
        full = detect_dots(image)
        near = dots_near(image, previous.uv, previous.side)
        assert len(near) == len(previous) and near.level == full.level == dark_level(image)
        d = np.linalg.norm(previous.uv[:, None] - full.uv[None], axis=-1)
        # a dot is found in its window exactly when the full detection finds it (at noise 8, blur 1.5 a
        # dot near the board's edge merges with the dark surroundings now and then: lost by both)
        there = d.min(axis=1) < 3.0
        np.testing.assert_array_equal(np.isfinite(near.uv[:, 0]), there)
        j = d.argmin(axis=1)[there]
        worst = max(worst, float(np.abs(near.uv[there] - full.uv[j]).max(initial=0.0)))
        np.testing.assert_array_equal(near.area[there], full.area[j])
        np.testing.assert_array_equal(near.side[there], full.side[j])
        compared += int(there.sum())
        previous = full
    print(f"\n{camera.width}x{camera.height} noise {noise} blur {blur}: {compared} dots, window - full {worst:.1e} px")
    assert compared > 25 * 7
    assert worst < 1e-9


def test_dots_near_all_windows_at_once_are_each_window_alone() -> None:
    """dots_near traces every window on one canvas; one window at a time gives the same dots, also
    with windows overlapping each other, neighbouring blobs, dots inside rings and windows at the
    image border (the canvas separates windows by a never-dark column)."""
    rng = np.random.default_rng(12)
    compared = 0
    for seed in range(6):
        img = _clutter(seed)
        full = detect_dots(img)
        pred = np.vstack([full.uv + rng.normal(0.0, 1.5, full.uv.shape), rng.uniform(0, 200, (4, 2))])
        side = np.concatenate([full.side, rng.integers(3, 12, 4)])
        for s in (DotDetectorSettings(), DotDetectorSettings(pad=0), DotDetectorSettings(threshold=100, pad=3)):
            near = dots_near(img, pred, side, s)
            alone = [dots_near(img, pred[k : k + 1], side[k : k + 1], s) for k in range(len(pred))]
            np.testing.assert_array_equal(near.uv, np.vstack([a.uv for a in alone]))
            np.testing.assert_array_equal(near.area, np.concatenate([a.area for a in alone]))
            np.testing.assert_array_equal(near.side, np.concatenate([a.side for a in alone]))
            compared += int(np.isfinite(near.uv[:, 0]).sum())
    assert compared > 100


def test_dots_near_loses_a_dot_that_left_jumped_or_was_never_there() -> None:
    img = np.full((120, 160), 220, np.uint8)
    cv2.circle(img, (40, 40), 5, 20, -1)
    cv2.circle(img, (100, 60), 5, 20, -1)
    cv2.circle(img, (3, 100), 5, 20, -1)  # clipped by the border
    full = detect_dots(img)
    assert len(full) == 2
    side = [11, 11, 11, 11, 11]
    pred = [(40.4, 39.8), (100.0, 60.0), (3.0, 100.0), (130.0, 30.0), (100.0, 70.0)]
    near = dots_near(img, pred, side)
    np.testing.assert_allclose(near.uv[:2], full.uv[np.argsort(full.uv[:, 0])], atol=1e-9)
    # clipped at the border, nothing there, and a dot 10 px from where it was predicted (margin 4 px)
    assert np.isnan(near.uv[2:]).all() and (near.area[2:] == 0).all()
    assert np.isfinite(dots_near(img, [(100.0, 70.0)], [11], margin_px=12.0).uv).all()


def test_dots_near_refuses_bad_input() -> None:
    img = np.full((50, 50), 220, np.uint8)
    with pytest.raises(ValueError, match="mono8"):
        dots_near(np.zeros((50, 50, 3), np.uint8), [(10.0, 10.0)], [5])
    with pytest.raises(ValueError, match="sides"):
        dots_near(img, [(10.0, 10.0)], [5, 5])
    assert len(dots_near(img, np.empty((0, 2)), [])) == 0
    assert np.isnan(dots_near(img, [(np.nan, 10.0)], [5]).uv).all()


def test_the_dark_level_is_the_fixed_threshold_or_otsus_between_dots_and_board() -> None:
    img = np.full((200, 200), 220, np.uint8)
    for c in range(20, 200, 40):
        cv2.circle(img, (c, 100), 8, 20, -1)
    assert 20 <= dark_level(img) < 220
    assert dark_level(img, DotDetectorSettings(threshold=90)) == 89  # darker than 90: at most 89


def test_minimal_models_recover_eq_10() -> None:
    """Each triple's exact h = rows X, Y of H = R + (q/d*) n*^T (eq. 10), whose Z row is [0, 0, 1]
    (eq. 11); a collinear triple is reported unsolvable. (The least-squares refit to all inliers is
    eqs. (15)-(17) of wmr_hil.geometry.homography, tested in tests/geometry.)"""
    pose = Pose2D(-0.7, 0.25, 0.2)
    n_star, d_star = plane_from_points(POINTS_9)
    H = euclidean_homography(pose.theta, q_from_pose(pose.x, pose.y, pose.theta) / d_star, n_star)
    m_star = normalized_points(POINTS_9)
    m = normalized_points(points_in_current_frame(POINTS_9, pose.x, pose.y, pose.theta))
    triples = np.array([(0, 2, 6), (3, 5, 8), (1, 6, 8)])  # well-spread triangles
    h, ok = minimal_models(m_star[triples], m[triples])
    assert ok.all()
    np.testing.assert_allclose(h, np.tile(np.concatenate([H[0], H[1]]), (3, 1)), atol=1e-9)
    line = np.array([[1.0, y, 0.1 + 0.5 * y] for y in (-0.2, 0.0, 0.3)])  # m* on one line
    _, ok = minimal_models(line[None], m[None, :3])
    assert not ok.any()


@pytest.mark.parametrize("points", [POINTS, POINTS_9], ids=["wall4", "tilted9"])
def test_identification_from_the_taught_image(points) -> None:
    rng = np.random.default_rng(3)
    taught = project_target(points, GOAL, SMALL)
    ids = tuple(range(len(points)))
    found = 0
    for pose in _poses(25, seed=4):
        true = project_target(points, pose, SMALL)
        seen = np.flatnonzero(true.visible)
        if seen.size < 4:
            continue
        order = rng.permutation(seen)
        clutter = rng.uniform([5, 5], [255, 255], (2, 2))  # two spurious blobs
        det = np.vstack([true.uv[order] + rng.normal(0, 0.1, (order.size, 2)), clutter])
        ident = identify_dots(det, ids, taught.uv, SMALL)
        assert ident is not None, pose
        for i, j in zip(ident.ids, ident.det_index, strict=True):
            assert j < order.size and order[j] == i
        assert set(ident.ids) == set(seen.tolist())
        found += 1
    assert found >= 15


def test_identification_refuses_three_points_and_mirror_or_shift_ambiguity() -> None:
    taught = project_target(POINTS, GOAL, SMALL)
    assert identify_dots(taught.uv[:3], (0, 1, 2, 3), taught.uv, SMALL) is None
    # The left-right mirror of the taught image is what the board's back side looks like: det H < 0.
    mirrored = taught.uv.copy()
    mirrored[:, 0] = 2 * SMALL.cx - mirrored[:, 0]
    ident = identify_dots(mirrored, (0, 1, 2, 3), taught.uv, SMALL)
    assert ident is None or len(ident.ids) < 4
    # A 3x2 grid seen with one column out of view: a sideways shift by one column explains it as well.
    grid = np.array([(2.0, y, z) for y in (0.3, 0.0, -0.3) for z in (0.2, -0.2)])
    taught_grid = project_target(grid, GOAL, SMALL)
    two_columns = project_target(grid, Pose2D(0.0, 0.3, 0.0), SMALL).uv[2:]
    assert identify_dots(two_columns, tuple(range(6)), taught_grid.uv, SMALL) is None


def test_ids_stay_stable_through_a_rendered_motion() -> None:
    """Drive an arc that turns two dots out of the image and back: ids never swap and return."""
    camera = SMALL
    renderer = DotBoardRenderer(camera, POINTS_9, RADIUS)
    rng = np.random.default_rng(5)
    taught = project_target(POINTS_9, GOAL, camera)
    tracker = DotTracker(tuple(range(9)), taught.uv, camera)
    pose = Pose2D(-1.0, -0.2, 0.0)
    lost_and_back = set()
    seen_before: set[int] = set()
    previous: set[int] = set()
    for step in range(160):
        w = 0.9 if step < 60 else -0.9 if step < 120 else 0.4
        pose = integrate_unicycle_exact(pose, 0.2, w, 0.02)
        img = _degrade(renderer.render(pose), 2.0, 0.6, rng)
        tracks = tracker.update(detect_dots(img).uv)
        true = project_target(POINTS_9, pose, camera)
        for i, uv in zip(tracks.ids, tracks.uv, strict=True):
            assert np.linalg.norm(uv - true.uv[i]) < 0.5, (step, i)
        current = set(tracks.ids)
        lost_and_back |= {i for i in current if i in seen_before and i not in previous}
        previous = current
        seen_before |= current
        inside = set(np.flatnonzero(true.visible & inside_image(true.uv, camera, margin=8)).tolist())
        if step > 2 and len(inside) >= 4:  # identification needs 4
            assert inside <= current, (step, inside - current)
    assert lost_and_back, "the motion should take some dots out of view and bring them back"
