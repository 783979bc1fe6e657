"""What calibration gets wrong about the camera as mounted, measured from the views (docs/mount.md,
"Estimating the mount from the views", eqs. (E1)-(E12)).

Two estimates, both least squares with a Gauss-Newton covariance scaled by the residuals (E6):

* ``level_tilt_from_homographies`` / ``level_tilt_from_views`` (item 3 of issue 20): under planar
  motion the Euclidean homography of the virtual level camera has third row [0, 0, 1] (Fang et al.
  2002, eq. 11). The mounted camera sees H = C^-1 H_level C (E2), C the rotation that levels its
  normalized points; the pitch and roll that bring the measured views closest to that structure are
  the camera's effective tilt (E3), (E5). A vertical principal-point error acts as a pitch of
  cy_error / fy and differs from one only in second-order field-angle terms (E4), far below a
  detector's noise: the two are not told apart, and the estimate is the effective pitch, which is
  what leveling the points needs. Yaw and a horizontal principal-point error leave the structure
  exactly as it is: they are not observable here.
* ``mount_from_motion`` (item 5): from board views taken while the robot drives a short known motion
  (odometry: a straight segment and a turn on the spot), the mount's yaw, pitch, roll and its forward and
  left offset (planar hand-eye calibration): the turn's camera rotation axis is the robot's up axis in
  the camera (pitch, roll, E7), the straight segment's camera translation is the robot's heading (yaw),
  the turn's camera translation the offset (E8), refined on the board corners' reprojection (E9)-(E10).
  The height of the optical centre (``up``) does not change under planar motion: it is not observable.

Around them: ``views_with`` and ``tilt_resolved`` for an online estimate (the views worth keeping,
and when the tilt is known well enough to correct for), and ``pose_effects_of_intrinsics_std``, what
each calibrated value's standard deviation does to the pose at the teach distance (E11)-(E12).

Frames as in ``wmr_hil.geometry.mount``: the paper's (X forward, Y left, Z up), normalized points
m = [1, m_y, m_z] (eq. 2); R_robot_from_camera = Rz(yaw) Ry(pitch) Rx(roll).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels, normalized_from_pixels, pixels_from_m
from wmr_hil.geometry.decomposition import decomposition_with_normal
from wmr_hil.geometry.frames import C_PAPER_FROM_OPENCV
from wmr_hil.geometry.homography import (
    homography_from_points_dlt,
    homography_top_rows_reference,
    planar_homography_from_points,
)
from wmr_hil.geometry.mount import Mount, rotation_robot_from_camera
from wmr_hil.geometry.planar import points_in_current_frame

#: Relative condition number of J^T J above which the views do not determine the parameters.
ILL_CONDITIONED = 1e12
#: RMS change of the residuals per unit of a parameter below which the views do not see it at all.
NO_EFFECT = 1e-8
#: Gauss-Newton iterations (the problems here converge in 3-5 from the closed-form start).
GN_ITERATIONS = 20
#: A turn between two views smaller than this (rad) says nothing of the rotation axis (E7).
MIN_TURN = 0.02
#: A straight segment (two views less than MIN_TURN apart in heading) shorter than this (m) fixes no yaw.
MIN_STRAIGHT = 0.05


class LevelTilt(NamedTuple):
    """The camera's effective tilt from the planar-motion structure of its views (E3)-(E6).

    pitch, roll: rad, the mount's signs (pitch positive down, roll positive lifting the image's left);
    the pitch is the *effective* one, the mount's pitch plus cy_error / fy (E4); pitch_std, roll_std:
    one standard deviation of each; correlation: of pitch and roll; rms_residual: the residuals'
    noise s = sqrt(|r|^2 / dof), in normalized image units (times fy: px) for ``level_tilt_from_views``,
    third-row units (E3) for ``level_tilt_from_homographies``; views: the views used; dof: residuals
    minus parameters.
    """

    pitch: float
    roll: float
    pitch_std: float
    roll_std: float
    correlation: float
    rms_residual: float
    views: int
    dof: int


class MountFit(NamedTuple):
    """The mount from a known planar motion (E7)-(E10), and one standard deviation of each value.

    mount: yaw, pitch, roll (rad), forward, left (m) estimated, ``up`` as given (not observable);
    *_std: their standard deviations; rms_px: the corners' reprojection noise sqrt(|r|^2 / dof) (px);
    views, dof.
    """

    mount: Mount
    yaw_std: float
    pitch_std: float
    roll_std: float
    forward_std: float
    left_std: float
    rms_px: float
    views: int
    dof: int


class BoardSighting(NamedTuple):
    """One view of the board with the robot's odometry pose when it was taken.

    object_points: (N, 3) board metres (Z = 0); image_points: (N, 2) pixels; x, y (m), theta (rad):
    the robot's pose in the odometry frame (X forward, Y left at the start, theta counter-clockwise).
    """

    object_points: NDArray[np.float64]
    image_points: NDArray[np.float64]
    x: float
    y: float
    theta: float


def _rx(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def level_correction(pitch: float, roll: float) -> NDArray[np.float64]:
    """C of eq. (E1): m_level ~ C m for the camera's measured normalized points m (3x3).

    C = Ry(pitch) Rx(roll), the mount's rotation without its yaw (``level_m``'s with yaw 0).
    """
    return _ry(pitch) @ _rx(roll)


def pitch_from_cy_error(cy_error: float, fy: float) -> float:
    """Eq. (E4): the pitch (rad) a principal point believed ``cy_error`` px below the true one acts as.

    m_z = -(v - cy)/fy, so a believed cy larger by e adds e/fy to every m_z; a pitch p of the camera
    (positive down) makes m_z^level = (m_z - p)/(1 + p m_z) ~ m_z - p - p m_z^2. The two agree up to the
    p m_z^2 (and p m_y m_z) terms of the field angle, 0.04 px for a 1 px error 0.2 rad off axis.
    """
    return cy_error / fy


def homographies_from_views(m_views: Sequence[ArrayLike], m_star: ArrayLike) -> list[NDArray[np.float64]]:
    """The full 3x3 homographies m ~ H m* (eq. 10, no planar-motion constraint) of each view's normalized
    points (N, 3) against the reference view's m* (same points, same order), by the DLT
    (``homography_from_points_dlt``, H33 = 1): the measurement of eq. (E2)."""
    return [homography_from_points_dlt(m, m_star) for m in m_views]


def third_row_residuals(H: ArrayLike, C: ArrayLike) -> tuple[float, float]:
    """Eq. (E3): (G31, G32) / G33 of G = C H C^-1, zero when the leveled homography has the planar
    structure [0, 0, 1] of eq. (11) (H's scale is free: only the ratios are measured)."""
    C = np.asarray(C, dtype=float)
    G = C @ np.asarray(H, dtype=float) @ np.linalg.inv(C)
    return float(G[2, 0] / G[2, 2]), float(G[2, 1] / G[2, 2])


class _GaussNewton(NamedTuple):
    """The parameters, their covariance, the residuals' noise s = sqrt(|r|^2 / dof) and dof."""

    params: NDArray[np.float64]
    covariance: NDArray[np.float64]
    rms: float
    dof: int


def _step(JtJ: NDArray[np.float64], J: NDArray[np.float64], r: NDArray[np.float64], what: str) -> NDArray[np.float64]:
    """The Gauss-Newton step solving J^T J dp = -J^T r; GeometryError when it is not finite (the views are
    so far from the model that the iteration left it: not planar motion, or a mismatched view)."""
    try:
        dp = np.linalg.solve(JtJ, -J.T @ r)
    except np.linalg.LinAlgError as err:
        raise GeometryError(f"the views do not fit the model of {what} ({err}): not planar motion?") from err
    if not np.isfinite(dp).all():
        raise GeometryError(f"the views do not fit the model of {what} (the iteration diverged): not planar motion?")
    return dp


def _gauss_newton(
    residuals: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    start: NDArray[np.float64],
    steps: NDArray[np.float64],
    what: str,
    inner: int = 0,
) -> _GaussNewton:
    """Least squares by Gauss-Newton with central-difference Jacobians, and its covariance
    s^2 (J^T J)^-1, s^2 = |r|^2 / (n - p - inner) (E6), ``inner`` the parameters solved inside
    ``residuals`` (variable projection). Raises GeometryError when J^T J is singular."""
    p = np.array(start, dtype=float)
    J = np.zeros((0, p.size))
    for _ in range(GN_ITERATIONS):
        r = residuals(p)
        J = np.empty((r.size, p.size))
        for k in range(p.size):
            e = np.zeros(p.size)
            e[k] = steps[k]
            J[:, k] = (residuals(p + e) - residuals(p - e)) / (2.0 * steps[k])
        JtJ = J.T @ J
        scale = np.sqrt(np.diag(JtJ))
        # A parameter whose residuals move by less than NO_EFFECT per unit (rms over them) is not seen
        # at all (rounding alone makes J nonzero); the others may still trade off (the condition).
        if (scale < NO_EFFECT * math.sqrt(r.size)).any() or np.linalg.cond(
            JtJ / np.outer(scale, scale)
        ) > ILL_CONDITIONED:
            raise GeometryError(f"the views do not determine {what} (J^T J singular): see docs/mount.md (E6)")
        dp = _step(JtJ, J, r, what)
        p += dp
        if np.all(np.abs(dp) < 1e-3 * steps):
            break
    r = residuals(p)
    dof = r.size - p.size - inner
    if dof <= 0:
        raise GeometryError(f"{r.size} residuals for {p.size} parameters: more views are needed for {what}")
    s2 = float(r @ r) / dof
    return _GaussNewton(p, s2 * np.linalg.inv(J.T @ J), math.sqrt(s2), dof)


def _level_tilt(fit: _GaussNewton, views: int, roll: float | None) -> LevelTilt:
    """The fit's LevelTilt; with the roll held (``roll`` given), its std is NaN: not estimated."""
    std = np.sqrt(np.diag(fit.covariance))
    held = roll is not None
    return LevelTilt(
        pitch=float(fit.params[0]),
        roll=float(roll) if held else float(fit.params[1]),
        pitch_std=float(std[0]),
        roll_std=math.nan if held else float(std[1]),
        correlation=0.0 if held else float(fit.covariance[0, 1] / (std[0] * std[1])),
        rms_residual=fit.rms,
        views=views,
        dof=fit.dof,
    )


#: Finite-difference steps (rad) of pitch and roll.
_TILT_STEPS = np.array([1e-5, 1e-5])


def level_tilt_from_homographies(H: Sequence[ArrayLike], *, roll: float | None = None) -> LevelTilt:
    """The pitch and roll that bring the measured homographies closest to planar motion, eqs. (E3), (E5).

    H: full 3x3 homographies of views against one reference view of the same camera
    (``homographies_from_views``), H ~ C^-1 H_level C (E2). Minimizes the third-row residuals (E3) of
    C H C^-1 over all views, from zero tilt; the covariance is Gauss-Newton's scaled by the residuals
    (E6), unweighted: as good as the views are alike in noise. ``level_tilt_from_views`` weighs the
    same information point by point and is about 3 times more precise (docs/mount.md).

    Yaw and a horizontal principal-point error leave the third row as it is (not measured); a vertical
    principal-point error is measured as the pitch it acts as (E4). Raises GeometryError when the
    views do not determine the tilt (no motion, or only translation along one direction: there the
    pitch alone is measured, holding the ``roll`` given, e.g. [mount]'s).
    """
    Hs = [np.asarray(h, dtype=float).reshape(3, 3) for h in H]

    def residuals(p: NDArray[np.float64]) -> NDArray[np.float64]:
        C = level_correction(p[0], p[1] if roll is None else roll)
        return np.array([third_row_residuals(h, C) for h in Hs]).ravel()

    n = 2 if roll is None else 1
    fit = _gauss_newton(residuals, np.zeros(n), _TILT_STEPS[:n], _tilt_name(roll))
    return _level_tilt(fit, len(Hs), roll)


def _tilt_name(roll: float | None) -> str:
    return "the camera's pitch and roll" if roll is None else "the camera's pitch"


def _views_residuals(
    tilt: NDArray[np.float64],
    ref: NDArray[np.float64],
    G: NDArray[np.float64],
    m_star: NDArray[np.float64],
    views: NDArray[np.float64],
    reference_weight: float = 1.0,
) -> NDArray[np.float64]:
    """Eq. (E5)'s residuals, (K + 1, N, 2): the reference view's measured m* against C^-1 [1, ref]
    (times ``reference_weight``), then view k's m against C^-1 G_k [1, ref] (ref (N, 2): the points'
    leveled m_y*, m_z*; G (K, 6): the views' planar homographies' top rows, third row [0, 0, 1])."""
    C_inv = level_correction(tilt[0], tilt[1]).T
    level = np.concatenate([np.ones((ref.shape[0], 1)), ref], axis=1)  # (N, 3)
    H = np.concatenate([G.reshape(-1, 2, 3), np.broadcast_to([[[0.0, 0.0, 1.0]]], (G.shape[0], 1, 3))], axis=1)
    seen = np.concatenate([level[None], np.einsum("kij,nj->kni", H, level)], axis=0) @ C_inv.T  # (K + 1, N, 3)
    observed = np.concatenate([m_star[None], views], axis=0)
    r = seen[..., 1:] / seen[..., :1] - observed[..., 1:]
    r[0] *= reference_weight
    return r


def level_tilt_from_views(
    m_views: Sequence[ArrayLike], m_star: ArrayLike, *, reference_frames: int = 1, roll: float | None = None
) -> LevelTilt:
    """The pitch and roll under which the views are best explained by planar motion, eqs. (E5)-(E6).

    m_views: each view's normalized points (N, 3), the same points in the same order as the reference
    view's m_star. All views, the reference one included, are measurements alike: the unknowns are the
    tilt, the points as the level camera sees them from the reference pose and each view's planar
    homography G_k (third row [0, 0, 1]), fitted together to the measured points (E5) by Gauss-Newton
    from ``level_tilt_from_homographies`` and eqs. (15)-(17). The residuals are image errors, so
    ``rms_residual`` times fy is the pixel noise (a check: it should match the detector's), and the
    covariance (E6) includes the reference view's own noise, which every view shares: a reference
    averaged over ``reference_frames`` frames (teach's goal image) weighs sqrt(reference_frames) times more.
    A motion along one straight line (teach's baseline) determines the pitch only (a roll about the
    direction of travel keeps it horizontal): give ``roll`` (e.g. [mount]'s) to hold it and estimate the pitch.
    """
    if reference_frames < 1:
        raise GeometryError(f"reference_frames must be at least 1, got {reference_frames}")
    w = math.sqrt(reference_frames)
    ms = np.asarray(m_star, dtype=float).reshape(-1, 3)
    ms = ms / ms[:, :1]
    vs = np.stack([np.asarray(m, dtype=float).reshape(-1, 3) for m in m_views]) if len(m_views) else np.zeros((0, 3))
    if vs.ndim != 3 or vs.shape[1:] != ms.shape:
        raise GeometryError("every view needs the reference view's points, in the same order")
    vs = vs / vs[..., :1]
    K, N = vs.shape[0], ms.shape[0]
    # From the homographies' estimate: from zero tilt a camera pitched towards the target sees it at
    # its own height (m_z* ~ 0), where eq. (15) divides by ~0.
    start = level_tilt_from_homographies(homographies_from_views(list(vs), ms), roll=roll)
    T = 1 if roll is not None else 2  # tilt parameters estimated
    tilt = np.array([start.pitch, start.roll])
    C = level_correction(tilt[0], tilt[1])
    leveled = ms @ C.T
    ref = leveled[:, 1:] / leveled[:, :1]
    level_star = np.concatenate([np.ones((N, 1)), ref], axis=1)
    G = np.empty((K, 6))
    for k, m in enumerate(vs):
        ml = m @ C.T
        G[k] = homography_top_rows_reference(ml / ml[:, :1], level_star).ravel()
    n_params = T + 2 * N + 6 * K
    n_res = 2 * N * (K + 1)
    if n_res - n_params <= 0:
        raise GeometryError(f"{K} views of {N} points: more views are needed for {_tilt_name(roll)}")
    # Columns of J: tilt (T), ref (2N, point n's y and z), G (6K, view k's six). A point's ref moves only
    # its own residuals and a view's G only its view's, so one perturbation of every point's y (or of
    # every view's j-th entry) at once gives all those columns: 20 evaluations make the whole J.
    rows_of_point = np.arange(n_res).reshape(K + 1, N, 2)
    J = np.zeros((n_res, n_params))
    r = _views_residuals(tilt, ref, G, ms, vs, w).ravel()
    for iteration in range(GN_ITERATIONS):
        J[:] = 0.0
        for j in range(T):
            e = np.zeros(2)
            e[j] = _TILT_STEPS[j]
            plus = _views_residuals(tilt + e, ref, G, ms, vs, w).ravel()
            minus = _views_residuals(tilt - e, ref, G, ms, vs, w).ravel()
            J[:, j] = (plus - minus) / (2 * e[j])
        for j in range(2):
            e = np.zeros((N, 2))
            e[:, j] = 1e-6
            d = (_views_residuals(tilt, ref + e, G, ms, vs, w) - _views_residuals(tilt, ref - e, G, ms, vs, w)) / 2e-6
            for n in range(N):
                J[rows_of_point[:, n].ravel(), T + 2 * n + j] = d[:, n].ravel()
        for j in range(6):
            e = np.zeros((K, 6))
            e[:, j] = 1e-6
            d = (_views_residuals(tilt, ref, G + e, ms, vs, w) - _views_residuals(tilt, ref, G - e, ms, vs, w)) / 2e-6
            for k in range(K):
                J[rows_of_point[k + 1].ravel(), T + 2 * N + 6 * k + j] = d[k + 1].ravel()
        JtJ = J.T @ J
        scale = np.sqrt(np.diag(JtJ))
        # Checked at the start only: the condition number's SVD costs more than the step's solve.
        if iteration == 0 and (
            (scale < NO_EFFECT * math.sqrt(n_res)).any()
            or np.linalg.cond(JtJ / np.outer(scale, scale)) > ILL_CONDITIONED
        ):
            raise GeometryError(f"the views do not determine {_tilt_name(roll)} (J^T J singular): docs/mount.md (E6)")
        dp = _step(JtJ, J, r, _tilt_name(roll))
        tilt[:T] += dp[:T]
        ref = ref + dp[T : T + 2 * N].reshape(N, 2)
        G = G + dp[T + 2 * N :].reshape(K, 6)
        r = _views_residuals(tilt, ref, G, ms, vs, w).ravel()
        if np.all(np.abs(dp[:T]) < 1e-3 * _TILT_STEPS[:T]):
            break
    dof = n_res - n_params
    covariance = float(r @ r) / dof * np.linalg.inv(JtJ)[:T, :T]
    fit = _GaussNewton(tilt[:T], covariance, math.sqrt(float(r @ r) / dof), dof)
    return _level_tilt(fit, K, roll)


def _rotvec_matrix(w: NDArray[np.float64]) -> NDArray[np.float64]:
    R, _ = cv2.Rodrigues(np.asarray(w, dtype=float).reshape(3, 1))
    return np.asarray(R, dtype=float)


def _axis_vector(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """sin(angle) times the rotation axis of R (its skew-symmetric part)."""
    return 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def tilt_from_up_axis(u: ArrayLike) -> tuple[float, float]:
    """(pitch, roll) of eq. (E7) from the robot's up axis seen in the camera's paper frame, u = R^T e_z
    = [-sin pitch, cos pitch sin roll, cos pitch cos roll] (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    u = np.asarray(u, dtype=float) / np.linalg.norm(u)
    return math.atan2(-u[0], math.hypot(u[1], u[2])), math.atan2(u[1], u[2])


def _camera_in_board(
    s: BoardSighting, intrinsics: Intrinsics
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """PnP of one sighting: Q (camera paper frame -> board), o (camera centre in the board), and R, t
    of p_cv = R P + t."""
    ok, rvec, tvec = cv2.solvePnP(
        np.asarray(s.object_points, dtype=np.float64),
        np.asarray(s.image_points, dtype=np.float64),
        intrinsics.K,
        np.asarray(intrinsics.dist, dtype=float) if intrinsics.dist else None,
        flags=cv2.SOLVEPNP_IPPE,
    )
    if not ok:
        raise GeometryError("the board's pose could not be found in a view (PnP failed)")
    R = _rotvec_matrix(rvec.ravel())
    t = tvec.ravel()
    return R.T @ C_PAPER_FROM_OPENCV.T, -R.T @ t, R, t


def mount_from_motion_closed_form(sightings: Sequence[BoardSighting], intrinsics: Intrinsics, up: float = 0.0) -> Mount:
    """The planar hand-eye solution of eqs. (E7)-(E8), from the board's pose in each view (PnP).

    (E7) over every pair of views i, j the camera's rotation Q_i^T Q_j = R^T Rz(theta_j - theta_i) R
    turns about u = R^T e_z: the turns' axes, signed by the odometry's turn, give pitch and roll.
    (E8) the camera centre's displacement, leveled (L = Ry(pitch) Rx(roll)) into d, satisfies
    Rz(yaw) d = Rz(theta_i)^T (p_j - p_i) + (Rz(theta_j - theta_i) - I) c, linear in (cos yaw, sin yaw,
    c_x, c_y): the straight segments fix the yaw, the turns the offset c. Raises GeometryError without
    a turn (pitch, roll) or without a straight segment (yaw and the offset's direction trade off).
    """
    poses = [_camera_in_board(s, intrinsics) for s in sightings]
    axis = np.zeros(3)
    for i in range(len(sightings)):
        for j in range(i + 1, len(sightings)):
            turn = sightings[j].theta - sightings[i].theta
            if abs(turn) >= MIN_TURN:
                axis += math.copysign(1.0, turn) * _axis_vector(poses[i][0].T @ poses[j][0])
    if np.linalg.norm(axis) < 1e-9:
        raise GeometryError(
            f"no two views differ by a turn of {MIN_TURN} rad or more: turn on the spot while the board is seen"
        )
    straight = max(
        (
            math.hypot(b.x - a.x, b.y - a.y)
            for k, a in enumerate(sightings)
            for b in sightings[k + 1 :]
            if abs(b.theta - a.theta) < MIN_TURN
        ),
        default=0.0,
    )
    if straight < MIN_STRAIGHT:
        raise GeometryError(
            f"no two views of the same heading lie {MIN_STRAIGHT} m or more apart: drive a straight segment as well "
            "as the turn (without it the yaw and the offset's direction trade off)"
        )
    pitch, roll = tilt_from_up_axis(axis)
    L = _ry(pitch) @ _rx(roll)
    rows, rhs = [], []
    for i in range(len(sightings)):
        for j in range(i + 1, len(sightings)):
            si, sj = sightings[i], sightings[j]
            d = L @ poses[i][0].T @ (poses[j][1] - poses[i][1])
            b = _rz(si.theta)[:2, :2].T @ np.array([sj.x - si.x, sj.y - si.y])
            E = _rz(sj.theta - si.theta)[:2, :2] - np.eye(2)
            rows.append([d[0], -d[1], -E[0, 0], -E[0, 1]])
            rows.append([d[1], d[0], -E[1, 0], -E[1, 1]])
            rhs += [b[0], b[1]]
    A = np.asarray(rows)
    s = np.linalg.svd(A, compute_uv=False)
    if s[-1] < 1e-6 * s[0]:
        raise GeometryError(
            "the motion does not separate the yaw from the offset: drive a straight segment as well as a turn"
        )
    cos_yaw, sin_yaw, c_x, c_y = np.linalg.lstsq(A, np.asarray(rhs), rcond=None)[0]
    return _fitted_mount(float(c_x), float(c_y), up, math.atan2(sin_yaw, cos_yaw), pitch, roll)


def _fitted_mount(forward: float, left: float, up: float, yaw: float, pitch: float, roll: float) -> Mount:
    """The Mount of fitted values; GeometryError (not the config's error) for one no mount can be: a
    camera turned past 90 deg, or not finite, says the views and the odometry do not belong together."""
    try:
        return Mount(forward=forward, left=left, up=up, yaw=yaw, pitch=pitch, roll=roll)
    except ConfigError as err:
        raise GeometryError(
            f"the views and the odometry fit no mount ({err}): are the odometry's rows those of their images?"
        ) from err


def board_pixels_from_motion(
    mount: Mount, board_rotation: ArrayLike, board_origin: ArrayLike, s: BoardSighting, intrinsics: Intrinsics
) -> NDArray[np.float64]:
    """Eq. (E9): the pixels (N, 2) of a sighting's board points with the board at X_W = R_wb P + t_wb in
    the odometry frame, the robot at (x, y, theta) and the camera on ``mount`` (no distortion: compare
    with undistorted points)."""
    R_m = rotation_robot_from_camera(mount)
    P_w = np.asarray(s.object_points, float) @ np.asarray(board_rotation, float).T + np.asarray(board_origin, float)
    P_r = (P_w - np.array([s.x, s.y, 0.0])) @ _rz(s.theta)  # Rz(theta)^T (X_W - p)
    P_c = (P_r - mount.offset) @ R_m  # R^T (X_r - c), the camera's paper frame
    p_cv = P_c @ C_PAPER_FROM_OPENCV  # C^T P_c
    xy = p_cv[:, :2] / p_cv[:, 2:3]
    return np.stack([intrinsics.fx * xy[:, 0] + intrinsics.cx, intrinsics.fy * xy[:, 1] + intrinsics.cy], axis=1)


def mount_from_motion(sightings: Sequence[BoardSighting], intrinsics: Intrinsics, *, up: float = 0.0) -> MountFit:
    """Yaw, pitch, roll, forward and left of the mount from board views along a known planar motion.

    Starts from the closed form (E7)-(E8) and refines the mount together with the board's pose in the
    odometry frame on the corners' reprojection error (E9)-(E10); the covariance is Gauss-Newton's
    scaled by the residuals (E6). The odometry is taken as exact (over a short motion its error is
    small against the camera's; a slipping wheel shows as a large ``rms_px``). ``up`` is kept as given.
    """
    if len(sightings) < 3:
        raise GeometryError(f"{len(sightings)} views: the mount needs at least 3 (a straight segment and a turn)")
    start = mount_from_motion_closed_form(sightings, intrinsics, up)
    # The board in the odometry frame from the first view: X_W = p_0 + Rz(theta_0) (R C (R_0 P + t_0) + c).
    s0 = sightings[0]
    _, _, R0, t0 = _camera_in_board(s0, intrinsics)
    W = _rz(s0.theta) @ rotation_robot_from_camera(start) @ C_PAPER_FROM_OPENCV
    R_wb = W @ R0
    t_wb = np.array([s0.x, s0.y, 0.0]) + W @ t0 + _rz(s0.theta) @ start.offset
    w_wb, _ = cv2.Rodrigues(R_wb)
    measured = []
    for s in sightings:
        xy = normalized_from_pixels(s.image_points, intrinsics)  # undistorted
        measured.append(
            np.stack([intrinsics.fx * xy[:, 0] + intrinsics.cx, intrinsics.fy * xy[:, 1] + intrinsics.cy], 1)
        )
    observed = np.concatenate(measured).ravel()

    def unpack(p: NDArray[np.float64]) -> tuple[Mount, NDArray[np.float64], NDArray[np.float64]]:
        yaw, pitch, roll, forward, left = (float(v) for v in p[:5])
        mount = _fitted_mount(forward, left, up, yaw, pitch, roll)
        return mount, _rotvec_matrix(p[5:8]), p[8:11]

    def residuals(p: NDArray[np.float64]) -> NDArray[np.float64]:
        mount, R_b, t_b = unpack(p)
        return (
            np.concatenate([board_pixels_from_motion(mount, R_b, t_b, s, intrinsics) for s in sightings]).ravel()
            - observed
        )

    p0 = np.concatenate([[start.yaw, start.pitch, start.roll, start.forward, start.left], w_wb.ravel(), t_wb])
    fit = _gauss_newton(residuals, p0, np.full(p0.size, 1e-6), "the mount")  # rad and m alike
    std = np.sqrt(np.diag(fit.covariance))
    mount, _, _ = unpack(fit.params)
    return MountFit(
        mount=mount,
        yaw_std=float(std[0]),
        pitch_std=float(std[1]),
        roll_std=float(std[2]),
        forward_std=float(std[3]),
        left_std=float(std[4]),
        rms_px=fit.rms,
        views=len(sightings),
        dof=fit.dof,
    )


class PoseEffect(NamedTuple):
    """What one calibrated value off by its std does to the pose estimate (E11)-(E12).

    parameter: its name (fx, fy, cx, cy, k1, ...); std: its standard deviation (px, or unitless for
    distortion); tilt: rad, the pitch (cy) or yaw (cx) it acts as, std / f (E4), 0 for the others;
    theta: rad, the heading error; position: m, the position error, of the pose at the reference scene.
    """

    parameter: str
    std: float
    tilt: float
    theta: float
    position: float


#: The reference scene of E11, in units of d*: the robot this far behind the goal, this far to its
#: left and turned this much (rad); a square wall target of this side, centred this far below the axis.
EFFECT_BEHIND, EFFECT_LEFT, EFFECT_THETA = 0.5, 0.1, 0.1
EFFECT_SIDE, EFFECT_BELOW = 0.25, 0.1


def _pose_from_views(m: NDArray[np.float64], m_star: NDArray[np.float64], d_star: float) -> tuple[float, float, float]:
    """The pose (x, y, theta) in F* of eqs. (15)-(17) and the decomposition with the wall's n* = [1, 0, 0]."""
    d = decomposition_with_normal(planar_homography_from_points(m, m_star).H, [1.0, 0.0, 0.0])
    q = d.q_over_d_star * d_star
    x, y, _ = -d.R.T @ q  # eq. (7): q = -R [x, y, 0]
    return float(x), float(y), d.theta


def pose_effects_of_intrinsics_std(
    intrinsics: Intrinsics, fx: float, fy: float, cx: float, cy: float, dist: Sequence[float], d_star: float
) -> list[PoseEffect]:
    """Each calibrated value's std propagated to the pose at the teach distance ``d_star`` (m), (E11).

    The reference scene: a square wall target d* ahead of the goal (side EFFECT_SIDE d*, its centre
    EFFECT_BELOW d* below the camera), the robot EFFECT_BEHIND d* behind the goal, EFFECT_LEFT d* to its
    left, turned EFFECT_THETA rad. Its pixels are projected with ``intrinsics`` (the calibration) and read
    back, goal and current view alike, with one value off by its std; the pose of eqs. (15)-(17) and the
    decomposition with the wall's known normal is compared with the true one (E12). First order: each
    std alone, their correlations left out (OpenCV gives the stds only).
    """
    if not d_star > 0:
        raise GeometryError(f"the teach distance must be positive, got {d_star}")
    h = EFFECT_SIDE * d_star / 2
    z0 = -EFFECT_BELOW * d_star
    target = np.array([[d_star, h, z0 + h], [d_star, -h, z0 + h], [d_star, -h, z0 - h], [d_star, h, z0 - h]])
    pose = (-EFFECT_BEHIND * d_star, EFFECT_LEFT * d_star, EFFECT_THETA)
    uv_star = pixels_from_m(target / target[:, :1], intrinsics)
    P = points_in_current_frame(target, *pose)
    uv = pixels_from_m(P / P[:, :1], intrinsics)
    base = _pose_from_views(m_from_pixels(uv, intrinsics), m_from_pixels(uv_star, intrinsics), d_star)
    stds = {"fx": fx, "fy": fy, "cx": cx, "cy": cy}
    names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    stds.update({name: float(s) for name, s in zip(names, dist, strict=False)})
    out = []
    for name, std in stds.items():
        if name in ("fx", "fy", "cx", "cy"):
            believed = dataclasses.replace(intrinsics, **{name: getattr(intrinsics, name) + std})
        else:
            dist_b = list(intrinsics.dist) + [0.0] * max(0, 5 - len(intrinsics.dist))
            dist_b[names.index(name)] += std
            believed = dataclasses.replace(intrinsics, dist=tuple(dist_b))
        x, y, theta = _pose_from_views(m_from_pixels(uv, believed), m_from_pixels(uv_star, believed), d_star)
        tilt = std / intrinsics.fy if name == "cy" else std / intrinsics.fx if name == "cx" else 0.0
        out.append(PoseEffect(name, std, tilt, abs(theta - base[2]), math.hypot(x - base[0], y - base[1])))
    return out


#: A view is kept for the online tilt estimate when its points moved this much (normalized RMS, ~3 px
#: at f = 600) from every kept one: views much alike add little geometry, and the cap on the kept
#: views (the bundle of E5 grows with them) is better spent on views apart.
MIN_VIEW_MOTION = 0.005
#: The tilt counts as resolved when both stds, as pixels at the focal length, are under this (px). The
#: sweep's centred camera (ideal, 36 cases, polar_fov) succeeds 100 % with cy 0.1 px off, 86 % at 0.25
#: px, 83 % at 0.5; a roll of 0.05 deg (0.5 px at fy 610) gives 89 % (docs/mount.md).
RESOLVED_PX = 0.1


def views_with(
    kept: tuple[NDArray[np.float64], ...], m: ArrayLike, *, max_views: int = 40
) -> tuple[NDArray[np.float64], ...]:
    """The views an online estimate keeps after seeing the frame's normalized points m (N, 3, the
    reference's order): ``kept`` plus m when it moved MIN_VIEW_MOTION or more from each kept view (the
    oldest dropped beyond ``max_views``), else ``kept`` itself."""
    m = np.asarray(m, dtype=float).reshape(-1, 3)
    m = m / m[:, :1]
    for k in kept:
        if math.sqrt(float(np.mean((k[:, 1:] - m[:, 1:]) ** 2))) < MIN_VIEW_MOTION:
            return kept
    return (*kept, m)[-max_views:]


def tilt_resolved(tilt: LevelTilt, fy: float, max_px: float = RESOLVED_PX) -> bool:
    """Whether the tilt is known well enough to correct for (and a normal to be held, issue 20 item 3):
    its pitch and roll stds times fy under ``max_px``."""
    return tilt.pitch_std * fy <= max_px and tilt.roll_std * fy <= max_px


def pitch_resolved(tilt: LevelTilt, fy: float, max_px: float = RESOLVED_PX) -> bool:
    """Whether the pitch alone is known well enough to correct for: its std times fy under ``max_px``.
    What a straight baseline (teach's) can give: its roll is held (``roll_std`` NaN), not measured."""
    return tilt.pitch_std * fy <= max_px


def pitch_from_baseline(
    m_views: Sequence[ArrayLike], m_star: ArrayLike, *, reference_frames: int = 1, roll: float = 0.0
) -> LevelTilt | None:
    """The pitch a straight baseline's views give (teach's: straight back from the goal), the roll held
    at ``roll`` (a straight line does not determine it: ``level_tilt_from_views``); None when the views
    do not determine even the pitch (too few views or points, no motion). Views through [mount]'s level
    camera give the pitch left over by [mount] (then ``roll`` = 0 holds [mount]'s own roll)."""
    try:
        return level_tilt_from_views(m_views, m_star, reference_frames=reference_frames, roll=roll)
    except GeometryError:
        return None
