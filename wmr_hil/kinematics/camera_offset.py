"""The camera is not the unicycle: a level camera at o = [forward, left, 0] from the wheel-axis midpoint,
and the virtual level camera at the rotation centre that the laws are given instead (docs/mount.md).

A robot twist (v, w) moves the optical centre, in the robot's axes, at

    u = [v - w l, w f]                                                          (M5)

so a turn on the spot also translates the camera sideways by w f; the paper's error system (24)
(eq. 23 with no sideways velocity) no longer holds for the camera's e_t. It holds again for the
virtual level camera at the axle, whose translation error is

    e_r = e_t + (I - R) o                                                      (M6)

(R of eq. 6; e_t = q of eq. 18 for the real camera), and which sees each target point at

    P_i = m_i (d/d*) / (n^T m_i),  n = R n*,  d/d* = 1 + n^T q/d*              (M7)
    A_i = P_i + o/d*,  A_i* = m_i*/(n*^T m_i*) + o/d*,  m_a = A/A_x             (M8)

(every length in units of the real camera's d*). It is a planar-motion camera with the same theta, plane
normal n*, plane distance d_a* = d* (1 + n*^T o/d*) and translation q_a = e_r (M9), so eqs. (15)-(28) hold
for it as the paper states them, with its wheels under it. Pure; the only scale it needs is o/d*.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import PointBehindCameraError


def camera_velocity(v: float, w: float, forward: float, left: float) -> tuple[float, float]:
    """The optical centre's velocity (m/s, robot axes: forward, left) for the robot twist (v, w): (M5)."""
    return v - w * left, w * forward


def axle_translation_error(e_t: ArrayLike, theta: float, offset: ArrayLike) -> NDArray[np.float64]:
    """e_r = e_t + (I - R) o (M6): the goal axle in the current axle frame, from the camera's e_t.

    e_t, offset: [x, y] in the same unit (m, or units of d*); theta: rad; R: rotation by -theta (eq. 6).
    """
    e = np.asarray(e_t, dtype=float).reshape(2)
    o = np.asarray(offset, dtype=float).reshape(2)
    c, s = math.cos(theta), math.sin(theta)
    r_o = np.array([c * o[0] + s * o[1], -s * o[0] + c * o[1]])
    return e + o - r_o


class AxleView(NamedTuple):
    """What the virtual level camera at the axle measures (M7)-(M9).

    m, m_star: its normalized points (N, 3); q_over_d_star: [q_ax, q_ay, 0]/d_a* (its own plane distance);
    d_ratio: d_a*/d* = 1 + n*^T o/d*; depth_ratio: x_a,i/x_a,i* of each point (N,).
    """

    m: NDArray[np.float64]
    m_star: NDArray[np.float64]
    q_over_d_star: tuple[float, float, float]
    d_ratio: float
    depth_ratio: NDArray[np.float64]


def axle_view(
    m: ArrayLike,
    m_star: ArrayLike,
    theta: float,
    n_star: ArrayLike,
    q_over_d_star: ArrayLike,
    offset_over_d_star: ArrayLike,
) -> AxleView:
    """The virtual axle camera's view (M7)-(M9) from the level camera's points and decomposition.

    m, m_star: the level camera's matched normalized points (N, 3); theta, n_star, q_over_d_star: its
    decomposition (eq. 10); offset_over_d_star: [forward, left]/d* of the camera from the axle.
    Raises PointBehindCameraError when the plane is not in front of a camera for this decomposition
    (the same condition as eq. 28's) or a point is not in front of the virtual camera.
    """
    m = np.asarray(m, dtype=float).reshape(-1, 3)
    m_star = np.asarray(m_star, dtype=float).reshape(-1, 3)
    n_s = np.asarray(n_star, dtype=float).reshape(3)
    q = np.asarray(q_over_d_star, dtype=float).reshape(3)
    o = np.array([*np.asarray(offset_over_d_star, dtype=float).reshape(2), 0.0])
    c, s = math.cos(theta), math.sin(theta)
    n = np.array([c * n_s[0] + s * n_s[1], c * n_s[1] - s * n_s[0], n_s[2]])  # R n*, R of eq. 6
    d_now = 1.0 + float(n @ q)  # d/d*, eq. (48)
    den, den_star = m @ n, m_star @ n_s
    d_ratio = 1.0 + float(n_s @ o)
    if d_now <= 0.0 or d_ratio <= 0.0 or (den <= 0.0).any() or (den_star <= 0.0).any():
        raise PointBehindCameraError("the target's plane is not in front of the camera or of the axle")
    a = m * (d_now / den)[:, None] + o  # (M7)-(M8)
    a_star = m_star / den_star[:, None] + o
    if (a[:, 0] <= 1e-9).any() or (a_star[:, 0] <= 1e-9).any():
        raise PointBehindCameraError("a target point is not in front of the virtual camera at the axle")
    e_r = axle_translation_error(q[:2], theta, o[:2])  # (M6), in units of d*
    return AxleView(
        a / a[:, :1],
        a_star / a_star[:, :1],
        (float(e_r[0] / d_ratio), float(e_r[1] / d_ratio), 0.0),
        d_ratio,
        a[:, 0] / a_star[:, 0],
    )
