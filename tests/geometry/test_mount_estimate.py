"""The camera's effective tilt from the planar-motion structure (E3)-(E6) and the mount from a known
motion (E7)-(E10), against simulated views with known pitch, roll, cy error and mount."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tests.geometry.mount_views import BOARD, CAMERA, MOTION, MOUNT, rendered_views
from wmr_hil.errors import GeometryError
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels, pixels_from_m
from wmr_hil.geometry.mount import Mount, rotation_robot_from_camera
from wmr_hil.geometry.mount_estimate import (
    BoardSighting,
    homographies_from_views,
    level_correction,
    level_tilt_from_homographies,
    level_tilt_from_views,
    mount_from_motion,
    mount_from_motion_closed_form,
    pitch_from_cy_error,
    tilt_from_up_axis,
    tilt_resolved,
    views_with,
)
from wmr_hil.geometry.planar import points_in_current_frame
from wmr_hil.vision.calibration import find_corners, upright_view

TRUE_CAMERA = Intrinsics(610.0, 610.0, 318.0, 243.0, 640, 480)
#: A 4 x 4 grid of points 0.5 x 0.4 m on a wall 1.5 m ahead of the goal, below the camera.
WALL = np.stack(
    [np.full(16, 1.5), *(g.ravel() for g in np.meshgrid(np.linspace(-0.25, 0.25, 4), np.linspace(-0.4, 0.0, 4)))],
    axis=1,
)
TILTED = Mount(forward=0.25, up=0.3, yaw=0.02, pitch=math.radians(3.0), roll=math.radians(1.0))


def _views(mount: Mount, cy_error: float, sigma: float, seed: int, n: int = 20):
    """Normalized points of n views from random poses behind the goal and the goal's m*, as the
    camera on ``mount`` sees them through intrinsics whose cy is ``cy_error`` px off, with ``sigma`` px
    of noise (the goal's averaged over 300 frames, as teach does)."""
    rng = np.random.default_rng(seed)
    believed = Intrinsics(610.0, 610.0, 318.0, 243.0 + cy_error, 640, 480)
    R = rotation_robot_from_camera(mount)

    def seen(x: float, y: float, theta: float, noise: float) -> np.ndarray:
        P = (points_in_current_frame(WALL, x, y, theta) - mount.offset) @ R  # the camera's paper frame
        uv = pixels_from_m(P / P[:, :1], TRUE_CAMERA)
        return m_from_pixels(uv + rng.normal(0.0, noise, uv.shape), believed)

    m_star = seen(0.0, 0.0, 0.0, sigma / math.sqrt(300))
    views = [seen(rng.uniform(-0.8, -0.1), rng.uniform(-0.3, 0.3), rng.uniform(-0.25, 0.25), sigma) for _ in range(n)]
    return views, m_star


def test_level_correction_undoes_the_mounts_tilt_up_to_a_turn_about_z():
    # R_robot_from_camera = Rz(yaw) C for C = Ry(pitch) Rx(roll): leveling leaves only the yaw.
    R = rotation_robot_from_camera(TILTED)
    Z = R @ level_correction(TILTED.pitch, TILTED.roll).T
    assert np.allclose(Z, rotation_robot_from_camera(Mount(yaw=TILTED.yaw)), atol=1e-12)


def test_noise_free_views_give_the_tilt_exactly_and_the_yaw_does_not_matter():
    for yaw in (0.0, 0.05):
        mount = dataclasses.replace(TILTED, yaw=yaw)
        views, m_star = _views(mount, 0.0, 0.0, seed=1, n=6)
        tilt = level_tilt_from_views(views, m_star)
        assert tilt.pitch == pytest.approx(mount.pitch, abs=1e-8)
        assert tilt.roll == pytest.approx(mount.roll, abs=1e-8)
        from_h = level_tilt_from_homographies(homographies_from_views(views, m_star))
        assert from_h.pitch == pytest.approx(mount.pitch, abs=1e-7)
        assert from_h.roll == pytest.approx(mount.roll, abs=1e-7)


def test_a_cy_error_alone_is_measured_as_the_pitch_it_acts_as():
    # E4: a believed cy 2 px below the true one acts as a pitch of 2/fy; they differ only by second
    # order field-angle terms (here under 3 % of it).
    views, m_star = _views(Mount(), 2.0, 0.0, seed=2, n=10)
    tilt = level_tilt_from_views(views, m_star)
    assert tilt.pitch == pytest.approx(pitch_from_cy_error(2.0, 610.0), rel=0.03)
    assert abs(tilt.roll) < 1e-5


@pytest.mark.parametrize("seed", range(5))
def test_pitch_roll_and_cy_error_at_half_a_pixel_within_the_reported_uncertainty(seed):
    # The effective pitch is the mount's plus the cy error's (E4): 3 deg + 1 px / 610 px.
    views, m_star = _views(TILTED, 1.0, 0.5, seed)
    pitch = TILTED.pitch + pitch_from_cy_error(1.0, 610.0)
    tilt = level_tilt_from_views(views, m_star, reference_frames=300)
    assert abs(tilt.pitch - pitch) < 3.0 * tilt.pitch_std
    assert abs(tilt.roll - TILTED.roll) < 3.0 * tilt.roll_std
    assert tilt.pitch_std < 0.002 and tilt.roll_std < 0.003  # 20 views at 0.5 px: ~1.1 and 1.5 mrad
    assert tilt.rms_residual * 610.0 == pytest.approx(0.5, rel=0.2)  # the residuals are the pixel noise
    from_h = level_tilt_from_homographies(homographies_from_views(views, m_star))
    assert abs(from_h.pitch - pitch) < 3.0 * from_h.pitch_std
    assert abs(from_h.roll - TILTED.roll) < 3.0 * from_h.roll_std


def test_views_without_motion_determine_no_tilt():
    _, m_star = _views(Mount(), 0.0, 0.0, seed=3, n=1)
    with pytest.raises(GeometryError, match="do not determine"):
        level_tilt_from_views([m_star, m_star], m_star)
    with pytest.raises(GeometryError, match="do not determine"):
        level_tilt_from_homographies([np.eye(3), np.eye(3)])


def test_tilt_from_up_axis_inverts_the_mount_rotation():
    R = rotation_robot_from_camera(TILTED)
    assert tilt_from_up_axis(R.T @ [0.0, 0.0, 1.0]) == pytest.approx((TILTED.pitch, TILTED.roll), abs=1e-12)


def _sightings(motion=MOTION):
    out = []
    for image, (x, y, theta) in zip(rendered_views(motion=motion), motion, strict=True):
        view = find_corners(image, BOARD)
        assert view is not None
        view = upright_view(view, BOARD)
        out.append(BoardSighting(view.object_points, view.image_points, x, y, theta))
    return out


def test_the_mount_from_rendered_views_along_a_straight_segment_and_a_turn():
    fit = mount_from_motion(_sightings(), CAMERA, up=MOUNT.up)
    m = fit.mount
    for name in ("yaw", "pitch", "roll", "forward", "left"):
        error = getattr(m, name) - getattr(MOUNT, name)
        assert abs(error) < 3.0 * getattr(fit, f"{name}_std"), name
    # Measured here: each angle within 0.2 mrad (std 0.2-0.3 mrad), forward 0.05 mm (std 0.3 mm), left
    # 1.3 mm (std 2.3 mm: the turns of +-0.2 rad move the camera little sideways).
    assert abs(m.yaw - MOUNT.yaw) < 1e-3 and abs(m.pitch - MOUNT.pitch) < 1e-3 and abs(m.roll - MOUNT.roll) < 1e-3
    assert abs(m.forward - MOUNT.forward) < 0.005 and abs(m.left - MOUNT.left) < 0.01
    assert m.up == MOUNT.up
    assert fit.rms_px < 0.5


def test_the_closed_form_starts_near_the_mount():
    m = mount_from_motion_closed_form(_sightings(), CAMERA, up=MOUNT.up)
    assert abs(m.pitch - MOUNT.pitch) < 0.01 and abs(m.roll - MOUNT.roll) < 0.01
    assert abs(m.yaw - MOUNT.yaw) < 0.06 and abs(m.forward - MOUNT.forward) < 0.05


def test_a_motion_without_a_turn_or_without_a_straight_segment_is_refused():
    sightings = _sightings()
    with pytest.raises(GeometryError, match="turn"):
        mount_from_motion(sightings[:4], CAMERA)  # the straight segment only
    with pytest.raises(GeometryError, match="straight segment"):
        mount_from_motion(sightings[3:], CAMERA)  # the turn only


def test_the_online_view_set_keeps_distinct_views_and_resolves_the_tilt():
    views, m_star = _views(TILTED, 1.0, 0.05, seed=0, n=45)
    kept: tuple = ()
    for m in [views[0], views[0] + 1e-4, *views]:
        kept = views_with(kept, m, max_views=40)
    assert len(kept) == 40  # the near-copy of views[0] was not kept, the oldest dropped past 40
    assert all(k[:, 0].tolist() == [1.0] * 16 for k in kept)
    tilt = level_tilt_from_views(list(kept), m_star, reference_frames=300)
    # 40 views at 0.05 px: pitch and roll std 0.06 and 0.09 px at fy, under the 0.1 px the sweep asks.
    assert tilt_resolved(tilt, 610.0)
    assert abs(tilt.pitch - (TILTED.pitch + pitch_from_cy_error(1.0, 610.0))) < 3 * tilt.pitch_std
    assert not tilt_resolved(tilt._replace(pitch_std=3e-4), 610.0)  # 0.18 px of cy: not yet


def test_a_straight_baseline_gives_the_pitch_alone():
    # teach's baseline: straight back along the heading, views averaged over 300 frames. A roll about
    # the direction of travel keeps it horizontal: the roll is not determined, the pitch is.
    rng = np.random.default_rng(7)
    believed = Intrinsics(610.0, 610.0, 318.0, 244.0, 640, 480)  # cy 1 px off
    R = rotation_robot_from_camera(TILTED)
    sigma = 0.5 / math.sqrt(300)

    def seen(x: float) -> np.ndarray:
        P = (points_in_current_frame(WALL, x, 0.0, 0.0) - TILTED.offset) @ R
        uv = pixels_from_m(P / P[:, :1], TRUE_CAMERA)
        return m_from_pixels(uv + rng.normal(0.0, sigma, uv.shape), believed)

    m_star = seen(0.0)
    views = [seen(-0.1 * k) for k in range(1, 6)]
    both = level_tilt_from_views(views, m_star, reference_frames=300)
    assert both.roll_std > 1.0 and abs(both.correlation) > 0.99  # measured: 970 rad, -0.99996: not determined
    tilt = level_tilt_from_views(views, m_star, reference_frames=300, roll=TILTED.roll)
    pitch = TILTED.pitch + pitch_from_cy_error(1.0, 610.0)
    assert abs(tilt.pitch - pitch) < 3.0 * tilt.pitch_std
    assert tilt.pitch_std * 610.0 < 0.2  # 0.13 px of cy from five stops 0.1 m apart
    assert tilt.roll == TILTED.roll and math.isnan(tilt.roll_std) and not tilt_resolved(tilt, 610.0)
    from_h = level_tilt_from_homographies(homographies_from_views(views, m_star), roll=TILTED.roll)
    assert abs(from_h.pitch - pitch) < 3.0 * from_h.pitch_std
