"""The virtual level camera at the axle (kinematics.camera_offset, docs/mount.md eqs. M5-M9) against a
camera physically there: the same points, depth ratios and translation, from the real camera's view."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmr_hil.geometry.depth_ratio import depth_ratio_from_homography
from wmr_hil.geometry.planar import plane_from_points, points_in_current_frame, q_from_pose
from wmr_hil.kinematics.camera_offset import axle_translation_error, axle_view, camera_velocity
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact

#: a wall yawed by 20 deg, 2 m ahead of the goal robot (its frame), four dots on it
_ALONG = np.array([math.sin(math.radians(20.0)), math.cos(math.radians(20.0)), 0.0])
WALL = (
    np.array([2.0, 0.0, 0.0]) + np.outer([0.3, -0.3, 0.05, -0.2], _ALONG) + np.outer([0.2, 0.25, -0.3, -0.2], [0, 0, 1])
)
OFFSET = np.array([0.25, -0.05])


def _seen_from(points_robot: np.ndarray, pose: Pose2D, offset: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the frame of a level camera at ``offset`` (forward, left) on the robot at pose."""
    return points_in_current_frame(points_robot, pose.x, pose.y, pose.theta) - np.array([*offset, 0.0])


def _camera_pose(pose: Pose2D, offset: np.ndarray) -> Pose2D:
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    return Pose2D(pose.x + c * offset[0] - s * offset[1], pose.y + s * offset[0] + c * offset[1], pose.theta)


@pytest.mark.parametrize("pose", [Pose2D(-1.0, 0.3, 0.3), Pose2D(-0.4, -0.2, -0.5), Pose2D(-1.5, 0.0, 0.0)])
def test_axle_view_is_what_a_camera_at_the_axle_sees(pose: Pose2D) -> None:
    # the real camera: F* is its own goal frame, the points there, its pose in it
    star_cam = _seen_from(WALL, Pose2D(0.0, 0.0, 0.0), OFFSET)
    now_cam = _seen_from(WALL, pose, OFFSET)
    n_star, d_star = plane_from_points(star_cam)
    cam_pose = _camera_pose(pose, OFFSET)
    cam_goal = _camera_pose(Pose2D(0.0, 0.0, 0.0), OFFSET)
    # the real camera's pose relative to its goal, in its goal frame (eq. 7's q for that pose)
    c0 = math.cos(cam_goal.theta)
    rel = Pose2D((cam_pose.x - cam_goal.x) * c0, cam_pose.y - cam_goal.y, cam_pose.theta)
    q = np.array([*q_from_pose(rel.x, rel.y, rel.theta)[:2], 0.0])
    view = axle_view(
        now_cam / now_cam[:, :1], star_cam / star_cam[:, :1], pose.theta, n_star, q / d_star, OFFSET / d_star
    )
    # a camera at the axle, independently
    star_axle = _seen_from(WALL, Pose2D(0.0, 0.0, 0.0), np.zeros(2))
    now_axle = _seen_from(WALL, pose, np.zeros(2))
    n_a, d_a = plane_from_points(star_axle)
    assert view.m == pytest.approx(now_axle / now_axle[:, :1], abs=1e-12)
    assert view.m_star == pytest.approx(star_axle / star_axle[:, :1], abs=1e-12)
    assert view.depth_ratio == pytest.approx(now_axle[:, 0] / star_axle[:, 0], abs=1e-12)
    assert view.d_ratio == pytest.approx(d_a / d_star, abs=1e-12)
    assert view.q_over_d_star[:2] == pytest.approx(q_from_pose(pose.x, pose.y, pose.theta)[:2] / d_a, abs=1e-12)
    assert n_a == pytest.approx(n_star)
    for i in range(len(WALL)):  # eq. (28) for the virtual camera, with its own q/d_a*, gives its depth ratios
        ratio = depth_ratio_from_homography(view.m[i], view.m_star[i], pose.theta, n_star, view.q_over_d_star)
        assert ratio == pytest.approx(view.depth_ratio[i], abs=1e-12)


def test_axle_error_obeys_the_papers_error_system_and_the_cameras_does_not() -> None:
    """e_r (M6) moves as eq. (24) says under the robot's twist; the camera's e_t also slides by w f (M5)."""
    pose, v, w, dt = Pose2D(-1.0, 0.2, 0.3), 0.2, 0.5, 1e-6
    after = integrate_unicycle_exact(pose, v, w, dt)

    def errors(p: Pose2D) -> tuple[np.ndarray, np.ndarray]:
        cam, goal = _camera_pose(p, OFFSET), _camera_pose(Pose2D(0.0, 0.0, 0.0), OFFSET)
        e_t = q_from_pose(cam.x - goal.x, cam.y - goal.y, cam.theta)[:2]
        return e_t, axle_translation_error(e_t, p.theta, OFFSET)

    (e_t0, e_r0), (e_t1, e_r1) = errors(pose), errors(after)
    assert e_r0 == pytest.approx(q_from_pose(pose.x, pose.y, pose.theta)[:2], abs=1e-12)
    de_r = (e_r1 - e_r0) / dt
    assert de_r == pytest.approx([-v + w * e_r0[1], -w * e_r0[0]], abs=1e-5)  # eq. (24)
    u_x, u_y = camera_velocity(v, w, *OFFSET)
    de_t = (e_t1 - e_t0) / dt
    assert de_t == pytest.approx([-u_x + w * e_t0[1], -u_y - w * e_t0[0]], abs=1e-5)  # eq. (24) with (M5)
    assert abs(u_y) == pytest.approx(w * OFFSET[0])


def test_camera_on_the_axle_changes_nothing() -> None:
    star = WALL / WALL[:, :1]
    now = points_in_current_frame(WALL, -1.0, 0.3, 0.3)
    n_star, d_star = plane_from_points(WALL)
    q = np.array([*q_from_pose(-1.0, 0.3, 0.3)[:2], 0.0]) / d_star
    view = axle_view(now / now[:, :1], star, 0.3, n_star, q, (0.0, 0.0))
    assert view.m == pytest.approx(now / now[:, :1], abs=1e-13) and view.d_ratio == 1.0
    assert view.q_over_d_star[:2] == pytest.approx(q[:2], abs=1e-15)
