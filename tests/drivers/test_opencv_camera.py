"""The opencv camera backend: a video file written here, fake live captures, devices (the contract every
backend keeps is tests/drivers/test_camera_contract.py)."""

from __future__ import annotations

import itertools
import logging
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from wmr_hil.drivers.camera import CameraScene, GrabberSettings, camera_backend, camera_from_config, grabber_settings
from wmr_hil.drivers.opencv_camera import OpenCvCamera, OpenCvSettings, backoff_delays, gstreamer_available, source_kind
from wmr_hil.sim_backends.board_renderer import DotBoardRenderer

from tests.sim_backends.scenes import POINTS, RADIUS, SMALL
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import ConfigError, DeviceError, EndOfStreamError
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.lifecycle import Lifecycle
from wmr_hil.vision.dot_detection import detect_dots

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
        with pytest.raises(EndOfStreamError, match="end of the video file"):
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
        OpenCvCamera(str(tmp_path / "nothing.avi")).configure()
    with pytest.raises(DeviceError, match=r"does not exist|cannot be opened"):
        OpenCvCamera(97).configure()  # /dev/video97
    with pytest.raises(ConfigError, match="unknown"):
        camera_backend("firewire")
    with pytest.raises(ConfigError, match="backend"):
        GrabberSettings(backend="firewire")


class FakeCapture:
    """A cv2.VideoCapture stand-in: ``read`` hands out numbered frames the test releases one by one
    (``release_frames``), fails after ``patience`` s without one (as V4L2's select timeout does), and
    reports the source gone after ``lifetime`` frames."""

    def __init__(self, opened: bool = True, lifetime: int | None = None, shape=(48, 64), patience=1.0) -> None:
        self.patience = patience
        self.opened = opened
        self.lifetime = lifetime
        self.shape = shape
        self.released = threading.Semaphore(0)
        self.served = 0
        self.props: dict[int, float] = {}
        self.calls: list[tuple[int, float]] = []
        self.closed = False

    def isOpened(self) -> bool:
        return self.opened

    def release_frames(self, n: int) -> None:
        for _ in range(n):
            self.released.release()

    def read(self):
        if self.lifetime is not None and self.served >= self.lifetime:
            return False, None
        if self.closed or not self.released.acquire(timeout=self.patience):
            return False, None
        frame = np.full(self.shape, self.served % 256, np.uint8)
        self.served += 1
        return True, cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)

    def set(self, prop: int, value: float) -> bool:
        self.calls.append((prop, value))
        if prop != cv2.CAP_PROP_FPS:  # this "driver" ignores frame-rate requests
            self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, 0.0)

    def release(self) -> None:
        self.closed = True


def _wait(condition, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.002)
    return condition()


def test_live_source_keeps_only_the_newest_frame_and_counts_the_dropped() -> None:
    cap = FakeCapture()
    camera = OpenCvCamera("rtsp://camera.local/stream", capture_factory=lambda source, api: cap)
    with camera:
        cap.release_frames(5)  # five frames arrive while nobody grabs
        assert _wait(lambda: cap.served == 5)
        assert _wait(lambda: camera._latest is not None and camera._latest[2] == 4)
        first = camera.grab()
        assert first.seq == 4 and int(first.image[0, 0]) == 4  # the newest wins
        assert camera.dropped == 0  # the first frame sets the origin
        cap.release_frames(3)
        assert _wait(lambda: camera._latest[2] == 7)
        second = camera.grab()
        assert second.seq == 7 and int(second.image[0, 0]) == 7
        assert camera.dropped == 2  # frames 5 and 6 were overwritten, never queued
        assert second.stamp_ns >= first.stamp_ns
        cap.release_frames(1)
        assert camera.grab().seq == 8 and camera.dropped == 2


