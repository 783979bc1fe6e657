"""n* from a short baseline of known motion: the two wall decompositions told apart by odometry.

One view of a wall target (n_z* = 0) has two exact decompositions of eq. (10), H = R + (q/d*) n*^T
(Fang et al. 2002; the two-fold ambiguity of Faugeras & Lustman 1988): the true (theta, q/d*, n*) and
a false one whose normal and translation nearly swap roles (on a wall yawed by 35 deg and a camera
backing straight out, the false n* is [1, 0, 0], exactly the default prior). The views alone need
motion that changes the false normal to tell them apart; what the robot knows of its own motion does
it with one view: the true candidate's q/d* points along the q = -R p (eq. 7) the odometry measured,
and its theta is the measured turn (Malis & Vargas 2007, "Deeper understanding of the homography
decomposition for vision-based control", INRIA RR-6303, sec. 4: a known translation direction selects
the solution).

``normal_from_baseline`` takes the taught view m* (at the goal, F*) and views taken from poses the
odometry measured in F* (say, driven straight back 0.3 m during teach), picks in each view the
candidate consistent with the motion, and returns the mean normal, its standard error and d*
(|q| / |q/d*|, the odometry's scale). Pure.

``normal_from_motion`` uses the known motion all the way instead of only to choose: with the poses
known, the plane is the one parameter left, w = n*/d* (eq. 8: a taught ray m_i* meets it at
m_bar_i* = m_i* / (w^T m_i*)), and every view's points are predicted by eq. (5). A least-squares fit
of w and the taught points themselves to the taught view and all the baseline views (a small bundle
adjustment, Gauss-Newton) has no two-fold ambiguity to resolve: the false decomposition does not
predict the views at the measured poses. It decides where the candidate choice cannot (a view
straight back from a wall facing the camera, whose two candidates noise pulls a few degrees apart
with nearly equal motion scores: 5 of 48 tune-seed teaches held no normal), and its standard error
is the fit's covariance at the points' noise, so it is small when the views agree. The teach verbs
and the simulator's teach use it; ``normal_from_baseline`` stays as the candidate-choice reference.
A focal-length error is not fitted: from views straight back it is not observable (the image
scale and the normal's sideways components enter as their product), and a known turn measures it
only as well as the odometry knows the angle (slip: about 3 % over 0.1 rad, no better than the 5 %
it would correct); it leaves n* biased by about atan(tan(angle to the axis) * error), 1.3 deg on the
35 deg walls at 5 %, and that bias changed no tune-seed outcome (the true normal held, or the
normal as the mis-scaled image shows it: 22 and 23 of 32 cases).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import DegenerateHomographyError
from wmr_hil.geometry.decomposition import Candidate, candidate_pair
from wmr_hil.geometry.estimate import in_front_of_target
from wmr_hil.geometry.homography import planar_homography_top_rows, planar_target
from wmr_hil.geometry.planar import points_in_current_frame, q_from_pose, wrap_angle


class BaselineView(NamedTuple):
    """A view m (N, 3 normalized points, the taught points' order) taken with the camera at the pose
    (x, y, theta) in F* the odometry measured (m, m, rad)."""

    m: ArrayLike
    x: float
    y: float
    theta: float


class TaughtNormal(NamedTuple):
    """n* as measured at teach time.

    n_star: unit normal in F* (three floats); std_deg: its standard error (deg, the views' angular
    spread over sqrt(views), and at least ``MIN_STD_DEG``); d_star: m, the plane's distance from the
    odometry's scale; views: the views that decided; separation_deg: the smallest angle between a
    deciding view's two candidate normals (small: the baseline barely tells them apart).
    """

    n_star: tuple[float, float, float]
    std_deg: float
    d_star: float
    views: int
    separation_deg: float


#: deg, the least standard error claimed: the odometry's own direction error (1 % track error over
#: a short baseline) limits how well a baseline can choose, whatever the views' spread.
MIN_STD_DEG = 0.5

#: deg: a view's two candidate normals closer than this are one normal (nothing to tell apart).
AGREE_DEG = 2.0


def motion_score(c: Candidate, q: tuple[float, float], theta: float) -> float:
    """How far candidate c is from the measured motion: the angle (rad) between its q/d* and the
    measured q (eq. 7), plus |theta_c - theta|. 0 for the true candidate of noise-free views."""
    angle = abs(wrap_angle(math.atan2(c.t_y, c.t_x) - math.atan2(q[1], q[0])))
    return angle + abs(wrap_angle(c.theta - theta))


def normal_from_baseline(
    m_star: ArrayLike,
    views: Sequence[BaselineView],
    min_translation: float = 0.05,
    min_margin: float = 0.05,
    point_std: float = 0.0,
    draws: int = 32,
) -> TaughtNormal:
    """n* from the taught view and views of known motion (module docstring).

    Each view's homography (eqs. 15-17) and its two decompositions (eq. 10); a view decides when it is
    observable (|q/d*| >= min_translation), the candidates' ``motion_score`` differ by at least
    min_margin (rad) or their normals agree within AGREE_DEG, and the better one puts the target in
    front of both cameras. The deciding views' normals are averaged with weights |q/d*|^2 (the
    conditioning of the normal grows with the baseline). Raises DegenerateHomographyError when no
    view decides (too short a baseline, or noise as large as the two candidates' difference): the
    caller then holds nothing rather than a guess.

    point_std: the standard deviation of the normalized points' m_y, m_z (pixel noise over f, of the
    averaged frames); given, ``draws`` copies of the views perturbed by it (seeded: the result is a
    function of its input) are solved again and std_deg is at least their RMS angle from the estimate,
    the noise's effect on n* (the views of one baseline share m*'s noise: their spread alone says
    too little). A focal-length error biases n* beyond this std.
    """
    nominal = _baseline_estimate(m_star, views, min_translation, min_margin)
    if point_std <= 0.0:
        return nominal
    rng = np.random.default_rng(0)
    n0 = np.asarray(nominal.n_star)
    angles = []
    for _ in range(draws):

        def noisy(m: ArrayLike) -> np.ndarray:
            a = np.array(m, dtype=float)
            a = a / a[:, :1]
            a[:, 1:] += rng.normal(0.0, point_std, (a.shape[0], 2))
            return a

        # Each draw takes its better-scoring candidate whatever the margin: what the noise does to the
        # choice made, not whether it is made.
        draw_views = [v._replace(m=noisy(v.m)) for v in views]
        try:
            n = _baseline_estimate(noisy(m_star), draw_views, min_translation, 0.0)
        except DegenerateHomographyError:
            angles.append(90.0)  # a draw with no view in front: it knows nothing
            continue
        angles.append(math.degrees(math.acos(min(1.0, abs(float(n0 @ np.asarray(n.n_star)))))))
    spread = math.sqrt(float(np.mean(np.square(angles))))
    return nominal._replace(std_deg=max(nominal.std_deg, spread))


def _baseline_estimate(
    m_star: ArrayLike, views: Sequence[BaselineView], min_translation: float, min_margin: float
) -> TaughtNormal:
    """``normal_from_baseline`` without the noise draws."""
    target = planar_target(m_star)
    normals, weights, d_stars, separations = [], [], [], []
    for view in views:
        q = q_from_pose(view.x, view.y, view.theta)
        h, m_iy, m_iz, _ = planar_homography_top_rows(target, view.m)
        pair = candidate_pair(h, target.m_star_sum)
        best, other = sorted(pair, key=lambda c: motion_score(c, (q[0], q[1]), view.theta))
        t = math.hypot(best.t_x, best.t_y)
        if t < min_translation or math.hypot(q[0], q[1]) < 1e-9:
            continue
        n = np.array([best.n_x, best.n_y, best.n_z])
        o = np.array([other.n_x, other.n_y, other.n_z])
        separation = math.degrees(math.acos(np.clip(n @ o / np.linalg.norm(n) / np.linalg.norm(o), -1, 1)))
        gap = motion_score(other, (q[0], q[1]), view.theta) - motion_score(best, (q[0], q[1]), view.theta)
        # The two agree (a motion along n*: one decomposition, twice): no choice to make.
        if (gap < min_margin and separation > AGREE_DEG) or not in_front_of_target(best, target, m_iy, m_iz):
            continue
        normals.append(n / np.linalg.norm(n))
        weights.append(t * t)
        d_stars.append(math.hypot(q[0], q[1]) / t)
        separations.append(separation)
    if not normals:
        raise DegenerateHomographyError(
            "no baseline view tells the two decompositions apart: drive a longer baseline, or one across the "
            "target's normal"
        )
    w = np.asarray(weights)
    mean = np.average(np.asarray(normals), axis=0, weights=w)
    mean /= np.linalg.norm(mean)
    spread = np.degrees(np.arccos(np.clip(np.asarray(normals) @ mean, -1.0, 1.0)))
    n_views = len(normals)
    std = math.sqrt(float(np.average(spread**2, weights=w))) / math.sqrt(n_views) if n_views > 1 else 0.0
    return TaughtNormal(
        (float(mean[0]), float(mean[1]), float(mean[2])),
        max(std, MIN_STD_DEG),
        float(np.average(d_stars, weights=w)),
        n_views,
        min(separations),
    )


#: Gauss-Newton iterations of ``normal_from_motion`` (it converges in 3-5 from a candidate's normal).
MOTION_ITERATIONS = 20


class MotionFit(NamedTuple):
    """``normal_from_motion``'s fit: w = n*/d* (1/m), the taught points' [y, z] (N, 2), the residuals'
    RMS (normalized units) and the covariance of w at unit point noise (3x3)."""

    w: NDArray[np.float64]
    m_star_yz: NDArray[np.float64]
    rms: float
    cov_w: NDArray[np.float64]


def predicted_views(
    w: NDArray[np.float64], m_star_yz: NDArray[np.float64], poses: Sequence[tuple[float, float, float]]
) -> NDArray[np.float64]:
    """The [y, z] of the taught points seen from each pose (K, N, 2): the ray m_i* = [1, y, z] meets the
    plane w^T m_bar = 1 at m_bar_i* = m_i* / (w^T m_i*) (eq. 8), seen from (x, y, theta) by eq. (5)."""
    rays = np.column_stack([np.ones(len(m_star_yz)), m_star_yz])
    points = rays / (rays @ w)[:, None]
    out = np.empty((len(poses), len(m_star_yz), 2))
    for k, (x, y, theta) in enumerate(poses):
        m_bar = points_in_current_frame(points, x, y, theta)
        out[k] = m_bar[:, 1:] / m_bar[:, :1]
    return out


#: rad and m: the odometry's heading and sideways error over a teach baseline (the slip of a 0.15-0.3 m
#: leg turns a differential base by about 0.005 rad: ``kinematics.odometry``'s model): the fit frees each
#: view's heading and sideways offset about the odometry's by these (a heading error of 0.005 rad
#: shifts the image 3 px at f = 600, beyond what any plane explains), keeping its distance, the scale.
ODOMETRY_HEADING_STD = 0.01
ODOMETRY_LATERAL_STD = 0.01


def _motion_residuals(
    params: NDArray[np.float64],
    observed: NDArray[np.float64],
    odometry: NDArray[np.float64],
    prior_weight: tuple[float, float],
) -> NDArray[np.float64]:
    """Observed minus predicted [y, z] of the taught view (row 0 of observed) and the views, then the
    views' headings and sideways offsets against the odometry's (x, y, theta rows), weighted."""
    n, k = observed.shape[1], odometry.shape[0]
    w, m_star_yz = params[:3], params[3 : 3 + 2 * n].reshape(n, 2)
    free = params[3 + 2 * n :].reshape(k, 2)  # (theta, y) per view
    poses = [(float(x), float(y), float(theta)) for x, (theta, y) in zip(odometry[:, 0], free, strict=True)]
    predicted = np.concatenate([m_star_yz[None], predicted_views(w, m_star_yz, poses)])
    prior = np.concatenate(
        [(free[:, 0] - odometry[:, 2]) * prior_weight[0], (free[:, 1] - odometry[:, 1]) * prior_weight[1]]
    )
    return np.concatenate([(observed - predicted).ravel(), prior])


def fit_plane_to_motion(
    m_star: ArrayLike, views: Sequence[BaselineView], w0: ArrayLike, point_std: float = 0.0
) -> MotionFit:
    """Gauss-Newton from w0 for w = n*/d*, the taught points and each view's heading and sideways offset
    (about the odometry's: ODOMETRY_HEADING_STD, ODOMETRY_LATERAL_STD, weighed against the points'
    noise point_std), a forward-difference Jacobian (3 + 2N + 2K parameters: teach time, not a hot
    path)."""

    def yz(m: ArrayLike) -> NDArray[np.float64]:
        a = np.asarray(m, dtype=float).reshape(-1, 3)
        return a[:, 1:] / a[:, :1]

    observed = np.stack([yz(m_star), *(yz(v.m) for v in views)])
    odometry = np.array([[v.x, v.y, v.theta] for v in views], dtype=float).reshape(-1, 3)
    params = np.concatenate([np.asarray(w0, dtype=float), observed[0].ravel(), odometry[:, [2, 1]].ravel()])
    n = observed.shape[1]
    sigma = max(point_std, 1e-9)
    # Noise-free (point_std 0) the odometry's weight is set again from the residual the views show, so
    # that the covariance weighs it as the data do.
    for _ in range(1 if point_std > 0.0 else 2):
        weight = (sigma / ODOMETRY_HEADING_STD, sigma / ODOMETRY_LATERAL_STD)
        params, r, jac = _gauss_newton(params, observed, odometry, weight)
        rms = float(np.sqrt(np.mean(r[: observed.size] ** 2)))
        sigma = max(point_std, rms, 1e-9)
    cov = np.linalg.pinv(jac.T @ jac)
    return MotionFit(params[:3], params[3 : 3 + 2 * n].reshape(n, 2), rms, cov[:3, :3])


def _gauss_newton(
    params: NDArray[np.float64],
    observed: NDArray[np.float64],
    odometry: NDArray[np.float64],
    weight: tuple[float, float],
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """``fit_plane_to_motion``'s iterations: the parameters, residuals and Jacobian at the end."""
    r = _motion_residuals(params, observed, odometry, weight)
    jac = np.empty((r.size, params.size))
    for _ in range(MOTION_ITERATIONS):
        for j in range(params.size):
            step = 1e-7 * max(1.0, abs(params[j]))
            shifted = params.copy()
            shifted[j] += step
            jac[:, j] = -(_motion_residuals(shifted, observed, odometry, weight) - r) / step
        delta = np.linalg.lstsq(jac, r, rcond=None)[0]
        params = params + delta
        r = _motion_residuals(params, observed, odometry, weight)
        if float(np.abs(delta).max()) < 1e-12:
            break
    return params, r, jac


