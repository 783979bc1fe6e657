"""The depth ratio x_i/x_i*: eq. (28) from the decomposition against eq. (15) from the heights."""

from __future__ import annotations

import numpy as np
import pytest

from tests.geometry.scenes import random_scene
from wmr_hil.errors import PointAtCameraHeightError, PointBehindCameraError
from wmr_hil.geometry.decomposition import decomposition_with_normal
from wmr_hil.geometry.depth_ratio import (
    depth_ratio_disagreement,
    depth_ratio_from_heights,
    depth_ratio_from_homography,
)
from wmr_hil.geometry.homography import planar_homography_from_points


def test_hand_derived():
    # Wall n* = [1, 0, 0] at d* = 2, robot 0.5 m behind the goal: x_i = 2.5, x_i* = 2, ratio 1.25.
    # Eq. (28): n*^T m* = 1, n*^T R^T m = 1, 1 + n*^T (q/d*) = 1 + 0.25 -> 1.25.
    # Eq. (15): m_iz = z/2.5, m_iz* = z/2 -> m_iz*/m_iz = 1.25.
    ratio = depth_ratio_from_homography([1, 0.12, 0.08], [1, 0.15, 0.1], 0.0, [1, 0, 0], [0.25, 0, 0])
    assert ratio == pytest.approx(1.25, abs=1e-15)
    assert depth_ratio_from_heights(0.08, 0.1) == pytest.approx(1.25, abs=1e-15)


def test_eq28_equals_truth_and_eq15_noise_free():
    rng = np.random.default_rng(0)
    worst28, worst_gap = 0.0, 0.0
    for tilted in (False, True):
        for _ in range(1000):
            s = random_scene(rng, tilted=tilted)
            c = decomposition_with_normal(planar_homography_from_points(s.m, s.m_star).H, s.n_star)
            truth = s.points[:, 0] / s.points_star[:, 0]
            for i in range(len(s.m)):
                r28 = depth_ratio_from_homography(s.m[i], s.m_star[i], c.theta, c.n_star, c.q_over_d_star)
                r15 = depth_ratio_from_heights(s.m[i, 2], s.m_star[i, 2])
                worst28 = max(worst28, abs(r28 - truth[i]) / truth[i])
                worst_gap = max(worst_gap, depth_ratio_disagreement(r28, r15))
    # Measured: both ~1e-10 relative over 2000 poses.
    assert worst28 < 1e-9
    assert worst_gap < 1e-9


def test_disagreement_grows_with_noise():
    rng = np.random.default_rng(1)
    scenes = [random_scene(rng, tilted=True, n_points=6) for _ in range(300)]
    medians = []
    for sigma in (0.0, 1e-4, 1e-3, 5e-3):
        gaps = []
        for s in scenes:
            noise = np.concatenate([np.zeros((6, 1)), rng.normal(0.0, sigma, (6, 2))], axis=1)
            m = s.m + noise
            c = decomposition_with_normal(planar_homography_from_points(m, s.m_star).H, s.n_star)
            try:
                r28 = depth_ratio_from_homography(m[0], s.m_star[0], c.theta, c.n_star, c.q_over_d_star)
                r15 = depth_ratio_from_heights(m[0, 2], s.m_star[0, 2])
            except (PointBehindCameraError, PointAtCameraHeightError):
                continue
            gaps.append(depth_ratio_disagreement(r28, r15))
        medians.append(float(np.median(gaps)))
    assert medians[0] < 1e-9
    assert medians[0] < medians[1] < medians[2] < medians[3]


def test_degenerate_cases():
    with pytest.raises(PointAtCameraHeightError, match="camera height"):
        depth_ratio_from_heights(0.05, 1e-5)
    with pytest.raises(PointBehindCameraError, match="not positive"):
        depth_ratio_from_heights(-0.05, 0.1)
    # A decomposition with n* pointing away (d* < 0) puts the plane behind the camera.
    with pytest.raises(PointBehindCameraError, match=r"eq. \(28\) is not positive"):
        depth_ratio_from_homography([1, 0.1, 0.1], [1, 0.1, 0.1], 0.0, [-1, 0, 0], [0.1, 0, 0])
    # d/d* = 1 + n^T q/d* <= 0: the camera has crossed the plane.
    with pytest.raises(PointBehindCameraError, match="d/d"):
        depth_ratio_from_homography([1, 0.1, 0.1], [1, 0.1, 0.1], 0.0, [1, 0, 0], [-1.5, 0, 0])


def test_disagreement_is_symmetric_and_relative():
    assert depth_ratio_disagreement(1.0, 1.1) == pytest.approx(0.1)
    assert depth_ratio_disagreement(1.1, 1.0) == pytest.approx(0.1)
    assert depth_ratio_disagreement(2.0, 2.0) == 0.0
