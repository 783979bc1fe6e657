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

import math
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
    cluster_deg: candidate normals of different views closer than this count as the same normal.
    min_votes: views' worth of support the leading normal needs before it is held (a view with one
    valid candidate gives it 1 vote, a view with two gives each 1/2). dominance: how many times the
    runner-up's support the leader needs. separate_deg: the deciding view's other candidate must be
    at least this far from the leader, else the two are too close to tell apart. Noise-free,
    min_votes = 1 holds n* from the first view that decides it. With pixel noise single views scatter
    by several degrees: measured with 0.5 px on the default 4-dot wall, min_votes = 8 and
    dominance = 2 held a normal 13-22 deg wrong in 3 of 20 approaches, while 30 and 3 held none (the
    prior stays in use), hence these defaults.
    """

    prior: tuple[float, float, float] | None = (1.0, 0.0, 0.0)
    min_translation: float = 0.05
    residual_gate: float = 2e-3
    cluster_deg: float = 5.0
    separate_deg: float = 10.0
    min_votes: float = 30.0
    dominance: float = 3.0


@dataclass(frozen=True)
class NormalBelief:
    """What is known of the constant n*: votes for candidate normals, then the held normal.

    clusters: (sum of member unit normals, votes) per candidate normal seen so far, leader first.
    """

    n_star: NDArray[np.float64] | None = None
    weight: float = 0.0
    clusters: tuple[tuple[NDArray[np.float64], float], ...] = field(default=())

    @property
    def resolved(self) -> bool:
        return self.n_star is not None

    @property
    def reference(self) -> tuple[NDArray[np.float64], ...]:
        """The candidate normals voted for so far (cluster means), leader first."""
        return tuple(total / np.linalg.norm(total) for total, _ in self.clusters)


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


def _merge(belief: NormalBelief, n: NDArray[np.float64], weight: float) -> NormalBelief:
    if belief.n_star is None:
        return replace(belief, n_star=n / np.linalg.norm(n), weight=weight)
    total = belief.weight + weight
    mean = (belief.n_star * belief.weight + n * weight) / total
    return replace(belief, n_star=mean / np.linalg.norm(mean), weight=min(total, 1e6))


#: Candidate normals remembered while n* is unresolved (the weakest are forgotten first).
MAX_CLUSTERS = 8


def _update_belief(belief: NormalBelief, valid: list[PlanarDecomposition], policy: NormalPolicy) -> NormalBelief:
    """Fold one observable view's valid candidates into the belief (rules 1 and 2 of the module)."""
    weight = valid[0].translation_norm ** 2 if valid else 0.0
    cos_gate = math.cos(math.radians(policy.cluster_deg))
    if belief.resolved:
        assert belief.n_star is not None
        near = max(valid, key=lambda c: float(c.n_star @ belief.n_star))
        if float(near.n_star @ belief.n_star) > cos_gate:
            return _merge(belief, near.n_star, weight)
        return belief
    # Each view spreads one vote over its valid candidates: the true normal collects a vote from every
    # view, a false one only from the views whose false candidates happen to coincide.
    clusters = [(total.copy(), votes) for total, votes in belief.clusters]
    share = 1.0 / len(valid)
    used: set[int] = set()  # one view's two candidates are different normals: never the same cluster
    for c in valid:
        for k, (total, votes) in enumerate(clusters):
            if k not in used and float(c.n_star @ total) > cos_gate * float(np.linalg.norm(total)):
                clusters[k] = (total + share * c.n_star, votes + share)
                used.add(k)
                break
        else:
            clusters.append((share * c.n_star, share))
            used.add(len(clusters) - 1)
    clusters.sort(key=lambda kv: -kv[1])
    clusters = clusters[:MAX_CLUSTERS]
    belief = replace(belief, clusters=tuple(clusters))
    leader_total, leader_votes = clusters[0]
    runner_votes = clusters[1][1] if len(clusters) > 1 else 0.0
    if leader_votes < policy.min_votes or leader_votes < policy.dominance * runner_votes:
        return belief
    # Hold this view's candidate nearest the leader (exact when views are), not the cluster mean, which
    # may have absorbed a false normal within the gate; later views refine it.
    ranked = sorted(valid, key=lambda c: -float(c.n_star @ leader_total))
    leader = leader_total / np.linalg.norm(leader_total)
    if len(ranked) > 1 and float(ranked[1].n_star @ leader) > math.cos(math.radians(policy.separate_deg)):
        return belief
    return _merge(belief, ranked[0].n_star, weight * leader_votes)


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
