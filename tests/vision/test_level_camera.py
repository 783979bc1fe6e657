"""The camera process as mounted: identification, tracking and outlier rejection fit planar motion in
the [mount]'s level camera (docs/mount.md, eq. M3), and still measure in the mounted camera's pixels."""

from __future__ import annotations

import numpy as np
import pytest

from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels
from wmr_hil.geometry.mount import PAPER_MOUNT, MountSettings, level_m
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.vision.dot_identification import identify_dots
from wmr_hil.vision.dot_tracking import DotTracker
from wmr_hil.vision.level_camera import camera_m_from_level, level_m_from_pixels, pixels_from_level_m
from wmr_hil.vision.outliers import OutlierRejector, OutlierSettings, planar_inliers, reject_outliers
from wmr_hil.vision.points import ImagePoints

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
DISTORTED = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480, dist=(-0.1, 0.02, 0.0, 0.0, 0.0))
#: issue 20's realistic mount: 0.25 m ahead of the axle, 0.5 m up, pitched down 15 deg, 1 deg yaw and roll
REALISTIC = MountSettings(forward=0.25, up=0.5, yaw=1.0, pitch=15.0, roll=1.0).mount
#: the built-in scenario's wall target (robot frame at the goal): 4 dots 2 m ahead
WALL4 = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]])
#: a 3x3 grid, 0.2 m apart, on a wall 1.8 m ahead, below the camera's height
GRID9 = np.array([[1.8, y, z] for z in (0.1, -0.1, -0.3) for y in (0.2, 0.0, -0.2)])
GOAL = Pose2D(0.0, 0.0, 0.0)
#: three poses 0.5-1.1 m behind the goal, aside and turned (C1 measured: none identified before)
POSES = (Pose2D(-0.5, 0.05, 0.05), Pose2D(-0.8, -0.1, -0.1), Pose2D(-1.1, 0.15, 0.1))


@pytest.mark.parametrize("camera", [CAMERA, DISTORTED], ids=["pinhole", "distorted"])
def test_the_level_camera_round_trip_and_the_paper_mount_unchanged(camera: Intrinsics) -> None:
    uv = np.random.default_rng(0).uniform([10, 10], [630, 470], (12, 2))
    m_l = level_m_from_pixels(uv, camera, REALISTIC)
    assert np.array_equal(m_l, level_m(m_from_pixels(uv, camera), REALISTIC))
    assert np.allclose(camera_m_from_level(m_l, REALISTIC), m_from_pixels(uv, camera), atol=1e-12)
    assert np.allclose(pixels_from_level_m(m_l, camera, REALISTIC), uv, atol=1e-6)
    # a level mount (an offset alone too) is its own level camera: the same floats as before
    offset_only = MountSettings(forward=0.25, up=0.5).mount
    for mount in (PAPER_MOUNT, offset_only):
        assert np.array_equal(level_m_from_pixels(uv, camera, mount), m_from_pixels(uv, camera))


@pytest.mark.parametrize("points", [WALL4, GRID9], ids=["wall4", "grid9"])
def test_a_pitched_camera_is_identified_from_three_poses_back(points) -> None:
    taught = project_target(points, GOAL, CAMERA, mount=REALISTIC)
    assert taught.visible.all()
    ids = tuple(range(10, 10 + len(points)))
    rng = np.random.default_rng(1)
    for pose in POSES:
        true = project_target(points, pose, CAMERA, mount=REALISTIC)
        seen = np.flatnonzero(true.visible)
        assert seen.size == len(points), pose
        order = rng.permutation(seen)
        clutter = rng.uniform([5, 5], [635, 475], (2, 2))  # two spurious blobs
        det = np.vstack([true.uv[order] + rng.normal(0.0, 0.1, (order.size, 2)), clutter])
        # the mounted camera's own planar model (eq. 11's [0 0 1] row) explains none of it
        assert identify_dots(det, ids, taught.uv, CAMERA) is None, pose
        ident = identify_dots(det, ids, taught.uv, CAMERA, mount=REALISTIC)
        assert ident is not None, pose
        assert sorted(ident.ids) == list(ids)
        for i, j in zip(ident.ids, ident.det_index, strict=True):
            assert ids[order[j]] == i  # the detection showing taught point i is i's
        assert ident.rms_px < 0.5  # in the mounted camera's pixels: 0.1 px of noise


