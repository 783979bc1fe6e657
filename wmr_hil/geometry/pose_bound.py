"""What the sensor allows: the Cramer-Rao bound of the robot's planar pose from a target's image points.

However a servo estimates the pose (x, y, theta) of the robot in the goal frame F* from the image, no
unbiased estimator does better than the inverse of the Fisher information of the pixels. For N target
points P_j in F* (metres, paper frame) seen from the pose p = (x, y, theta), eq. (5) puts them at
m_bar_j = R(P_j - [x, y, 0]) in the current frame (R the rotation by -theta), i.e.

    a_j = c (X_j - x) + s (Y_j - y),    b_j = -s (X_j - x) + c (Y_j - y),    z_j = Z_j      (c, s of theta)

and the normalized point m_j = [1, b_j/a_j, z_j/a_j] (eq. 2) images at the pixel
(u, v) = (c_x - f_x b_j/a_j, c_y - f_y z_j/a_j) (eq. 4, OpenCV's x right = -Y, y down = -Z). With
independent Gaussian pixel noise sigma on u and v the Fisher information of p is

    J(p) = (1/sigma^2) sum_j [ f_x^2 g_j g_j^T + f_y^2 h_j h_j^T ]                                   (B1)

    g_j = d(b_j/a_j)/dp = (a_j db_j/dp - b_j da_j/dp) / a_j^2,    h_j = d(z_j/a_j)/dp = -z_j da_j/dp / a_j^2

    da/dp = (-c, -s, b),    db/dp = (s, -c, -a)                                                      (B2)

This is the bound of an estimator that knows the target's metric geometry (n* and d* exact): the
homography method, which must also find n* and works up to the scale d*, can only do worse.

K independent views from the same pose add information: the bound shrinks as 1/sqrt(K). Views from
other poses add to the estimate of the final pose only through the motion between them: with that
motion known exactly (ideal odometry), pose_k = p_f (+) Delta_k and the final pose's information is

    J_f = sum_k A_k^T J(pose_k) A_k,   A_k = d pose_k / d p_f = [[1, 0, -(y_k - y_f)],
                                                                  [0, 1,  x_k - x_f ],
                                                                  [0, 0,  1         ]]            (B3)

(SE(2) composition, Delta_k fixed). Pure functions: no I/O, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import GeometryError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.unicycle import Pose2D


class PoseBound(NamedTuple):
    """Standard deviations no unbiased estimator beats: position (the radius sqrt(var x + var y), m,
    the one |e_t| is compared with), x, y (m) and theta (rad); ``covariance`` the 3 x 3 bound."""

    position: float
    x: float
    y: float
    theta: float
    covariance: NDArray[np.float64]


def pixel_jacobian(points_star: ArrayLike, pose: Pose2D, intrinsics: Intrinsics) -> NDArray[np.float64]:
    """d(u_j, v_j)/d(x, y, theta) (2N, 3) of the points (N, 3) in F* seen from ``pose``: eqs. (B1)-(B2).

    Rows 2j and 2j + 1 are u_j and v_j. GeometryError if a point is not in front of the camera.
    """
    P = np.asarray(points_star, dtype=float).reshape(-1, 3)
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    dx, dy, z = P[:, 0] - pose.x, P[:, 1] - pose.y, P[:, 2]
    a = c * dx + s * dy
    b = -s * dx + c * dy
    if np.any(a <= 1e-9):
        raise GeometryError("a target point is not in front of the camera: no pixel, no information")
    da = np.stack([np.full_like(a, -c), np.full_like(a, -s), b], axis=1)
    db = np.stack([np.full_like(a, s), np.full_like(a, -c), -a], axis=1)
    g = (a[:, None] * db - b[:, None] * da) / (a * a)[:, None]
    h = -(z / (a * a))[:, None] * da
    jac = np.empty((2 * P.shape[0], 3))
    jac[0::2] = -intrinsics.fx * g
    jac[1::2] = -intrinsics.fy * h
    return jac


def fisher_information(
    points_star: ArrayLike, pose: Pose2D, intrinsics: Intrinsics, pixel_sigma: float
) -> NDArray[np.float64]:
    """J(p) of eq. (B1), 3 x 3, for one view with pixel noise ``pixel_sigma`` (px, > 0)."""
    if not (math.isfinite(pixel_sigma) and pixel_sigma > 0):
        raise ValueError(f"pixel_sigma must be positive, got {pixel_sigma}")
    jac = pixel_jacobian(points_star, pose, intrinsics)
    return jac.T @ jac / pixel_sigma**2


def bound_from_information(information: NDArray[np.float64]) -> PoseBound:
    """The bound J^-1 as standard deviations; GeometryError where the pose is unobservable (J singular)."""
    if np.linalg.cond(information) > 1e12:
        raise GeometryError("the views do not determine the pose (singular Fisher information)")
    cov = np.linalg.inv(information)
    sx, sy, st = (math.sqrt(max(v, 0.0)) for v in np.diag(cov))
    return PoseBound(math.hypot(sx, sy), sx, sy, st, cov)


def pose_bound(
    points_star: ArrayLike, pose: Pose2D, intrinsics: Intrinsics, pixel_sigma: float, views: int = 1
) -> PoseBound:
    """The bound at ``pose`` from ``views`` independent views taken there (1/sqrt(views) of one view's)."""
    if views < 1:
        raise ValueError(f"views must be at least 1, got {views}")
    return bound_from_information(views * fisher_information(points_star, pose, intrinsics, pixel_sigma))


def motion_jacobian(pose: Pose2D, final: Pose2D) -> NDArray[np.float64]:
    """A_k of eq. (B3): d pose / d final for ``pose`` = ``final`` composed with a fixed motion."""
    return np.array([[1.0, 0.0, -(pose.y - final.y)], [0.0, 1.0, pose.x - final.x], [0.0, 0.0, 1.0]])


def path_bound(
    points_star: ArrayLike, path: Sequence[Pose2D], intrinsics: Intrinsics, pixel_sigma: float
) -> PoseBound:
    """The bound of the last pose of ``path`` from one view at each of its poses, the motion between
    them known exactly (eq. B3): what vision with ideal odometry allows over an approach. Poses that
    see a point behind the camera are skipped (they carry no pixel)."""
    if not path:
        raise ValueError("path has no pose")
    final = path[-1]
    total = np.zeros((3, 3))
    for pose in path:
        try:
            info = fisher_information(points_star, pose, intrinsics, pixel_sigma)
        except GeometryError:
            continue
        a = motion_jacobian(pose, final)
        total += a.T @ info @ a
    return bound_from_information(total)
