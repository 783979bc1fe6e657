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

    opencv   drivers.opencv_camera:OpenCvCamera     device index, file or URL through cv2.VideoCapture
    sim      sim_backends.sim_camera:SimCamera      renders the dot board at the simulated base's pose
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
    "opencv": "drivers.opencv_camera:OpenCvCamera",
    "sim": "sim_backends.sim_camera:SimCamera",
}


@dataclass(frozen=True)
class GrabberSettings:
    """[grabber]: which camera, how fast, and (simulated camera) what the picture looks like."""

    backend: str = "sim"  # "sim" | "opencv"
    source: str = "0"  # opencv: device index, video file or URL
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

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"[grabber] backend {self.backend!r} is unknown; known: {sorted(BACKENDS)}")
        if self.fps < 0 or self.blur < 0 or self.noise < 0:
            raise ConfigError("[grabber] fps, blur and noise must be >= 0")
        if self.dot_radius <= 0 or self.board_margin < 0:
            raise ConfigError("[grabber] dot_radius must be > 0 and board_margin >= 0")
        if not 0 <= self.camera_id < 2**16:
            raise ConfigError(f"[grabber] camera_id must fit 16 bits, got {self.camera_id}")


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
