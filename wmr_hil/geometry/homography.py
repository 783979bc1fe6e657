"""The Euclidean homography under planar motion, Fang et al. 2002, eqs. (12)-(17).

With planar motion H's third row is [0, 0, 1] (eq. 11), so eq. (15) gives the depth ratio
x_i*/x_i = m_iz/m_iz* directly, and eqs. (16)-(17) are linear in the six unknowns H_jk, j = 1, 2.
Multiplying them through by m_iz* (which keeps a point with small m_iz from dominating) gives, per
point,

    m_iz (H11 + H12 m_iy* + H13 m_iz*) = m_iz*            (16)
    m_iz (H21 + H22 m_iy* + H23 m_iz*) = m_iy m_iz*        (17)

i.e. two systems A h_j = b_j sharing A = diag(m_iz) M, M = [1, m_iy*, m_iz*]. Three points give the
exact solution, more points the least-squares one; both are the solution of the 3x3 normal equations

    (sum_i m_iz^2 v_i v_i^T) h_1 = sum_i m_iz m_iz* v_i,   (sum_i m_iz^2 v_i v_i^T) h_2 = sum_i m_iz m_iy m_iz* v_i

with v_i = [1, m_iy*, m_iz*]^T, solved in closed form. Everything that depends on m* alone (the
products of v_i, which points are usable, whether they are collinear) is prepared once per task in a
``PlanarTarget``; a servo step then costs one pass over the current points in plain float arithmetic
(numpy calls cost more than the arithmetic on arrays this small). Two cases are cheaper still:

* three points: A is square, so the solution is exact, h_j = M^{-1} diag(1/m_iz) b_j, with M^{-1} of
  the desired points prepared once: h_1 = M^{-1} [m_iz*/m_iz], h_2 = M^{-1} [m_iy m_iz*/m_iz]
  (``three_point_top_rows``);
* many points (``MATRIX_SUMS_MIN_POINTS``): the twelve sums of the normal equations come from one
  matrix product, sum_i m_iz [1, m_iy, m_iz]_i^T f_i with the m*-only factors f_i prepared once.

Both give the normal equations' solution up to rounding (tested against the pass over the points).
``homography_top_rows_reference`` states eqs. (15)-(17) as one numpy least-squares problem: read it
first; every path here is tested equal to it.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import (
    CollinearPointsError,
    GeometryError,
    NonFiniteInputError,
    PointAtCameraHeightError,
    PointBehindCameraError,
    TooFewPointsError,
)

#: |m_iz*| below this (tan of ~0.06 deg) means the point is at camera height: eq. (15) is singular.
CAMERA_HEIGHT_TOL = 1e-3
#: Smallest/largest singular value of [1, m_iy*, m_iz*] below this means the points are collinear.
COLLINEAR_TOL = 1e-4
#: From this many usable points on, the twelve sums of the normal equations are one matrix product
#: (~4.5 us whatever N; the pass over the points costs ~2 us plus ~0.25 us a point).
MATRIX_SUMS_MIN_POINTS = 12

#: H's top two rows (H11, H12, H13, H21, H22, H23); the third is [0, 0, 1] (eq. 11).
TopRows = tuple[float, float, float, float, float, float]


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


@dataclass(frozen=True)
class PlanarTarget:
    """The desired points m* of a task, prepared once for eqs. (15)-(17) and the checks around them.

    m_star: (N, 3) normalized rows [1, m_iy*, m_iz*]. used, used_rows, all_used: the points with
    |m_iz*| >= camera_height_tol, the only ones eq. (15) gives a depth ratio for. terms: per used point
    (u, v, u^2, u v, v^2, m_iz*) with u = (m_iy* - c_y)/s_y, v = (m_iz* - c_z)/s_z centred and scaled
    by ``frame`` = (c_y, s_y, c_z, s_z): the m*-only factors of the normal equations. m_star_sum: sum of
    the used rows (the sign of n*, d* > 0). bounds: (min, max) of m_iy* and of m_iz* over the used
    points; m_iy_star, m_iz_star: their values (the validity checks of ``estimate``). unusable /
    collinear: the error the desired points alone make inevitable, raised by
    ``planar_homography_top_rows`` in the order the checks have always run (after m's own checks).
    m_star_inverse: M^{-1} row by row for exactly three usable points (M rows [1, m_iy*, m_iz*]; None
    otherwise, or when they are collinear); normal_det_unit: det of the normal equations' matrix with
    unit weights, in the centred basis (with weights m_iz^2 and three points it is this times
    prod m_iz^2). features: (N_used, 9) rows m_iz* [1, u, v] and [1, u, v, u^2, u v, v^2] for the
    matrix-product sums (None below ``MATRIX_SUMS_MIN_POINTS`` usable points); m_iz_index: (N_used, 3)
    indices of the flattened used points, row i all 3 i + 2, so that ``used.ravel()[m_iz_index]`` is
    each m_iz repeated along its row (with ``features``).
    """

    m_star: NDArray[np.float64]
    used: NDArray[np.bool_]
    used_rows: tuple[int, ...]
    terms: tuple[tuple[float, float, float, float, float, float], ...]
    m_star_sum: tuple[float, float, float]
    bounds: tuple[float, float, float, float]
    unusable: GeometryError | None
    collinear: str | None
    frame: tuple[float, float, float, float]
    m_iy_star: tuple[float, ...]
    m_iz_star: tuple[float, ...]
    all_used: bool
    m_star_inverse: tuple[float, float, float, float, float, float, float, float, float] | None = None
    normal_det_unit: float = 0.0
    features: NDArray[np.float64] | None = None
    m_iz_index: NDArray[np.intp] | None = None


def _singular_values_squared(g: tuple[float, float, float, float, float, float]) -> tuple[float, float]:
    """(largest, smallest) eigenvalue of the symmetric 3x3 [[g0, g1, g2], [g1, g3, g4], [g2, g4, g5]].

    Closed form (trigonometric solution of the characteristic cubic); its absolute error is a few eps
    times the largest eigenvalue, far below the COLLINEAR_TOL**2 ratio it is compared with.
    """
    a00, a01, a02, a11, a12, a22 = g
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    if p == 0.0:
        return q, q
    b00, b11, b22, b01, b02, b12 = b00 / p, b11 / p, b22 / p, a01 / p, a02 / p, a12 / p
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    phi = math.acos(max(-1.0, min(1.0, r))) / 3.0
    return q + 2.0 * p * math.cos(phi), q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


def planar_target(
    m_star: ArrayLike, *, camera_height_tol: float = CAMERA_HEIGHT_TOL, collinear_tol: float = COLLINEAR_TOL
) -> PlanarTarget:
    """Prepare the desired points m* (N, 3) (or (N, 2)) for ``planar_homography_top_rows``.

    Raises the errors of ``as_normalized_points`` for m* itself; the errors that also depend on the
    current points' checks coming first (too few points, camera height, collinear) are kept in the
    target and raised when it is used.
    """
    ms = as_normalized_points(m_star, "m_star")
    used = np.abs(ms[:, 2]) >= camera_height_tol
    used_rows = tuple(np.flatnonzero(used).tolist())
    M = ms[used]  # rows [1, m_iy*, m_iz*] of eqs. (16)-(17)
    n, k = ms.shape[0], M.shape[0]
    _, ys, zs = M.T.tolist()
    # The normal equations are formed in centred, scaled coordinates u = (m_iy* - c_y)/s_y,
    # v = (m_iz* - c_z)/s_z: that keeps their condition number near that of the point spread instead of
    # growing with the target's offset from the optical axis (it is squared by the normal equations).
    c_y, c_z = (sum(ys) / k, sum(zs) / k) if k else (0.0, 0.0)
    s_y = math.sqrt(sum([(y - c_y) ** 2 for y in ys]) / k) if k else 0.0
    s_z = math.sqrt(sum([(z - c_z) ** 2 for z in zs]) / k) if k else 0.0
    s_y, s_z = s_y or 1.0, s_z or 1.0
    terms = tuple(
        (u, v, u * u, u * v, v * v, z)
        for u, v, z in [((y - c_y) / s_y, (z - c_z) / s_z, z) for y, z in zip(ys, zs, strict=True)]
    )
    unusable: GeometryError | None = None
    collinear = None
    if n < 3:
        unusable = TooFewPointsError(f"a planar homography needs at least 3 points, got {n}")
    elif k < 3:
        low = np.flatnonzero(~used).tolist()
        unusable = PointAtCameraHeightError(
            f"points {low} lie at camera height (|m_iz*| < {camera_height_tol}): eq. (15) gives no depth "
            f"ratio for them, leaving {k} usable of the 3 needed"
        )
    else:
        # M^T M: its eigenvalues are M's squared singular values.
        (g00, g01, g02), (_, g11, g12), (_, _, g22) = (M.T @ M).tolist()
        largest, smallest = _singular_values_squared((g00, g01, g02, g11, g12, g22))
        if not smallest >= collinear_tol * collinear_tol * largest:
            s = np.linalg.svd(M, compute_uv=False)
            collinear = (
                f"the desired points are collinear in the image (singular values {s.round(6).tolist()}): "
                "eqs. (16)-(17) do not determine H"
            )
    m_star_inverse = None
    normal_det_unit = 0.0
    if n == 3 and k == 3 and collinear is None:
        (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = np.linalg.inv(M).tolist()
        m_star_inverse = (i00, i01, i02, i10, i11, i12, i20, i21, i22)
        (u0, v0, *_), (u1, v1, *_), (u2, v2, *_) = terms
        normal_det_unit = ((u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0)) ** 2  # det([1, u_i, v_i])^2
    features = m_iz_index = None
    if k >= MATRIX_SUMS_MIN_POINTS:
        t = np.array(terms)  # u, v, uu, uv, vv, m_iz*
        features = np.column_stack([t[:, 5], t[:, 5] * t[:, 0], t[:, 5] * t[:, 1], np.ones(k), t[:, :5]])
        features.setflags(write=False)
        m_iz_index = np.repeat(np.arange(2, 3 * k, 3), 3).reshape(k, 3)
        m_iz_index.setflags(write=False)
    ys, zs = ys or [0.0], zs or [0.0]
    return PlanarTarget(
        m_star=ms,
        used=used,
        used_rows=used_rows,
        terms=terms,
        m_star_sum=(float(k), sum(ys), sum(zs)),
        bounds=(min(ys), max(ys), min(zs), max(zs)),
        frame=(c_y, s_y, c_z, s_z),
        m_iy_star=tuple(ys) if k else (),
        m_iz_star=tuple(zs) if k else (),
        all_used=k == n,
        unusable=unusable,
        collinear=collinear,
        m_star_inverse=m_star_inverse,
        normal_det_unit=normal_det_unit,
        features=features,
        m_iz_index=m_iz_index,
    )


def _raise_opposite_sides(target: PlanarTarget, m_iz: list[float]) -> None:
    wrong = [k for k, mz, t in zip(target.used_rows, m_iz, target.terms, strict=True) if mz * t[5] <= 0.0]
    raise PointBehindCameraError(
        f"points {wrong}: m_iz and m_iz* have opposite signs, so "
        "x_i*/x_i = m_iz/m_iz* <= 0 (a point behind a camera, or a wrong correspondence)"
    )


_SINGULAR_NORMAL_EQUATIONS = (
    "the normal equations of eqs. (16)-(17) are singular (weights m_iz^2 collapse the desired points "
    "onto a line): eqs. (16)-(17) do not determine H"
)


def planar_homography_top_rows(
    target: PlanarTarget, m: ArrayLike
) -> tuple[TopRows, list[float], list[float], NDArray[np.float64]]:
    """Eqs. (15)-(17) for the current points m (N, 3) against a prepared target, in one pass.

    Returns (H's top rows, m_iy and m_iz of the used points, m normalized to rows [1, m_iy, m_iz]: m
    itself, not a copy, when it already is). Raises what ``planar_homography_from_points`` raises, in
    the same order. Three usable points take the exact solution (``three_point_top_rows``), many the
    matrix-product sums; both equal ``normal_equations_top_rows``'s solution up to rounding.
    """
    a = np.asarray(m, dtype=float)  # m itself when it already is float64
    if a.ndim != 2 or a.shape[1] != 3:
        a = as_normalized_points(a, "m")  # raises for a wrong shape; (N, 2) becomes [1, m_iy, m_iz]
    if a.shape[0] != target.m_star.shape[0]:
        as_normalized_points(a, "m")  # m's own errors come first
        raise TooFewPointsError(f"m has {a.shape[0]} points but m_star has {target.m_star.shape[0]}")
    if target.all_used:
        xs, m_iy, m_iz = a.T.tolist()
        if xs.count(1.0) != len(xs):  # not normalized, or x_i <= 0, NaN, infinite
            a = as_normalized_points(a, "m")  # raises for the latter, naming the points
            xs, m_iy, m_iz = a.T.tolist()
        used = a
    else:
        a = as_normalized_points(a, "m")  # the unused points are validated too
        used = a[list(target.used_rows)]
        xs, m_iy, m_iz = used.T.tolist()
    if target.m_star_inverse is not None:
        return three_point_top_rows(target, a, m_iy, m_iz), m_iy, m_iz, a
    if target.features is None:
        return normal_equations_top_rows(target, a, m_iy, m_iz), m_iy, m_iz, a
    # The twelve sums of normal_equations_top_rows as one product: rows m_iz [1, m_iy, m_iz] against
    # the prepared m_iz* [1, u, v] (giving the right-hand sides) and [1, u, v, u^2, u v, v^2] (the matrix).
    # Those rows are used * m_iz with m_iz repeated to used's shape by one flat take: numpy multiplies
    # equal shapes in its fast loop, while broadcasting used * used[:, 2:] costs ~0.6 us more. The
    # products are the same and come out C-contiguous whatever m's memory order, so BLAS sums them in one
    # order (the broadcast kept an F-ordered m's order, which BLAS rounds differently in the last bits).
    weighted = used * used.ravel()[target.m_iz_index]
    (
        (r10, r11, r12, _, _, _, _, _, _),
        (r20, r21, r22, _, _, _, _, _, _),
        (_, _, _, s00, s01, s02, s11, s12, s22),
    ) = np.dot(weighted.T, target.features).tolist()
    if not math.isfinite(s00 + r10 + r20):
        as_normalized_points(a, "m")  # a NaN or infinity in m_iy or m_iz reaches one of these sums
    if target.unusable is not None:
        raise type(target.unusable)(str(target.unusable))
    if min(map(operator.mul, m_iz, target.m_iz_star)) <= 0.0:
        _raise_opposite_sides(target, m_iz)
    if target.collinear is not None:
        raise CollinearPointsError(target.collinear)
    h = _solve_normal_equations(target.frame, s00, s01, s02, s11, s12, s22, r10, r11, r12, r20, r21, r22)
    return h, m_iy, m_iz, a


def three_point_top_rows(target: PlanarTarget, m: NDArray[np.float64], m_iy: list[float], m_iz: list[float]) -> TopRows:
    """Eqs. (16)-(17) for exactly three points: h_1 = M^{-1} [m_iz*/m_iz], h_2 = M^{-1} [m_iy m_iz*/m_iz].

    A = diag(m_iz) M is square, so the least-squares solution of ``normal_equations_top_rows`` is the
    exact one; M^{-1} (rows [1, m_iy*, m_iz*]) is ``target.m_star_inverse``. m_iy, m_iz: the current
    points (m, (3, 3), normalized, for the error message of a non-finite point). Raises as
    ``normal_equations_top_rows`` does, in the same order: NonFiniteInputError, PointBehindCameraError
    (m_iz and m_iz* of opposite signs), CollinearPointsError (the weighted normal equations' determinant,
    normal_det_unit * prod m_iz^2, not positive: an m_iz at the edge of underflow).
    """
    inverse = target.m_star_inverse
    if inverse is None:
        raise ValueError("three_point_top_rows needs a target of three usable, non-collinear points")
    y0, y1, y2 = m_iy
    z0, z1, z2 = m_iz
    if not math.isfinite(y0 + y1 + y2 + z0 + z1 + z2):
        as_normalized_points(m, "m")  # names the point
    zs0, zs1, zs2 = target.m_iz_star
    if z0 * zs0 <= 0.0 or z1 * zs1 <= 0.0 or z2 * zs2 <= 0.0:
        _raise_opposite_sides(target, m_iz)
    zzz = z0 * z1 * z2
    if not target.normal_det_unit * zzz * zzz > 0.0:
        raise CollinearPointsError(_SINGULAR_NORMAL_EQUATIONS)
    b0, b1, b2 = zs0 / z0, zs1 / z1, zs2 / z2  # eq. (15): x_i/x_i*
    c0, c1, c2 = b0 * y0, b1 * y1, b2 * y2
    i00, i01, i02, i10, i11, i12, i20, i21, i22 = inverse
    return (
        i00 * b0 + i01 * b1 + i02 * b2,
        i10 * b0 + i11 * b1 + i12 * b2,
        i20 * b0 + i21 * b1 + i22 * b2,
        i00 * c0 + i01 * c1 + i02 * c2,
        i10 * c0 + i11 * c1 + i12 * c2,
        i20 * c0 + i21 * c1 + i22 * c2,
    )


def normal_equations_top_rows(
    target: PlanarTarget, m: NDArray[np.float64], m_iy: list[float], m_iz: list[float]
) -> TopRows:
    """Eqs. (16)-(17) by the 3x3 normal equations (module docstring), summed in one pass over the points.

    The reference form, for any number of points: m (N, 3) normalized, m_iy, m_iz of the used points.
    Raises NonFiniteInputError, the target's own error (too few points, camera height),
    PointBehindCameraError (m_iz and m_iz* of opposite signs), CollinearPointsError, in that order.
    """
    s00 = s01 = s02 = s11 = s12 = s22 = r10 = r11 = r12 = r20 = r21 = r22 = 0.0
    opposite = False
    for y, z, (u, v, uu, uv, vv, z_star) in zip(m_iy, m_iz, target.terms, strict=True):
        w = z * z
        c1 = z * z_star
        c2 = c1 * y
        if c1 <= 0.0:
            opposite = True
        s00 += w
        s01 += w * u
        s02 += w * v
        s11 += w * uu
        s12 += w * uv
        s22 += w * vv
        r10 += c1
        r11 += c1 * u
        r12 += c1 * v
        r20 += c2
        r21 += c2 * u
        r22 += c2 * v
    if not math.isfinite(s00 + r10 + r20):
        as_normalized_points(m, "m")  # a NaN or infinity in m_iy or m_iz reaches one of these sums
    if target.unusable is not None:
        raise type(target.unusable)(str(target.unusable))
    if opposite:
        _raise_opposite_sides(target, m_iz)
    if target.collinear is not None:
        raise CollinearPointsError(target.collinear)
    return _solve_normal_equations(target.frame, s00, s01, s02, s11, s12, s22, r10, r11, r12, r20, r21, r22)


def _solve_normal_equations(
    frame: tuple[float, float, float, float],
    s00: float,
    s01: float,
    s02: float,
    s11: float,
    s12: float,
    s22: float,
    r10: float,
    r11: float,
    r12: float,
    r20: float,
    r21: float,
    r22: float,
) -> TopRows:
    """H's top rows from the symmetric 3x3 normal equations S h_j = r_j in the centred, scaled basis."""
    # Solved with the adjugate.
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    c11 = s00 * s22 - s02 * s02
    c12 = s01 * s02 - s00 * s12
    c22 = s00 * s11 - s01 * s01
    det = s00 * c00 + s01 * c01 + s02 * c02
    if not det > 0.0:
        raise CollinearPointsError(_SINGULAR_NORMAL_EQUATIONS)
    inv = 1.0 / det
    # Back from the centred, scaled basis [1, u, v] to [1, m_iy*, m_iz*].
    c_y, s_y, c_z, s_z = frame
    h01 = (c01 * r10 + c11 * r11 + c12 * r12) * inv / s_y
    h02 = (c02 * r10 + c12 * r11 + c22 * r12) * inv / s_z
    h11 = (c01 * r20 + c11 * r21 + c12 * r22) * inv / s_y
    h12 = (c02 * r20 + c12 * r21 + c22 * r22) * inv / s_z
    h00 = (c00 * r10 + c01 * r11 + c02 * r12) * inv - h01 * c_y - h02 * c_z
    h10 = (c00 * r20 + c01 * r21 + c02 * r22) * inv - h11 * c_y - h12 * c_z
    return (h00, h01, h02, h10, h11, h12)


def homography_top_rows_reference(
    m: ArrayLike, m_star: ArrayLike, *, camera_height_tol: float = CAMERA_HEIGHT_TOL
) -> NDArray[np.float64]:
    """H's top rows (2, 3) by eqs. (15)-(17) in numpy, as the module docstring states them: read this first.

    For every point off camera height (|m_iz*| >= camera_height_tol), eq. (15) x_i*/x_i = m_iz/m_iz*
    turns eqs. (16)-(17), multiplied through by m_iz*, into rows of two linear systems sharing A:

        A = diag(m_iz) M,   M = [1, m_iy*, m_iz*],   A h_1 = m_iz*,   A h_2 = m_iy m_iz*

    solved by least squares (exact for three points). ``planar_homography_top_rows`` computes the same
    through a prepared ``PlanarTarget`` (the normal equations in a centred basis, the exact inverse for
    three points, one matrix product for many; tested equal). No degenerate case is named here: use the
    fast path for its errors.
    """
    m = np.asarray(m, dtype=float)
    m_star = np.asarray(m_star, dtype=float)
    m, m_star = m / m[:, :1], m_star / m_star[:, :1]
    used = np.abs(m_star[:, 2]) >= camera_height_tol
    m, m_star = m[used], m_star[used]
    A = m[:, 2:3] * m_star  # diag(m_iz) [1, m_iy*, m_iz*]
    b = np.column_stack([m_star[:, 2], m[:, 1] * m_star[:, 2]])  # (16), (17)
    h, *_ = np.linalg.lstsq(A, b, rcond=None)
    return h.T


def homography_from_top_rows(h: TopRows) -> NDArray[np.float64]:
    """The 3x3 H of eq. (10) from its top rows; the third row is [0, 0, 1] (eq. 11)."""
    return np.array([[h[0], h[1], h[2]], [h[3], h[4], h[5]], [0.0, 0.0, 1.0]])


def homography_rms_residual(h: TopRows, target: PlanarTarget, m_iy: list[float], m_iz: list[float]) -> float:
    """sqrt(mean((A h - b)^2)) over both systems (16)-(17), summed point by point (no cancellation)."""
    h00, h01, h02, h10, h11, h12 = h
    total = 0.0
    for y, z, ys, zs in zip(m_iy, m_iz, target.m_iy_star, target.m_iz_star, strict=True):
        e1 = z * (h00 + h01 * ys + h02 * zs) - zs
        e2 = z * (h10 + h11 * ys + h12 * zs) - y * zs
        total += e1 * e1 + e2 * e2
    return math.sqrt(total / (2 * len(m_iz)))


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
    try:
        target = planar_target(m_star, camera_height_tol=camera_height_tol, collinear_tol=collinear_tol)
    except GeometryError:
        as_normalized_points(m, "m")  # m's own errors come first
        raise
    h, m_iy, m_iz, _ = planar_homography_top_rows(target, m)
    return PlanarHomographyEstimate(
        H=homography_from_top_rows(h), used=target.used, rms_residual=homography_rms_residual(h, target, m_iy, m_iz)
    )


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
