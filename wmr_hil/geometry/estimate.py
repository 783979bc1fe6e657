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

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from operator import itemgetter
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError, DegenerateHomographyError, GeometryError
from wmr_hil.geometry.decomposition import (
    Candidate,
    PlanarDecomposition,
    as_decomposition,
    candidate_pair,
    candidate_with_normal,
)
from wmr_hil.geometry.homography import (
    PlanarTarget,
    TopRows,
    as_normalized_points,
    homography_from_top_rows,
    homography_rms_residual,
    planar_homography_top_rows,
    planar_target,
)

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
    prior stays in use), hence these defaults. refine_every: a servo refines the held n* with every
    refine_every-th view only and fits the others with it directly (``candidate_with_held_normal``):
    consecutive frames are nearly the same view, and refining costs the two-candidate decomposition
    (the slower half of a held step). ``estimate_planar_pose`` (one view) always refines.
    contradict_deg: an observable view whose valid candidates are all farther than this from the held
    n* contradicts it; min_votes more contradicting than agreeing views release the hold (voting
    starts afresh): a held normal the views contradict is not held (``NormalBelief.against``).
    hold_std_deg: a normal measured at teach time (``belief_from_taught``) is held from the start when
    its standard error is at most this, else it is only the prior, and that only when its standard
    error is at most prior_std_deg (else ``prior`` stays: a taught normal known to +-30 deg is no
    better a tie-break between two candidates than the plane-faces-the-camera guess). A taught normal
    so held is fixed: the views do not refine it, they can only release it. Measured on the sweep's
    tune seeds (0.5 px, 5 % focal error, 96 cases, envelope off): the true normal refined by the views
    reached the tolerance in 56, held fixed in 63; a single view's normal at 1 m carries the focal
    error's bias and its weight (|q|/d*)^2 outweighs the 300-frame baseline within a few views.
    contradict_translation: |q|/d* below which a view neither refines nor contradicts a held n*: near
    the goal a view's candidate normals scatter by tens of degrees at 0.5 px, which says nothing of
    the normal (tune seeds, noisy: 8 of 17 runs on the wall, three-point and off-axis targets that
    held a right taught normal from the start released it so, and chose by the prior after).
    """

    prior: tuple[float, float, float] | None = (1.0, 0.0, 0.0)
    min_translation: float = 0.05
    residual_gate: float = 2e-3
    cluster_deg: float = 5.0
    separate_deg: float = 10.0
    min_votes: float = 30.0
    dominance: float = 3.0
    refine_every: int = 4
    contradict_deg: float = 15.0
    hold_std_deg: float = 3.0
    prior_std_deg: float = 20.0
    contradict_translation: float = 0.15

    def __post_init__(self) -> None:
        if isinstance(self.refine_every, bool) or not isinstance(self.refine_every, int) or self.refine_every < 1:
            raise ConfigError(f"normal.refine_every must be a positive integer, got {self.refine_every!r}")

    @cached_property
    def cos_cluster(self) -> float:
        """cos(cluster_deg), the gate every view's candidates are compared with."""
        return math.cos(math.radians(self.cluster_deg))


#: One candidate normal of the vote: (sum of its members' unit normals, votes, norm of the sum).
Cluster = tuple[tuple[float, float, float], float, float]


@dataclass(frozen=True, slots=True)
class NormalBelief:
    """What is known of the constant n*: votes for candidate normals, then the held normal.

    clusters: (sum of member unit normals as three floats, votes, the sum's norm) per candidate normal
    seen so far, leader first (floats: they are updated every view, and arrays this small cost more than
    their math; the norm is taken once when the sum changes, not for every view it is compared with).
    """

    n_star: NDArray[np.float64] | None = None
    weight: float = 0.0
    clusters: tuple[Cluster, ...] = field(default=())
    against: float = 0.0  # contradicting views of the held n* beyond agreeing ones (NormalPolicy.contradict_deg)
    fixed: bool = False  # a taught normal: the views may release it, never move it (belief_from_taught)

    @property
    def resolved(self) -> bool:
        return self.n_star is not None

    @property
    def reference(self) -> tuple[NDArray[np.float64], ...]:
        """The candidate normals voted for so far (cluster means), leader first."""
        return tuple(np.asarray(total) / norm for total, _, norm in self.clusters)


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


