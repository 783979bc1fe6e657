"""Dot detection, identification and tracking on rendered images, against the exact projections.

Reference: ``project_target`` (eq. 5 through the pinhole model). The detector's error against it
includes the projective bias of a disc's centroid (up to ~0.1 px here, see test_sim_camera.py).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim_backends.target_render import DotBoardRenderer
from tests.sim_backends.scenes import POINTS, POINTS_9, RADIUS, SMALL, VGA
from wmr_hil.geometry.camera import inside_image
from wmr_hil.geometry.planar import (
    euclidean_homography,
    normalized_points,
    plane_from_points,
    points_in_current_frame,
    q_from_pose,
)
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact
from wmr_hil.sim.closed_loop import project_target
from wmr_hil.vision.dots import DotTracker, detect_dots, fit_planar_motion_model, identify_dots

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


def test_planar_motion_model_recovers_eq_10() -> None:
    """Fitted h = rows X, Y of H = R + (q/d*) n*^T (eq. 10), whose Z row is [0, 0, 1] (eq. 11)."""
    pose = Pose2D(-0.7, 0.25, 0.2)
    n_star, d_star = plane_from_points(POINTS_9)
    H = euclidean_homography(pose.theta, q_from_pose(pose.x, pose.y, pose.theta) / d_star, n_star)
    m_star = normalized_points(POINTS_9)
    m = normalized_points(points_in_current_frame(POINTS_9, pose.x, pose.y, pose.theta))
    h = fit_planar_motion_model(m_star, m)
    assert h is not None
    np.testing.assert_allclose(h, np.concatenate([H[0], H[1]]), atol=1e-9)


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
