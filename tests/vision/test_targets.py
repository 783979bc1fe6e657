"""Every [grabber] target kind on the simulated camera: subpixel accuracy, KLT through a motion, outliers."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from wmr_hil.drivers.camera import CameraScene, GrabberSettings
from wmr_hil.sim_backends.board_renderer import marker_wall_points
from wmr_hil.sim_backends.sim_camera import SimCamera, SimSettings

from tests.sim_backends.scenes import POINTS_9, VGA
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import ConfigError
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.nodes.camera import build_pipeline, taught_image
from wmr_hil.vision.dot_blobs import DotDetectorSettings
from wmr_hil.vision.dot_tracking import DotTracker
from wmr_hil.vision.klt import KltSettings
from wmr_hil.vision.outliers import OutlierSettings
from wmr_hil.vision.points import ImagePoints
from wmr_hil.vision.targets import DotTargetDetector, DotWindows, TargetPipeline

MARKERS, MARKER_IDS = marker_wall_points([[0, 1, 2], [3, 4, 5]], side=0.16, gap=0.08, distance=2.0)
POSES = [Pose2D(0.0, 0.0, 0.0), Pose2D(-0.6, 0.15, 0.12), Pose2D(-0.9, -0.2, -0.15), Pose2D(-0.3, 0.3, 0.2)]


def _setup(kind: str, detect_every: int = 1, **look) -> tuple[GrabberSettings, CameraScene, SimSettings]:
    """[grabber], the scene and [grabber.sim] (``look``: noise, blur, seed) of a target kind."""
    if kind == "dots":
        settings = GrabberSettings(fps=0.0, detect_every=detect_every)
        return settings, CameraScene(VGA, POINTS_9, POSES[0]), SimSettings(dot_radius=0.025, **look)
    settings = GrabberSettings(fps=0.0, target=kind, marker_ids=MARKER_IDS, detect_every=detect_every)
    return settings, CameraScene(VGA, MARKERS, POSES[0]), SimSettings(board_margin=0.05, **look)


def _truth(settings: GrabberSettings, scene: CameraScene, pose: Pose2D) -> dict[int, np.ndarray]:
    ids = settings.target_point_ids(scene.points_star.shape[0])
    img = project_target(scene.points_star, pose, scene.intrinsics)
    return {ids[k]: img.uv[k] for k in np.flatnonzero(img.visible)}


@pytest.mark.parametrize("kind", ["dots", "aruco", "apriltag"])
@pytest.mark.parametrize(("noise", "blur"), [(0.0, 0.0), (3.0, 0.8)])
def test_every_target_kind_is_found_to_subpixel_accuracy(kind: str, noise: float, blur: float) -> None:
    settings, scene, sim = _setup(kind, noise=noise, blur=blur, seed=1)
    camera = SimCamera.from_settings(settings, sim, scene)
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
    settings, scene, sim = _setup(kind, noise=2.0, detect_every=6, seed=2)
    camera = SimCamera.from_settings(settings, sim, scene)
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


def test_klt_detects_on_its_schedule_and_agrees_with_detection_in_between() -> None:
    """With detect_every=n the detector runs on ceil(frames / n) frames (seq 0, n, 2n, ...) plus the
    redetections the KLT tracker counts (points lost), and on the frames KLT tracks, its points are
    those a detection in every frame finds. (What KLT saves per frame: bench/vision_bench.py.)"""
    outputs = {}
    for every in (1, 10):
        settings, scene, sim = _setup("aruco", detect_every=every)
        camera = SimCamera.from_settings(settings, sim, scene)
        frames = [camera.render(Pose2D(-0.9 + 0.01 * k, 0.1, 0.1 - 0.002 * k)) for k in range(30)]
        pipeline = build_pipeline(settings, *taught_image(settings, scene))
        outputs[every] = [pipeline.update(image, seq=k) for k, image in enumerate(frames)]
        klt = pipeline.tracker
        assert klt.detections == math.ceil(len(frames) / every) + klt.redetections
        detected = [k for k, out in enumerate(outputs[every]) if out.detected]
        assert len(detected) == klt.detections and set(range(0, len(frames), every)) <= set(detected)
    assert pipeline.tracker.redetections == 0  # nothing is lost in this motion: 3 detections in 30 frames
    worst = 0.0
    for tracked, full in zip(outputs[10], outputs[1], strict=True):
        assert tracked.points.ids == full.points.ids
        worst = max(worst, float(np.abs(tracked.points.uv - full.points.uv).max()))
    print(f"\naruco VGA: KLT between detections every 10 frames, worst {worst:.3f} px from detecting every frame")
    assert worst < 0.3  # measured 0.13 px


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
    settings, scene, _ = _setup("aruco")
    taught, intrinsics = taught_image(settings, scene)
    truth = _truth(settings, scene, POSES[1])
    seen = ImagePoints(tuple(truth), np.array(list(truth.values())))
    planted = _Planted(seen, 5, 4.0)
    pipeline = TargetPipeline(planted, KltSettings(detect_every=1), taught, intrinsics, OutlierSettings())
    out = pipeline.update(np.zeros((VGA.height, VGA.width), np.uint8))
    assert seen.ids[5] not in out.points.ids and len(out.points) == len(seen) - 1 and out.rejected == 1


def _dot_detector(windows: DotWindows | None = None, camera=VGA, points=POINTS_9) -> DotTargetDetector:
    taught = project_target(points, POSES[0], camera)
    tracker = DotTracker(tuple(range(len(points))), taught.uv, camera)
    return DotTargetDetector(DotDetectorSettings(), tracker, windows)


def _frames(poses, noise: float = 3.0, blur: float = 0.8, camera=VGA, points=POINTS_9):
    sim = SimSettings(dot_radius=0.025, noise=noise, blur=blur, seed=3)
    camera = SimCamera.from_settings(GrabberSettings(fps=0.0), sim, CameraScene(camera, points, poses[0]))
    return [camera.render(p) for p in poses]


def test_dots_followed_in_windows_are_the_full_detections() -> None:
    """Between full detections every dot is measured in its window: the same ids and centroids as a
    full detection on every frame, at a fraction of the full detections."""
    poses = [Pose2D(-0.9 + 0.003 * k, 0.1 - 0.001 * k, 0.1 - 0.002 * k) for k in range(40)]
    windowed, full = _dot_detector(), _dot_detector(DotWindows(enabled=False))
    worst = 0.0
    for image in _frames(poses):
        a, b = windowed.detect(image), full.detect(image)
        assert a.ids == b.ids and len(a) == 9
        worst = max(worst, float(np.abs(a.uv - b.uv).max()))
    print(f"\nwindows vs full detections: max {worst:.1e} px, {windowed.full_detections} full of {len(poses)}")
    assert worst < 0.01
    assert windowed.full_detections == 1 and windowed.window_frames == len(poses) - 1
    assert full.full_detections == len(poses) and full.window_frames == 0


def test_a_jump_or_follow_makes_the_next_detection_full() -> None:
    poses = [Pose2D(-0.9 + 0.002 * k, 0.1, 0.1) for k in range(6)] + [Pose2D(-0.7, 0.0, -0.05)]
    frames = _frames(poses, noise=0.0, blur=0.0)
    detector = _dot_detector()
    for image in frames[:6]:
        detector.detect(image)
    assert detector.full_detections == 1
    points = detector.detect(frames[6])  # ~20 px jumps: no dot is in its window
    assert detector.full_detections == 2
    truth = _truth(*_setup("dots")[:2], poses[6])
    assert set(points.ids) == set(truth)
    assert max(np.linalg.norm(uv - truth[i]) for i, uv in zip(points.ids, points.uv, strict=True)) < 0.2
    detector.detect(frames[6])
    assert detector.full_detections == 2  # followed in windows again
    detector.follow(points)
    detector.detect(frames[6])
    assert detector.full_detections == 3  # someone else moved the tracks: detected in full


def test_a_dot_leaving_the_view_is_dropped_and_looked_for_every_few_frames() -> None:
    """Turn until dots leave the image and come back: each dot in view keeps its id, a dot that
    leaves is dropped at once, and while one is missing every full_every-th frame is a full detection."""
    turn = [Pose2D(-0.5, 0.0, 0.015 * k) for k in range(40)]
    poses = turn + turn[::-1]
    settings, scene, _ = _setup("dots")
    detector = _dot_detector(DotWindows(full_every=5))
    left, back = set(), set()
    previous: set[int] = set()
    for k, image in enumerate(_frames(poses)):
        points = detector.detect(image)
        truth = _truth(settings, scene, poses[k])
        inside = {i for i, uv in truth.items() if 8 <= uv[0] <= VGA.width - 9}
        assert set(points.ids) <= set(truth)
        for i, uv in zip(points.ids, points.uv, strict=True):
            assert np.linalg.norm(uv - truth[i]) < 0.3, (k, i)
        left |= previous - set(points.ids)
        back |= set(points.ids) & left
        previous = set(points.ids)
        assert inside - set(points.ids) == set() or k >= 40, (k, inside - set(points.ids))
    assert left and back, "some dots should leave and come back"
    assert detector.full_detections < len(poses) // 2


def test_a_wrong_blob_in_a_dots_window_is_refused() -> None:
    """A dot hidden and a dark blob 8 px away, inside its window and gate: off the planar-motion model
    of the others by more than tol_px, so the frame is detected in full and the id is not published."""
    poses = [Pose2D(-0.9, 0.1, 0.1)] * 3
    frames = _frames(poses, noise=0.0, blur=0.0)
    detector = _dot_detector(DotWindows(margin_px=12.0))
    detector.detect(frames[0])
    points = detector.detect(frames[1])
    assert detector.window_frames == 1
    u, v = points.uv[points.ids.index(4)]
    image = frames[2].copy()
    cv2.circle(image, (round(u), round(v)), 9, 220, -1)  # hide dot 4
    cv2.circle(image, (round(u) + 8, round(v)), 4, 20, -1)  # a blob of its size nearby
    out = detector.detect(image)
    assert detector.full_detections == 2 and 4 not in out.ids and len(out) == 8


def test_bad_frames_are_refused_clearly() -> None:
    detector = _dot_detector()
    with pytest.raises(ValueError, match="mono8"):
        detector.detect(np.zeros((VGA.height, VGA.width, 3), np.uint8))
    with pytest.raises(ConfigError):
        DotWindows(margin_px=0.0)
    with pytest.raises(ConfigError):
        DotWindows(full_every=0)
