"""Decomposing the planar-motion H into theta, q/d* and n* (eq. 10), against ground truth and OpenCV."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.geometry.scenes import Scene, normal, plane_points, random_scene, well_placed
from wmr_hil.errors import DegenerateHomographyError
from wmr_hil.geometry import frames
from wmr_hil.geometry.decomposition import (
    Candidate,
    PlanarDecomposition,
    candidate_pair,
    candidate_with_normal,
    decompose_planar_homography,
    decompose_reference,
    decomposition_with_normal,
    decomposition_with_normal_reference,
)
from wmr_hil.geometry.homography import planar_homography_from_points
from wmr_hil.geometry.planar import euclidean_homography, rotation_from_theta, wrap_angle

N_POSES = 2000


def error(c: PlanarDecomposition, s: Scene) -> float:
    """Largest error of a candidate against the ground truth: theta (rad), q/d* and n* (components)."""
    return max(
        abs(wrap_angle(c.theta - s.theta)),
        float(np.abs(c.q_over_d_star - s.q_over_d_star).max()),
        float(np.abs(c.n_star - s.n_star).max()),
    )


def test_hand_derived_wall_has_two_exact_solutions():
    # Wall n* = [1, 0, 0], d* = 2, robot at (x, y, theta) = (-0.5, 0, 0): H = diag(1.25, 1, 1).
    # G = diag(1.25, 1): cos(theta) (G11 + G22) + sin(theta) (G12 - G21) = det G + 1 gives
    # 2.25 cos(theta) = 2.25, a double root theta = 0: the two candidates coincide here (t || n*).
    cands = decompose_planar_homography(np.diag([1.25, 1.0, 1.0]), [[1.0, 0.0, 0.0]])
    for c in cands:
        assert c.theta == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(c.q_over_d_star, [0.25, 0.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(c.n_star, [1.0, 0.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(euclidean_homography(c.theta, c.q_over_d_star, c.n_star), np.diag([1.25, 1, 1]))


@pytest.mark.parametrize("tilted", [False, True], ids=["wall", "tilted"])
def test_one_candidate_is_the_ground_truth(tilted):
    rng = np.random.default_rng(0 if tilted else 1)
    worst_true, worst_best, best_is_true = 0.0, 0.0, 0
    for _ in range(N_POSES):
        s = random_scene(rng, tilted=tilted)
        H = planar_homography_from_points(s.m, s.m_star).H  # the measured H, not the true one
        cands = decompose_planar_homography(H, s.m_star)
        assert len(cands) == 2 and cands[0].residual <= cands[1].residual
        errors = [error(c, s) for c in cands]
        worst_true = max(worst_true, min(errors))
        worst_best = max(worst_best, errors[0])
        best_is_true += errors[0] < 1e-6
        for c in cands:
            assert np.linalg.norm(c.n_star) == pytest.approx(1.0)
            assert c.q_over_d_star[2] == 0.0
            assert (s.m_star @ c.n_star).sum() > 0  # the target in front of the desired camera
    # Measured: worst error of the true candidate 1.0e-11 (wall) and 3.7e-11 (tilted) over 2000 poses each.
    assert worst_true < 1e-7
    if tilted:
        # A tilted plane (|n_z*| >= sin 0.2): the smallest residual is the truth in 100% of noise-free views.
        assert best_is_true == N_POSES
        assert worst_best < 1e-7


def test_wall_candidates_both_fit_exactly():
    # n_z* = 0: H's third column is [0, 0, 1], and the false candidate is an exact solution as well.
    rng = np.random.default_rng(2)
    separations = []
    for _ in range(500):
        s = random_scene(rng, tilted=False)
        cands = decompose_planar_homography(s.H, s.m_star)
        for c in cands:
            assert c.residual < 1e-9
            np.testing.assert_allclose(euclidean_homography(c.theta, c.q_over_d_star, c.n_star), s.H, atol=1e-9)
            assert c.n_star[2] == pytest.approx(0.0, abs=1e-12)
        separations.append(abs(wrap_angle(cands[0].theta - cands[1].theta)))
    assert max(separations) > 0.1  # the two are genuinely different poses, not copies


def test_tilted_false_candidate_does_not_fit():
    rng = np.random.default_rng(3)
    ratios = []
    for _ in range(500):
        s = random_scene(rng, tilted=True)
        cands = decompose_planar_homography(s.H, s.m_star)
        assert error(cands[0], s) < 1e-7
        ratios.append(cands[1].residual / max(np.abs(s.H[:2, 2]).max(), 1e-300))
    # The misfit of the false candidate is a sizeable share of h3 = (q/d*) n_z* in a typical view.
    assert np.median(ratios) > 0.1


def _opencv_solutions(H_paper):
    H_cv = frames.C_PAPER_FROM_OPENCV.T @ H_paper @ frames.C_PAPER_FROM_OPENCV
    _, Rs, ts, ns = cv2.decomposeHomographyMat(H_cv, np.eye(3))
    return [(R, t.ravel(), n.ravel()) for R, t, n in zip(Rs, ts, ns, strict=True)]


def _matches_opencv(c: PlanarDecomposition, solutions, atol=1e-7) -> bool:
    R_cv = frames.rotation_opencv_from_paper(c.R)
    t_cv = frames.opencv_from_paper(c.q_over_d_star)
    n_cv = frames.opencv_from_paper(c.n_star)
    return any(
        np.allclose(R, R_cv, atol=atol) and np.allclose(t, t_cv, atol=atol) and np.allclose(n, n_cv, atol=atol)
        for R, t, n in solutions
    )


@pytest.mark.parametrize("tilted", [False, True], ids=["wall", "tilted"])
def test_agrees_with_opencv_decompose_homography_mat(tilted):
    # OpenCV works in its own frame: H_cv = C^T H C (P_cv = C^T P_paper on both sides of eq. 9),
    # with R_cv = C^T R C, t_cv = C^T q/d*, n_cv = C^T n*. It returns up to 4 general 3D solutions.
    rng = np.random.default_rng(4)
    for _ in range(300):
        s = random_scene(rng, tilted=tilted)
        H = planar_homography_from_points(s.m, s.m_star).H
        solutions = _opencv_solutions(H)
        cands = decompose_planar_homography(H, s.m_star)
        true = min(cands, key=lambda c: error(c, s))
        assert error(true, s) < 1e-7
        assert _matches_opencv(true, solutions)
        if not tilted:
            # For a wall, OpenCV's other physically valid solution is our second candidate: the
            # two-fold ambiguity is a property of the homography, not of this decomposition.
            assert all(_matches_opencv(c, solutions) for c in cands)


def test_decomposition_with_known_normal():
    rng = np.random.default_rng(5)
    for tilted in (False, True):
        for _ in range(300):
            s = random_scene(rng, tilted=tilted)
            c = decomposition_with_normal(s.H, s.n_star * 3.0)  # any scale: n* is normalized
            assert error(c, s) < 1e-9 and c.residual < 1e-9


def test_with_noise_errors_stay_proportional():
    # 1e-3 normalized (0.6 px at f = 600) noise on m: the true candidate degrades gracefully.
    rng = np.random.default_rng(6)
    worst = 0.0
    for _ in range(300):
        s = random_scene(rng, tilted=True, n_points=8)
        m = s.m + np.concatenate([np.zeros((8, 1)), rng.normal(0, 1e-3, (8, 2))], axis=1)
        c = decomposition_with_normal(planar_homography_from_points(m, s.m_star).H, s.n_star)
        worst = max(worst, abs(wrap_angle(c.theta - s.theta)))
    assert worst < 0.05


def test_degenerate_inputs():
    with pytest.raises(DegenerateHomographyError, match="no rotation part"):
        decompose_planar_homography(np.diag([0.0, 0.0, 1.0]), [[1.0, 0.0, 0.0]])
    with pytest.raises(DegenerateHomographyError, match="finite 3x3"):
        decompose_planar_homography(np.full((3, 3), np.nan), [[1.0, 0.0, 0.0]])
    with pytest.raises(DegenerateHomographyError, match="finite 3x3"):
        decompose_planar_homography(np.eye(2), [[1.0, 0.0, 0.0]])
    with pytest.raises(DegenerateHomographyError, match="non-zero"):
        decomposition_with_normal(np.eye(3), [0.0, 0.0, 0.0])


def test_identity_is_unobservable_but_exact():
    # At the goal H = I: theta = 0, q/d* = 0, and n* is arbitrary (reported, but not meaningful).
    cands = decompose_planar_homography(np.eye(3), [[1.0, 0.1, 0.2]])
    for c in cands:
        assert c.theta == pytest.approx(0.0, abs=1e-12)
        assert c.translation_norm == pytest.approx(0.0, abs=1e-12)


@settings(derandomize=True, deadline=None, max_examples=300)
@given(
    theta=st.floats(-0.6, 0.6),
    x=st.floats(-1.2, 0.2),
    y=st.floats(-0.6, 0.6),
    azimuth=st.floats(-0.7, 0.7),
    elevation=st.floats(-0.8, 0.8),
    d_star=st.floats(1.0, 5.0),
)
def test_property_truth_among_candidates(theta, x, y, azimuth, elevation, d_star):
    n_star = normal(azimuth, elevation)
    s = Scene(n_star, d_star, plane_points(np.random.default_rng(0), n_star, d_star, 4), x, y, theta)
    if not well_placed(s):
        return
    cands = decompose_planar_homography(s.H, s.m_star)
    assert min(error(c, s) for c in cands) < 1e-7
    for c in cands:
        R = rotation_from_theta(c.theta)
        assert np.allclose(R.T @ R, np.eye(3))
        assert math.isfinite(c.residual)


@pytest.mark.parametrize("tilted", [False, True], ids=["wall", "tilted"])
def test_float_candidates_equal_the_numpy_reference(tilted):
    # candidate_pair writes the iteration out in floats (the servo's hot path): it must be the same
    # computation as decompose_reference, the plain numpy statement of it, on measured (noisy)
    # homographies of 3, 4 and 16 points.
    rng = np.random.default_rng(20 + tilted)
    worst = 0.0
    for k in range(600):
        s = random_scene(rng, tilted=tilted, n_points=(3, 4, 16)[k % 3])
        m = s.m + np.concatenate([np.zeros((len(s.m), 1)), rng.normal(0, 1e-3, (len(s.m), 2))], axis=1)
        H = planar_homography_from_points(m, s.m_star).H
        fast = decompose_planar_homography(H, s.m_star)
        for r in decompose_reference(H, s.m_star):
            # Matched by pose: two wall candidates can fit equally well, so their order is not compared.
            c = min(fast, key=lambda c: abs(wrap_angle(c.theta - r.theta)) + np.abs(c.n_star - r.n_star).sum())
            got = (*c.q_over_d_star[:2], *c.n_star, c.residual)
            ref = (*r.q_over_d_star[:2], *r.n_star, r.residual)
            worst = max(worst, abs(wrap_angle(c.theta - r.theta)), float(np.abs(np.subtract(got, ref)).max()))
    # Measured: 2e-13 (wall), 9e-13 (tilted): rounding, near-merged roots amplify it.
    assert worst < 1e-10


@pytest.mark.parametrize("tilted", [False, True], ids=["wall", "tilted"])
def test_float_fit_with_a_normal_equals_the_numpy_reference(tilted):
    rng = np.random.default_rng(30 + tilted)
    worst = 0.0
    for _ in range(600):
        s = random_scene(rng, tilted=tilted, n_points=4)
        m = s.m + np.concatenate([np.zeros((4, 1)), rng.normal(0, 1e-3, (4, 2))], axis=1)
        H = planar_homography_from_points(m, s.m_star).H
        n = s.n_star + rng.normal(0, 0.05, 3)  # a held n*, a little off
        fast, ref = decomposition_with_normal(H, n), decomposition_with_normal_reference(H, n)
        worst = max(
            worst,
            abs(wrap_angle(fast.theta - ref.theta)),
            float(np.abs(fast.q_over_d_star - ref.q_over_d_star).max()),
            float(np.abs(fast.n_star - ref.n_star).max()),
            abs(fast.residual - ref.residual),
        )
    assert worst < 1e-12  # measured: a few eps


def test_candidates_are_read_by_field():
    H = np.diag([1.25, 1.0, 1.0])
    a, b = candidate_pair(tuple(H[:2].ravel().tolist()), (1.0, 0.0, 0.0))
    assert isinstance(a, Candidate) and a.residual <= b.residual
    assert (a.t_x, a.t_y, *a.n_star) == pytest.approx((0.25, 0.0, 1.0, 0.0, 0.0), abs=1e-12)
    c = candidate_with_normal(tuple(H[:2].ravel().tolist()), 2.0, 0.0, 0.0)
    assert c == Candidate(0.0, 0.25, 0.0, 1.0, 0.0, 0.0, 0.0)


def test_reference_refuses_a_homography_without_rotation():
    with pytest.raises(DegenerateHomographyError, match="no rotation part"):
        decompose_reference(np.diag([0.0, 0.0, 1.0]), [[1.0, 0.0, 0.0]])
