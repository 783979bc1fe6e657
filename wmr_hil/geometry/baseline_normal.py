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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from wmr_hil.errors import DegenerateHomographyError
from wmr_hil.geometry.decomposition import Candidate, candidate_pair
from wmr_hil.geometry.estimate import in_front_of_target
from wmr_hil.geometry.homography import planar_homography_top_rows, planar_target
from wmr_hil.geometry.planar import q_from_pose, wrap_angle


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
