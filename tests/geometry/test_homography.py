"""The planar-motion homography, Fang et al. 2002, eqs. (12)-(17), and its degenerate inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.geometry.scenes import Scene, plane_points, random_scene, well_placed
from wmr_hil.errors import (
    CollinearPointsError,
    GeometryError,
    NonFiniteInputError,
    PointAtCameraHeightError,
    PointBehindCameraError,
    TooFewPointsError,
)
from wmr_hil.geometry.homography import (
    PlanarTarget,
    homography_from_points_dlt,
    homography_from_top_rows,
    homography_top_rows_reference,
    normal_equations_top_rows,
    planar_homography_from_points,
    planar_homography_top_rows,
    planar_target,
)
from wmr_hil.geometry.planar import euclidean_homography, normalized_points, rotation_from_theta


def test_hand_derived_pure_translation():
    # A wall at d* = 2 (n* = [1, 0, 0]), robot 0.5 m behind the goal (x = -0.5, theta = 0):
    # q = -R [x, y, 0] = [0.5, 0, 0], so eq. (10) H = I + [0.25, 0, 0]^T [1, 0, 0] = diag(1.25, 1, 1).
    P_star = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3]])
    P = P_star + np.array([0.5, 0.0, 0.0])
    est = planar_homography_from_points(normalized_points(P), normalized_points(P_star))
    np.testing.assert_allclose(est.H, np.diag([1.25, 1.0, 1.0]), atol=1e-14)
    assert est.used.all() and est.rms_residual == pytest.approx(0.0, abs=1e-15)


def test_three_points_are_exact():
    rng = np.random.default_rng(0)
    for tilted in (False, True):
        for _ in range(200):
            s = random_scene(rng, tilted=tilted, n_points=3)
            est = planar_homography_from_points(s.m, s.m_star)
            np.testing.assert_allclose(est.H, s.H, atol=1e-9)
            np.testing.assert_array_equal(est.H[2], [0.0, 0.0, 1.0])  # eq. (11)


def test_more_points_least_squares_recovers_eq_10():
    rng = np.random.default_rng(1)
    worst = 0.0
    for tilted in (False, True):
        for _ in range(500):
            s = random_scene(rng, tilted=tilted, n_points=int(rng.integers(4, 12)))
            est = planar_homography_from_points(s.m, s.m_star)
            worst = max(worst, float(np.abs(est.H - s.H).max()))
            assert est.rms_residual < 1e-12
    # Measured: 1.8e-14 in the worst of 1000.
    assert worst < 1e-8


def test_least_squares_with_noise_beats_three_points():
    # Redundancy averages noise: with 12 noisy points the error is smaller than with the first 3.
    rng = np.random.default_rng(2)
    err3, err12 = [], []
    for _ in range(200):
        s = random_scene(rng, tilted=True, n_points=12)
        m = s.m + np.concatenate([np.zeros((12, 1)), rng.normal(0, 1e-3, (12, 2))], axis=1)
        err3.append(np.abs(planar_homography_from_points(m[:3], s.m_star[:3]).H - s.H).max())
        est = planar_homography_from_points(m, s.m_star)
        err12.append(np.abs(est.H - s.H).max())
        assert est.rms_residual > 0
    assert np.median(err12) < np.median(err3)


@settings(derandomize=True, deadline=None, max_examples=300)
@given(
    theta=st.floats(-0.6, 0.6),
    x=st.floats(-1.2, 0.2),
    y=st.floats(-0.6, 0.6),
    azimuth=st.floats(-0.7, 0.7),
    elevation=st.floats(-0.8, 0.8),
    d_star=st.floats(1.0, 5.0),
    seed=st.integers(0, 2**16),
)
def test_dlt_cross_check(theta, x, y, azimuth, elevation, d_star, seed):
    # The general 8-dof DLT ignores planar motion; it must still find eq. (10) and agree with (16)-(17).
    rng = np.random.default_rng(seed)
    ce = math.cos(elevation)
    n_star = np.array([ce * math.cos(azimuth), ce * math.sin(azimuth), math.sin(elevation)])
    s = Scene(n_star, d_star, plane_points(rng, n_star, d_star, 6), x, y, theta)
    if not well_placed(s):
        return
    H_dlt = homography_from_points_dlt(s.m, s.m_star)
    H_planar = planar_homography_from_points(s.m, s.m_star).H
    np.testing.assert_allclose(H_dlt, s.H, atol=1e-7)
    np.testing.assert_allclose(H_dlt, H_planar, atol=1e-7)
    np.testing.assert_allclose(H_dlt[2], [0.0, 0.0, 1.0], atol=1e-7)


def _three_points():
    P_star = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3]])
    P = P_star @ rotation_from_theta(0.1).T + [0.4, 0.1, 0.0]
    return normalized_points(P), normalized_points(P_star)


def test_fewer_than_three_points():
    m, m_star = _three_points()
    with pytest.raises(TooFewPointsError, match="at least 3 points, got 2"):
        planar_homography_from_points(m[:2], m_star[:2])
    with pytest.raises(TooFewPointsError, match="m has 3 points but m_star has 2"):
        planar_homography_from_points(m, m_star[:2])
    with pytest.raises(TooFewPointsError, match="shape"):
        planar_homography_from_points(np.ones(3), np.ones(3))
    with pytest.raises(TooFewPointsError, match="at least 4"):
        homography_from_points_dlt(m, m_star)


def test_collinear_points():
    # Three points on one line of the wall: [1, m_iy*, m_iz*] has rank 2.
    P_star = np.array([[2.0, -0.3, -0.2], [2.0, 0.0, 0.1], [2.0, 0.3, 0.4], [2.0, 0.6, 0.7]])
    P = P_star + np.array([0.4, 0.1, 0.0])
    with pytest.raises(CollinearPointsError, match="collinear"):
        planar_homography_from_points(normalized_points(P), normalized_points(P_star))
    with pytest.raises(CollinearPointsError, match="unique"):
        homography_from_points_dlt(normalized_points(P), normalized_points(P_star))


def test_point_at_camera_height():
    # Point 2 at z = 0 (camera height): m_iz* = 0 and eq. (15) is 0/0. With 4 points it is left out ...
    P_star = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, 0.0], [2.0, -0.2, -0.2]])
    P = P_star + np.array([0.4, 0.1, 0.0])
    est = planar_homography_from_points(normalized_points(P), normalized_points(P_star))
    assert est.used.tolist() == [True, True, False, True]
    np.testing.assert_allclose(est.H, euclidean_homography(0.0, [0.2, 0.05, 0.0], [1.0, 0.0, 0.0]), atol=1e-12)
    # ... with only 3 points it leaves too few, and the error names the point.
    with pytest.raises(PointAtCameraHeightError, match=r"points \[2\] lie at camera height"):
        planar_homography_from_points(normalized_points(P[:3]), normalized_points(P_star[:3]))


def test_points_behind_the_camera():
    m, m_star = _three_points()
    behind = m.copy()
    behind[1] *= -1.0  # x_i < 0: the unnormalized first component is negative
    with pytest.raises(PointBehindCameraError, match=r"m points \[1\] are behind the camera"):
        planar_homography_from_points(behind, m_star)
    # Normalized rows whose heights disagree in sign: x_i*/x_i = m_iz/m_iz* < 0.
    flipped = m.copy()
    flipped[0, 2] *= -1.0
    with pytest.raises(PointBehindCameraError, match=r"points \[0\]: m_iz and m_iz\* have opposite signs"):
        planar_homography_from_points(flipped, m_star)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_input(bad):
    m, m_star = _three_points()
    m[2, 1] = bad
    with pytest.raises(NonFiniteInputError, match=r"m has NaN or infinite coordinates at points \[2\]"):
        planar_homography_from_points(m, m_star)
    with pytest.raises(NonFiniteInputError, match="m_star"):
        planar_homography_from_points(m_star, m)


def test_errors_are_value_errors():
    # The error tree lets callers that know only the builtin catch them (wmr_hil.errors).
    with pytest.raises(ValueError):
        planar_homography_from_points(np.ones((2, 3)), np.ones((2, 3)))
    assert issubclass(PointAtCameraHeightError, GeometryError)


def test_two_column_input_means_m_y_m_z():
    m, m_star = _three_points()
    a = planar_homography_from_points(m[:, 1:], m_star[:, 1:]).H
    np.testing.assert_allclose(a, planar_homography_from_points(m, m_star).H, atol=0)


def _noisy(rng: np.random.Generator, m: np.ndarray, sigma: float) -> np.ndarray:
    return m + np.concatenate([np.zeros((len(m), 1)), rng.normal(0.0, sigma, (len(m), 2))], axis=1)


def _pass_over_the_points(target: PlanarTarget, m: np.ndarray) -> tuple[float, ...]:
    """The pass over the points (``normal_equations_top_rows``) for a target the fast paths would take."""
    a = m / m[:, :1]
    used = a[list(target.used_rows)]
    return normal_equations_top_rows(target, a, used[:, 1].tolist(), used[:, 2].tolist())


@pytest.mark.parametrize("n_points", [3, 12, 16, 40])
def test_fast_paths_equal_the_normal_equations(n_points):
    # Three points take the exact solution M^{-1} [m_iz*/m_iz, ...], many the matrix-product sums: both
    # must be the normal equations' solution, noise-free (and eq. 10) and with pixel noise.
    rng = np.random.default_rng(n_points)
    worst = 0.0
    for k in range(300):
        s = random_scene(rng, tilted=bool(k % 2), n_points=n_points)
        target = planar_target(s.m_star)
        if n_points == 3:
            assert target.m_star_inverse is not None and target.features is None
        else:
            assert target.features is not None and target.m_star_inverse is None
        for m in (s.m, _noisy(rng, s.m, 1e-3)):
            fast, m_iy, m_iz, _ = planar_homography_top_rows(target, m)
            reference = _pass_over_the_points(target, m)
            worst = max(worst, float(np.abs(np.subtract(fast, reference)).max()))
            assert m_iy == m[:, 1].tolist() and m_iz == m[:, 2].tolist()
        np.testing.assert_allclose(homography_from_top_rows(planar_homography_top_rows(target, s.m)[0]), s.H, atol=1e-9)
    # Measured: 4.4e-11 for three points (the normal equations' own rounding: the exact form is within
    # 2e-14 of eq. 10), 1.2e-14 for 12 to 40.
    assert worst < 1e-9


@pytest.mark.parametrize("n_points", [3, 16])
def test_fast_paths_raise_the_reference_errors(n_points):
    # Every degenerate input names the same error and points in the fast paths as in the pass over the points.
    rng = np.random.default_rng(100 + n_points)
    s = random_scene(rng, tilted=False, n_points=n_points)
    target = planar_target(s.m_star)
    cases = {}
    nan = s.m.copy()
    nan[1, 1] = np.nan
    cases["nan"] = (nan, NonFiniteInputError, r"points \[1\]")
    inf = s.m.copy()
    inf[2, 2] = np.inf
    cases["inf"] = (inf, NonFiniteInputError, r"points \[2\]")
    flipped = s.m.copy()
    flipped[0, 2] *= -1.0
    cases["opposite"] = (flipped, PointBehindCameraError, r"points \[0\]: m_iz and m_iz\* have opposite signs")
    at_height = s.m.copy()
    at_height[1, 2] = 0.0  # m_iz = 0: x_i*/x_i = 0
    cases["zero height"] = (at_height, PointBehindCameraError, r"points \[1\]")
    tiny = s.m.copy()
    tiny[:, 2] *= 1e-120  # the weighted normal equations' determinant underflows
    cases["underflow"] = (tiny, CollinearPointsError, "singular")
    for m, error, match in cases.values():
        with pytest.raises(error, match=match):
            planar_homography_top_rows(target, m)
        with pytest.raises(error, match=match):
            _pass_over_the_points(target, m)


def test_many_points_with_one_at_camera_height_use_the_others():
    # 16 points, one at camera height: the matrix-product sums run over the 15 used ones.
    rng = np.random.default_rng(7)
    s = random_scene(rng, tilted=False, n_points=16)
    m, m_star = s.m.copy(), s.m_star.copy()
    m_star[5, 2], m[5, 2] = 1e-4, 1e-4
    target = planar_target(m_star)
    assert target.features is not None and not target.all_used and 5 not in target.used_rows
    fast = planar_homography_top_rows(target, m)[0]
    np.testing.assert_allclose(fast, _pass_over_the_points(target, m), atol=1e-12)
    np.testing.assert_allclose(homography_from_top_rows(fast), s.H, atol=1e-9)


def test_many_collinear_points():
    P_star = np.array([[2.0, -0.3 + 0.05 * k, -0.2 + 0.05 * k] for k in range(16)])
    P = P_star + np.array([0.4, 0.1, 0.0])
    target = planar_target(normalized_points(P_star))
    assert target.features is not None
    with pytest.raises(CollinearPointsError, match="collinear"):
        planar_homography_top_rows(target, normalized_points(P))


@pytest.mark.parametrize("n_points", [3, 4, 12, 16, 40])
def test_fast_paths_equal_the_numpy_reference(n_points):
    # homography_top_rows_reference states eqs. (15)-(17) as a least-squares problem in numpy; every fast
    # path (exact for 3, the pass over the points, the matrix-product sums) must give its solution.
    rng = np.random.default_rng(50 + n_points)
    worst = 0.0
    for k in range(300):
        s = random_scene(rng, tilted=bool(k % 2), n_points=n_points)
        target = planar_target(s.m_star)
        for m in (s.m, _noisy(rng, s.m, 1e-3)):
            fast = np.reshape(planar_homography_top_rows(target, m)[0], (2, 3))
            worst = max(worst, float(np.abs(fast - homography_top_rows_reference(m, s.m_star)).max()))
    assert worst < 1e-9  # measured: below 1e-10 (the normal equations' rounding)


def test_numpy_reference_leaves_out_points_at_camera_height():
    rng = np.random.default_rng(7)
    s = random_scene(rng, tilted=False, n_points=16)
    m, m_star = s.m.copy(), s.m_star.copy()
    m_star[5, 2], m[5, 2] = 1e-4, 1e-4
    fast = planar_homography_top_rows(planar_target(m_star), m)[0]
    np.testing.assert_allclose(np.reshape(fast, (2, 3)), homography_top_rows_reference(m, m_star), atol=1e-12)
