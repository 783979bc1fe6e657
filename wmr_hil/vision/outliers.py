"""Outlier rejection: a point that breaks the planar homography with the taught image is dropped.

All the target's points lie on one plane, so under planar motion the current and desired normalized
points satisfy m_i ~ H m_i* with H's third row [0, 0, 1] (Fang et al. 2002, eqs. 10-11, 15-17). A
misidentified point, a reflection or a KLT track that slid onto another edge does not. The law must
never see it: one such point biases the least-squares H and hence e_t, theta and the depth ratio (28).

``planar_inliers`` is RANSAC over that model: minimal sets of 3 points give H exactly
(``planar_homography_from_points``); a point is an inlier when H m_i* lands within ``threshold_px``
of the measured m_i, measured in (undistorted) pixels: |K (pi(H m_i*) - pi(m_i))| with pi the
projection to the image plane. Hypotheses are scored by MSAC, sum(min(e_i, threshold)^2), not by
inlier count: a minimal set that contains a moderately displaced point bends H just enough to keep
every point under the threshold and would win a count. The best consensus is refitted on all its
inliers (least squares) and the inliers recomputed once. A frame whose fit to all points leaves
every point within half the threshold skips RANSAC (the common case: ~50x cheaper for 24 points).
All minimal sets are tried when there are few points, else a seeded random sample (deterministic).

A camera on a [mount] (docs/mount.md) is fitted as its virtual level camera sees the points, where the
planar model holds again: m and m* are the level camera's (``vision.level_camera``), and each transfer
error is still measured in the mounted camera's (undistorted) pixels. The default, level mount is the
paper's camera, every result as before.

``model="projective"`` runs the same loop over the 8-dof homography (``homography_from_points_dlt``,
4-point sets), for a camera whose motion is not quite planar (a tilted mount). It is weaker: among
8 points it bends to absorb a 4 px displacement with every residual under 0.6 px, which the 6-dof
planar model cannot. Use "planar" whenever the planar-motion assumption of the law holds anyway.

Identifiability: with N points and a 3-point model, k outliers can be told apart only if the
N - k >= 4 inliers outvote them; with N = 4 any 3 fit exactly, so a single outlier is ambiguous
and ``planar_inliers`` returns all points as inliers with ``identifiable=False`` (N = 5 for
"projective"). A marker gives 4 points: two markers (8 points) are the least for rejection to work.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError, GeometryError, TooFewPointsError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.homography import (
    PlanarTarget,
    TopRows,
    as_normalized_points,
    homography_from_points_dlt,
    homography_from_top_rows,
    planar_homography_from_points,
    planar_homography_top_rows,
    planar_target,
)
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount
from wmr_hil.vision.level_camera import level_m_from_pixels, undistorted_pixels_from_level_m
from wmr_hil.vision.points import ImagePoints


@dataclass(frozen=True)
class OutlierSettings:
    """[outliers]: RANSAC threshold (px), model (planar or projective), sample budget and seed."""

    threshold_px: float = 2.0
    model: str = "planar"
    max_iterations: int = 200
    seed: int = 0

    def __post_init__(self) -> None:
        if self.threshold_px <= 0:
            raise ConfigError("[outliers] threshold_px must be positive")
        if self.model not in ("planar", "projective"):
            raise ConfigError(f"[outliers] model must be planar or projective, got {self.model!r}")
        if self.max_iterations < 1:
            raise ConfigError("[outliers] max_iterations must be at least 1")


@dataclass(frozen=True)
class InlierResult:
    """Which of the matched points agree with one homography (``inliers`` (N,)), the homography
    (paper normalized coordinates, m ~ H m*), and each point's
    transfer error in pixels (N,). ``identifiable`` is False when there are too few points to tell."""

    inliers: NDArray[np.bool_]
    H: NDArray[np.float64]
    errors_px: NDArray[np.float64]
    identifiable: bool


def _undistorted_pixels(m: NDArray[np.float64], K: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pixels of an ideal (distortion-free) camera K for paper normalized points m (N, 3)."""
    xy = np.stack([-m[:, 1] / m[:, 0], -m[:, 2] / m[:, 0]], axis=1)  # OpenCV normalized (frames.py)
    return xy @ K[:2, :2].T + K[:2, 2]


def _transfer_errors(
    H: NDArray[np.float64], m: NDArray[np.float64], m_star: NDArray[np.float64], K, mount: Mount = PAPER_MOUNT
) -> NDArray:
    """|K (pi(H m_i*) - pi(m_i))| (N,) in the mounted camera's undistorted pixels, m and m* the level
    camera's; inf for a point the model puts behind the camera."""
    pred = m_star @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        if mount.is_level:
            err = np.linalg.norm(_undistorted_pixels(pred, K) - _undistorted_pixels(m, K), axis=1)
        else:
            pred_uv = undistorted_pixels_from_level_m(pred / pred[:, :1], K, mount)
            err = np.linalg.norm(pred_uv - undistorted_pixels_from_level_m(m, K, mount), axis=1)
    err[~np.isfinite(err) | (pred[:, 0] <= 0)] = np.inf
    return err


