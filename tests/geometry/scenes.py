"""Random planar-motion scenes with ground truth, shared by the geometry tests.

A scene is a target plane (unit normal n* pointing from F* to the plane, distance d* > 0), points on
it expressed in F*, and a robot pose (x, y, theta) in F*. Everything follows Fang et al. 2002,
eqs. (5)-(10), computed from ``wmr_hil.geometry.planar`` only (no homography code involved).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from wmr_hil.geometry.planar import (
    euclidean_homography,
    normalized_points,
    points_in_current_frame,
    q_from_pose,
)

#: Scenes keep every point this far in front of both cameras (m) ...
MIN_DEPTH = 0.3
#: ... and this far off camera height (|m_iz*| and |m_iz|), away from eq. (15)'s singularity.
MIN_ABS_MZ = 0.02
#: |q|/d* at least this: below it n* is unobservable (``NormalPolicy.min_translation``).
MIN_TRANSLATION = 0.05


@dataclass(frozen=True)
class Scene:
    n_star: NDArray[np.float64]
    d_star: float
    points_star: NDArray[np.float64]  # (N, 3) in F*
    x: float
    y: float
    theta: float

    @property
    def q_over_d_star(self) -> NDArray[np.float64]:
        return q_from_pose(self.x, self.y, self.theta) / self.d_star

    @property
    def H(self) -> NDArray[np.float64]:
        """Eq. (10): the ground-truth Euclidean homography."""
        return euclidean_homography(self.theta, self.q_over_d_star, self.n_star)

    @property
    def points(self) -> NDArray[np.float64]:
        """The points in F (eq. 5)."""
        return points_in_current_frame(self.points_star, self.x, self.y, self.theta)

    @property
    def m(self) -> NDArray[np.float64]:
        return normalized_points(self.points)

    @property
    def m_star(self) -> NDArray[np.float64]:
        return normalized_points(self.points_star)


def normal(azimuth: float, elevation: float) -> NDArray[np.float64]:
    """Unit normal of a plane facing the camera: azimuth about Z, elevation towards Z (rad)."""
    ce = math.cos(elevation)
    return np.array([ce * math.cos(azimuth), ce * math.sin(azimuth), math.sin(elevation)])


def plane_points(
    rng: np.random.Generator, n_star: NDArray[np.float64], d_star: float, n_points: int, half_size: float = 0.6
) -> NDArray[np.float64]:
    """n_points random points on the plane n*^T P = d*, in a square of side 2 half_size around d* n*."""
    u = np.cross(n_star, [0.0, 0.0, 1.0])
    u = np.array([0.0, 1.0, 0.0]) if np.linalg.norm(u) < 1e-9 else u / np.linalg.norm(u)
    w = np.cross(n_star, u)
    a = rng.uniform(-half_size, half_size, (n_points, 1))
    b = rng.uniform(-half_size, half_size, (n_points, 1))
    return d_star * n_star + a * u + b * w


def random_pose(rng: np.random.Generator) -> tuple[float, float, float]:
    """A start pose behind and beside the goal, heading within ~30 degrees of it."""
    return rng.uniform(-1.0, 0.0), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)


def well_placed(scene: Scene) -> bool:
    """Every point in front of both cameras and off camera height, and the pose observably far from F*."""
    if (scene.points_star[:, 0] < MIN_DEPTH).any() or (scene.points[:, 0] < MIN_DEPTH).any():
        return False
    if (np.abs(scene.m_star[:, 2]) < MIN_ABS_MZ).any() or (np.abs(scene.m[:, 2]) < MIN_ABS_MZ).any():
        return False
    if np.linalg.norm(scene.q_over_d_star) < MIN_TRANSLATION:
        return False
    # Not collinear in the desired image (smallest singular value of rows [1, m_iy*, m_iz*]).
    s = np.linalg.svd(scene.m_star, compute_uv=False)
    return bool(s[-1] > 1e-2 * s[0])


def random_scene(rng: np.random.Generator, *, tilted: bool, n_points: int | None = None) -> Scene:
    """A well-placed random scene: a vertical wall (n_z* = 0) or a plane tilted by 0.2-0.8 rad."""
    while True:
        elevation = rng.uniform(0.2, 0.8) * rng.choice([-1.0, 1.0]) if tilted else 0.0
        n_star = normal(rng.uniform(-0.6, 0.6), elevation)
        d_star = rng.uniform(1.0, 4.0)
        count = int(rng.integers(3, 7)) if n_points is None else n_points
        scene = Scene(n_star, d_star, plane_points(rng, n_star, d_star, count), *random_pose(rng))
        if well_placed(scene):
            return scene


def moved(rng: np.random.Generator, scene: Scene) -> Scene:
    """The same target seen from another random well-placed pose (n* is a constant of the task)."""
    while True:
        other = Scene(scene.n_star, scene.d_star, scene.points_star, *random_pose(rng))
        if well_placed(other):
            return other