def normal_from_motion(
    m_star: ArrayLike,
    views: Sequence[BaselineView],
    point_std: float,
    min_translation: float = 0.05,
) -> TaughtNormal:
    """n* and d* fitted to the taught view and views from poses the odometry measured (module docstring).

    Started from both candidate normals of the view farthest from the goal and from [1, 0, 0], the
    fit with the smallest residual is kept. point_std: the normalized points' standard deviation
    (pixel noise / f, of the averaged frames; 0: noise-free, the fit's residual is used, at least
    1e-9): the covariance of w at it gives std_deg (at least ``MIN_STD_DEG``). separation_deg: the
    angle from the farthest view's other candidate normal (small: the views barely tell them
    apart). Raises DegenerateHomographyError when no view moved |q|/d* >= min_translation (nothing
    to fit n* to), or the best fit puts the target behind a camera.
    """
    target = planar_target(m_star)
    far = max(views, key=lambda v: math.hypot(v.x, v.y), default=None)
    if far is None or math.hypot(far.x, far.y) < 1e-9:
        raise DegenerateHomographyError("no baseline view moved: drive a baseline to measure n*")
    h, *_ = planar_homography_top_rows(target, far.m)
    pair = candidate_pair(h, target.m_star_sum)
    q = q_from_pose(far.x, far.y, far.theta)
    starts = []
    for c in pair:
        t = math.hypot(c.t_x, c.t_y)
        if t < min_translation:
            continue
        d = math.hypot(q[0], q[1]) / t
        starts.append(np.array([c.n_x, c.n_y, c.n_z]) / d)
    if not starts:
        raise DegenerateHomographyError(
            "no baseline view tells the two decompositions apart: drive a longer baseline, or one across the "
            "target's normal"
        )
    starts.append(np.array([1.0, 0.0, 0.0]) / (math.hypot(q[0], q[1]) / math.hypot(pair[0].t_x, pair[0].t_y)))
    fits = []
    for w0 in starts:
        try:
            fit = fit_plane_to_motion(m_star, views, w0, point_std)
        except np.linalg.LinAlgError:
            continue
        if np.all(np.isfinite(fit.w)):
            fits.append(fit)
    best = min(fits, key=lambda f: f.rms) if fits else None
    rays = np.column_stack([np.ones(len(target.m_iy_star)), target.m_iy_star, target.m_iz_star])
    if best is None or not np.all(rays @ best.w > 0.0):
        raise DegenerateHomographyError("no plane in front of the goal camera fits the baseline views")
    w = best.w
    d_star = 1.0 / float(np.linalg.norm(w))
    n = w * d_star
    sigma = max(point_std, best.rms, 1e-9)
    tangent = (np.eye(3) - np.outer(n, n)) * d_star  # d(w/|w|)/dw
    cov_n = tangent @ best.cov_w @ tangent.T * sigma * sigma
    std = math.degrees(math.sqrt(max(float(np.trace(cov_n)), 0.0)))
    others = [c for c in pair if abs(np.dot([c.n_x, c.n_y, c.n_z], n)) < 1.0 - 1e-12] or list(pair)
    other = min(others, key=lambda c: float(np.dot([c.n_x, c.n_y, c.n_z], n)))
    separation = math.degrees(math.acos(min(1.0, abs(float(np.dot([other.n_x, other.n_y, other.n_z], n))))))
    moved = sum(1 for v in views if math.hypot(v.x, v.y) > 1e-9)
    return TaughtNormal((float(n[0]), float(n[1]), float(n[2])), max(std, MIN_STD_DEG), d_star, moved, separation)