class PlanarFit(NamedTuple):
    """Eqs. (15)-(17) fitted to a frame's points: H's top rows, and each point's transfer error (px)."""

    h: TopRows
    errors_px: list[float]


def planar_fit_errors(
    target: PlanarTarget, m: NDArray[np.float64], K: NDArray[np.float64], mount: Mount = PAPER_MOUNT
) -> PlanarFit:
    """Eqs. (15)-(17) fitted to the current points m (N, 3) against a prepared m* (``planar_target``),
    and each point's transfer error in undistorted pixels, |K (pi(H m_i*) - pi(m_i))| (inf for a
    point the fit puts behind the camera): what ``planar_inliers`` computes, in plain floats (for
    3-16 points numpy's per-call overhead costs more than the arithmetic). With a tilted ``mount``,
    m and m* are its level camera's and the errors are in the mounted camera's pixels
    (``_transfer_errors``, numpy: the level camera's rotation back is the cost).

    Raises what ``planar_homography_from_points`` raises for a degenerate set. Fang et al. 2002,
    eqs. (10), (15)-(17)."""
    h, _, _, a = planar_homography_top_rows(target, m)
    if not mount.is_level:
        errors = _transfer_errors(homography_from_top_rows(h), a, target.m_star, K, mount)
        return PlanarFit(h, errors.tolist())
    h00, h01, h02, h10, h11, h12 = h
    fx, skew, fy = float(K[0, 0]), float(K[0, 1]), float(K[1, 1])
    errors = []
    for (_, m_y, m_z), (_, ys, zs) in zip(a.tolist(), target.m_star.tolist(), strict=True):
        ratio = h00 + h01 * ys + h02 * zs  # x_i / x_i* = H_X . m*
        if not ratio > 0.0:
            errors.append(math.inf)
            continue
        # predicted minus measured m = [1, H_Y . m* / ratio, m_z* / ratio]; OpenCV's x = -m_y, y = -m_z
        dy = (h10 + h11 * ys + h12 * zs) / ratio - m_y
        dz = zs / ratio - m_z
        error = math.hypot(fx * dy + skew * dz, fy * dz)
        errors.append(error if math.isfinite(error) else math.inf)
    return PlanarFit(h, errors)


