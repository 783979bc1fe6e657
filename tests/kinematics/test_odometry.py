"""Odometry: the arc update against the closed-form unicycle, wrapping encoders, both drives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from wmr_hil.kinematics.drive import DriveKind, DriveKinematics
from wmr_hil.kinematics.odometry import OdometryState, odometry_update, pose_after_arc, wrapped_delta
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact


@given(
    st.floats(-2, 2),
    st.floats(-2, 2),
    st.floats(-math.pi, math.pi),
    st.floats(-1, 1),
    st.floats(-3, 3),
    st.floats(0.001, 0.5),
)
def test_arc_matches_the_exact_unicycle(x: float, y: float, th: float, v: float, w: float, dt: float) -> None:
    pose = Pose2D(x, y, th)
    got = pose_after_arc(pose, v * dt, w * dt)
    ref = integrate_unicycle_exact(pose, v, w, dt)
    assert (got.x, got.y, got.theta) == pytest.approx((ref.x, ref.y, ref.theta), abs=1e-12)


def test_quarter_circle_by_hand() -> None:
    # radius 1 m, a quarter turn from the origin heading +x ends at (1, 1) heading +y.
    end = pose_after_arc(Pose2D(0, 0, 0), math.pi / 2, math.pi / 2)
    assert (end.x, end.y, end.theta) == pytest.approx((1.0, 1.0, math.pi / 2))


def test_tiny_turn_is_a_straight_line() -> None:
    end = pose_after_arc(Pose2D(0, 0, 0), 1.0, 1e-12)
    assert end.x == pytest.approx(1.0) and abs(end.y) < 1e-11


def test_wrapped_delta_across_the_int32_edge() -> None:
    assert wrapped_delta(-(2**31) + 5, 2**31 - 5) == 10
    assert wrapped_delta(2**31 - 5, -(2**31) + 5) == -10
    assert wrapped_delta(7, 3) == 4


def test_first_update_only_latches() -> None:
    kin = DriveKinematics(DriveKind.SYNCHRO)
    s = odometry_update(OdometryState(Pose2D(1, 2, 3)), kin, 1000, 2000, 1e-4, 1e-4)
    assert s.pose == Pose2D(1, 2, 3) and (s.last_a, s.last_b) == (1000, 2000)


@pytest.mark.parametrize("kind", list(DriveKind))
def test_circle_from_wheel_counts(kind: DriveKind) -> None:
    """Drive a full circle of radius 0.5 m in 1000 encoder steps: odometry comes back to the start."""
    kin = DriveKinematics(kind, 0.1, 0.5)
    v, w, T = 0.5, 1.0, 2 * math.pi
    a_rate, b_rate = kin.axes_from_twist(v, w)
    scale = 1e-4
    state = OdometryState(Pose2D(0, 0, 0))
    start = 2**31 - 1000  # wrap the counters on the way
    for t in np.linspace(0, T, 1001):
        raw_a = (start + round(a_rate * t / scale) + 2**31) % 2**32 - 2**31
        raw_b = (start + round(b_rate * t / scale) + 2**31) % 2**32 - 2**31
        state = odometry_update(state, kin, raw_a, raw_b, scale, scale)
    assert state.pose.x == pytest.approx(0.0, abs=2e-3)
    assert state.pose.y == pytest.approx(0.0, abs=2e-3)
    assert state.pose.theta == pytest.approx(2 * math.pi, abs=2e-3)
