"""OpenCV camera frame (x right, y down, z forward) <-> the paper's (X forward, Y left, Z up)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from wmr_hil.geometry import frames
from wmr_hil.geometry.planar import rotation_from_theta

coordinate = st.floats(-10.0, 10.0, allow_nan=False)
point3 = st.tuples(coordinate, coordinate, coordinate)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


def test_c_is_a_proper_rotation():
    C = frames.C_PAPER_FROM_OPENCV
    np.testing.assert_allclose(C.T @ C, np.eye(3), atol=0)
    assert np.linalg.det(C) == 1.0


def test_points_hand_derived():
    # OpenCV (x, y, z) = (1, 2, 3): 1 m right, 2 m down, 3 m ahead.
    # Paper: X = ahead = z = 3, Y = left = -x = -1, Z = up = -y = -2.
    np.testing.assert_array_equal(frames.paper_from_opencv([1.0, 2.0, 3.0]), [3.0, -1.0, -2.0])
    np.testing.assert_array_equal(frames.opencv_from_paper([3.0, -1.0, -2.0]), [1.0, 2.0, 3.0])
    # The matrix form says the same: P_paper = C p_cv.
    np.testing.assert_array_equal(frames.C_PAPER_FROM_OPENCV @ [1.0, 2.0, 3.0], [3.0, -1.0, -2.0])
    # Batches keep their shape.
    batch = np.arange(12.0).reshape(2, 2, 3)
    assert frames.paper_from_opencv(batch).shape == (2, 2, 3)


def test_normalized_points_hand_derived():
    # OpenCV normalized (x/z, y/z) = (0.1, -0.2): right of and above the optical axis.
    # Paper m = [1, Y/X, Z/X] = [1, -x/z, -y/z] = [1, -0.1, 0.2]: right is -Y, above is +Z.
    m = frames.m_from_opencv_normalized([[0.1, -0.2]])
    np.testing.assert_array_equal(m, [[1.0, -0.1, 0.2]])
    np.testing.assert_array_equal(frames.opencv_normalized_from_m(m), [[0.1, -0.2]])
    # An unnormalized m (first component 2) is divided through: [2, -0.2, 0.4] is the same ray.
    np.testing.assert_allclose(frames.opencv_normalized_from_m([[2.0, -0.2, 0.4]]), [[0.1, -0.2]])


def test_rotation_hand_derived():
    # Eq. (6) R(theta) = [[c, s, 0], [-s, c, 0], [0, 0, 1]] is a rotation by -theta about Z (up).
    # Up is -y in OpenCV, so in OpenCV's frame it is a rotation by +theta about y:
    # Ry(theta) = [[c, 0, s], [0, 1, 0], [-s, 0, c]]. Check: R maps the paper's forward X = [1, 0, 0]
    # to [c, -s, 0] (turned to the right for theta > 0), Ry maps z = [0, 0, 1] to [s, 0, c] (right too).
    theta = 0.3
    c, s = math.cos(theta), math.sin(theta)
    R_cv = frames.rotation_opencv_from_paper(rotation_from_theta(theta))
    np.testing.assert_allclose(R_cv, [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], atol=1e-15)
    np.testing.assert_allclose(frames.rotation_paper_from_opencv(R_cv), rotation_from_theta(theta), atol=1e-15)


@settings(derandomize=True, deadline=None, max_examples=200)
@given(point3)
def test_points_round_trip(p):
    np.testing.assert_array_equal(frames.opencv_from_paper(frames.paper_from_opencv(p)), p)
    np.testing.assert_array_equal(frames.paper_from_opencv(frames.opencv_from_paper(p)), p)
    np.testing.assert_allclose(frames.paper_from_opencv(p), frames.C_PAPER_FROM_OPENCV @ np.asarray(p), atol=1e-12)


@settings(derandomize=True, deadline=None, max_examples=200)
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.1, 10.0))
def test_normalized_points_agree_with_3d_conversion(x, y, z):
    # Normalizing in OpenCV's frame then converting equals converting then normalizing (eq. 2).
    m_direct = frames.m_from_opencv_normalized([[x / z, y / z]])[0]
    P = frames.paper_from_opencv([x, y, z])
    np.testing.assert_allclose(m_direct, P / P[0], atol=1e-12)
    np.testing.assert_allclose(frames.opencv_normalized_from_m(m_direct)[0], [x / z, y / z], atol=1e-12)


@settings(derandomize=True, deadline=None, max_examples=200)
@given(angle, angle, angle, point3)
def test_rotation_conversion_commutes_with_points(a, b, c, p):
    # A general rotation (ZYX Euler) in the paper's frame acts on points the same way on both sides.
    def rx(t):
        return np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])

    def ry(t):
        return np.array([[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]])

    R = rotation_from_theta(a) @ ry(b) @ rx(c)
    R_cv = frames.rotation_opencv_from_paper(R)
    np.testing.assert_allclose(R_cv.T @ R_cv, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(
        frames.opencv_from_paper(R @ np.asarray(p)), R_cv @ frames.opencv_from_paper(p), atol=1e-9
    )
    np.testing.assert_allclose(frames.rotation_paper_from_opencv(R_cv), R, atol=1e-12)
