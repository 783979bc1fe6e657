"""Pinhole camera with skew and OpenCV distortion: pixels <-> normalized <-> the paper's m."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import (
    FEW_POINTS,
    Intrinsics,
    inside_image,
    m_from_pixels,
    normalized_from_pixels,
    pixels_from_m,
    pixels_from_normalized,
)

PLAIN = Intrinsics(fx=600.0, fy=610.0, cx=320.0, cy=240.0, width=640, height=480)
SKEWED = Intrinsics(fx=600.0, fy=610.0, cx=320.0, cy=240.0, width=640, height=480, skew=4.0)
#: A strongly distorted wide-angle lens (barrel, k1 = -0.3) with tangential terms.
DISTORTED = Intrinsics(
    fx=600.0, fy=610.0, cx=320.0, cy=240.0, width=640, height=480, skew=4.0, dist=(-0.3, 0.1, 1e-3, -2e-3, -0.02)
)
RATIONAL = Intrinsics(
    fx=500.0, fy=500.0, cx=330.0, cy=250.0, width=640, height=480, dist=(0.2, -0.05, 1e-3, 1e-3, 0.01, 0.0, 0.0, 0.0)
)
CAMERAS = [PLAIN, SKEWED, DISTORTED, RATIONAL]


def test_hand_derived_pixels():
    # u = fx x + skew y + cx = 600 * 0.1 + 4 * (-0.2) + 320 = 379.2; v = fy y + cy = 610 * (-0.2) + 240 = 118.
    np.testing.assert_allclose(pixels_from_normalized([[0.1, -0.2]], SKEWED), [[379.2, 118.0]])
    np.testing.assert_allclose(normalized_from_pixels([[379.2, 118.0]], SKEWED), [[0.1, -0.2]], atol=1e-15)
    # The principal point is the optical axis: m = [1, 0, 0]; a pixel above it has m_z > 0 (Z up).
    np.testing.assert_allclose(m_from_pixels([[320.0, 240.0], [320.0, 179.0]], PLAIN), [[1, 0, 0], [1, 0, 0.1]])


def test_distortion_matches_opencv_without_skew():
    # Without skew, OpenCV's own projectPoints is an independent reference for the distortion path.
    xy = np.random.default_rng(0).uniform(-0.5, 0.5, (100, 2))
    pts = np.concatenate([xy, np.ones((100, 1))], axis=1)
    expected, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), RATIONAL.K, np.asarray(RATIONAL.dist))
    np.testing.assert_allclose(pixels_from_normalized(xy, RATIONAL), expected.reshape(-1, 2), atol=1e-9)


def test_skew_applies_with_distortion():
    # OpenCV's projectPoints/undistortPoints ignore K[0, 1]; the camera model must not: a vanishing
    # distortion gives the same pixels as none.
    tiny = Intrinsics(600.0, 610.0, 320.0, 240.0, 640, 480, skew=4.0, dist=(1e-15, 0.0, 0.0, 0.0))
    xy = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 2))
    np.testing.assert_allclose(pixels_from_normalized(xy, tiny), pixels_from_normalized(xy, SKEWED), atol=1e-9)


@pytest.mark.parametrize("camera", CAMERAS, ids=["plain", "skew", "distorted", "rational"])
def test_pixels_round_trip_over_the_whole_image(camera):
    rng = np.random.default_rng(0)
    uv = rng.uniform([-0.5, -0.5], [camera.width - 0.5, camera.height - 0.5], (2000, 2))
    # Undistortion iterates to convergence: 1e-6 px even in the corners of a k1 = -0.3 lens.
    np.testing.assert_allclose(pixels_from_normalized(normalized_from_pixels(uv, camera), camera), uv, atol=1e-6)
    np.testing.assert_allclose(pixels_from_m(m_from_pixels(uv, camera), camera), uv, atol=1e-6)


@pytest.mark.parametrize("camera", CAMERAS, ids=["plain", "skew", "distorted", "rational"])
def test_normalized_round_trip(camera):
    xy = np.random.default_rng(1).uniform([-0.5, -0.38], [0.5, 0.38], (2000, 2))
    np.testing.assert_allclose(normalized_from_pixels(pixels_from_normalized(xy, camera), camera), xy, atol=1e-9)


@settings(derandomize=True, deadline=None, max_examples=200)
@given(
    st.floats(200.0, 1500.0),
    st.floats(200.0, 1500.0),
    st.floats(-10.0, 10.0),
    st.floats(-0.6, 0.6),
    st.floats(-0.4, 0.4),
)
def test_round_trip_property_with_skew(fx, fy, skew, x, y):
    camera = Intrinsics(fx, fy, 320.0, 240.0, 640, 480, skew=skew)
    uv = pixels_from_normalized([[x, y]], camera)
    np.testing.assert_allclose(normalized_from_pixels(uv, camera), [[x, y]], atol=1e-12)
    m = m_from_pixels(uv, camera)
    np.testing.assert_allclose(m, [[1.0, -x, -y]], atol=1e-12)


def test_inside_image_is_the_sensor_area():
    uv = [[-0.5, 0.0], [-0.51, 0.0], [639.5, 479.5], [639.6, 0.0], [np.nan, 1.0], [10.0, 10.0]]
    assert inside_image(uv, PLAIN).tolist() == [True, False, True, False, False, True]
    assert inside_image([[5.0, 5.0]], PLAIN, margin=10.0).tolist() == [False]


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"fx": -1.0}, "focal"),
        ({"fy": 0.0}, "focal"),
        ({"width": 0}, "image size"),
        ({"cx": float("nan")}, "finite"),
        ({"dist": (0.1, 0.2, 0.3)}, "distortion"),
    ],
)
def test_bad_intrinsics_raise_config_error(kwargs, word):
    args = {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480} | kwargs
    with pytest.raises(ConfigError, match=word):
        Intrinsics(**args)


def test_scaled_changes_only_focal_lengths():
    s = DISTORTED.scaled(1.1)
    assert (s.fx, s.fy) == pytest.approx((660.0, 671.0))
    assert (s.cx, s.cy, s.skew, s.dist) == (DISTORTED.cx, DISTORTED.cy, DISTORTED.skew, DISTORTED.dist)


@pytest.mark.parametrize("n", [0, 1, 3, 16, FEW_POINTS, FEW_POINTS + 1])
def test_m_from_pixels_few_points_path_gives_the_array_paths_floats(n: int) -> None:
    """The plain-float path for a frame's few points is the array path bit for bit (skew included)."""
    from wmr_hil.geometry.frames import m_from_opencv_normalized

    rng = np.random.default_rng(n)
    for skew in (0.0, 0.37):
        camera = Intrinsics(fx=812.3, fy=797.9, cx=311.7, cy=245.1, skew=skew, width=640, height=480)
        uv = rng.uniform(-50, 700, size=(n, 2))
        expected = m_from_opencv_normalized(normalized_from_pixels(uv, camera))
        got = m_from_pixels(uv, camera)
        assert got.shape == (n, 3) and got.dtype == np.float64
        assert np.array_equal(got, expected)
        assert np.array_equal(m_from_pixels(uv.tolist(), camera), expected)
