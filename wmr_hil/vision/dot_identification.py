"""Which detected dot is which taught point: ``identify_dots``.

The robot moves in a plane and the camera only yaws, so the Euclidean homography has H's Z row =
[0, 0, 1] (Fang et al. 2002, eq. (11)): with m = [1, m_y, m_z] (eq. 2) of the current image and m*
of the taught image,

    m_y (H_X . m*) - H_Y . m* = 0,        m_z (H_X . m*) = m_z*          (x_i / x_i* = H_X . m*)

are linear in the six unknowns H_X, H_Y (3 each): three correspondences fix them. Every ordered
triple of detections is tried against the triples of taught points, largest triangles first (pairs
that break the sign of m_z or a triangle's orientation, both kept by planar motion in front of the
board, are skipped; the rest solved at once as a batch of 6x6 systems, ``minimal_models``); each
candidate predicts every taught point and scores those landing within ``tol_px`` of a detection,
then their rms residual. Candidates must be physical: every taught point in front (x_i/x_i* > 0) and
det H > 0 (det H = d/d*: the camera stays on the board's front side; a mirrored assignment has det
H < 0). The best candidate is refitted to all its inliers by eqs. (15)-(17)'s least squares
(``wmr_hil.geometry.homography``, m* prepared once per set of ids by ``TaughtTargets``).

A camera on a [mount] pitched or rolled (docs/mount.md) is not in planar motion itself, its virtual
level camera is (eq. M3): with ``mount`` given, m and m* above are the level camera's
(``vision.level_camera``), so the model, the horizon band and the triangles' orientation hold again,
while predictions are still compared with the detections in the mounted camera's pixels. Taught
points the level camera cannot see (a ray behind it) are left out. The default mount is the
paper's camera: identification as before.

Limits: it needs calibrated intrinsics (the model lives in normalized coordinates) and at least 4
visible points (3 always fit exactly). With only 4 points the fourth is the only check, so clutter
near the board can, rarely, fit a wrong assignment within ``tol_px``: more dots make it robust. The
six-parameter model is looser than a planar motion (it does not force H - R to rank one), so a
pattern with a symmetry (a grid seen with one column out of view: a sideways shift by one spacing
explains it as well) is ambiguous: when a second, different assignment explains as many points
about as well (rms within max(3x the best's, 0.3 px)), identification refuses (returns None)
instead of guessing, and the tracker retries on the next frame. Targets with every point at camera
height (m_z* = 0) leave the scale of H unfixed and are refused too.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.homography import planar_homography_top_rows
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount
from wmr_hil.vision.level_camera import level_m_from_pixels, pixels_from_level_m
from wmr_hil.vision.outliers import TaughtTargets, taught_targets

#: Candidate (basis triple, detection triple) pairs solved at most, the largest taught triangles first.
MAX_CANDIDATES = 8000
#: |m_z| (normalized) under which a point counts as at camera height, either side of the horizon.
HORIZON_BAND = 0.02
#: A rival fitting its points within max(3x the best's rms, this) pixels rms is as good as the best.
AMBIGUOUS_RMS_PX = 0.3


@dataclass(frozen=True)
class Identification:
    """Taught ids of some detections: ``det_index[j]`` is the detection showing taught id ``ids[j]``."""

    ids: tuple[int, ...]
    det_index: tuple[int, ...]
    rms_px: float


@dataclass(frozen=True)
class IdentifySettings:
    tol_px: float = 3.0  # a predicted taught point this close to a detection explains it
    min_points: int = 4  # identified points needed (3 always fit exactly)
    max_detections: int = 16  # only the first this many detections are tried
    basis_triples: int = 84  # taught triples (largest triangles first) tried as minimal sets: all of 9

    def __post_init__(self) -> None:
        if self.tol_px <= 0 or self.min_points < 4 or self.max_detections < 4 or self.basis_triples < 1:
            raise ConfigError("identify: tol_px > 0, min_points >= 4, max_detections >= 4, basis_triples >= 1")


# --- the planar-motion model ---------------------------------------------------------------------


class PredictedPoints(NamedTuple):
    """Taught points m* carried into the current image by models h: m (..., N, 3), x_i/x_i* (..., N)."""

    m: NDArray[np.float64]
    ratio: NDArray[np.float64]


def predicted_points(h: NDArray[np.float64], m_star: NDArray[np.float64]) -> PredictedPoints:
    """m = [1, H_Y . m* / ratio, m_z* / ratio] of the taught m* (N, 3) under models h = [H_X, H_Y]
    (..., 6), with ratio = H_X . m* = x_i / x_i* (Fang et al. 2002, eqs. (10)-(11), (15))."""
    ratio = np.einsum("...j,nj->...n", h[..., :3], m_star)  # H_X . m* = x_i / x_i*
    y = np.einsum("...j,nj->...n", h[..., 3:], m_star)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.stack([np.ones_like(ratio), y / ratio, m_star[:, 2] / ratio], axis=-1)
    return PredictedPoints(m, ratio)


def physical(h: NDArray[np.float64], ratio: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Every taught point in front (x_i/x_i* > 0), and det H = H_XX H_YY - H_XY H_YX > 0 (camera on
    the board's front side), for models h (..., 6) and their ``PredictedPoints.ratio``."""
    det = h[..., 0] * h[..., 4] - h[..., 1] * h[..., 3]
    return (ratio > 1e-6).all(axis=-1) & (det > 1e-9)


