"""From normalized points to (theta, q/d*, n*): the measurement chain with n* treated as a task constant.

A single view of a wall target (n_z* = 0) has two exact decompositions (see ``decomposition``).
They are told apart, in order, by

1. physical validity: the plane in front of both cameras, n*^T m_i* > 0 and (R n*)^T m_i > 0 for
   every point, and a residual within the gate of the best fit (a tilted target rejects the false
   candidate here);
2. n* being constant: the true candidate's normal stays put as the robot moves while the false one
   moves with the pose, so two views taken from different poses agree on exactly one normal;
3. a user prior on n* (the plane faces the camera, [1, 0, 0], by default) until 1 or 2 succeeds.

Once resolved, n* is held (refined by a weighted mean over well-conditioned views) and each view is
fitted with that normal (``decomposition_with_normal``). Near H = I (|q|/d* small) n* is unobservable
and is not re-estimated at all.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import DegenerateHomographyError
from wmr_hil.geometry.decomposition import (
    PlanarDecomposition,
    decompose_planar_homography,
    decomposition_with_normal,
)
from wmr_hil.geometry.homography import planar_homography_from_points

NormalSource = Literal["held", "unique", "prior", "best-fit"]


@dataclass(frozen=True)
class NormalPolicy:
    """How n* is estimated and held.

    prior: unit normal expected in F*, or None. min_translation: |q|/d* below which n* is unobservable.
    residual_gate: absolute slack on a candidate's residual beyond the best one's (times 4).
    agree_deg: two views' normals closer than this agree; separate_deg: the false pair must differ by more.
    """

    prior: tuple[float, float, float] | None = (1.0, 0.0, 0.0)
    min_translation: float = 0.05
    residual_gate: float = 2e-3
    agree_deg: float = 2.0
    separate_deg: float = 6.0


@dataclass(frozen=True)
class NormalBelief:
    """What is known of the constant n*: nothing yet, the candidate pair of a reference view, or held."""

    n_star: NDArray[np.float64] | None = None
    weight: float = 0.0
    reference: tuple[NDArray[np.float64], ...] = field(default=())

    @property
    def resolved(self) -> bool:
        return self.n_star is not None


@dataclass(frozen=True)
class PlanarPoseEstimate:
    """The decomposition used for control, how n* was chosen, and the updated belief about n*."""

    H: NDArray[np.float64]
    decomposition: PlanarDecomposition
    candidates: tuple[PlanarDecomposition, ...]
    n_valid: int
    source: NormalSource
    observable: bool
    belief: NormalBelief
    homography_rms: float


def is_physically_valid(c: PlanarDecomposition, m: NDArray[np.float64], m_star: NDArray[np.float64]) -> bool:
    """The plane is in front of both cameras: n*^T m_i* > 0 and (R n*)^T m_i > 0 for every point."""
    return bool((m_star @ c.n_star > 0).all() and (m @ (c.R @ c.n_star) > 0).all())


def _angle_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def _merge(belief: NormalBelief, n: NDArray[np.float64], weight: float) -> NormalBelief:
    if belief.n_star is None:
        return NormalBelief(n_star=n / np.linalg.norm(n), weight=weight, reference=belief.reference)
    total = belief.weight + weight
    mean = (belief.n_star * belief.weight + n * weight) / total
    return replace(belief, n_star=mean / np.linalg.norm(mean), weight=min(total, 1e6))


def _update_belief(belief: NormalBelief, valid: list[PlanarDecomposition], policy: NormalPolicy) -> NormalBelief:
    """Fold one observable view's valid candidates into the belief (rules 1 and 2 of the module)."""
    weight = valid[0].translation_norm ** 2 if valid else 0.0
    if belief.resolved:
        assert belief.n_star is not None
        near = max(valid, key=lambda c: float(c.n_star @ belief.n_star))
        if _angle_deg(near.n_star, belief.n_star) < policy.agree_deg * 2:
            return _merge(belief, near.n_star, weight)
        return belief
    if len(valid) == 1:
        return _merge(belief, valid[0].n_star, weight)
    pair = tuple(c.n_star for c in valid)
    if not belief.reference:
        return replace(belief, reference=pair)
    pairs = sorted((_angle_deg(c.n_star, r), i) for i, c in enumerate(valid) for r in belief.reference)
    (best, i_best), (second, _) = pairs[0], pairs[1]
    if best < policy.agree_deg and second > policy.separate_deg:
        return _merge(belief, valid[i_best].n_star, weight)
    # Keep the better separated pair as the reference: a reference whose two normals are closer than
    # separate_deg can never be told apart by a later view, and would leave n* unresolved for good.
    if len(pair) == 2 and _angle_deg(*pair) > _angle_deg(*belief.reference[:2]):
        return replace(belief, reference=pair)
    return belief


def estimate_planar_pose(
    m: ArrayLike,
    m_star: ArrayLike,
    belief: NormalBelief = NormalBelief(),
    policy: NormalPolicy = NormalPolicy(),
) -> PlanarPoseEstimate:
    """Homography (eqs. 15-17), its decomposition (eq. 10) and the choice of n*, for one view.

    m, m_star: matched normalized points (N, 3). Returns the estimate, whose ``belief`` the caller keeps
    for the next view. Raises the GeometryError subclasses of ``planar_homography_from_points``, and
    DegenerateHomographyError when no candidate is physically valid, or two are and neither a held n*
    nor a prior tells them apart.
    """
    est = planar_homography_from_points(m, m_star)
    mu = np.asarray(m, float)[est.used]
    mu = mu / mu[:, :1]
    mus = np.asarray(m_star, float)[est.used]
    mus = mus / mus[:, :1]
    candidates = decompose_planar_homography(est.H, mus)
    gate = candidates[0].residual * 4.0 + policy.residual_gate
    valid = [c for c in candidates if c.residual <= gate and is_physically_valid(c, mu, mus)]
    observable = candidates[0].translation_norm >= policy.min_translation
    if observable and not valid:
        raise DegenerateHomographyError(
            "no decomposition puts the target in front of both cameras: wrong correspondences or intrinsics?"
        )
    if observable:
        belief = _update_belief(belief, valid, policy)

    source: NormalSource
    if belief.n_star is not None:
        chosen, source = decomposition_with_normal(est.H, belief.n_star), "held"
    elif observable and len(valid) == 1:
        chosen, source = valid[0], "unique"
    elif policy.prior is not None:
        prior = np.asarray(policy.prior, float)
        prior = prior / np.linalg.norm(prior)
        if observable:
            chosen = max(valid, key=lambda c: float(c.n_star @ prior))
        else:
            chosen = decomposition_with_normal(est.H, prior)
        source = "prior"
    elif not observable:
        chosen, source = candidates[0], "best-fit"
    else:
        raise DegenerateHomographyError(
            "two decompositions fit this view of a wall target and no prior on n* was given: "
            "move the robot or set a prior"
        )
    return PlanarPoseEstimate(
        H=est.H,
        decomposition=chosen,
        candidates=candidates,
        n_valid=len(valid),
        source=source,
        observable=observable,
        belief=belief,
        homography_rms=est.rms_residual,
    )
