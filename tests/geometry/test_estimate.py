"""Choosing the decomposition (estimate_planar_pose): the correct candidate in every well-conditioned view.

"Well-conditioned" here, for noise-free views that are already ``scenes.well_placed`` (points >= 0.3 m
in front of both cameras, |m_iz| >= 0.02, |q|/d* >= 0.05, not collinear):

* tilted plane: the two roots theta = psi +- delta of the decomposition are >= 0.01 rad apart. Closer
  than that the two solutions merge (the false one is within the root separation of the truth and
  fits H almost as well), so no residual test can separate them; we check that the error is then
  bounded by the separation instead.
* wall (n_z* = 0, both candidates fit exactly): a single view is ambiguous by construction, so two
  views are used; they are well-conditioned when each view's two normals are > 7 deg apart and the two
  false normals are > 7 deg apart: then exactly one normal is common to both views.

These views are exact, so the tests use ``EXACT`` (one view's worth of votes holds n*); the default
policy asks for more views because noisy normals scatter by degrees.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tests.geometry.scenes import Scene, moved, random_scene
from wmr_hil.errors import DegenerateHomographyError
from wmr_hil.geometry.decomposition import decompose_planar_homography
from wmr_hil.geometry.estimate import (
    NormalBelief,
    NormalPolicy,
    choose_decomposition,
    estimate_planar_pose,
    is_physically_valid,
)
from wmr_hil.geometry.homography import planar_homography_top_rows, planar_target
from wmr_hil.geometry.planar import wrap_angle

ROOT_SEPARATION = 0.01  # rad
WALL_SEPARATION = 7.0  # deg
#: Noise-free views decide at once: hold n* from the first view (or pair) that tells the candidates apart.
EXACT = NormalPolicy(min_votes=1.0, dominance=2.0, cluster_deg=2.0, separate_deg=6.0)


def angle_deg(a, b) -> float:
    return math.degrees(math.acos(float(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def root_separation(H) -> float:
    """2 delta: the distance between the two candidate angles (see ``decomposition``)."""
    P, Q = H[0, 0] + H[1, 1], H[0, 1] - H[1, 0]
    return 2.0 * math.acos(min(1.0, (np.linalg.det(H[:2, :2]) + 1.0) / math.hypot(P, Q)))


def pose_error(est, s: Scene) -> float:
    c = est.decomposition
    return max(
        abs(wrap_angle(c.theta - s.theta)),
        float(np.abs(c.q_over_d_star - s.q_over_d_star).max()),
        float(np.abs(c.n_star - s.n_star).max()),
    )


def test_tilted_plane_residual_alone_resolves():
    rng = np.random.default_rng(0)
    n, well, near_merged, worst_merged_ratio = 3000, 0, 0, 0.0
    for _ in range(n):
        s = random_scene(rng, tilted=True)
        est = estimate_planar_pose(s.m, s.m_star, policy=EXACT)  # no belief, default prior: one view only
        sep = root_separation(s.H)
        if sep >= ROOT_SEPARATION:
            well += 1
            assert est.n_valid == 1 and est.belief.resolved  # held from this very view
            assert pose_error(est, s) < 1e-7
        else:
            near_merged += 1
            worst_merged_ratio = max(worst_merged_ratio, abs(wrap_angle(est.decomposition.theta - s.theta)) / sep)
    # Measured: 94% (2818 of 3000) of random tilted views are well-conditioned; in the rest the heading
    # error is below the root separation (< 0.01 rad).
    assert well > 0.9 * n
    assert worst_merged_ratio <= 1.0


def test_wall_single_view_is_ambiguous():
    rng = np.random.default_rng(1)
    ambiguous = 0
    for _ in range(500):
        s = random_scene(rng, tilted=False)
        est = estimate_planar_pose(s.m, s.m_star, policy=EXACT)
        if est.n_valid == 2:
            ambiguous += 1
            assert est.source == "prior" and not est.belief.resolved
            assert len(est.belief.reference) == 2
            # Both candidates explain the view exactly: no residual can tell them apart.
            assert max(c.residual for c in est.candidates) < 1e-9
    assert ambiguous > 400  # measured ~96%; the rest are resolved by visibility alone


def _wall_view_pair(rng):
    s1 = random_scene(rng, tilted=False)
    return s1, moved(rng, s1)


def _false_normal(s: Scene):
    cands = decompose_planar_homography(s.H, s.m_star)
    return max(cands, key=lambda c: angle_deg(c.n_star, s.n_star)), cands


def test_wall_two_views_resolve_every_well_conditioned_pair():
    rng = np.random.default_rng(2)
    n, well = 2000, 0
    for _ in range(n):
        s1, s2 = _wall_view_pair(rng)
        f1, c1 = _false_normal(s1)
        f2, c2 = _false_normal(s2)
        both_valid = all(is_physically_valid(c, s.m, s.m_star) for s, cs in ((s1, c1), (s2, c2)) for c in cs)
        conditioned = (
            angle_deg(f1.n_star, s1.n_star) > WALL_SEPARATION
            and angle_deg(f2.n_star, s2.n_star) > WALL_SEPARATION
            and angle_deg(f1.n_star, f2.n_star) > WALL_SEPARATION
        )
        e1 = estimate_planar_pose(s1.m, s1.m_star, policy=EXACT)
        e2 = estimate_planar_pose(s2.m, s2.m_star, e1.belief, EXACT)
        if e2.belief.resolved:  # never resolved to the wrong normal, conditioned or not
            assert angle_deg(e2.belief.n_star, s1.n_star) < 1e-6
        if conditioned or not both_valid:
            well += 1
            assert e2.belief.resolved
            assert e2.source == "held"
            assert pose_error(e2, s2) < 1e-7
    # Measured: 66% of random pairs are well-conditioned (1315 of 2000), and all of those resolve.
    assert well > 0.6 * n


def test_wall_view_sequence_resolves_and_then_holds():
    # The servo's situation: views keep coming. Measured: 99.8% resolve within 6 views, none wrongly.
    rng = np.random.default_rng(3)
    n, resolved = 1000, 0
    for _ in range(n):
        s = random_scene(rng, tilted=False)
        belief = NormalBelief()
        for _ in range(6):
            est = estimate_planar_pose(s.m, s.m_star, belief, EXACT)
            belief = est.belief
            if belief.resolved:
                break
            s = moved(rng, s)
        if belief.resolved:
            resolved += 1
            assert angle_deg(belief.n_star, s.n_star) < 1e-6
            later = moved(rng, s)
            est = estimate_planar_pose(later.m, later.m_star, belief, EXACT)
            assert est.source == "held" and pose_error(est, later) < 1e-7
    assert resolved >= 0.99 * n


def test_poorly_separated_first_view_does_not_block_resolution():
    # A first view whose two normals are < 6 deg apart cannot be matched against later views; it must be
    # replaced by a better separated reference (it used to stay forever, leaving n* unresolved).
    rng = np.random.default_rng(4)
    found = 0
    while found < 20:
        s = random_scene(rng, tilted=False)
        est = estimate_planar_pose(s.m, s.m_star, policy=EXACT)
        if est.n_valid != 2 or angle_deg(*est.belief.reference[:2]) >= 6.0:
            continue
        found += 1
        belief = est.belief
        for _ in range(8):
            s = moved(rng, s)
            belief = estimate_planar_pose(s.m, s.m_star, belief, EXACT).belief
            if belief.resolved:
                break
        assert belief.resolved and angle_deg(belief.n_star, s.n_star) < 1e-6


def test_near_identity_is_not_observable():
    rng = np.random.default_rng(5)
    s = random_scene(rng, tilted=False)
    near = Scene(s.n_star, s.d_star, s.points_star, -0.01 * s.d_star, 0.0, 0.002)
    est = estimate_planar_pose(near.m, near.m_star)
    assert not est.observable and est.source == "prior" and not est.belief.resolved
    assert est.belief.reference == ()
    np.testing.assert_allclose(est.decomposition.n_star, [1.0, 0.0, 0.0])
    est = estimate_planar_pose(near.m, near.m_star, policy=NormalPolicy(prior=None))
    assert est.source == "best-fit"


def test_ambiguous_wall_without_prior_raises():
    rng = np.random.default_rng(6)
    while True:
        s = random_scene(rng, tilted=False)
        if estimate_planar_pose(s.m, s.m_star).n_valid == 2:
            break
    with pytest.raises(DegenerateHomographyError, match="no prior on n\\* was given: move the robot or set a prior"):
        estimate_planar_pose(s.m, s.m_star, policy=NormalPolicy(prior=None))


def test_no_physically_valid_candidate_raises():
    # The target mirrored left-right between the views (a wrong correspondence pattern).
    rng = np.random.default_rng(7)
    for _ in range(200):
        s = random_scene(rng, tilted=True, n_points=4)
        m = s.m * [1.0, -1.0, 1.0]
        try:
            est = estimate_planar_pose(m, s.m_star)
        except DegenerateHomographyError as err:
            assert "in front of both cameras" in str(err)
            return
        assert est.n_valid >= 1
    pytest.fail("no mirrored view was rejected")


def test_policy_gate_cosine_follows_the_policy():
    policy = NormalPolicy(cluster_deg=5.0)
    assert policy.cos_cluster == math.cos(math.radians(5.0))
    wider = dataclasses.replace(policy, cluster_deg=20.0)
    assert wider.cos_cluster == math.cos(math.radians(20.0)) and policy.cos_cluster == math.cos(math.radians(5.0))
    assert policy == NormalPolicy(cluster_deg=5.0) and hash(policy) == hash(NormalPolicy(cluster_deg=5.0))


def test_validity_by_the_bounding_box_is_the_point_by_point_check():
    # _in_front first bounds each linear function over the points' bounding box and visits the points
    # only when that bound is not positive: it must say exactly what visiting every point says
    # (random normals, most pointing away from some points).
    from wmr_hil.geometry.decomposition import Candidate
    from wmr_hil.geometry.estimate import _in_front

    rng = np.random.default_rng(21)
    outcomes = set()
    for k in range(800):
        s = random_scene(rng, tilted=bool(k % 2), n_points=int(rng.integers(3, 17)))
        target = planar_target(s.m_star)
        m_iy, m_iz = s.m[:, 1].tolist(), s.m[:, 2].tolist()
        n = rng.normal(size=3) + np.array([2.0, 0.0, 0.0])
        n0, n1, n2 = (n / np.linalg.norm(n)).tolist()
        theta = float(rng.uniform(-0.6, 0.6))
        c, sn = math.cos(theta), math.sin(theta)
        r0, r1 = c * n0 + sn * n1, c * n1 - sn * n0
        reference = all(n0 + n1 * y + n2 * z > 0.0 for _, y, z in s.m_star.tolist()) and all(
            r0 + r1 * y + n2 * z > 0.0 for y, z in zip(m_iy, m_iz, strict=True)
        )
        assert _in_front(Candidate(theta, 0.0, 0.0, n0, n1, n2, 0.0), target, m_iy, m_iz) == reference
        outcomes.add(reference)
    assert outcomes == {True, False}


def test_cluster_norms_are_the_norms_of_their_sums():
    # Each cluster carries its sum's norm, taken when the sum changes (the vote compares every view's
    # candidates with it): it must be the norm of the sum it sits beside.
    rng = np.random.default_rng(22)
    s = random_scene(rng, tilted=False, n_points=5)
    policy = NormalPolicy(min_votes=math.inf)
    belief = NormalBelief()
    for _ in range(40):
        target = planar_target(s.m_star)
        h, m_iy, m_iz, _ = planar_homography_top_rows(target, s.m)
        belief = choose_decomposition(h, target, m_iy, m_iz, belief, policy).belief
        s = moved(rng, s)
    assert len(belief.clusters) >= 3
    for (x, y, z), votes, norm in belief.clusters:
        assert norm == math.sqrt(x * x + y * y + z * z) and votes > 0.0
    for (total, _, _), unit in zip(belief.clusters, belief.reference, strict=True):
        np.testing.assert_allclose(unit, np.asarray(total) / np.linalg.norm(total), atol=1e-15)
