"""The ``opencv`` camera backend: cv2.VideoCapture of a V4L2 device, a video file, a URL or a GStreamer pipeline.

``source`` decides the kind (``source_kind``): a bare integer or ``/dev/videoN`` is a V4L2 device
(opened with CAP_V4L2), a string containing `` ! `` a GStreamer pipeline (CAP_GSTREAMER, which this
OpenCV build must have: ``gstreamer_available``; the pipeline should end in ``appsink``), ``scheme://``
a network stream, a path with a printf field (``f_%03d.png``) an image sequence (its files in
numerical order), a directory a folder of images (``IMAGE_SUFFIXES``, in name order), a file with an
image suffix a single image, anything else a video file. Images (one, a sequence, a folder) are read
with cv2.imread, one frame per image in order (sequence number = its index), paced as a video file
is (at [grabber] ``fps`` times ``replay_rate`` when fps is set, else as fast as asked), and raise
EndOfStreamError after the last; ``image_count`` says how many there are, so a caller (``wmr-hil
teach``) can ask for no more. Its settings are [grabber.opencv] (``OpenCvSettings``)
and [grabber] ``fps``: ``fourcc``, ``width``/``height``, ``fps`` and ``exposure`` are requested from a
device in that order and read back: a value the driver did not take is logged (a GStreamer pipeline
sets them in its caps instead).

Live sources (device, URL, pipeline) are read by a grab thread that keeps only the newest frame: when
the process falls behind, older frames are overwritten, never queued, and show as sequence gaps
(``Camera.dropped``). When a live source stops delivering (unplugged, stream down) the thread closes
it and reopens it with exponential back-off (``backoff_delays``: ``reconnect_first`` doubling up to
``reconnect_max`` seconds) until it is back or the camera is closed; meanwhile ``grab`` raises
DeviceError at once (the thread saw the source go) or after ``frame_timeout`` s without a frame (a
read that blocks: OpenCV's V4L2 read gives up after its select timeout, 10 s), so the caller can
report it and carry on. The loss is logged once, a failed reopening when its reason is new, the
return with the attempts and the outage's length. A V4L2 device unplugged (the kernel's vivid driver
unbound, tests/drivers/test_v4l2_vivid.py in the VM) ends the read in progress with ENODEV: the
grab thread saw it 34-51 ms after the unbind (3 runs), no read blocked. The device must come back under the
same node (``/dev/v4l/by-id/...``, udev's stable name, for a USB camera that may be renumbered). A
video file is read in order, frame by frame (nothing dropped), paced at its own frame rate times
``rate`` ([grabber.opencv] ``replay_rate``; 0: as fast as asked), and raises EndOfStreamError at its end.

Stamps (CLOCK_REALTIME ns) come from CLOCK_MONOTONIC mapped to the wall clock with the offset taken
at configure, so a wall-clock step during a run does not bend the frame times: a V4L2 device's
CAP_PROP_POS_MSEC is the buffer's kernel timestamp (CLOCK_MONOTONIC, the capture time) and is used
when it is plausible (recent, not ahead); otherwise, and for other sources, the monotonic time at which
the frame was read. The sequence number is a file's frame index, else a count of the frames read,
plus the gaps a device's stamps show (more than 1.5 periods at the configured fps).

A missing device, one without permission, one that cannot be opened (busy: another process streams
from it) or one that opens but delivers no frame raises DeviceError naming the cause at ``configure()``.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from wmr_hil.drivers.camera import REPLAY_PREFIX, Camera, CameraScene, GrabberSettings

from wmr_hil.errors import ConfigError, DeviceError, EndOfStreamError

log = logging.getLogger(__name__)

#: The source kinds read image by image with cv2.imread.
IMAGE_KINDS = ("image", "sequence", "folder")

#: A capture factory: (source, cv2 API preference) -> a cv2.VideoCapture or an object with its methods.
CaptureFactory = Callable[[int | str, int], Any]


@dataclass(frozen=True)
class OpenCvSettings:
    """[grabber.opencv]: which device, file or stream, and what is requested of it."""

    source: str = "0"  # device index, /dev/videoN, video file, URL or GStreamer pipeline
    width: int = 0  # requested frame size (0: leave it)
    height: int = 0
    fourcc: str = ""  # pixel format requested from the device, e.g. "MJPG", "YUYV" ("": leave it)
    exposure: float = 0.0  # manual exposure in the driver's units (V4L2: 100 us); 0: auto
    reconnect_max: float = 5.0  # longest wait between reopen attempts of a lost live source (s)
    replay_rate: float = 1.0  # a video file: speed-up of its own frame rate (0: as fast as asked)

    def __post_init__(self) -> None:
        if self.fourcc and len(self.fourcc) != 4:
            raise ConfigError(f"[grabber.opencv] fourcc must be 4 characters (e.g. MJPG), got {self.fourcc!r}")
        if self.width < 0 or self.height < 0 or self.exposure < 0 or self.replay_rate < 0:
            raise ConfigError("[grabber.opencv] width, height, exposure and replay_rate must be >= 0")
        if self.reconnect_max <= 0:
            raise ConfigError("[grabber.opencv] reconnect_max must be > 0")
        if self.source.startswith(REPLAY_PREFIX):
            raise ConfigError(
                f'[grabber.opencv] source {self.source!r} is a recording: backend = "replay" and its '
                "[grabber.replay] source (or --source replay:FILE.mcap)"
            )


def _open_capture(source: int | str, api: int) -> cv2.VideoCapture:
    return cv2.VideoCapture(source, api)


def gstreamer_available() -> bool:
    """Was this OpenCV built with GStreamer (``cv2.getBuildInformation()``'s ``GStreamer: YES``)?"""
    for line in cv2.getBuildInformation().splitlines():
        if line.strip().startswith("GStreamer:"):
            return "YES" in line.split(":", 1)[1]
    return False


#: Suffixes read as images (a single image, or the files of a folder), lower case.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
#: A printf integer field in a source path: an image sequence.
_SEQUENCE_FIELD = re.compile(r"%0?(\d*)d")


def source_kind(source: int | str) -> str:
    """``device``, ``gstreamer``, ``url``, ``sequence``, ``folder``, ``image`` or ``file`` for a source."""
    if isinstance(source, int) or source.strip().isdigit() or source.startswith("/dev/video"):
        return "device"
    if " ! " in source or source.rstrip().endswith("appsink"):
        return "gstreamer"
    if "://" in source:
        return "url"
    if _SEQUENCE_FIELD.search(Path(source).name):
        return "sequence"
    if Path(source).is_dir():
        return "folder"
    if Path(source).suffix.lower() in IMAGE_SUFFIXES:
        return "image"
    return "file"


def image_paths(source: str) -> list[Path]:
    """The images of an ``image``, ``sequence`` or ``folder`` source, in reading order (may be empty)."""
    kind = source_kind(source)
    path = Path(source)
    if kind == "image":
        return [path] if path.is_file() else []
    if kind == "folder":
        return sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if kind == "sequence":
        field = _SEQUENCE_FIELD.search(path.name)
        assert field is not None
        width = field.group(1)
        digits = rf"\d{{{int(width)}}}" if width else r"\d+"
        name = re.compile(
            re.escape(path.name[: field.start()]) + f"({digits})" + re.escape(path.name[field.end() :]) + "$"
        )
        folder = path.parent if str(path.parent) else Path(".")
        found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := name.match(p.name)) and p.is_file()]
        return [p for _, p in sorted(found)] if folder.is_dir() else []
    raise ConfigError(f"{source!r} is a {kind} source, not images")


