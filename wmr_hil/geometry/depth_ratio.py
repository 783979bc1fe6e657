"""The depth ratio x_i/x_i*, two ways: eq. (28) from the decomposition and eq. (15) from the heights.

Eq. (28) (Appendix A) is what the control law uses. Eq. (15) gives it independently, since planar
motion leaves z_i unchanged: m_iz = (x_i*/x_i) m_iz*. With an exact homography and decomposition they
agree; their relative disagreement grows with pixel noise, calibration error, non-planar motion or a
wrong correspondence, so it is a consistency measure the servo can act on.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from wmr_hil.errors import PointAtCameraHeightError, PointBehindCameraError


def _vec3(v: ArrayLike) -> tuple[float, float, float]:
    a, b, c = np.asarray(v, dtype=float).reshape(3).tolist()
    return a, b, c


_FLOATS = (tuple, list)


def depth_ratio_from_homography(
    m_i: ArrayLike, m_i_star: ArrayLike, theta: float, n_star: ArrayLike, q_over_d_star: ArrayLike
) -> float:
    """x_i/x_i* = (n*^T m_i*) / (n*^T R^T m_i) * [1 + n*^T R^T (q/d*)], Fang et al. 2002, eq. (28).

    m_i, m_i_star: normalized points [1, m_iy, m_iz]; theta: rad; n_star: unit normal in F*;
    q_over_d_star: [q_x, q_y, 0]/d*. Raises PointBehindCameraError when a denominator or the result is
    not positive (the plane is not in front of the camera for this decomposition). Any of the vectors
    may be a tuple or list of three floats (the servo passes those; no array is built).
    """
    m0, m1, m2 = m_i if type(m_i) in _FLOATS else _vec3(m_i)
    s0, s1, s2 = m_i_star if type(m_i_star) in _FLOATS else _vec3(m_i_star)
    n0, n1, n2 = n_star if type(n_star) in _FLOATS else _vec3(n_star)
    q0, q1, q2 = q_over_d_star if type(q_over_d_star) in _FLOATS else _vec3(q_over_d_star)
    c, s = math.cos(theta), math.sin(theta)
    # n = R n* (eq. 6's R), so n*^T R^T v = n^T v.
    r0, r1 = c * n0 + s * n1, c * n1 - s * n0
    den = r0 * m0 + r1 * m1 + n2 * m2
    num = n0 * s0 + n1 * s1 + n2 * s2
    d_ratio = 1.0 + r0 * q0 + r1 * q1 + n2 * q2  # d/d*, eq. (48)
    if den <= 0.0 or num <= 0.0 or d_ratio <= 0.0:
        raise PointBehindCameraError(
            f"eq. (28) is not positive (n*^T m_i* = {num:.3g}, n*^T R^T m_i = {den:.3g}, d/d* = {d_ratio:.3g}):"
            " the plane is not in front of the camera for this decomposition"
        )
    return num / den * d_ratio


def depth_ratio_from_heights(m_iz: float, m_iz_star: float, tol: float = 1e-3) -> float:
    """x_i/x_i* = m_iz*/m_iz, from eq. (15) (z_i is constant under planar motion)."""
    if abs(m_iz_star) < tol or abs(m_iz) < tol * 1e-3:
        raise PointAtCameraHeightError(f"m_iz* = {m_iz_star:.3g}: the point is at camera height, eq. (15) is 0/0")
    ratio = m_iz_star / m_iz
    if ratio <= 0.0 or not math.isfinite(ratio):
        raise PointBehindCameraError(f"m_iz*/m_iz = {ratio:.3g} is not positive")
    return ratio


def depth_ratio_disagreement(ratio_eq28: float, ratio_eq15: float) -> float:
    """Relative disagreement |a - b| / min(a, b) of the two depth ratios; 0 for a consistent view."""
    return abs(ratio_eq28 - ratio_eq15) / min(ratio_eq28, ratio_eq15)
