"""One camera interface; backends looked up by name and imported lazily.

Lifecycle (as every driver of the stack)::

    created --open()--> open --activate()--> active --deactivate()--> open --close()--> closed

``grab()`` is refused (LifecycleError) unless active and returns ``Frame(image, stamp_ns, seq)``: a
mono8 (H, W) uint8 array, the capture stamp (CLOCK_REALTIME ns, ``time.time_ns()``'s clock) and a
sequence number that increases by one per frame the source produced, so a gap is a dropped frame
(counted in ``dropped``). ``close()`` is idempotent; ``with camera:`` opens, activates and closes.

A backend implements ``_open``, ``_grab`` and ``_close`` (``_activate``/``_deactivate`` if it has a
stream to start) and a ``from_settings(settings, scene)`` constructor; ``camera_backend(name)``
imports it on first use, so a missing vendor library breaks only its own backend::

    opencv   wmr_hil.drivers.opencv_camera:OpenCvCamera     V4L2 device, video file, URL or GStreamer pipeline
    sim      wmr_hil.sim_backends.sim_camera:SimCamera      renders the target (dots or markers) at the simulated pose
    replay   wmr_hil.sim_backends.replay:ReplayCamera       the ImageMsg frames of an MCAP recording, at its timing

A source that is over for good (a video file or a recording at its end) raises ``EndOfStreamError``; any
other ``DeviceError`` from ``grab`` is a failure the caller may wait out (a backend that reconnects
keeps trying behind it).

Targets ([grabber] ``target``): ``dots`` (dark discs; [target] points are their centres, point id =
row of [target] points), ``aruco`` and ``apriltag`` (square markers of ``dictionary``; [target]
points are the markers' outer corners, four per marker in ``marker_ids`` order, each marker's corners
clockwise from its top-left as printed, point id = 4 * marker id + corner index). The simulated
camera draws exactly that board; a real one sees whatever is printed, and the same points say where.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass
from types import TracebackType
from typing import ClassVar, NamedTuple, Self

import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import ConfigError, DeviceError, LifecycleError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.unicycle import Pose2D

log = logging.getLogger(__name__)

#: backend name -> "module:Class"
BACKENDS: dict[str, str] = {
    "opencv": "wmr_hil.drivers.opencv_camera:OpenCvCamera",
    "sim": "wmr_hil.sim_backends.sim_camera:SimCamera",
    "replay": "wmr_hil.sim_backends.replay:ReplayCamera",
}

#: [grabber] target kinds, and the default dictionary of each marker kind.
TARGET_KINDS = ("dots", "aruco", "apriltag")
DEFAULT_DICTIONARY = {"aruco": "DICT_4X4_50", "apriltag": "DICT_APRILTAG_36h11"}
#: ``source`` prefix naming an MCAP recording to replay (the ``replay`` backend).
REPLAY_PREFIX = "replay:"


@dataclass(frozen=True)
class GrabberSettings:
    """[grabber]: which camera, how fast, and (simulated camera) what the picture looks like."""

    backend: str = "sim"  # "sim" | "opencv" | "replay" (a source "replay:FILE.mcap" implies replay)
    source: str = "0"  # opencv: device index, /dev/videoN, video file, URL or GStreamer pipeline
    fps: float = 30.0  # sim: the frame clock; opencv: requested from the device (0: leave it)
    camera: str = "cam0"  # camera name in the topics
    camera_id: int = 0  # carried in PointTracks and ImageMsg
    teach_file: str = ""  # taught image whose ids the tracks carry ("": the [target] seen from F*)
    dot_radius: float = 0.03  # sim: dot radius on the board (m)
    board_margin: float = 0.06  # sim: white board past the outermost dots (m)
    blur: float = 0.0  # sim: Gaussian blur sigma (px)
    noise: float = 0.0  # sim: Gaussian noise sigma (grey levels)
    supersample: int = 2  # sim: samples per pixel side
    seed: int = 0  # sim: noise seed
    threshold: int = 0  # detector: 0 Otsu, else a fixed grey level
    gate_px: float = 20.0  # tracker: largest frame-to-frame jump
    tol_px: float = 3.0  # identification: model residual that still explains a point
    width: int = 0  # opencv: requested frame size (0: leave it)
    height: int = 0
    fourcc: str = ""  # opencv: pixel format requested from the device, e.g. "MJPG", "YUYV" ("": leave it)
    exposure: float = 0.0  # opencv: manual exposure in the driver's units (V4L2: 100 us); 0: auto
    reconnect_max: float = 5.0  # opencv: longest wait between reopen attempts of a lost live source (s)
    replay_rate: float = 1.0  # replay / video file: speed-up of the recorded timing (0: as fast as possible)
    target: str = "dots"  # "dots" | "aruco" | "apriltag"
    dictionary: str = ""  # markers: cv2.aruco DICT_* name ("": DICT_4X4_50, or DICT_APRILTAG_36h11)
    marker_ids: tuple[int, ...] = ()  # markers: the target's markers, their corners in [target] points
    refine: str = "edges"  # markers: corner refinement (wmr_hil.vision.aruco)
    detect_every: int = 1  # full detection every n-th frame, KLT in between (1: detect every frame)
    outlier_px: float = 2.0  # reject points off the planar homography to the taught image by more (0: off)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"[grabber] backend {self.backend!r} is unknown; known: {sorted(BACKENDS)}")
        if self.target not in TARGET_KINDS:
            raise ConfigError(f"[grabber] target {self.target!r} is unknown; known: {list(TARGET_KINDS)}")
        if self.target != "dots" and not self.marker_ids:
            raise ConfigError(f"[grabber] target {self.target!r} needs marker_ids (the markers of [target])")
        if len(set(self.marker_ids)) != len(self.marker_ids) or any(i < 0 for i in self.marker_ids):
            raise ConfigError("[grabber] marker_ids must be distinct and >= 0")
        if self.fourcc and len(self.fourcc) != 4:
            raise ConfigError(f"[grabber] fourcc must be 4 characters (e.g. MJPG), got {self.fourcc!r}")
        if self.exposure < 0 or self.reconnect_max <= 0 or self.replay_rate < 0 or self.outlier_px < 0:
            raise ConfigError("[grabber] exposure, replay_rate, outlier_px must be >= 0 and reconnect_max > 0")
        if self.detect_every < 1:
            raise ConfigError("[grabber] detect_every must be at least 1")
        if self.fps < 0 or self.blur < 0 or self.noise < 0:
            raise ConfigError("[grabber] fps, blur and noise must be >= 0")
        if self.dot_radius <= 0 or self.board_margin < 0:
            raise ConfigError("[grabber] dot_radius must be > 0 and board_margin >= 0")
        if not 0 <= self.camera_id < 2**16:
            raise ConfigError(f"[grabber] camera_id must fit 16 bits, got {self.camera_id}")
        if self.source.startswith(REPLAY_PREFIX) and self.backend != "replay":
            object.__setattr__(self, "backend", "replay")

    @property
    def marker_dictionary(self) -> str:
        """The markers' dictionary: ``dictionary``, else the target kind's default."""
        return self.dictionary or DEFAULT_DICTIONARY.get(self.target, "")

    def target_point_ids(self, n_points: int) -> tuple[int, ...]:
        """Point ids of the [target] points' rows: the row index (dots), 4 * marker id + corner (markers)."""
        if self.target == "dots":
            return tuple(range(n_points))
        if n_points != 4 * len(self.marker_ids):
            raise ConfigError(
                f"[target] lists {n_points} points for {len(self.marker_ids)} markers: give each marker's 4 corners"
            )
        return tuple(4 * m + c for m in self.marker_ids for c in range(4))

    def target_description(self, points: NDArray[np.float64]) -> dict[str, object]:
        """The target as a teach file records it ("target")."""
        out: dict[str, object] = {"kind": self.target, "points": np.asarray(points, float).tolist()}
        if self.target == "dots":
            out["radius"] = self.dot_radius
        else:
            out["dictionary"] = self.marker_dictionary
            out["marker_ids"] = list(self.marker_ids)
        return out


