"""The ``opencv`` camera backend: cv2.VideoCapture of a device index, a video file or a URL.

Frames are converted to mono8. The capture stamp is the driver's own where it means a capture time:
a V4L2 device reports CAP_PROP_POS_MSEC as the buffer's kernel timestamp (CLOCK_MONOTONIC), which is
moved to CLOCK_REALTIME with the current offset between the clocks; a file's CAP_PROP_POS_MSEC is a
position in the video, not a time, and a network stream's is unreliable, so those are stamped when
the frame is read. The sequence number is the file's frame index (CAP_PROP_POS_FRAMES), else a
count; a device's dropped frames show as stamp gaps of more than 1.5 periods at the configured fps.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.camera import Camera, CameraScene, GrabberSettings
from wmr_hil.errors import DeviceError

log = logging.getLogger(__name__)


def _source(spec: str) -> int | str:
    """A device index for a bare integer, else the path or URL itself."""
    return int(spec) if spec.strip().isdigit() else spec


class OpenCvCamera(Camera):
    """A cv2.VideoCapture source. ``source`` is a device index (int or digits), a file path or a URL."""

    def __init__(self, source: int | str, fps: float = 0.0, width: int = 0, height: int = 0) -> None:
        super().__init__()
        self.source = _source(source) if isinstance(source, str) else int(source)
        self.fps = float(fps)
        self.size = (int(width), int(height))
        self._cap: cv2.VideoCapture | None = None
        self._is_file = isinstance(self.source, str) and "://" not in self.source
        self._is_device = isinstance(self.source, int) or str(self.source).startswith("/dev/video")
        self._count = 0
        self._last_stamp: int | None = None
        self._period_ns = 0

    @classmethod
    def from_settings(cls, settings: GrabberSettings, scene: CameraScene) -> OpenCvCamera:
        return cls(settings.source, settings.fps, settings.width, settings.height)

    def _open(self) -> None:
        if isinstance(self.source, str) and "://" not in self.source and not Path(self.source).exists():
            raise DeviceError(f"camera source {self.source!r}: no such file or device")
        if isinstance(self.source, int) and not Path(f"/dev/video{self.source}").exists():
            raise DeviceError(f"camera device {self.source} (/dev/video{self.source}) does not exist")
        cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            raise DeviceError(f"camera source {self.source!r} cannot be opened by OpenCV")
        if self.size[0] and self.size[1]:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
        if self.fps and self._is_device:
            cap.set(cv2.CAP_PROP_FPS, self.fps)
        fps = self.fps or cap.get(cv2.CAP_PROP_FPS)
        self._period_ns = int(1e9 / fps) if fps and fps > 0 else 0
        self._cap = cap

    def _stamp(self, cap: cv2.VideoCapture) -> int:
        now = time.time_ns()
        if not self._is_device:
            return now
        msec = cap.get(cv2.CAP_PROP_POS_MSEC)
        # V4L2: the buffer's CLOCK_MONOTONIC timestamp in ms; use it when it is recent and not ahead.
        mono_ns = time.monotonic_ns()
        drv_ns = int(msec * 1e6)
        if msec > 0 and 0 <= mono_ns - drv_ns < 1_000_000_000:
            return now - (mono_ns - drv_ns)
        return now

    def _grab(self) -> tuple[NDArray[np.uint8], int, int]:
        cap = self._cap
        if cap is None:
            raise DeviceError("camera is not open")
        ok, frame = cap.read()
        if not ok or frame is None:
            raise DeviceError(f"camera source {self.source!r}: no frame (end of stream or device lost)")
        stamp = self._stamp(cap)
        if self._is_file:
            seq = int(cap.get(cv2.CAP_PROP_POS_FRAMES)) - 1
        else:
            seq = self._count
            if self._period_ns and self._last_stamp is not None:
                gap = (stamp - self._last_stamp) / self._period_ns
                if gap > 1.5:
                    seq += round(gap) - 1
        self._count = seq + 1
        self._last_stamp = stamp
        if frame.ndim == 3:
            code = cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            frame = cv2.cvtColor(frame, code)
        return np.ascontiguousarray(frame, dtype=np.uint8), stamp, max(seq, 0)

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