def minimal_models(m_star: NDArray[np.float64], m: NDArray[np.float64]) -> tuple[NDArray, NDArray[np.bool_]]:
    """Exact models h = [H_X, H_Y] (C', 6) of C triples of correspondences, m* and m (C, 3, 3), and
    which of the C were solvable (C,) (the rows of h are theirs).

    Per point, the two linear equations of the module docstring, m_y (H_X . m*) - H_Y . m* = 0 and
    m_z (H_X . m*) = m_z*: a batch of 6x6 systems, solved at once (thousands of candidates; the
    least-squares fit of many points is ``wmr_hil.geometry.homography``'s)."""
    A = np.zeros((*m_star.shape[:-1], 2, 6))
    A[..., 0, :3] = m[..., 1:2] * m_star
    A[..., 0, 3:] = -m_star
    A[..., 1, :3] = m[..., 2:3] * m_star
    b = np.zeros((*m_star.shape[:-1], 2))
    b[..., 1] = m_star[..., 2]
    A, b = A.reshape(-1, 6, 6), b.reshape(-1, 6)
    ok = np.abs(np.linalg.det(A)) > 1e-12
    if not ok.any():
        return np.empty((0, 6)), ok
    return np.linalg.solve(A[ok], b[ok][..., None])[..., 0], ok


def _turn(tri: NDArray[np.float64]) -> NDArray[np.float64]:
    """Twice the signed area of triangles (..., 3, >=2) in their last two coordinates (m_y, m_z)."""
    y, z = tri[..., -2], tri[..., -1]
    return (y[..., 1] - y[..., 0]) * (z[..., 2] - z[..., 0]) - (z[..., 1] - z[..., 0]) * (y[..., 2] - y[..., 0])


def _basis_triples(m_star: NDArray[np.float64], count: int) -> list[tuple[int, int, int]]:
    """Taught point triples with the largest triangles in (m_y*, m_z*) (well-conditioned minimal sets)."""
    triples = list(itertools.combinations(range(m_star.shape[0]), 3))
    areas = np.abs(_turn(m_star[np.array(triples)]))
    order = np.argsort(-areas, kind="stable")[:count]
    return [triples[k] for k in order if areas[k] > 1e-9]


def assign_nearest(pred_uv: NDArray[np.float64], det_uv: NDArray[np.float64], tol: float) -> NDArray[np.int64]:
    """For each predicted point (N, 2) the detection within ``tol``, nearest first, one each; -1 if none."""
    dist = np.linalg.norm(pred_uv[:, None, :] - det_uv[None, :, :], axis=-1)
    dist[~np.isfinite(dist)] = np.inf
    out = np.full(pred_uv.shape[0], -1, dtype=np.int64)
    used = np.zeros(det_uv.shape[0], dtype=bool)
    for flat in np.argsort(dist, axis=None):
        i, j = divmod(int(flat), det_uv.shape[0])
        if dist[i, j] > tol:
            break
        if out[i] < 0 and not used[j]:
            out[i], used[j] = j, True
    return out