@dataclass(frozen=True)
class CameraScene:
    """What a simulated camera needs of the world: the camera, the target's dots in F*, the start pose."""

    intrinsics: Intrinsics
    points_star: NDArray[np.float64]
    start: Pose2D


class Frame(NamedTuple):
    image: NDArray[np.uint8]
    stamp_ns: int
    seq: int


class Camera:
    """Base of every camera backend: lifecycle, frame validation and the dropped-frame count."""

    #: True for a backend that renders from a pose it is given (``set_pose``): the simulated camera.
    follows_pose: ClassVar[bool] = False

    def __init__(self) -> None:
        self.state = "created"
        self.frames = 0
        self.dropped = 0
        self._last_seq: int | None = None

    @classmethod
    def from_settings(cls, settings: GrabberSettings, scene: CameraScene) -> Camera:
        raise NotImplementedError

    # --- what a backend implements ---
    def _open(self) -> None:
        raise NotImplementedError

    def _activate(self) -> None:
        """Start the stream (nothing by default)."""

    def _deactivate(self) -> None:
        """Stop the stream (nothing by default)."""

    def _grab(self) -> tuple[NDArray[np.uint8], int, int]:
        """The next frame: mono8 image, capture stamp (ns), source sequence number."""
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def set_pose(self, pose: Pose2D) -> None:
        """The pose to render from next (only a backend with ``follows_pose``)."""
        raise LifecycleError(f"{type(self).__name__} does not render from a pose")

    def stop_waiting(self) -> None:
        """Wake a ``grab`` blocked waiting for its frame, on shutdown (nothing by default)."""

    # --- the lifecycle ---
    def open(self) -> None:
        if self.state != "created":
            raise LifecycleError(f"{type(self).__name__}: open() in state {self.state}")
        self._open()
        self.state = "open"

    def activate(self) -> None:
        if self.state != "open":
            raise LifecycleError(f"{type(self).__name__}: activate() in state {self.state}")
        self._activate()
        self.state = "active"

    def deactivate(self) -> None:
        if self.state == "active":
            self._deactivate()
            self.state = "open"

    def close(self) -> None:
        """Release the device; safe to call in any state, any number of times."""
        if self.state == "closed":
            return
        try:
            self.deactivate()
        finally:
            if self.state in ("open", "active"):
                self._close()
            self.state = "closed"

    def grab(self) -> Frame:
        if self.state != "active":
            raise LifecycleError(f"{type(self).__name__}: grab() in state {self.state}, needs active")
        image, stamp_ns, seq = self._grab()
        if image.ndim != 2 or image.dtype != np.uint8:
            raise DeviceError(f"{type(self).__name__}: frame is {image.dtype} {image.shape}, not mono8")
        if self._last_seq is not None and seq > self._last_seq + 1:
            self.dropped += seq - self._last_seq - 1
        self._last_seq = seq
        self.frames += 1
        return Frame(image, int(stamp_ns), int(seq))

    def __enter__(self) -> Self:
        if self.state == "created":
            self.open()
        if self.state == "open":
            self.activate()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def camera_backend(name: str) -> type[Camera]:
    """The backend class registered as ``name``, imported now; ConfigError/DeviceError if unavailable."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise ConfigError(f"camera backend {name!r} is unknown; known: {sorted(BACKENDS)}") from None
    module_name, _, class_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise DeviceError(f"camera backend {name!r} cannot be loaded: {err}") from err
    cls = getattr(module, class_name)
    if not (isinstance(cls, type) and issubclass(cls, Camera)):
        raise ConfigError(f"{target} is not a Camera")
    return cls