def test_the_tracker_follows_a_pitched_camera_through_an_approach() -> None:
    taught = project_target(GRID9, GOAL, CAMERA, mount=REALISTIC)
    tracker = DotTracker(tuple(range(9)), taught.uv, CAMERA, mount=REALISTIC)
    rng = np.random.default_rng(2)
    for k in range(60):  # from 1.1 m back, 0.15 m aside, turned 0.1 rad, to the goal
        s = 1.0 - k / 59
        pose = Pose2D(-1.1 * s, 0.15 * s, 0.1 * s)
        true = project_target(GRID9, pose, CAMERA, mount=REALISTIC)
        order = rng.permutation(np.flatnonzero(true.visible))
        tracks = tracker.update(true.uv[order] + rng.normal(0.0, 0.1, (order.size, 2)))
        assert tracks.ids == tuple(range(9)), k
        assert np.abs(tracks.uv - true.uv).max() < 0.6, k
    assert tracker.identifications == 1  # identified once, then tracked


def test_outliers_are_rejected_in_the_level_camera_and_measured_in_pixels() -> None:
    taught = project_target(GRID9, GOAL, DISTORTED, mount=REALISTIC)
    true = project_target(GRID9, POSES[1], DISTORTED, mount=REALISTIC)
    ids = tuple(range(9))
    desired, current = ImagePoints(ids, taught.uv), ImagePoints(ids, true.uv)
    settings = OutlierSettings(threshold_px=2.0)
    m_star = level_m_from_pixels(taught.uv, DISTORTED, REALISTIC)
    m = level_m_from_pixels(true.uv, DISTORTED, REALISTIC)
    clean = planar_inliers(m, m_star, DISTORTED, settings, REALISTIC)
    assert clean.inliers.all() and clean.errors_px.max() < 1e-6
    assert abs(clean.H[2] - [0.0, 0.0, 1.0]).max() < 1e-12  # the planar model, exactly
    # the mounted camera's own points break that model by several pixels: every frame an outlier
    own = planar_inliers(m_from_pixels(true.uv, DISTORTED), m_from_pixels(taught.uv, DISTORTED), DISTORTED, settings)
    assert own.errors_px.max() > 2.0
    # a point moved 4 px (twice the threshold) is dropped, by the rejector's fast path or RANSAC
    bad_uv = true.uv.copy()
    bad_uv[4] += [2.4, 3.2]
    bad = ImagePoints(ids, bad_uv)
    kept, result = reject_outliers(bad, desired, DISTORTED, settings, REALISTIC)
    assert kept.ids == tuple(i for i in ids if i != 4)
    assert 3.0 < result.errors_px[4] < 5.0  # pixels of the mounted camera (4 px moved)
    rejector = OutlierRejector(desired, DISTORTED, settings, REALISTIC)
    assert rejector.kept(bad).ids == kept.ids
    assert rejector.kept(current).ids == ids
    assert max(rejector(current)[1].errors_px) < 1e-6


@pytest.mark.parametrize("kind", ["dots", "aruco"])
def test_the_camera_process_pipeline_reads_the_mount_and_publishes_its_pixels(kind: str) -> None:
    """Rendered from the realistic mount (the sim camera's [grabber.sim] mount), found by the pipeline
    the camera process builds from [mount]: every point with its id, where the mounted camera sees it."""
    from wmr_hil.drivers.camera import GrabberSettings
    from wmr_hil.sim_backends.board_renderer import marker_wall_points
    from wmr_hil.sim_backends.sim_camera import SimCamera, SimSettings

    from wmr_hil.nodes.camera import build_pipeline, scene_from_config, taught_image

    table = {"forward": 0.25, "left": 0.0, "up": 0.5, "yaw": 1.0, "pitch": 15.0, "roll": 1.0}
    if kind == "dots":
        points, settings = GRID9, GrabberSettings(fps=0.0)
        sim = SimSettings(dot_radius=0.025, mount=tuple(table.values()))
    else:
        points, marker_ids = marker_wall_points([[0, 1, 2]], side=0.16, gap=0.08, distance=2.0)
        settings = GrabberSettings(fps=0.0, target=kind, marker_ids=marker_ids)
        sim = SimSettings(board_margin=0.05, mount=tuple(table.values()))
    data = {
        "camera": {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480},
        "target": {"points": points.tolist()},
        "mount": table,
    }
    scene = scene_from_config(data)
    assert scene.mount == REALISTIC
    camera = SimCamera.from_settings(settings, sim, scene)
    ids = settings.target_point_ids(points.shape[0])
    for pose in POSES:
        pipeline = build_pipeline(settings, *taught_image(settings, scene), mount=scene.mount)
        found = pipeline.update(camera.render(pose)).points
        true = project_target(points, pose, CAMERA, mount=REALISTIC)
        truth = {ids[k]: true.uv[k] for k in np.flatnonzero(true.visible)}
        assert set(found.ids) == set(truth), pose
        assert max(np.linalg.norm(uv - truth[i]) for i, uv in zip(found.ids, found.uv, strict=True)) < 0.3
        # the pipeline without the mount fits the mounted camera's own planar model: nothing off the goal
        plain = build_pipeline(settings, *taught_image(settings, scene))
        if kind == "dots":
            assert len(plain.update(camera.render(pose)).points) == 0, pose
