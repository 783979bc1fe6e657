"""The Euclidean homography under planar motion, Fang et al. 2002, eqs. (12)-(17).

With planar motion H's third row is [0, 0, 1] (eq. 11), so eq. (15) gives the depth ratio
x_i*/x_i = m_iz/m_iz* directly, and eqs. (16)-(17) are linear in the six unknowns H_jk, j = 1, 2.
Multiplying them through by m_iz* (which keeps a point with small m_iz from dominating) gives, per
point,

    m_iz (H11 + H12 m_iy* + H13 m_iz*) = m_iz*            (16)
    m_iz (H21 + H22 m_iy* + H23 m_iz*) = m_iy m_iz*        (17)

i.e. two systems A h_j = b_j sharing A = diag(m_iz) [1, m_iy*, m_iz*]. Three points give the exact
solution, more points the least-squares one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import (
    CollinearPointsError,
    NonFiniteInputError,
    PointAtCameraHeightError,
    PointBehindCameraError,
    TooFewPointsError,
)

#: |m_iz*| below this (tan of ~0.06 deg) means the point is at camera height: eq. (15) is singular.
CAMERA_HEIGHT_TOL = 1e-3
#: Smallest/largest singular value of [1, m_iy*, m_iz*] below this means the points are collinear.
COLLINEAR_TOL = 1e-4


@dataclass(frozen=True)
class PlanarHomographyEstimate:
    """The estimated H (3x3, third row [0, 0, 1]), the points it used and its algebraic residual."""

    H: NDArray[np.float64]
    used: NDArray[np.bool_]
    rms_residual: float


def as_normalized_points(m: ArrayLike, name: str) -> NDArray[np.float64]:
    """Validate paper normalized points: shape (N, 3) with m_i = [1, m_iy, m_iz], or (N, 2) [m_iy, m_iz].

    A first component that is not 1 is divided out; a non-positive one means the point is behind
    the camera (x_i <= 0) and raises.
    """
    a = np.asarray(m, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise TooFewPointsError(f"{name} must have shape (N, 3) or (N, 2), got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a).all(axis=1)).tolist()
        raise NonFiniteInputError(f"{name} has NaN or infinite coordinates at points {bad}")
    if a.shape[1] == 2:
        return np.concatenate([np.ones((a.shape[0], 1)), a], axis=1)
    if (a[:, 0] <= 0).any():
        bad = np.flatnonzero(a[:, 0] <= 0).tolist()
        raise PointBehindCameraError(f"{name} points {bad} are behind the camera (x_i <= 0)")
    return a / a[:, :1]


def planar_homography_from_points(
    m: ArrayLike,
    m_star: ArrayLike,
    *,
    camera_height_tol: float = CAMERA_HEIGHT_TOL,
    collinear_tol: float = COLLINEAR_TOL,
) -> PlanarHomographyEstimate:
    """H with third row [0, 0, 1] such that m_i = (x_i*/x_i) H m_i*, from N >= 3 correspondences.

    Args:
        m: current normalized points, (N, 3) rows [1, m_iy, m_iz] (or (N, 2) rows [m_iy, m_iz]).
        m_star: desired normalized points, same shape and order.
        camera_height_tol: points with |m_iz*| below it carry no depth ratio (eq. 15) and are left out.
        collinear_tol: relative singular-value bound below which the desired points count as collinear.

    Returns the estimate; ``used`` marks the points that entered eqs. (16)-(17).

    Raises TooFewPointsError (fewer than 3 usable points), NonFiniteInputError, PointBehindCameraError
    (x_i <= 0, or m_iz and m_iz* of opposite sign so that x_i*/x_i = m_iz/m_iz* < 0),
    PointAtCameraHeightError (fewer than 3 points off camera height), CollinearPointsError.

    Fang et al. 2002, eqs. (15)-(17).
    """
    m = as_normalized_points(m, "m")
    m_star = as_normalized_points(m_star, "m_star")
    if m.shape != m_star.shape:
        raise TooFewPointsError(f"m has {m.shape[0]} points but m_star has {m_star.shape[0]}")
    n = m.shape[0]
    if n < 3:
        raise TooFewPointsError(f"a planar homography needs at least 3 points, got {n}")

    used = np.abs(m_star[:, 2]) >= camera_height_tol
    if used.sum() < 3:
        low = np.flatnonzero(~used).tolist()
        raise PointAtCameraHeightError(
            f"points {low} lie at camera height (|m_iz*| < {camera_height_tol}): eq. (15) gives no depth "
            f"ratio for them, leaving {int(used.sum())} usable of the 3 needed"
        )
    ratio_sign = m[:, 2] * m_star[:, 2]
    wrong_side = used & (ratio_sign <= 0)
    if wrong_side.any():
        raise PointBehindCameraError(
            f"points {np.flatnonzero(wrong_side).tolist()}: m_iz and m_iz* have opposite signs, so "
            "x_i*/x_i = m_iz/m_iz* <= 0 (a point behind a camera, or a wrong correspondence)"
        )

    mu, mus = m[used], m_star[used]
    M = mus  # rows [1, m_iy*, m_iz*]
    s = np.linalg.svd(M, compute_uv=False)
    if s[-1] < collinear_tol * s[0]:
        raise CollinearPointsError(
            f"the desired points are collinear in the image (singular values {s.round(6).tolist()}): "
            "eqs. (16)-(17) do not determine H"
        )
    A = M * mu[:, 2:3]
    b = np.stack([mus[:, 2], mu[:, 1] * mus[:, 2]], axis=1)
    h, *_ = np.linalg.lstsq(A, b, rcond=None)
    H = np.empty((3, 3))
    H[0] = h[:, 0]
    H[1] = h[:, 1]
    H[2] = (0.0, 0.0, 1.0)
    rms = float(np.sqrt(np.mean((A @ h - b) ** 2)))
    return PlanarHomographyEstimate(H=H, used=used, rms_residual=rms)


def homography_from_points_dlt(m: ArrayLike, m_star: ArrayLike) -> NDArray[np.float64]:
    """General projective homography (8 dof) with m_i ~ H m_i*, from N >= 4 points by the direct linear transform.

    This ignores planar motion and serves as an independent cross-check of eqs. (16)-(17): under
    planar motion its third row comes out proportional to [0, 0, 1], and it is returned scaled so that
    H[2, 2] = 1, which makes it the Euclidean homography of eq. (10).
    """
    m = as_normalized_points(m, "m")
    m_star = as_normalized_points(m_star, "m_star")
    if m.shape[0] < 4 or m.shape != m_star.shape:
        raise TooFewPointsError(f"the DLT needs at least 4 matched points, got {m.shape[0]} and {m_star.shape[0]}")
    rows = []
    for (a1, a2, a3), (b1, b2, b3) in zip(m_star, m, strict=True):
        # m x (H m*) = 0: two independent rows per point.
        rows.append([0, 0, 0, -b3 * a1, -b3 * a2, -b3 * a3, b2 * a1, b2 * a2, b2 * a3])
        rows.append([b3 * a1, b3 * a2, b3 * a3, 0, 0, 0, -b1 * a1, -b1 * a2, -b1 * a3])
    _, s, vt = np.linalg.svd(np.asarray(rows))
    if s[-2] < 1e-12 * s[0]:
        raise CollinearPointsError("the points do not determine a unique projective homography")
    H = vt[-1].reshape(3, 3)
    if abs(H[2, 2]) < 1e-12:
        raise CollinearPointsError("the estimated homography has H33 = 0: not a planar-motion view")
    return H / H[2, 2]
