"""Eq. (27)-(28), the measurable law, equals eq. (25) computed from the unmeasurable e_t and x_i*."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.geometry.scenes import random_scene
from wmr_hil.control.fang2002 import Fang2002Gains, fang2002_velocity, scaled_translation_error
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.decomposition import decomposition_with_normal
from wmr_hil.geometry.depth_ratio import depth_ratio_from_homography
from wmr_hil.geometry.homography import planar_homography_from_points

GAINS = Fang2002Gains(k_v=1.0, k_w1=2.0, k_w2=300.0)


def eq25(e_tx: float, e_ty: float, x_star: float, theta: float, t: float, g: Fang2002Gains):
    """Eq. (25) with the ground truth: v_c = k_v e_tx/x_i*, w_c = -k_w1 e_o + k_w2 (e_ty/x_i*)^2 sin t."""
    return g.k_v * e_tx / x_star, -g.k_w1 * theta + g.k_w2 * (e_ty / x_star) ** 2 * math.sin(t)


def test_hand_derived():
    # Goal pose reached in heading (theta = 0), 0.5 m behind: x_i/x_i* = 2.5/2, m_iy = m_iy* * 2/2.5.
    # e_tx/x_i* = 1.25 - 1 - 0 = 0.25 (= 0.5 m / 2 m); e_ty/x_i* = 1.25 * 0.08 - 0.1 = 0.
    e_tx, e_ty = scaled_translation_error(0.0, 1.25, 0.08, 0.1)
    assert (e_tx, e_ty) == pytest.approx((0.25, 0.0), abs=1e-15)
    v, w = fang2002_velocity(0.0, 1.25, 0.08, 0.1, t=1.0, gains=GAINS)
    assert (v, w) == pytest.approx((0.25, 0.0), abs=1e-15)


def test_eq27_equals_eq25_with_ground_truth():
    rng = np.random.default_rng(0)
    for _ in range(1000):
        s = random_scene(rng, tilted=bool(rng.integers(2)))
        e_tx, e_ty = s.q_over_d_star[:2] * s.d_star  # eq. (18): e_t = [q_x, q_y]
        t = rng.uniform(0.0, 20.0)
        for i in range(len(s.m)):
            x_star = s.points_star[i, 0]
            ratio = s.points[i, 0] / x_star
            # eq. (18) divided by x_i* is the same e_t seen through any point
            np.testing.assert_allclose(
                scaled_translation_error(s.theta, ratio, s.m[i, 1], s.m_star[i, 1]),
                (e_tx / x_star, e_ty / x_star),
                atol=1e-12,
            )
            expected = eq25(e_tx, e_ty, x_star, s.theta, t, GAINS)
            got = fang2002_velocity(s.theta, ratio, s.m[i, 1], s.m_star[i, 1], t, GAINS)
            np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-10)


def test_measured_chain_equals_eq25():
    # Homography -> decomposition -> eq. (28) -> eq. (27) from image points only, vs. eq. (25).
    rng = np.random.default_rng(1)
    for _ in range(500):
        s = random_scene(rng, tilted=True)
        c = decomposition_with_normal(planar_homography_from_points(s.m, s.m_star).H, s.n_star)
        ratio = depth_ratio_from_homography(s.m[0], s.m_star[0], c.theta, c.n_star, c.q_over_d_star)
        got = fang2002_velocity(c.theta, ratio, s.m[0, 1], s.m_star[0, 1], 3.0, GAINS)
        e_tx, e_ty = s.q_over_d_star[:2] * s.d_star
        np.testing.assert_allclose(got, eq25(e_tx, e_ty, s.points_star[0, 0], s.theta, 3.0, GAINS), atol=1e-7)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_gains_must_be_positive_and_finite(bad):
    with pytest.raises(ConfigError, match="k_w1 must be a positive finite gain"):
        Fang2002Gains(k_w1=bad)