def _positive_on(
    a: float, b: float, c: float, ys: list[float] | tuple[float, ...], zs: list[float] | tuple[float, ...]
) -> bool:
    """a + b y_i + c z_i > 0 for every normalized point [1, y_i, z_i], point by point."""
    return all(a + b * y + c * z > 0.0 for y, z in zip(ys, zs, strict=True))


def _in_front(c: Candidate, target: PlanarTarget, m_iy: list[float], m_iz: list[float]) -> bool:
    """The plane in front of both cameras for candidate c: n*^T m_i* > 0 and (R n*)^T m_i > 0 for every point.

    Each linear function a + b y + c z has its minimum over the points' bounding box at the corner the
    signs of b and c pick; that is a lower bound of its minimum over the points: when it is positive
    (the usual case, a plane facing the camera) no point needs to be visited.
    """
    n0, n1, n2 = c.n_x, c.n_y, c.n_z
    y_lo, y_hi, z_lo, z_hi = target.bounds
    lower = n0 + n1 * (y_lo if n1 > 0.0 else y_hi) + n2 * (z_lo if n2 > 0.0 else z_hi)
    if not lower > 0.0 and not _positive_on(n0, n1, n2, target.m_iy_star, target.m_iz_star):
        return False
    cs, sn = math.cos(c.theta), math.sin(c.theta)
    r0, r1 = cs * n0 + sn * n1, cs * n1 - sn * n0  # R n*, eq. (6)
    lower = r0 + r1 * (min(m_iy) if r1 > 0.0 else max(m_iy)) + n2 * (min(m_iz) if n2 > 0.0 else max(m_iz))
    return lower > 0.0 or _positive_on(r0, r1, n2, m_iy, m_iz)


def belief_from_taught(n_star: Sequence[float], std_deg: float, policy: NormalPolicy) -> NormalBelief:
    """The belief a task starts with when n* was measured at teach time: held and fixed (the views
    release it when they contradict it, they do not refine it: ``NormalPolicy``) when its standard
    error is within ``policy.hold_std_deg``, else nothing (the caller makes it the prior)."""
    if not std_deg <= policy.hold_std_deg:
        return NormalBelief()
    n = np.asarray(n_star, dtype=float)
    return NormalBelief(n / np.linalg.norm(n), policy.min_votes * 0.01, fixed=True)


def in_front_of_target(c: Candidate, target: PlanarTarget, m_iy: list[float], m_iz: list[float]) -> bool:
    """The target in front of both cameras for the fitted candidate c: n*^T m_i* > 0 and (R n*)^T m_i > 0
    for every point (m_iy, m_iz: the current points that entered H). False: the view says the camera
    is behind the target's plane (or the fit is wrong); the servo's safety envelope reads it."""
    return _in_front(c, target, m_iy, m_iz)


def is_physically_valid(c: PlanarDecomposition, m: NDArray[np.float64], m_star: NDArray[np.float64]) -> bool:
    """The plane is in front of both cameras: n*^T m_i* > 0 and (R n*)^T m_i > 0 for every point.

    m, m_star: normalized points (N, 3) with positive first components.
    """
    target = planar_target(m_star, camera_height_tol=0.0)
    mu = np.asarray(m, dtype=float)
    mu = mu / mu[:, :1]
    m_iy, m_iz = mu[:, 1].tolist(), mu[:, 2].tolist()
    theta, (t0, t1, _), (n0, n1, n2) = c.theta, c.q_over_d_star.tolist(), c.n_star.tolist()
    return _in_front(Candidate(theta, t0, t1, n0, n1, n2, c.residual), target, m_iy, m_iz)


def _merge(
    belief: NormalBelief, n: tuple[float, float, float], weight: float, held: list[float] | None = None
) -> NormalBelief:
    """The belief with n folded into the held n* (a weighted mean), or n held; held: n* as floats."""
    n0, n1, n2 = n
    if belief.n_star is not None:
        total = belief.weight + weight
        h0, h1, h2 = held if held is not None else belief.n_star.tolist()
        w = belief.weight
        n0, n1, n2 = (h0 * w + n0 * weight) / total, (h1 * w + n1 * weight) / total, (h2 * w + n2 * weight) / total
        weight = min(total, 1e6)
    norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    return NormalBelief(
        np.array([n0 / norm, n1 / norm, n2 / norm]), weight, belief.clusters, max(belief.against - 1.0, 0.0)
    )