def test_a_live_source_that_disappears_is_reopened_with_back_off(caplog) -> None:
    captures = [FakeCapture(lifetime=3), FakeCapture(opened=False), FakeCapture(opened=False), FakeCapture()]
    opened: list[FakeCapture] = []

    def factory(source, api):
        cap = captures[min(len(opened), len(captures) - 1)]
        opened.append(cap)
        return cap

    camera = OpenCvCamera(
        "rtsp://camera.local/stream", capture_factory=factory, reconnect_first=0.005, frame_timeout=0.05
    )
    caplog.set_level(logging.INFO, logger="wmr_hil.drivers.opencv_camera")
    with camera:
        for k in range(3):
            captures[0].release_frames(1)
            assert camera.grab().image[0, 0] == k
        deadline = time.monotonic() + 10.0  # liveness: the reopening takes 0.005 + 0.01 + 0.02 s of waits
        while not camera.connected or len(opened) < 4:  # the source is gone: grab says so at once, and returns
            with pytest.raises(DeviceError, match="no frame"):
                camera.grab()
            assert time.monotonic() < deadline
            time.sleep(0.002)
        captures[3].release_frames(1)
        back = camera.grab()
    assert int(back.image[0, 0]) == 0  # the new capture's first frame
    assert camera.losses == 1 and camera.reconnects == 1 and len(opened) == 4 and camera.reopen_attempts == 3
    assert caplog.text.count("reopen attempt") == 1  # the same reason twice: logged once
    assert captures[0].closed and camera.state is Lifecycle.CLOSED
    assert "reconnecting" in caplog.text and "back after 3 attempt(s)" in caplog.text


def test_back_off_doubles_up_to_the_cap() -> None:
    assert list(itertools.islice(backoff_delays(0.1, 1.0), 6)) == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]


def test_device_settings_are_requested_in_order_and_checked(monkeypatch, caplog) -> None:
    cap = FakeCapture()
    cap.release_frames(1)  # the frame configure() reads to prove the device streams
    monkeypatch.setattr("wmr_hil.drivers.opencv_camera.Path.exists", lambda self: True)
    monkeypatch.setattr("wmr_hil.drivers.opencv_camera.os.access", lambda path, mode: True)
    apis = []
    camera = OpenCvCamera(
        "/dev/video7",
        fps=60.0,
        width=320,
        height=240,
        fourcc="MJPG",
        exposure=150.0,
        capture_factory=lambda source, api: apis.append((source, api)) or cap,
    )
    caplog.set_level(logging.INFO, logger="wmr_hil.drivers.opencv_camera")
    camera.configure()
    camera.close()
    assert apis == [("/dev/video7", cv2.CAP_V4L2)]
    props = [p for p, _ in cap.calls]
    assert props == [
        cv2.CAP_PROP_FOURCC,
        cv2.CAP_PROP_FRAME_WIDTH,
        cv2.CAP_PROP_FRAME_HEIGHT,
        cv2.CAP_PROP_FPS,
        cv2.CAP_PROP_AUTO_EXPOSURE,
        cv2.CAP_PROP_EXPOSURE,
    ]
    assert cap.props[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"MJPG")
    assert "requested fps 60.0, the driver gives 0.0" in caplog.text  # the fake ignores fps


def test_a_device_that_will_not_open_or_stream_is_a_clear_error(monkeypatch) -> None:
    monkeypatch.setattr("wmr_hil.drivers.opencv_camera.Path.exists", lambda self: True)
    monkeypatch.setattr("wmr_hil.drivers.opencv_camera.os.access", lambda path, mode: True)
    busy = OpenCvCamera(3, capture_factory=lambda source, api: FakeCapture(opened=False))
    with pytest.raises(DeviceError, match=r"cannot be opened.*busy.*fuser /dev/video3"):
        busy.configure()
    silent = OpenCvCamera(3, capture_factory=lambda source, api: FakeCapture(lifetime=0))
    with pytest.raises(DeviceError, match="opens but delivers no frame"):
        silent.configure()
    monkeypatch.setattr("wmr_hil.drivers.opencv_camera.os.access", lambda path, mode: False)
    with pytest.raises(DeviceError, match="permission denied"):
        OpenCvCamera(3).configure()