def _device_path(source: int | str) -> str:
    return f"/dev/video{int(source)}" if isinstance(source, int) or source.strip().isdigit() else source


def backoff_delays(first: float, longest: float) -> Iterator[float]:
    """Waits between reopen attempts: ``first``, doubling, capped at ``longest`` (s), forever."""
    delay = first
    while True:
        yield min(delay, longest)
        delay = min(delay * 2.0, longest)


def _fourcc_text(code: float) -> str:
    value = int(code)
    return "".join(chr((value >> (8 * k)) & 0xFF) for k in range(4)) if value > 0 else ""


class OpenCvCamera(Camera):
    """A cv2.VideoCapture source (see the module docstring); ``capture_factory`` replaces
    ``cv2.VideoCapture(source, api)`` (tests hand in a fake capture)."""

    settings_type = OpenCvSettings

    def __init__(
        self,
        source: int | str,
        fps: float = 0.0,
        width: int = 0,
        height: int = 0,
        *,
        fourcc: str = "",
        exposure: float = 0.0,
        rate: float = 0.0,
        reconnect_first: float = 0.1,
        reconnect_max: float = 5.0,
        frame_timeout: float = 1.0,
        capture_factory: CaptureFactory | None = None,
    ) -> None:
        super().__init__()
        if fourcc and len(fourcc) != 4:
            raise ConfigError(f"fourcc must be 4 characters, got {fourcc!r}")
        if fps < 0 or exposure < 0 or rate < 0 or reconnect_first <= 0 or reconnect_max < reconnect_first:
            raise ConfigError("opencv camera: fps, exposure, rate >= 0 and 0 < reconnect_first <= reconnect_max")
        self.source: int | str = int(source) if isinstance(source, int) or source.strip().isdigit() else source
        self.kind = source_kind(self.source)
        self.fps = float(fps)
        self.size = (int(width), int(height))
        self.fourcc = fourcc
        self.exposure = float(exposure)
        self.rate = float(rate)
        self.reconnect_first = float(reconnect_first)
        self.reconnect_max = float(reconnect_max)
        self.frame_timeout = float(frame_timeout)
        self._factory = capture_factory or _open_capture
        self._cap: Any = None
        self._period_ns = 0
        self._wall0_ns = 0
        self._mono0_ns = 0
        self._count = 0
        self._last_stamp: int | None = None
        # the grab thread's newest frame (live sources): raw frame, stamp, seq; guarded by _cond
        self._cond = threading.Condition()
        self._latest: tuple[NDArray[np.uint8], int, int] | None = None
        self._returned_seq = -1
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0_ns = 0
        self.reconnects = 0  # successful reopenings of a lost live source
        self.losses = 0  # times a live source stopped delivering
        self.reopen_attempts = 0  # reopenings tried, failed or not (at most one per back-off delay)
        self.connected = False
        self._images: list[Path] = []
        self._next_image = 0

    @property
    def live(self) -> bool:
        """Read by the newest-frame-wins grab thread (everything but a video file or images)."""
        return self.kind not in ("file", *IMAGE_KINDS)

    @property
    def image_count(self) -> int | None:
        """How many frames an image source has (after ``configure``); None for any other source."""
        return len(self._images) if self.kind in IMAGE_KINDS else None

    @classmethod
    def from_settings(cls, grabber: GrabberSettings, settings: OpenCvSettings, scene: CameraScene) -> OpenCvCamera:
        return cls(
            settings.source,
            grabber.fps,
            settings.width,
            settings.height,
            fourcc=settings.fourcc,
            exposure=settings.exposure,
            rate=settings.replay_rate,
            reconnect_max=settings.reconnect_max,
        )

    # --- opening ---
    def _check_source(self) -> int:
        """The cv2 API preference for the source; DeviceError for one that cannot work at all."""
        if self.kind == "device":
            path = _device_path(self.source)
            if not Path(path).exists():
                raise DeviceError(f"camera device {path} does not exist (unplugged? `v4l2-ctl --list-devices`)")
            if not os.access(path, os.R_OK | os.W_OK):
                raise DeviceError(f"camera device {path}: permission denied (the user needs the video group)")
            return cv2.CAP_V4L2
        if self.kind == "gstreamer":
            if not gstreamer_available():
                raise DeviceError(
                    "this OpenCV build has no GStreamer support (cv2.getBuildInformation(): GStreamer NO), so "
                    "the pipeline source cannot be opened: use an OpenCV built with GStreamer, or a device, "
                    "file or URL source"
                )
            return cv2.CAP_GSTREAMER
        if self.kind == "file" and not Path(str(self.source)).exists():
            raise DeviceError(f"camera source {self.source!r}: no such file or device")
        if self.kind in IMAGE_KINDS and not image_paths(str(self.source)):
            what = {"image": "no such image", "folder": "no images in the folder", "sequence": "no image matches"}
            raise DeviceError(f"camera source {self.source!r}: {what[self.kind]}")
        return cv2.CAP_ANY

    def _connect(self) -> Any:
        """Open and configure the capture; DeviceError naming why it cannot be used."""
        api = self._check_source()
        cap = self._factory(self.source, api)
        if not cap.isOpened():
            cap.release()
            hint = ""
            if self.kind == "device":
                hint = f" (busy? another process may be streaming from it: `fuser {_device_path(self.source)}`)"
            raise DeviceError(f"camera source {self.source!r} cannot be opened by OpenCV{hint}")
        if self.kind == "device":
            self._configure(cap)
            ok, _ = cap.read()
            if not ok:
                cap.release()
                raise DeviceError(
                    f"camera device {self.source!r} opens but delivers no frame (busy, or the requested "
                    f"format {self.fourcc or '-'} {self.size[0]}x{self.size[1]} @ {self.fps:g} fps is unsupported)"
                )
        elif self.kind == "file" and (self.fourcc or self.exposure):
            log.info("camera %s is a file: fourcc and exposure are ignored", self.source)
        # a video file keeps its own timing ([grabber] fps is what a device is asked for)
        fps = (
            (cap.get(cv2.CAP_PROP_FPS) or self.fps) if self.kind == "file" else (self.fps or cap.get(cv2.CAP_PROP_FPS))
        )
        self._period_ns = int(1e9 / fps) if fps and fps > 0 else 0
        return cap

    def _configure(self, cap: Any) -> None:
        """Request fourcc, size, fps and exposure, in that order (a size is only valid for a format)."""
        if self.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
        if self.size[0] and self.size[1]:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
        if self.fps:
            cap.set(cv2.CAP_PROP_FPS, self.fps)
        if self.exposure:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2_EXPOSURE_MANUAL
            cap.set(cv2.CAP_PROP_EXPOSURE, self.exposure)
        got = {
            "fourcc": _fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)),
            "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": float(cap.get(cv2.CAP_PROP_FPS)),
            "exposure": float(cap.get(cv2.CAP_PROP_EXPOSURE)),
        }
        wanted = {"fourcc": self.fourcc, "width": self.size[0], "height": self.size[1], "fps": self.fps}
        wanted["exposure"] = self.exposure
        for name, value in wanted.items():
            if not value:
                continue
            same = got[name] == value if isinstance(value, str) else abs(float(got[name]) - float(value)) < 0.5
            if not same:
                log.warning("camera %s: requested %s %s, the driver gives %s", self.source, name, value, got[name])
        log.info("camera %s: %s", self.source, ", ".join(f"{k} {v}" for k, v in got.items()))

    def describe(self) -> str:
        if self.kind in IMAGE_KINDS:
            return f"opencv {self.kind} {self.source} ({len(self._images)} images)"
        return f"opencv {self.source}"

    def _on_configure(self) -> None:
        self._wall0_ns, self._mono0_ns = time.time_ns(), time.monotonic_ns()
        if self.kind in IMAGE_KINDS:
            self._check_source()
            self._images = image_paths(str(self.source))
            self._next_image = 0
            self._period_ns = int(1e9 / self.fps) if self.fps > 0 else 0
            if self.fourcc or self.exposure or self.size != (0, 0):
                log.info("camera %s is images: fourcc, size and exposure are ignored", self.source)
        else:
            self._cap = self._connect()
        self.connected = True

    def _wall(self, mono_ns: int) -> int:
        """CLOCK_MONOTONIC ns -> CLOCK_REALTIME ns with the offset taken at configure."""
        return self._wall0_ns + (mono_ns - self._mono0_ns)

    def _stamp_and_seq(self, cap: Any) -> tuple[int, int]:
        mono = time.monotonic_ns()
        if self.kind == "device":
            drv_ns = int(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6)
            if drv_ns > 0 and 0 <= mono - drv_ns < 1_000_000_000:
                mono = drv_ns
        stamp = self._wall(mono)
        if self.kind == "file":
            index = int(cap.get(cv2.CAP_PROP_POS_FRAMES)) - 1
            seq = index if index >= 0 else self._count
        else:
            seq = self._count
            if self._period_ns and self._last_stamp is not None:
                gap = (stamp - self._last_stamp) / self._period_ns
                if gap > 1.5:
                    seq += round(gap) - 1
        self._count = seq + 1
        self._last_stamp = stamp
        return stamp, seq

    # --- streaming ---
    def _on_activate(self) -> None:
        self._stop.clear()
        self._t0_ns = time.monotonic_ns()
        if self.live:
            self._thread = threading.Thread(target=self._grab_loop, name=f"grab {self.source}", daemon=True)
            self._thread.start()

    def _on_deactivate(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)  # a read in progress returns within the driver's timeout
            if self._thread.is_alive():
                log.warning("camera %s: the grab thread is still blocked in a read", self.source)
            self._thread = None

    def stop_waiting(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    def _reconnect(self) -> bool:
        """Reopen a lost live source with back-off; False when stopped first.

        A failed attempt is logged when its reason is new (the first, or the device back but
        refusing: busy, no permission), not at every attempt: an unplugged camera is one episode,
        whose start the grab thread logged, and its end is logged here."""
        lost_at = time.monotonic()
        reason = ""
        for attempt, delay in enumerate(backoff_delays(self.reconnect_first, self.reconnect_max), start=1):
            if self._stop.wait(delay):
                return False
            self.reopen_attempts += 1
            try:
                self._cap = self._connect()
            except DeviceError as err:
                if str(err) != reason:
                    reason = str(err)
                    log.warning("camera %s: reopen attempt %d failed: %s", self.source, attempt, err)
                continue
            self.reconnects += 1
            self.connected = True
            self._last_stamp = None  # the outage is no run of dropped frames: seq goes on by one
            log.info("camera %s: back after %d attempt(s), %.1f s", self.source, attempt, time.monotonic() - lost_at)
            return True
        return False  # pragma: no cover - the delays never end

    def _grab_loop(self) -> None:
        """The grab thread: read as fast as the source delivers, keep only the newest frame."""
        while not self._stop.is_set():
            if self._cap is None and not self._reconnect():
                return
            cap = self._cap
            ok, frame = cap.read()
            if self._stop.is_set():
                return
            if not ok or frame is None:
                self.losses += 1
                self.connected = False
                log.warning("camera %s: no frame (device lost or stream ended): reconnecting", self.source)
                cap.release()
                self._cap = None
                continue
            stamp, seq = self._stamp_and_seq(cap)
            with self._cond:
                self._latest = (frame, stamp, seq)
                self._cond.notify_all()

    def _grab_live(self) -> tuple[NDArray[np.uint8], int, int]:
        deadline = time.monotonic() + self.frame_timeout
        with self._cond:
            while self._latest is None or self._latest[2] <= self._returned_seq:
                left = deadline - time.monotonic()
                if self._stop.is_set():
                    raise DeviceError(f"camera {self.source!r}: stopped")
                if not self.connected:  # the grab thread saw the source go: say so now, not after frame_timeout
                    raise DeviceError(f"camera {self.source!r}: no frame: the source is lost (reconnecting)")
                if left <= 0:
                    state = "reconnecting" if not self.connected else "no new frame"
                    raise DeviceError(f"camera {self.source!r}: no frame for {self.frame_timeout:g} s ({state})")
                self._cond.wait(left)
            frame, stamp, seq = self._latest
        self._returned_seq = seq
        return frame, stamp, seq

    def _grab_file(self) -> tuple[NDArray[np.uint8], int, int]:
        cap = self._cap
        if cap is None:
            raise DeviceError("camera is not open")
        ok, frame = cap.read()
        if not ok or frame is None:
            raise EndOfStreamError(f"camera source {self.source!r}: end of the video file")
        stamp, seq = self._stamp_and_seq(cap)
        if self.rate > 0 and self._period_ns:
            due = self._t0_ns + seq * self._period_ns / self.rate
            delay = due - time.monotonic_ns()
            if delay > 0:
                self._stop.wait(delay * 1e-9)
            stamp = self._wall(max(time.monotonic_ns(), int(due)))
        return frame, stamp, seq

    def _grab_image(self) -> tuple[NDArray[np.uint8], int, int]:
        seq = self._next_image
        if seq >= len(self._images):
            raise EndOfStreamError(f"camera source {self.source!r}: no image after the {len(self._images)} given")
        path = self._images[seq]
        frame = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if frame is None:
            raise DeviceError(f"camera source {path}: not an image OpenCV can read")
        if frame.dtype != np.uint8:  # a 16-bit PNG or TIFF: its top 8 bits, as a camera's mono8 would be
            frame = (frame >> 8).astype(np.uint8) if frame.dtype == np.uint16 else frame.astype(np.uint8)
        self._next_image = seq + 1
        stamp = self._wall(time.monotonic_ns())
        if self.rate > 0 and self._period_ns:
            due = self._t0_ns + seq * self._period_ns / self.rate
            delay = due - time.monotonic_ns()
            if delay > 0:
                self._stop.wait(delay * 1e-9)
            stamp = self._wall(max(time.monotonic_ns(), int(due)))
        return frame, stamp, seq

    def _grab(self) -> tuple[NDArray[np.uint8], int, int]:
        if self.kind in IMAGE_KINDS:
            frame, stamp, seq = self._grab_image()
        else:
            frame, stamp, seq = self._grab_live() if self.live else self._grab_file()
        if frame.ndim == 3:
            code = cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            frame = cv2.cvtColor(frame, code)
        return np.ascontiguousarray(frame, dtype=np.uint8), stamp, seq

    def _on_close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self.connected = False