#: Candidate normals remembered while n* is unresolved (the weakest are forgotten first).
MAX_CLUSTERS = 8
_VOTES = itemgetter(1)


def _dot(c: Candidate, v: Sequence[float]) -> float:
    """n*^T v for candidate c."""
    return c.n_x * v[0] + c.n_y * v[1] + c.n_z * v[2]


def _weight(valid: list[Candidate]) -> float:
    """A view's weight in the held n*: (|q|/d*)^2 of its best valid candidate."""
    return valid[0].t_x ** 2 + valid[0].t_y ** 2 if valid else 0.0


def _update_belief(
    belief: NormalBelief, valid: list[Candidate], policy: NormalPolicy, may_hold: bool = True
) -> NormalBelief:
    """Fold one observable view's valid candidates into the belief (rules 1 and 2 of the module);
    ``may_hold`` False: the votes are counted, the leader is not held (a held n* is kept)."""
    cos_gate = policy.cos_cluster
    if belief.n_star is not None:
        if _weight(valid) < policy.contradict_translation**2:
            return belief  # too near the goal to say anything of n* (NormalPolicy.contradict_translation)
        held = belief.n_star.tolist()
        near, near_dot = valid[0], _dot(valid[0], held)
        for c in valid[1:]:
            c_dot = _dot(c, held)
            if c_dot > near_dot:
                near, near_dot = c, c_dot
        if near_dot > cos_gate:
            if belief.fixed:
                return dataclasses.replace(belief, against=max(belief.against - 1.0, 0.0))
            return _merge(belief, near.n_star, _weight(valid), held)
        if near_dot < math.cos(math.radians(policy.contradict_deg)):
            against = belief.against + 1.0
            if against >= policy.min_votes:
                return NormalBelief()  # released: the views vote again, the prior chooses meanwhile
            return NormalBelief(belief.n_star, belief.weight, belief.clusters, against, belief.fixed)
        return belief
    # Each view spreads one vote over its valid candidates: the true normal collects a vote from every
    # view, a false one only from the views whose false candidates happen to coincide.
    clusters = list(belief.clusters)
    share = 1.0 / len(valid)
    joined = -1  # one view's two candidates are different normals: never the same cluster
    overtaken = False
    for c in valid:  # at most the two of candidate_pair
        n0, n1, n2 = c.n_x, c.n_y, c.n_z
        k = 0
        for (x, y, z), votes, norm in clusters:
            if k != joined and n0 * x + n1 * y + n2 * z > cos_gate * norm:
                x, y, z = x + share * n0, y + share * n1, z + share * n2
                clusters[k] = ((x, y, z), votes + share, math.sqrt(x * x + y * y + z * z))
                break
            k += 1
        else:
            x, y, z = share * n0, share * n1, share * n2
            clusters.append(((x, y, z), share, math.sqrt(x * x + y * y + z * z)))  # k is its index
        joined = k
        # Votes only grow, so the list (leader first) is out of order only where a cluster voted for now
        # passed the one before it; mostly none did, and the stable sort would leave it as it is.
        overtaken = overtaken or (k > 0 and clusters[k - 1][1] < clusters[k][1])
    if overtaken:
        clusters.sort(key=_VOTES, reverse=True)  # stable: ties keep their order
    del clusters[MAX_CLUSTERS:]
    belief = NormalBelief(belief.n_star, belief.weight, tuple(clusters))
    leader_total, leader_votes, norm = clusters[0]
    runner_votes = clusters[1][1] if len(clusters) > 1 else 0.0
    if not may_hold or leader_votes < policy.min_votes or leader_votes < policy.dominance * runner_votes:
        return belief
    # Hold this view's candidate nearest the leader (exact when views are), not the cluster mean, which
    # may have absorbed a false normal within the gate; later views refine it.
    ranked = sorted(valid, key=lambda c: -_dot(c, leader_total))
    leader = [v / norm for v in leader_total]
    if len(ranked) > 1 and _dot(ranked[1], leader) > math.cos(math.radians(policy.separate_deg)):
        return belief
    return _merge(belief, ranked[0].n_star, _weight(valid) * leader_votes)


NOT_IN_FRONT = "no decomposition puts the target in front of both cameras: wrong correspondences or intrinsics?"