def _planar_fit(m: NDArray[np.float64], m_star: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Eqs. (16)-(17): H with third row [0, 0, 1], or None for a degenerate set."""
    try:
        return planar_homography_from_points(m, m_star).H
    except GeometryError:
        return None


def _projective_fit(m: NDArray[np.float64], m_star: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The 8-dof homography m ~ H m* (DLT), or None for a degenerate set."""
    try:
        return homography_from_points_dlt(m, m_star)
    except GeometryError:
        return None


def planar_inliers(
    m: ArrayLike,
    m_star: ArrayLike,
    intrinsics: Intrinsics,
    settings: OutlierSettings,
    mount: Mount = PAPER_MOUNT,
) -> InlierResult:
    """MSAC-RANSAC over the planar-motion homography (or a projective one) between matched points.

    Args:
        m, m_star: current and desired paper normalized points (N, 3), rows matched: the ``mount``'s
            level camera's (``vision.level_camera``; the default mount: the camera's own).
        intrinsics: the camera, for the pixel threshold (K only: the points are already undistorted).
        mount: where the errors are measured: the mounted camera's pixels.
    Raises TooFewPointsError for fewer points than a minimal set (3 planar, 4 projective), or when no
    minimal set leaves 3 points (4) within the threshold.
    """
    m = as_normalized_points(m, "m")
    m_star = as_normalized_points(m_star, "m_star")
    n = m.shape[0]
    if m_star.shape[0] != n:
        raise TooFewPointsError(f"{n} current points but {m_star.shape[0]} desired ones")
    K = intrinsics.K
    fit, size = (_planar_fit, 3) if settings.model == "planar" else (_projective_fit, 4)
    if n < size:
        raise TooFewPointsError(f"{settings.model} outlier rejection needs at least {size} points, got {n}")
    if n <= size + 1:  # every minimal set fits exactly: one bad point cannot be outvoted
        H = fit(m, m_star)
        if H is None:
            raise TooFewPointsError(f"the {n} points are degenerate (collinear or at camera height)")
        errors = _transfer_errors(H, m, m_star, K, mount)
        return InlierResult(np.ones(n, dtype=bool), H, errors, identifiable=False)

    # Fast path (the usual frame, no outlier): the fit to every point leaves each within half the
    # threshold. A displaced point pulls that fit by ~1/N of its error only, so it shows a residual
    # near its full displacement and sends the frame to RANSAC.
    H = fit(m, m_star)
    if H is not None:
        errors = _transfer_errors(H, m, m_star, K, mount)
        if (errors <= 0.5 * settings.threshold_px).all():
            return InlierResult(np.ones(n, dtype=bool), H, errors, identifiable=True)
    samples = list(itertools.combinations(range(n), size))
    if len(samples) > settings.max_iterations:
        rng = np.random.default_rng(settings.seed)
        samples = [tuple(rng.choice(n, size, replace=False)) for _ in range(settings.max_iterations)]
    best_cost = np.inf
    best_mask = np.zeros(n, dtype=bool)
    for sample in samples:
        H = fit(m[list(sample)], m_star[list(sample)])
        if H is None:
            continue
        err = _transfer_errors(H, m, m_star, K, mount)
        cost = float(np.sum(np.minimum(err, settings.threshold_px) ** 2))
        if cost < best_cost:
            best_cost, best_mask = cost, err <= settings.threshold_px
    H = fit(m[best_mask], m_star[best_mask]) if best_mask.sum() >= size else None
    if H is None:
        raise TooFewPointsError(
            f"no {size} of the {n} points agree on a {settings.model} homography within {settings.threshold_px} px"
        )
    errors = _transfer_errors(H, m, m_star, K, mount)
    inliers = errors <= settings.threshold_px
    if inliers.sum() >= size:
        refit = fit(m[inliers], m_star[inliers])
        if refit is not None:
            H, errors = refit, _transfer_errors(refit, m, m_star, K, mount)
            inliers = errors <= settings.threshold_px
    return InlierResult(inliers, H, errors, identifiable=True)


def reject_outliers(
    current: ImagePoints,
    desired: ImagePoints,
    intrinsics: Intrinsics,
    settings: OutlierSettings,
    mount: Mount = PAPER_MOUNT,
) -> tuple[ImagePoints, InlierResult]:
    """The points of ``current`` that have a desired (taught) counterpart and agree with the
    homography between the two views; the points without a counterpart are dropped too, and so are
    those the ``mount``'s level camera cannot see (no level image point: never the taught target's).

    ``desired`` holds the taught ids and pixels; both are in the same camera (``intrinsics``, on
    ``mount``), and the homography is its level camera's.
    """
    found, uv_star = desired.lookup(current.ids)
    m = level_m_from_pixels(current.uv[found], intrinsics, mount)
    m_star = level_m_from_pixels(uv_star[found], intrinsics, mount)
    if not mount.is_level:
        seen = np.isfinite(m).all(axis=1) & np.isfinite(m_star).all(axis=1)
        found[np.flatnonzero(found)[~seen]] = False
        m, m_star = m[seen], m_star[seen]
    matched = current.subset(found)
    result = planar_inliers(m, m_star, intrinsics, settings, mount)
    return matched.subset(result.inliers), result


class _LastFit(NamedTuple):
    """``fit_pixels``' last call: its key (ids, the pixels' bytes) and its result."""

    key: tuple[tuple[int, ...], bytes]
    fit: PlanarFit | None


class TaughtTargets:
    """The taught points m* prepared (``planar_target``) for each subset of ids a view shows, once per
    subset: ids come and go with the view, so at most ``max_size`` subsets are kept.

    Get one with ``taught_targets``: a pipeline's dot tracker and outlier rejector, built from the same
    taught image and camera, then share it, and ``fit_pixels`` fits a frame's points once for both."""

    def __init__(
        self,
        ids: tuple[int, ...],
        uv_star: NDArray[np.float64],
        intrinsics: Intrinsics,
        max_size: int = 64,
        mount: Mount = PAPER_MOUNT,
    ) -> None:
        self.index = {i: k for k, i in enumerate(ids)}
        self.intrinsics = intrinsics
        self.mount = mount
        self.K = intrinsics.K
        self._m_star = level_m_from_pixels(uv_star, intrinsics, mount)
        self._max_size = max_size
        self._targets: dict[tuple[int, ...], PlanarTarget | None] = {}
        # the last fit_pixels call and its result, one tuple: a reader never pairs a key with the wrong fit
        self._last: _LastFit | None = None

    def usable(self, ids: tuple[int, ...]) -> PlanarTarget | None:
        """m* of ``ids`` (all taught), prepared; None if they cannot fit eqs. (15)-(17) (collinear,
        at camera height, or a point the mount's level camera cannot see)."""
        target = self._targets.get(ids, False)
        if target is False:
            if len(self._targets) >= self._max_size:
                self._targets.clear()
            m_star = self._m_star[[self.index[i] for i in ids]]
            try:
                target = planar_target(m_star) if np.isfinite(m_star).all() else None
            except GeometryError:
                target = None
            if target is not None and (target.unusable is not None or target.collinear is not None):
                target = None
            self._targets[ids] = target
        return target

    def fit(self, ids: tuple[int, ...], m: NDArray[np.float64]) -> PlanarFit | None:
        """``planar_fit_errors`` of the points m (rows in ``ids``' order; the mount's level camera's)
        against m* of ``ids``; None where those cannot fit (``usable``) or the fit is degenerate
        (GeometryError, also for a point the level camera cannot see: NaN)."""
        target = self.usable(ids)
        if target is None:
            return None
        try:
            return planar_fit_errors(target, m, self.K, self.mount)
        except GeometryError:
            return None

    def fit_pixels(self, ids: tuple[int, ...], uv: NDArray[np.float64]) -> PlanarFit | None:
        """``fit`` of pixels uv (N, 2) in this camera. The last call is remembered: the tracker and the
        outlier rejector fit the same points of a frame, and the second gets the first's result (the
        same inputs, so the same floats). Callers must not change what it returns."""
        key = (ids, np.ascontiguousarray(uv, dtype=np.float64).tobytes())
        last = self._last
        if last is not None and last.key == key:
            return last.fit
        fit = self.fit(ids, level_m_from_pixels(uv, self.intrinsics, self.mount))
        self._last = _LastFit(key, fit)
        return fit


def taught_targets(
    ids: tuple[int, ...] | list[int], uv_star: ArrayLike, intrinsics: Intrinsics, mount: Mount = PAPER_MOUNT
) -> TaughtTargets:
    """The process's TaughtTargets of one taught image (ids, pixels) in one camera on one mount: the
    same instance for the same inputs (at most 16 kept), so everything built from that image shares
    its prepared m* and its last fit. Its results are pure functions of their inputs: sharing changes
    no output."""
    uv = np.ascontiguousarray(uv_star, dtype=np.float64).reshape(-1, 2)
    return _taught_targets(tuple(int(i) for i in ids), uv.tobytes(), intrinsics, mount)


@functools.lru_cache(maxsize=16)
def _taught_targets(ids: tuple[int, ...], uv_bytes: bytes, intrinsics: Intrinsics, mount: Mount) -> TaughtTargets:
    uv = np.frombuffer(uv_bytes, dtype=np.float64).reshape(-1, 2).copy()
    return TaughtTargets(ids, uv, intrinsics, mount=mount)


class OutlierRejector:
    """``reject_outliers`` against one desired image, with m* prepared once per set of ids.

    The usual frame has no outlier and takes ``planar_inliers``' fast path (the fit to every point
    leaves each within half the threshold, or there are too few points to outvote one); with m*
    prepared (``planar_target``) and the fit in plain floats (``planar_fit_errors``) that costs
    ~20 us instead of ~150. Anything else goes to ``reject_outliers`` itself: the same result.
    """

    def __init__(
        self, desired: ImagePoints, intrinsics: Intrinsics, settings: OutlierSettings, mount: Mount = PAPER_MOUNT
    ) -> None:
        self.desired = desired
        self.intrinsics = intrinsics
        self.settings = settings
        self.mount = mount  # fitted through its level camera (module docstring)
        self._targets = taught_targets(desired.ids, desired.uv, intrinsics, mount)

    def __call__(self, current: ImagePoints) -> tuple[ImagePoints, InlierResult]:
        fit = self._fast(current)
        if fit is None:
            return reject_outliers(current, self.desired, self.intrinsics, self.settings, self.mount)
        h, errors = fit
        n = len(current)
        return current, InlierResult(np.ones(n, dtype=bool), homography_from_top_rows(h), np.array(errors), n > 4)

    def kept(self, current: ImagePoints) -> ImagePoints:
        """``self(current)``'s points alone (raising what it raises), without building its InlierResult."""
        if self._fast(current) is None:
            return reject_outliers(current, self.desired, self.intrinsics, self.settings, self.mount)[0]
        return current

    def _fast(self, current: ImagePoints) -> PlanarFit | None:
        """The fit when it keeps every point (``planar_inliers``' fast path); None: ask reject_outliers."""
        n = len(current)
        if self.settings.model == "planar" and n >= 3 and all(i in self._targets.index for i in current.ids):
            # None: not fittable, or degenerate; reject_outliers raises the matching error then
            fit = self._targets.fit_pixels(current.ids, current.uv)
            if fit is not None and (n <= 4 or max(fit.errors_px) <= 0.5 * self.settings.threshold_px):
                return fit
        return None
