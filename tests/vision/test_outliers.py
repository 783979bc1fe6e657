"""Outlier rejection against the planar-motion homography of a known scene (Fang et al. 2002, eq. 10)."""

from __future__ import annotations

import numpy as np
import pytest

from wmr_hil.errors import ConfigError, NonFiniteInputError, TooFewPointsError
from wmr_hil.geometry.camera import Intrinsics, pixels_from_m
from wmr_hil.geometry.planar import normalized_points, points_in_current_frame
from wmr_hil.vision.outliers import OutlierRejector, OutlierSettings, planar_inliers, reject_outliers
from wmr_hil.vision.points import ImagePoints

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480, dist=(-0.1, 0.02, 0.0, 0.0, 0.0))


def _scene(n: int, seed: int = 0) -> tuple[ImagePoints, ImagePoints]:
    """Taught and current pixels of n points on a wall 2 m ahead (F*: X forward, Y left, Z up),
    the robot 0.8 m back, 0.3 m to the side, turned 0.2 rad."""
    rng = np.random.default_rng(seed)
    points_star = np.column_stack([np.full(n, 2.0), rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n)])
    points_star[:, 2] += np.sign(points_star[:, 2]) * 0.05  # off camera height (eq. 15)
    current = points_in_current_frame(points_star, -0.8, 0.3, 0.2)
    ids = tuple(range(100, 100 + n))
    taught = ImagePoints(ids, pixels_from_m(normalized_points(points_star), CAMERA))
    seen = ImagePoints(ids, pixels_from_m(normalized_points(current), CAMERA))
    return taught, seen


def _displaced(points: ImagePoints, which: list[int], by: float) -> ImagePoints:
    uv = points.uv.copy()
    uv[which] += [by * 0.6, by * 0.8]
    return ImagePoints(points.ids, uv)


@pytest.mark.parametrize(
    ("model", "n", "by"),
    [
        ("planar", 8, 4.0),  # 4 px, twice the threshold, among 8 points (two markers)
        # The 8-dof model bends to absorb the same 4 px displacement among 8 points (all residuals
        # < 0.6 px): it needs more points and a larger error to single one out.
        ("projective", 16, 8.0),
    ],
)
def test_a_displaced_point_is_dropped(model: str, n: int, by: float):
    taught, seen = _scene(n)
    bad = _displaced(seen, [3], by)
    kept, result = reject_outliers(bad, taught, CAMERA, OutlierSettings(threshold_px=2.0, model=model))
    assert result.identifiable
    assert result.inliers.tolist() == [k != 3 for k in range(n)]
    assert 103 not in kept.ids and len(kept) == n - 1
    assert result.errors_px[3] > by - 1.0 and result.errors_px[np.arange(n) != 3].max() < 1e-6


def test_several_outliers_and_noise():
    taught, seen = _scene(16, seed=1)
    rng = np.random.default_rng(2)
    noisy = ImagePoints(seen.ids, seen.uv + rng.normal(0.0, 0.2, seen.uv.shape))
    bad = _displaced(noisy, [0, 5, 11], 15.0)
    kept, result = reject_outliers(bad, taught, CAMERA, OutlierSettings(threshold_px=1.5))
    assert set(np.flatnonzero(~result.inliers)) == {0, 5, 11}
    assert len(kept) == 13


def test_points_without_a_taught_counterpart_are_dropped():
    taught, seen = _scene(8)
    extra = ImagePoints((*seen.ids, 999), np.vstack([seen.uv, [[10.0, 10.0]]]))
    kept, result = reject_outliers(extra, taught, CAMERA, OutlierSettings())
    assert kept.ids == taught.ids and result.inliers.all()


def test_four_points_cannot_outvote_one():
    taught, seen = _scene(4)
    _, result = reject_outliers(_displaced(seen, [0], 10.0), taught, CAMERA, OutlierSettings())
    assert not result.identifiable and result.inliers.all()


def test_too_few_points_and_bad_settings():
    taught, seen = _scene(3)
    with pytest.raises(TooFewPointsError):
        planar_inliers(np.ones((2, 3)), np.ones((2, 3)), CAMERA, OutlierSettings())
    with pytest.raises(TooFewPointsError):
        reject_outliers(seen, taught, CAMERA, OutlierSettings(model="projective"))
    with pytest.raises(ConfigError):
        OutlierSettings(threshold_px=0.0)
    with pytest.raises(ConfigError):
        OutlierSettings(model="affine")


