"""The Cramer-Rao bound of the planar pose (wmr_hil/geometry/pose_bound.py) against independent checks."""

import math

import numpy as np
import pytest

from wmr_hil.errors import GeometryError
from wmr_hil.geometry.camera import Intrinsics, pixels_from_m
from wmr_hil.geometry.planar import normalized_points, points_in_current_frame
from wmr_hil.geometry.pose_bound import fisher_information, path_bound, pixel_jacobian, pose_bound
from wmr_hil.kinematics.unicycle import Pose2D

CAM = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
WALL = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]])


def _pixels(points, p):
    """The image through the project's own eq. (5), (2) and (4) code: independent of (B1)-(B2)."""
    return pixels_from_m(normalized_points(points_in_current_frame(points, p[0], p[1], p[2])), CAM).ravel()


def _numeric_jacobian(points, p, h=1e-6):
    cols = []
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = h
        cols.append((_pixels(points, p + dp) - _pixels(points, p - dp)) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("pose", [Pose2D(0, 0, 0), Pose2D(-1.2, 0.3, 0.2), Pose2D(-0.5, -0.4, -0.3)])
def test_jacobian_matches_central_differences(pose):
    jac = pixel_jacobian(WALL, pose, CAM)
    numeric = _numeric_jacobian(WALL, np.array([pose.x, pose.y, pose.theta]))
    np.testing.assert_allclose(jac, numeric, rtol=1e-6, atol=1e-5)


def test_bound_is_met_by_a_least_squares_estimator():
    # Gauss-Newton on noisy pixels (numeric Jacobian): near-efficient at this SNR, so its spread must
    # come close to the bound from above; 400 draws give the std to ~4 %.
    rng = np.random.default_rng(0)
    truth = np.array([-0.8, 0.2, 0.1])
    sigma = 0.5
    clean = _pixels(WALL, truth)
    estimates = []
    for _ in range(400):
        noisy = clean + rng.normal(0.0, sigma, clean.shape)
        p = truth.copy()
        for _ in range(5):
            jac = _numeric_jacobian(WALL, p)
            p = p + np.linalg.lstsq(jac, noisy - _pixels(WALL, p), rcond=None)[0]
        estimates.append(p)
    spread = np.std(np.array(estimates), axis=0)
    bound = pose_bound(WALL, Pose2D(*truth), CAM, sigma)
    for measured, least in zip(spread, (bound.x, bound.y, bound.theta), strict=True):
        assert 0.9 * least < measured < 1.15 * least


def test_views_and_noise_scale_the_bound():
    one = pose_bound(WALL, Pose2D(0, 0, 0), CAM, 0.5)
    many = pose_bound(WALL, Pose2D(0, 0, 0), CAM, 0.5, views=100)
    assert many.position == pytest.approx(one.position / 10)
    assert pose_bound(WALL, Pose2D(0, 0, 0), CAM, 1.0).theta == pytest.approx(2 * one.theta)
    small = WALL * np.array([1.0, 1 / 6, 1 / 6])  # the same wall shrunk to a sixth: far less leverage
    assert pose_bound(small, Pose2D(0, 0, 0), CAM, 0.5).position > 5 * one.position


def test_path_bound_adds_the_approach_views():
    path = [Pose2D(-1.0 + 0.01 * k, 0.0, 0.0) for k in range(101)]
    at_goal_once = pose_bound(WALL, path[-1], CAM, 0.5)
    over_path = path_bound(WALL, path, CAM, 0.5)
    assert over_path.position < at_goal_once.position / 5
    # Every view from the goal itself: the motion Jacobian is the identity, so it is K views at the goal.
    same = path_bound(WALL, [Pose2D(0, 0, 0)] * 9, CAM, 0.5)
    assert same.position == pytest.approx(at_goal_once.position / 3)


def test_degenerate_cases_are_named():
    with pytest.raises(GeometryError, match="front"):
        pixel_jacobian(WALL, Pose2D(3.0, 0.0, 0.0), CAM)
    with pytest.raises(GeometryError, match="singular"):
        pose_bound(WALL[:1], Pose2D(0, 0, 0), CAM, 0.5)  # one point: 2 pixels for 3 unknowns
    with pytest.raises(ValueError):
        fisher_information(WALL, Pose2D(0, 0, 0), CAM, 0.0)
    assert math.isfinite(pose_bound(WALL[:3], Pose2D(0, 0, 0), CAM, 0.5).position)
