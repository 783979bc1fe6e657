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
from wmr_hil.geometry.planar import rotation_from_theta


def depth_ratio_from_homography(
    m_i: ArrayLike, m_i_star: ArrayLike, theta: float, n_star: ArrayLike, q_over_d_star: ArrayLike
) -> float:
    """x_i/x_i* = (n*^T m_i*) / (n*^T R^T m_i) * [1 + n*^T R^T (q/d*)], Fang et al. 2002, eq. (28).

    m_i, m_i_star: normalized points [1, m_iy, m_iz]; theta: rad; n_star: unit normal in F*;
    q_over_d_star: [q_x, q_y, 0]/d*. Raises PointBehindCameraError when a denominator or the result is
    not positive (the plane is not in front of the camera for this decomposition).
    """
    n = np.asarray(n_star, dtype=float)
    R = rotation_from_theta(theta)
    n_current = R @ n  # n = R n*, so n*^T R^T v = n^T v
    den = float(n_current @ np.asarray(m_i, dtype=float))
    num = float(n @ np.asarray(m_i_star, dtype=float))
    d_ratio = 1.0 + float(n_current @ np.asarray(q_over_d_star, dtype=float))  # d/d*, eq. (48)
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
