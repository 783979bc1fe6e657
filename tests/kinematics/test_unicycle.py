"""The unicycle of eq. (22): exact arcs vs RK4, and the open-loop error system eq. (24)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wmr_hil.geometry.planar import q_from_pose
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact, integrate_unicycle_rk4


def test_hand_derived_arcs():
    # A quarter circle of radius 1 from the origin heading +X, turning left: ends at (1, 1), heading pi/2.
    p = integrate_unicycle_exact(Pose2D(0.0, 0.0, 0.0), v=math.pi / 2, w=math.pi / 2, dt=1.0)
    assert (p.x, p.y, p.theta) == pytest.approx((1.0, 1.0, math.pi / 2), abs=1e-12)
    # Straight ahead at heading pi/4 for 2 s at 1 m/s.
    p = integrate_unicycle_exact(Pose2D(1.0, 2.0, math.pi / 4), v=1.0, w=0.0, dt=2.0)
    assert (p.x, p.y) == pytest.approx((1.0 + math.sqrt(2.0), 2.0 + math.sqrt(2.0)), abs=1e-12)
    # Turning on the spot.
    p = integrate_unicycle_exact(Pose2D(1.0, 2.0, 0.0), v=0.0, w=-1.0, dt=0.5)
    assert (p.x, p.y, p.theta) == (1.0, 2.0, -0.5)


def test_full_circle_returns_home():
    pose = Pose2D(0.3, -0.2, 0.7)
    for _ in range(100):
        pose = integrate_unicycle_exact(pose, 0.5, 2 * math.pi / 10, 0.1)
    assert (pose.x, pose.y, pose.theta - 2 * math.pi) == pytest.approx((0.3, -0.2, 0.7), abs=1e-12)


@settings(derandomize=True, deadline=None, max_examples=300)
@given(st.floats(-2.0, 2.0), st.floats(-3.0, 3.0), st.floats(-math.pi, math.pi), st.floats(1e-3, 0.05))
def test_rk4_converges_to_the_exact_arc(v, w, theta, dt):
    pose = Pose2D(0.1, -0.2, theta)
    exact = integrate_unicycle_exact(pose, v, w, dt)
    rk4 = integrate_unicycle_rk4(pose, v, w, dt, substeps=8)
    assert (rk4.x, rk4.y, rk4.theta) == pytest.approx((exact.x, exact.y, exact.theta), abs=1e-9)


@pytest.mark.parametrize("w", [1e-12, 1e-9, 1e-7, 1e-5, 1.999e-4, 2.001e-4, 1e-3])
def test_nearly_straight_arcs_keep_their_digits(w):
    # Reference: the arc as the limit of many RK4 steps (no division by w anywhere). The former
    # r (sin(theta_1) - sin(theta)) form with r = v/w was off by ~1e-7 m here at w = 1e-9 rad/s.
    pose = Pose2D(0.0, 0.0, 0.4)
    a = integrate_unicycle_exact(pose, 1.0, w, 1.0)
    b = integrate_unicycle_rk4(pose, 1.0, w, 1.0, substeps=4)
    assert (a.x, a.y, a.theta) == pytest.approx((b.x, b.y, b.theta), abs=1e-15)


def test_open_loop_error_system_eq24():
    # e_t = [q_x, q_y] (eq. 18) evolves as de_tx/dt = -v + w e_ty, de_ty/dt = -w e_tx, de_o/dt = w.
    rng = np.random.default_rng(0)
    h = 1e-6
    for _ in range(200):
        pose = Pose2D(*rng.uniform([-1.5, -1.0, -1.0], [0.5, 1.0, 1.0]))
        v, w = rng.uniform(-1.0, 1.0, 2)
        e0 = q_from_pose(pose.x, pose.y, pose.theta)
        after = integrate_unicycle_exact(pose, v, w, h)
        before = integrate_unicycle_exact(pose, v, w, -h)
        de = (q_from_pose(after.x, after.y, after.theta) - q_from_pose(before.x, before.y, before.theta)) / (2 * h)
        assert de[0] == pytest.approx(-v + w * e0[1], abs=1e-7)
        assert de[1] == pytest.approx(-w * e0[0], abs=1e-7)
        assert (after.theta - before.theta) / (2 * h) == pytest.approx(w, abs=1e-9)
