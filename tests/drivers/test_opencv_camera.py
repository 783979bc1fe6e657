"""The camera interface: the opencv backend on a video file written here, and one contract for every backend."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import Camera, CameraScene, GrabberSettings, camera_backend
from drivers.opencv_camera import OpenCvCamera
from sim_backends.target_render import DotBoardRenderer
from tests.sim_backends.scenes import POINTS, RADIUS, SMALL
from wmr_hil.errors import ConfigError, DeviceError, LifecycleError
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.sim.closed_loop import project_target
from wmr_hil.vision.dots import detect_dots

POSES = [Pose2D(-0.6 + 0.02 * k, 0.1, 0.1 - 0.01 * k) for k in range(12)]


@pytest.fixture
def video(tmp_path: Path) -> Path:
    """An MJPG AVI of the dot board along POSES, written with cv2.VideoWriter (BGR frames)."""
    path = tmp_path / "dots.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (SMALL.width, SMALL.height))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG AVI")
    renderer = DotBoardRenderer(SMALL, POINTS, RADIUS)
    for pose in POSES:
        writer.write(cv2.cvtColor(renderer.render(pose), cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def test_reads_a_video_file_as_mono8_with_frame_indices(video: Path) -> None:
    with OpenCvCamera(str(video)) as camera:
        frames = [camera.grab() for _ in POSES]
        with pytest.raises(DeviceError, match="no frame"):
            camera.grab()
    assert [f.seq for f in frames] == list(range(len(POSES)))
    assert all(f.image.shape == (SMALL.height, SMALL.width) and f.image.dtype == np.uint8 for f in frames)
    assert all(a.stamp_ns <= b.stamp_ns for a, b in itertools.pairwise(frames))
    assert camera.dropped == 0
    # the dots survive JPEG: detected near their projections
    errors = []
    for frame, pose in zip(frames, POSES, strict=True):
        dots = detect_dots(frame.image)
        true = project_target(POINTS, pose, SMALL)
        for uv in true.uv[true.visible]:
            errors.append(np.linalg.norm(dots.uv - uv, axis=1).min())
    print(f"\nMJPG round trip: worst dot error {max(errors):.3f} px")
    assert max(errors) < 0.3


def test_missing_sources_raise_a_clear_device_error(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="no such file"):
        OpenCvCamera(str(tmp_path / "nothing.avi")).open()
    with pytest.raises(DeviceError, match=r"does not exist|cannot be opened"):
        OpenCvCamera(97).open()  # /dev/video97
    with pytest.raises(ConfigError, match="unknown"):
        camera_backend("firewire")
    with pytest.raises(ConfigError, match="backend"):
        GrabberSettings(backend="firewire")


def _make(kind: str, video: Path) -> Camera:
    scene = CameraScene(SMALL, POINTS, Pose2D(-0.5, 0.1, 0.1))
    settings = GrabberSettings(backend=kind, source=str(video), fps=0.0)
    return camera_backend(kind).from_settings(settings, scene)


@pytest.mark.parametrize("kind", ["sim", "opencv"])
class TestCameraContract:
    """What the camera process relies on, for every backend."""

    def test_lifecycle(self, kind: str, video: Path) -> None:
        camera = _make(kind, video)
        with pytest.raises(LifecycleError):
            camera.grab()
        with pytest.raises(LifecycleError):
            camera.activate()
        camera.open()
        with pytest.raises(LifecycleError):
            camera.grab()
        camera.activate()
        frame = camera.grab()
        camera.deactivate()
        with pytest.raises(LifecycleError):
            camera.grab()
        camera.close()
        camera.close()
        assert camera.state == "closed"
        assert frame.image.shape == (SMALL.height, SMALL.width)

    def test_frames_are_mono8_with_increasing_seq(self, kind: str, video: Path) -> None:
        with _make(kind, video) as camera:
            frames = [camera.grab() for _ in range(5)]
        assert camera.state == "closed"
        assert all(f.image.dtype == np.uint8 and f.image.ndim == 2 for f in frames)
        seqs = [f.seq for f in frames]
        assert seqs == sorted(set(seqs))
        assert isinstance(frames[0], tuple) and len(frames[0]) == 3

    def test_context_manager_closes_on_error(self, kind: str, video: Path) -> None:
        camera = _make(kind, video)
        with pytest.raises(RuntimeError), camera:
            raise RuntimeError("boom")
        assert camera.state == "closed"

    def test_pose_input_only_where_rendered(self, kind: str, video: Path) -> None:
        camera = _make(kind, video)
        if camera.follows_pose:
            camera.set_pose(Pose2D(0.0, 0.0, 0.0))
        else:
            with pytest.raises(LifecycleError):
                camera.set_pose(Pose2D(0.0, 0.0, 0.0))
        camera.close()
