"""Planar-motion geometry of Fang et al. 2002, Sec. 2.1: eqs. (5)-(11).

The robot pose in F* is (x, y, theta): position of F's origin in F* (metres) and heading theta
(radians, counter-clockwise about Z). Then eq. (5) m_bar_i = R m_bar_i* + q holds with R of eq. (6),
which is the rotation by -theta about Z, and q = -R [x, y, 0]^T.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def rotation_from_theta(theta: float) -> NDArray[np.float64]:
    """R of eq. (6): rotation from F* to F, [[cos, sin, 0], [-sin, cos, 0], [0, 0, 1]]."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_angle(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def q_from_pose(x: float, y: float, theta: float) -> NDArray[np.float64]:
    """q of eq. (7), the translation from F to F* expressed in F: q = -R(theta) [x, y, 0]^T.

    Its planar part is the translation error e_t of eq. (18).
    """
    return -rotation_from_theta(theta) @ np.array([x, y, 0.0])


def points_in_current_frame(m_bar_star: ArrayLike, x: float, y: float, theta: float) -> NDArray[np.float64]:
    """Eq. (5): m_bar_i = R m_bar_i* + q for points (N, 3) given in F*, robot at (x, y, theta) in F*."""
    P = np.asarray(m_bar_star, dtype=float).reshape(-1, 3)
    return P @ rotation_from_theta(theta).T + q_from_pose(x, y, theta)


def normalized_points(m_bar: ArrayLike) -> NDArray[np.float64]:
    """Eq. (2): m_i = m_bar_i / x_i = [1, y_i/x_i, z_i/x_i] for points (N, 3); needs x_i > 0."""
    P = np.asarray(m_bar, dtype=float).reshape(-1, 3)
    return P / P[:, :1]


def euclidean_homography(theta: float, q_over_d_star: ArrayLike, n_star: ArrayLike) -> NDArray[np.float64]:
    """Eq. (10): H = R + (q/d*) n*^T, whose third row is [0, 0, 1] under planar motion (eq. 11)."""
    return rotation_from_theta(theta) + np.outer(np.asarray(q_over_d_star, float), np.asarray(n_star, float))


def plane_from_points(m_bar_star: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """Unit normal n* and distance d* > 0 (eq. 8: d* = n*^T m_bar_i*) of the plane through points in F*.

    n* points from the camera towards the plane, so d* > 0. Raises ValueError for collinear points.
    """
    P = np.asarray(m_bar_star, dtype=float).reshape(-1, 3)
    centroid = P.mean(axis=0)
    _, s, vt = np.linalg.svd(P - centroid)
    if s.size < 2 or s[1] < 1e-9 * max(1.0, s[0]):
        raise ValueError("target points are collinear: they define no plane")
    n = vt[-1]
    d = float(n @ centroid)
    if d < 0:
        n, d = -n, -d
    return n, d