def identify_dots(
    det_uv: ArrayLike,
    taught_ids: tuple[int, ...],
    taught_uv: ArrayLike,
    intrinsics: Intrinsics,
    settings: IdentifySettings | None = None,
    mount: Mount = PAPER_MOUNT,
) -> Identification | None:
    """Which detections (K, 2) are which taught points (N, 2), both pixels of the camera on ``mount``
    (fitted through its level camera, module docstring); None when too few or ambiguous."""
    s = settings or IdentifySettings()
    det_uv = np.asarray(det_uv, float).reshape(-1, 2)
    taught_uv = np.asarray(taught_uv, float).reshape(-1, 2)
    taught_ids = tuple(taught_ids)
    m_star = level_m_from_pixels(taught_uv, intrinsics, mount)
    seen = np.isfinite(m_star).all(axis=1)
    if not seen.all():  # no level image point: not a point of a target in front
        taught_ids = tuple(i for i, k in zip(taught_ids, seen, strict=True) if k)
        taught_uv, m_star = taught_uv[seen], m_star[seen]
    k_det = min(det_uv.shape[0], s.max_detections)
    if k_det < s.min_points or taught_uv.shape[0] < s.min_points:
        return None
    det_uv = det_uv[:k_det]
    m_det = level_m_from_pixels(det_uv, intrinsics, mount)  # NaN rows fail every test below
    bases = _basis_triples(m_star, s.basis_triples)
    perms = np.array(list(itertools.permutations(range(k_det), 3)), dtype=np.int64)  # (P, 3)
    if not bases or perms.size == 0:
        return None
    basis = np.array(bases, dtype=np.int64)  # (B, 3), largest triangles first
    # Cheap necessary conditions before solving: z_i = z_i* with x_i/x_i* > 0 keeps the sign of m_z
    # (a band around the horizon may go either way), and det H > 0 keeps a triangle's orientation.
    band = HORIZON_BAND
    sz_t = np.where(np.abs(m_star[:, 2]) < band, 0.0, np.sign(m_star[:, 2]))
    sz_d = np.where(np.abs(m_det[:, 2]) < band, 0.0, np.sign(m_det[:, 2]))
    heights_agree = (sz_t[basis][:, None, :] * sz_d[perms][None, :, :] >= 0).all(axis=-1)
    same_turn = _turn(m_star[basis])[:, None] * _turn(m_det[perms])[None, :] > 0
    b_sel, p_sel = np.nonzero(heights_agree & same_turn)
    b_sel, p_sel = b_sel[:MAX_CANDIDATES], p_sel[:MAX_CANDIDATES]  # row-major: the largest bases first
    h, ok = minimal_models(m_star[basis[b_sel]], m_det[perms[p_sel]])
    if not ok.any():
        return None
    m_pred, ratio = predicted_points(h, m_star)
    phys = physical(h, ratio)
    if not phys.any():
        return None
    m_pred = m_pred[phys]
    c, n = m_pred.shape[:2]
    pred_uv = pixels_from_level_m(m_pred.reshape(-1, 3), intrinsics, mount).reshape(c, n, 2)
    dist = np.linalg.norm(pred_uv[:, :, None, :] - det_uv[None, None, :, :], axis=-1)  # (C, N, K)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    nearest = dist.min(axis=2)
    hit = nearest <= s.tol_px
    nearest_det = np.where(hit, dist.argmin(axis=2), -1)  # (C, N)
    # inliers: detections explained, each once (a squashed model may pile taught points onto one)
    ranked = np.sort(nearest_det, axis=1)
    inliers = (ranked[:, :1] >= 0).sum(axis=1) + ((ranked[:, 1:] != ranked[:, :-1]) & (ranked[:, 1:] >= 0)).sum(axis=1)
    rms = np.sqrt(np.where(hit, nearest**2, 0.0).sum(axis=1) / np.maximum(inliers, 1))
    score = inliers - np.minimum(rms / s.tol_px, 1.0)  # inliers first, then residuals
    best = int(np.argmax(score))
    if inliers[best] < s.min_points:
        return None
    # ambiguity: another candidate explaining as many points, about as well, with a different assignment
    rivals = (inliers == inliers[best]) & (rms <= max(3.0 * rms[best], AMBIGUOUS_RMS_PX))
    if (rivals & (nearest_det != nearest_det[best]).any(axis=1)).any():
        return None
    assignment = assign_nearest(pred_uv[best], det_uv, s.tol_px)
    targets = taught_targets(taught_ids, taught_uv, intrinsics, mount)
    return _refine(assignment, taught_ids, targets, m_star, m_det, det_uv, intrinsics, s)


def _refine(
    assignment: NDArray[np.int64],
    taught_ids: tuple[int, ...],
    targets: TaughtTargets,
    m_star: NDArray[np.float64],
    m_det: NDArray[np.float64],
    det_uv: NDArray[np.float64],
    intrinsics: Intrinsics,
    s: IdentifySettings,
) -> Identification | None:
    """Refit the model to every matched pair (eqs. (15)-(17), least squares), reassign once, and
    report the pixel rms."""
    for _ in range(2):
        sel = np.flatnonzero(assignment >= 0)
        target = targets.usable(tuple(taught_ids[i] for i in sel))
        if target is None:
            return None
        try:
            top_rows, *_ = planar_homography_top_rows(target, m_det[assignment[sel]])
        except GeometryError:
            return None
        h = np.array(top_rows)
        m_pred, ratio = predicted_points(h, m_star)
        if not physical(h, ratio):
            return None
        pred_uv = pixels_from_level_m(m_pred, intrinsics, targets.mount)
        assignment = assign_nearest(pred_uv, det_uv, s.tol_px)
    sel = np.flatnonzero(assignment >= 0)
    if sel.size < s.min_points:
        return None
    rms = float(np.sqrt(np.mean(np.sum((pred_uv[sel] - det_uv[assignment[sel]]) ** 2, axis=1))))
    return Identification(tuple(taught_ids[i] for i in sel), tuple(int(j) for j in assignment[sel]), rms)
