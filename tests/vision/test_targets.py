"""Every [grabber] target kind on the simulated camera: subpixel accuracy, KLT through a motion, outliers."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.camera import CameraScene, GrabberSettings
from sim_backends.sim_camera import SimCamera
from sim_backends.target_render import marker_wall_points
from tests.sim_backends.scenes import POINTS_9, VGA
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.nodes.camera import build_pipeline, taught_image
from wmr_hil.sim.closed_loop import project_target
from wmr_hil.vision.klt import KltSettings
from wmr_hil.vision.outliers import OutlierSettings
from wmr_hil.vision.points import ImagePoints
from wmr_hil.vision.targets import TargetPipeline

MARKERS, MARKER_IDS = marker_wall_points([[0, 1, 2], [3, 4, 5]], side=0.16, gap=0.08, distance=2.0)
POSES = [Pose2D(0.0, 0.0, 0.0), Pose2D(-0.6, 0.15, 0.12), Pose2D(-0.9, -0.2, -0.15), Pose2D(-0.3, 0.3, 0.2)]


def _setup(kind: str, **extra) -> tuple[GrabberSettings, CameraScene]:
    if kind == "dots":
        return GrabberSettings(fps=0.0, dot_radius=0.025, **extra), CameraScene(VGA, POINTS_9, POSES[0])
    settings = GrabberSettings(fps=0.0, target=kind, marker_ids=MARKER_IDS, board_margin=0.05, **extra)
    return settings, CameraScene(VGA, MARKERS, POSES[0])


def _truth(settings: GrabberSettings, scene: CameraScene, pose: Pose2D) -> dict[int, np.ndarray]:
    ids = settings.target_point_ids(scene.points_star.shape[0])
    img = project_target(scene.points_star, pose, scene.intrinsics)
    return {ids[k]: img.uv[k] for k in np.flatnonzero(img.visible)}


@pytest.mark.parametrize("kind", ["dots", "aruco", "apriltag"])
@pytest.mark.parametrize(("noise", "blur"), [(0.0, 0.0), (3.0, 0.8)])
def test_every_target_kind_is_found_to_subpixel_accuracy(kind: str, noise: float, blur: float) -> None:
    settings, scene = _setup(kind, noise=noise, blur=blur, seed=1)
    camera = SimCamera.from_settings(settings, scene)
    errors = []
    for pose in POSES:
        pipeline = build_pipeline(settings, *taught_image(settings, scene))
        points = pipeline.update(camera.render(pose)).points
        truth = _truth(settings, scene, pose)
        # every point in view, with its id (noisy apriltag: a corner may be off by more than the
        # outlier threshold, 2 px, and is refused)
        assert set(points.ids) <= set(truth) and len(set(truth) - set(points.ids)) <= (1 if noise else 0)
        errors += [np.linalg.norm(uv - truth[i]) for i, uv in zip(points.ids, points.uv, strict=True)]
    errors = np.array(errors)
    print(
        f"\n{kind:8s} noise {noise:g} blur {blur:g}: {errors.size} points, "
        f"rms {np.sqrt(np.mean(errors**2)):.3f} px, p95 {np.percentile(errors, 95):.3f} px, max {errors.max():.3f} px"
    )
    # measured max clean: dots 0.03, aruco 0.05, apriltag 0.07 px; noise 3 blur 0.8: dots 0.04, aruco 0.12,
    # apriltag 0.32 rms, 1.7 max: at the far oblique poses (cells of ~4-5 px) the "edges" refinement
    # gives up under noise and cornerSubPix's fallback lands up to 1.7 px off (a known weakness, kept
    # visible here: use larger tags, or fewer bits, for sub-0.3 px corners)
    if noise == 0:
        assert errors.max() < 0.15
    elif kind == "apriltag":
        assert np.percentile(errors, 95) < 1.0 and errors.max() < 2.0
    else:
        assert errors.max() < 0.3


@pytest.mark.parametrize("kind", ["dots", "aruco"])
def test_klt_follows_a_rendered_motion_between_detections(kind: str) -> None:
    settings, scene = _setup(kind, noise=2.0, detect_every=6, seed=2)
    camera = SimCamera.from_settings(settings, scene)
    pipeline = build_pipeline(settings, *taught_image(settings, scene))
    worst_tracked, detected = 0.0, []
    for k in range(24):  # 0.5 m forward while turning 0.1 rad, 2 cm a frame
        pose = Pose2D(-0.9 + 0.02 * k, 0.1 - 0.004 * k, 0.1 - 0.004 * k)
        out = pipeline.update(camera.render(pose), seq=k)
        truth = _truth(settings, scene, pose)
        assert set(out.points.ids) == set(truth)
        err = max(np.linalg.norm(uv - truth[i]) for i, uv in zip(out.points.ids, out.points.uv, strict=True))
        detected.append(out.detected)
        if not out.detected:
            worst_tracked = max(worst_tracked, err)
    print(f"\n{kind}: KLT between detections every 6 frames, worst tracked error {worst_tracked:.3f} px")
    assert [k for k, d in enumerate(detected) if d] == [0, 6, 12, 18]
    assert worst_tracked < 0.3


def test_klt_costs_less_than_detecting_every_frame() -> None:
    """Frames/s of the aruco pipeline with and without KLT (printed; no timing assertion)."""
    rates = {}
    for every in (1, 10):
        settings, scene = _setup("aruco", detect_every=every)
        camera = SimCamera.from_settings(settings, scene)
        frames = [camera.render(Pose2D(-0.9 + 0.01 * k, 0.1, 0.1 - 0.002 * k)) for k in range(30)]
        pipeline = build_pipeline(settings, *taught_image(settings, scene))
        t0 = time.perf_counter()
        for k, image in enumerate(frames):
            pipeline.update(image, seq=k)
        rates[every] = len(frames) / (time.perf_counter() - t0)
    print(f"\naruco VGA pipeline: {rates[1]:.0f} frames/s detecting every frame, {rates[10]:.0f} with KLT (1 in 10)")
    assert pipeline.tracker.detections == 3


class _Planted:
    """A detector that returns the truth with one point displaced (a misidentified corner)."""

    def __init__(self, points: ImagePoints, bad: int, offset: float) -> None:
        uv = points.uv.copy()
        uv[bad] += offset
        self.points = ImagePoints(points.ids, uv)

    def detect(self, image):
        return self.points

    def follow(self, points):
        pass


def test_a_displaced_point_is_rejected_before_publishing() -> None:
    settings, scene = _setup("aruco")
    taught, intrinsics = taught_image(settings, scene)
    truth = _truth(settings, scene, POSES[1])
    seen = ImagePoints(tuple(truth), np.array(list(truth.values())))
    planted = _Planted(seen, 5, 4.0)
    pipeline = TargetPipeline(planted, KltSettings(detect_every=1), taught, intrinsics, OutlierSettings())
    out = pipeline.update(np.zeros((VGA.height, VGA.width), np.uint8))
    assert seen.ids[5] not in out.points.ids and len(out.points) == len(seen) - 1 and out.rejected == 1