@pytest.mark.parametrize("camera", [CAMERA, Intrinsics(260.0, 260.0, 130.0, 130.0, 260, 260, skew=0.5)])
def test_the_rejector_gives_what_reject_outliers_gives(camera) -> None:
    """OutlierRejector (m* prepared once, the fast path in plain floats) against reject_outliers on
    clean points, noise, a displaced point, four points, an extra id, NaN and a collinear set."""
    taught, seen = _scene(9, seed=3)
    rng = np.random.default_rng(4)
    noisy = ImagePoints(seen.ids, seen.uv + rng.normal(0.0, 0.3, seen.uv.shape))
    extra = ImagePoints((*seen.ids, 999), np.vstack([seen.uv, [[10.0, 10.0]]]))
    four = ImagePoints(seen.ids[:4], seen.uv[:4])
    settings = OutlierSettings()
    rejector = OutlierRejector(taught, camera, settings)
    for current in (seen, noisy, _displaced(seen, [3], 4.0), _displaced(four, [0], 10.0), extra, seen):
        kept, result = rejector(current)
        kept_ref, ref = reject_outliers(current, taught, camera, settings)
        assert kept.ids == kept_ref.ids and result.identifiable == ref.identifiable
        alone = rejector.kept(current)  # the same points, without the InlierResult
        assert alone.ids == kept.ids
        np.testing.assert_array_equal(alone.uv, kept.uv)
        np.testing.assert_array_equal(kept.uv, kept_ref.uv)
        np.testing.assert_array_equal(result.inliers, ref.inliers)
        np.testing.assert_allclose(result.errors_px, ref.errors_px, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(result.H, ref.H, rtol=1e-12, atol=1e-12)
    nan = ImagePoints(seen.ids, np.where(np.arange(9)[:, None] == 2, np.nan, seen.uv))
    with pytest.raises(NonFiniteInputError):
        rejector(nan)
    with pytest.raises(NonFiniteInputError):
        rejector.kept(nan)
    # collinear desired points (through the principal point: a line under distortion too)
    line = ImagePoints(taught.ids[:3], np.array([[camera.cx - d, camera.cy - d] for d in (60.0, 20.0, -50.0)]))
    with pytest.raises(TooFewPointsError):
        reject_outliers(line, line, camera, settings)
    with pytest.raises(TooFewPointsError):
        OutlierRejector(line, camera, settings)(line)
    with pytest.raises(TooFewPointsError):
        OutlierRejector(line, camera, settings).kept(line)


def test_a_taught_image_has_one_shared_target_set_whose_last_fit_is_reused() -> None:
    """A dot tracker and an outlier rejector built from one taught image and camera share their
    TaughtTargets; the second fit of the same frame's points is the first one's result, and other
    points are fitted afresh: the same floats as fitting them directly."""
    from wmr_hil.geometry.camera import m_from_pixels
    from wmr_hil.vision.dot_tracking import DotTracker
    from wmr_hil.vision.outliers import taught_targets

    taught, seen = _scene(6)
    shared = taught_targets(taught.ids, taught.uv, CAMERA)
    assert taught_targets(list(taught.ids), taught.uv.tolist(), CAMERA) is shared
    assert OutlierRejector(taught, CAMERA, OutlierSettings())._targets is shared
    assert DotTracker(taught.ids, taught.uv, CAMERA)._targets is shared
    assert taught_targets(taught.ids, taught.uv + 0.5, CAMERA) is not shared
    assert taught_targets(taught.ids, taught.uv, CAMERA.scaled(1.01)) is not shared

    direct = shared.fit(seen.ids, m_from_pixels(seen.uv, CAMERA))
    first = shared.fit_pixels(seen.ids, seen.uv)
    assert first == direct
    assert shared.fit_pixels(seen.ids, seen.uv.copy()) is first  # the same points: remembered
    moved = seen.uv + np.array([0.25, 0.0])
    again = shared.fit_pixels(seen.ids, moved)
    assert again is not first and again == shared.fit(seen.ids, m_from_pixels(moved, CAMERA))
    three = shared.fit_pixels(seen.ids[:3], seen.uv[:3])
    assert three == shared.fit(seen.ids[:3], m_from_pixels(seen.uv[:3], CAMERA))