def test_source_kinds_and_gstreamer_support() -> None:
    assert [source_kind(s) for s in (0, "2", "/dev/video1", "rtsp://h/s", "run.avi")] == [
        "device",
        "device",
        "device",
        "url",
        "file",
    ]
    pipeline = "videotestsrc num-buffers=5 ! videoconvert ! appsink"
    assert source_kind(pipeline) == "gstreamer"
    camera = OpenCvCamera(pipeline)
    if gstreamer_available():
        with camera:
            assert camera.grab().image.ndim == 2
    else:
        with pytest.raises(DeviceError, match="no GStreamer support"):
            camera.configure()


def test_settings_reach_the_backend(video: Path) -> None:
    data = {
        "grabber": {
            "backend": "opencv",
            "fps": 12.0,
            "opencv": {"source": str(video), "fourcc": "MJPG", "exposure": 10.0, "replay_rate": 0.0},
        }
    }
    overrides = {"replay_rate": None, "source": None}
    grabber = grabber_settings(data, overrides)
    camera = camera_from_config(grabber, data, CameraScene(SMALL, POINTS, Pose2D(0, 0, 0)), {"reconnect_max": 2.0})
    assert isinstance(camera, OpenCvCamera)
    assert (camera.fourcc, camera.exposure, camera.rate, camera.reconnect_max) == ("MJPG", 10.0, 0.0, 2.0)
    assert (camera.source, camera.fps) == (str(video), 12.0)
    assert not camera.live
    with pytest.raises(ConfigError, match=r"\[grabber.opencv\] fourcc"):
        OpenCvSettings(fourcc="MJPEG")


@pytest.fixture
def images(tmp_path: Path) -> Path:
    """Three PNGs of the dot board (f_001, f_002, f_010: a gap in the numbering), and a note.txt."""
    renderer = DotBoardRenderer(SMALL, POINTS, RADIUS)
    for k, index in enumerate((1, 2, 10)):
        cv2.imwrite(str(tmp_path / f"f_{index:03d}.png"), cv2.cvtColor(renderer.render(POSES[k]), cv2.COLOR_GRAY2BGR))
    (tmp_path / "note.txt").write_text("not an image")
    return tmp_path


@pytest.mark.parametrize("pattern", ["f_%03d.png", "", "f_002.png"])
def test_images_a_sequence_or_a_folder_are_frames_in_order(images: Path, pattern: str) -> None:
    source = str(images / pattern) if pattern else str(images)
    expected = [1] if pattern == "f_002.png" else [0, 1, 2]
    renderer = DotBoardRenderer(SMALL, POINTS, RADIUS)
    with OpenCvCamera(source) as camera:
        assert camera.image_count == len(expected)
        frames = [camera.grab() for _ in expected]
        with pytest.raises(EndOfStreamError, match="no image after"):
            camera.grab()
    assert [f.seq for f in frames] == list(range(len(expected)))
    for frame, k in zip(frames, expected, strict=True):
        assert frame.image.dtype == np.uint8 and frame.image.ndim == 2
        assert np.array_equal(frame.image, renderer.render(POSES[k]))  # PNG: lossless, grey again
    assert {source_kind(str(images / "f_%03d.png")), source_kind(str(images))} == {"sequence", "folder"}


def test_missing_images_are_a_device_error(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="no such image"):
        OpenCvCamera(str(tmp_path / "goal.png")).configure()
    with pytest.raises(DeviceError, match="no image matches"):
        OpenCvCamera(str(tmp_path / "f_%03d.png")).configure()
    with pytest.raises(DeviceError, match="no images in the folder"):
        OpenCvCamera(str(tmp_path)).configure()


def test_a_video_file_keeps_its_own_frame_rate(video: Path) -> None:
    """[grabber] fps is asked of a device; a file written at 25 fps is paced at 25 fps times replay_rate."""
    camera = OpenCvCamera(str(video), fps=30.0, rate=1.0)
    with camera:
        assert camera._period_ns == 40_000_000