class PoseChoice(NamedTuple):
    """``estimate_planar_pose``'s result as floats (see ``PlanarPoseEstimate``): the servo's hot path."""

    chosen: Candidate
    candidates: tuple[Candidate, Candidate]
    n_valid: int
    source: NormalSource
    observable: bool
    belief: NormalBelief


def choose_decomposition(
    h: TopRows,
    target: PlanarTarget,
    m_iy: list[float],
    m_iz: list[float],
    belief: NormalBelief,
    policy: NormalPolicy,
    may_hold: bool = True,
) -> PoseChoice:
    """Decomposition (eq. 10) of H's top rows and the choice of n* (module docstring), for one view.

    m_iy, m_iz: the current normalized points that entered H (``planar_homography_top_rows``).
    may_hold: False while the camera's residual tilt is unresolved (``control.online_level``, issue 20
    item 3): the views' votes are counted but no normal of theirs is held (a held one, taught or
    earlier, is kept). Raises what ``estimate_planar_pose`` raises after the homography.
    """
    candidates = candidate_pair(h, target.m_star_sum)
    best = candidates[0]
    gate = best.residual * 4.0 + policy.residual_gate
    valid = [c for c in candidates if c.residual <= gate and _in_front(c, target, m_iy, m_iz)]
    observable = math.hypot(best.t_x, best.t_y) >= policy.min_translation
    if observable and not valid:
        raise DegenerateHomographyError(NOT_IN_FRONT)
    if observable:
        belief = _update_belief(belief, valid, policy, may_hold)

    source: NormalSource
    if belief.n_star is not None:
        n0, n1, n2 = belief.n_star.tolist()
        chosen, source = candidate_with_normal(h, n0, n1, n2), "held"
    elif observable and len(valid) == 1:
        chosen, source = valid[0], "unique"
    elif policy.prior is not None:
        prior = policy.prior
        # The prior's scale changes no order, and candidate_with_normal normalizes it. Observable, not
        # unique: both candidates are valid; the first wins a tie (as max would choose).
        if observable:
            chosen = valid[1] if _dot(valid[1], prior) > _dot(valid[0], prior) else valid[0]
        else:
            chosen = candidate_with_normal(h, float(prior[0]), float(prior[1]), float(prior[2]))
        source = "prior"
    elif not observable:
        chosen, source = best, "best-fit"
    else:
        raise DegenerateHomographyError(
            "two decompositions fit this view of a wall target and no prior on n* was given: "
            "move the robot or set a prior"
        )
    return PoseChoice(chosen, candidates, len(valid), source, observable, belief)


def candidate_with_held_normal(
    h: TopRows,
    target: PlanarTarget,
    m_iy: list[float],
    m_iz: list[float],
    belief: NormalBelief,
    policy: NormalPolicy,
) -> Candidate:
    """One view fitted with the held n* (``candidate_with_normal``), n* itself left as it is.

    What ``choose_decomposition`` chooses as "held", without decomposing H into both candidates or
    refining n*: a servo's step on the views it does not refine on (``NormalPolicy.refine_every``).
    The validity check is made on this fit: when it is observable (|q|/d* >= min_translation) and
    does not put the target in front of both cameras, raises DegenerateHomographyError as
    ``choose_decomposition`` does. belief must hold n* (``belief.resolved``).
    """
    if belief.n_star is None:
        raise ValueError("candidate_with_held_normal needs a belief that holds n*")
    n0, n1, n2 = belief.n_star.tolist()
    chosen = candidate_with_normal(h, n0, n1, n2)
    if math.hypot(chosen.t_x, chosen.t_y) >= policy.min_translation and not _in_front(chosen, target, m_iy, m_iz):
        raise DegenerateHomographyError(NOT_IN_FRONT)
    return chosen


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
    try:
        target = planar_target(m_star)
    except GeometryError:
        as_normalized_points(m, "m")  # m's own errors come first
        raise
    h, m_iy, m_iz, _ = planar_homography_top_rows(target, m)
    choice = choose_decomposition(h, target, m_iy, m_iz, belief, policy)
    return PlanarPoseEstimate(
        H=homography_from_top_rows(h),
        decomposition=as_decomposition(choice.chosen),
        candidates=tuple(as_decomposition(c) for c in choice.candidates),
        n_valid=choice.n_valid,
        source=choice.source,
        observable=choice.observable,
        belief=choice.belief,
        homography_rms=homography_rms_residual(h, target, m_iy, m_iz),
    )
