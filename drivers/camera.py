"""One camera interface on the shared lifecycle; backends looked up by name and imported lazily.

Lifecycle (``wmr_hil.lifecycle.HardwarePart``, as every hardware part of the stack)::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE --deactivate()--> INACTIVE
    any state --close()--> CLOSED   (idempotent)

``configure()`` opens the source and checks it (a missing device, a file that is not there: DeviceError
naming why); ``activate()`` starts the stream; ``grab()`` is refused (LifecycleError) unless active and
returns ``Frame(image, stamp_ns, seq)``: a mono8 (H, W) uint8 array, the capture stamp
(CLOCK_REALTIME ns, ``time.time_ns()``'s clock) and a sequence number that increases by one per frame
the source produced, so a gap is a dropped frame (counted in ``dropped``). ``with camera:``
configures, activates and closes.

A backend implements the hooks ``_on_configure``, ``_grab`` and ``_on_close`` (abstract: a backend
missing one cannot be instantiated; ``_on_activate``/``_on_deactivate`` if it has a stream to start), a
``from_settings(grabber, settings, scene)`` constructor and ``settings_type``, the dataclass of its
own table ``[grabber.<name>]``. ``camera_backend(name)`` imports it on first use, so a missing vendor
library breaks only its own backend::

    opencv   wmr_hil.drivers.opencv_camera:OpenCvCamera  [grabber.opencv] V4L2 device, video file, URL, GStreamer
    sim      wmr_hil.sim_backends.sim_camera:SimCamera   [grabber.sim]    renders the target at the simulated pose
    replay   wmr_hil.sim_backends.replay:ReplayCamera    [grabber.replay] an MCAP recording's frames, at its timing

Settings: [grabber] (``GrabberSettings``) holds what every backend shares: which backend, the camera's
name and id, the frame rate, the teach file, the target and how its points are found and tracked in
any frame. Each backend's table holds its own keys; ``grabber_settings`` and ``camera_from_config``
read them from a config document with the command line's overrides, each override landing in the
table it belongs to. A key of the old single [grabber] table is refused with where it moved.

A source that is over for good (a video file or a recording at its end) raises ``EndOfStreamError``;
one over for good *before* its end (a recording cut short, or its medium gone, while it played)
``SourceLostError``, an EndOfStreamError the camera process exits 1 on; any other ``DeviceError``
from ``grab`` is a failure the caller may wait out (a backend that reconnects keeps trying behind it).

Targets ([grabber] ``target``): ``dots`` (dark discs; [target] points are their centres, point id =
row of [target] points), ``aruco`` and ``apriltag`` (square markers of ``dictionary``; [target]
points are the markers' outer corners, four per marker in ``marker_ids`` order, each marker's corners
clockwise from its top-left as printed, point id = 4 * marker id + corner index). The simulated
camera draws exactly that board; a real one sees whatever is printed, and the same points say where.
A target defined on its own board (``wmr_hil.vision.board``, ``wmr-hil target``) is taught from the
goal image (``wmr-hil teach --board``); the teach file then records the kind, dictionary and marker
ids, and a [grabber] that names no ``target`` takes them from its ``teach_file`` (``--teach``).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import NDArray

from wmr_hil.config import section
from wmr_hil.errors import ConfigError, DeviceError, EndOfStreamError, LifecycleError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.lifecycle import HardwarePart

log = logging.getLogger(__name__)

#: backend name -> "module:Class"; the backend's own settings are the table [grabber.<name>]
BACKENDS: dict[str, str] = {
    "opencv": "wmr_hil.drivers.opencv_camera:OpenCvCamera",
    "sim": "wmr_hil.sim_backends.sim_camera:SimCamera",
    "replay": "wmr_hil.sim_backends.replay:ReplayCamera",
}

#: The keys of the single [grabber] table that each backend's table took over (2026-12), and where they
#: went: history, so an old config names its key's new table even where that backend cannot be imported.
#: tests/drivers/test_camera_contract.py holds it equal to the backends' settings fields.
MOVED_KEYS: dict[str, tuple[str, ...]] = {
    "source": ("opencv", "replay"),
    "width": ("opencv",),
    "height": ("opencv",),
    "fourcc": ("opencv",),
    "exposure": ("opencv",),
    "reconnect_max": ("opencv",),
    "replay_rate": ("opencv", "replay"),
    "dot_radius": ("sim",),
    "board_margin": ("sim",),
    "blur": ("sim",),
    "noise": ("sim",),
    "supersample": ("sim",),
    "seed": ("sim",),
    "mount": ("sim",),  # never in the old table, but [grabber] mount is the simulated camera's: say where
}

#: [grabber] target kinds, and the default dictionary of each marker kind.
TARGET_KINDS = ("dots", "aruco", "apriltag")
DEFAULT_DICTIONARY = {"aruco": "DICT_4X4_50", "apriltag": "DICT_APRILTAG_36h11"}
#: ``--source`` prefix naming an MCAP recording to replay: it selects the ``replay`` backend.
REPLAY_PREFIX = "replay:"


@dataclass(frozen=True)
class GrabberSettings:
    """[grabber]: which camera, how fast, which target, and how its points are found (every backend)."""

    backend: str = "sim"  # "sim" | "opencv" | "replay"; its own keys are in [grabber.<backend>]
    fps: float = 30.0  # sim: the frame clock (0: as fast as asked); opencv: requested from the device (0: leave it)
    camera: str = "cam0"  # camera name in the topics
    camera_id: int = 0  # carried in PointTracks and ImageMsg
    teach_file: str = ""  # taught image whose ids the tracks carry ("": the [target] seen from F*)
    threshold: int = 0  # detector: 0 Otsu, else a fixed grey level
    gate_px: float = 20.0  # tracker: largest frame-to-frame jump
    tol_px: float = 3.0  # identification: model residual that still explains a point
    target: str = "dots"  # "dots" | "aruco" | "apriltag"
    dictionary: str = ""  # markers: cv2.aruco DICT_* name ("": DICT_4X4_50, or DICT_APRILTAG_36h11)
    marker_ids: tuple[int, ...] = ()  # markers: the target's markers, their corners in [target] points
    refine: str = "edges"  # markers: corner refinement (wmr_hil.vision.aruco)
    detect_every: int = 1  # full detection every n-th frame, KLT in between (1: detect every frame)
    outlier_px: float = 2.0  # reject points off the planar homography to the taught image by more (0: off)
    preview_rate: float = 10.0  # Hz, at most, of frames on the preview key (the live view's), while watched

    def __post_init__(self) -> None:
        if not (math.isfinite(self.preview_rate) and 0 < self.preview_rate <= 1000):
            raise ConfigError(f"[grabber] preview_rate must be within (0, 1000] Hz, got {self.preview_rate}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"[grabber] backend {self.backend!r} is unknown; known: {sorted(BACKENDS)}")
        if self.target not in TARGET_KINDS:
            raise ConfigError(f"[grabber] target {self.target!r} is unknown; known: {list(TARGET_KINDS)}")
        if self.target != "dots" and not self.marker_ids:
            raise ConfigError(f"[grabber] target {self.target!r} needs marker_ids (the markers of [target])")
        if len(set(self.marker_ids)) != len(self.marker_ids) or any(i < 0 for i in self.marker_ids):
            raise ConfigError("[grabber] marker_ids must be distinct and >= 0")
        if self.outlier_px < 0:
            raise ConfigError("[grabber] outlier_px must be >= 0")
        if self.detect_every < 1:
            raise ConfigError("[grabber] detect_every must be at least 1")
        if self.fps < 0:
            raise ConfigError("[grabber] fps must be >= 0")
        if not 0 <= self.camera_id < 2**16:
            raise ConfigError(f"[grabber] camera_id must fit 16 bits, got {self.camera_id}")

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

    def target_description(self, points: NDArray[np.float64], dot_radius: float | None = None) -> dict[str, object]:
        """The target as a teach file records it ("target"); a dot board's ``dot_radius`` where it is
        known (the simulated camera's [grabber.sim], a scenario), else none."""
        out: dict[str, object] = {"kind": self.target, "points": np.asarray(points, float).tolist()}
        if self.target == "dots":
            if dot_radius is not None:
                out["radius"] = dot_radius
        else:
            out["dictionary"] = self.marker_dictionary
            out["marker_ids"] = list(self.marker_ids)
        return out


SHARED_KEYS = frozenset(f.name for f in dataclasses.fields(GrabberSettings))


@dataclass(frozen=True)
class CameraScene:
    """What a simulated camera needs of the world: the camera, the target's dots in F*, the start pose;
    and the [mount] the camera process believes (its points are identified through its level camera,
    ``wmr_hil.vision.level_camera``; the simulated camera renders from [grabber.sim] mount, the true one)."""

    intrinsics: Intrinsics
    points_star: NDArray[np.float64]
    start: Pose2D
    mount: Mount = PAPER_MOUNT


class SourceLostError(EndOfStreamError):
    """The source is over for good before its end: a recording cut short, deleted or its medium gone
    while it played. Nothing after it can be trusted to be the recording's, so nothing more is played."""


class Frame(NamedTuple):
    image: NDArray[np.uint8]
    stamp_ns: int
    seq: int


class Camera(HardwarePart, ABC):
    """Base of every camera backend: the lifecycle, frame validation and the dropped-frame count."""

    part_name = "camera"
    #: True for a backend that renders from a pose it is given (``set_pose``): the simulated camera.
    follows_pose: ClassVar[bool] = False
    #: the dataclass of the backend's own table [grabber.<name>], whose fields are its keys
    settings_type: ClassVar[type[Any]]

    def __init__(self) -> None:
        super().__init__()
        self.frames = 0
        self.dropped = 0
        self._last_seq: int | None = None

    @classmethod
    @abstractmethod
    def from_settings(cls, grabber: GrabberSettings, settings: Any, scene: CameraScene) -> Camera:
        """The backend built from [grabber], its own table's ``settings`` (a ``settings_type``) and the scene."""

    # --- what a backend implements (HardwarePart's hooks; _on_activate/_on_deactivate if it streams) ---
    @abstractmethod
    def _on_configure(self) -> None:
        """Open the source and check it can deliver: DeviceError naming why not."""

    @abstractmethod
    def _grab(self) -> tuple[NDArray[np.uint8], int, int]:
        """The next frame: mono8 image, capture stamp (ns), source sequence number."""

    @abstractmethod
    def _on_close(self) -> None:
        """Release the source; called once."""

    def describe(self) -> str:
        """The source in a line (a teach file's "source"): the backend's name, and what it reads."""
        return type(self).__name__

    def set_pose(self, pose: Pose2D) -> None:
        """The pose to render from next (only a backend with ``follows_pose``)."""
        raise LifecycleError(f"{type(self).__name__} does not render from a pose")

    def stop_waiting(self) -> None:
        """Wake a ``grab`` blocked waiting for its frame, on shutdown (nothing by default)."""

    def grab(self) -> Frame:
        """The next frame; LifecycleError unless active. Not under the lifecycle's lock: a grab waiting
        for its frame must not hold up ``close`` from another thread."""
        self.require_active("grab")
        image, stamp_ns, seq = self._grab()
        if image.ndim != 2 or image.dtype != np.uint8:
            raise DeviceError(f"{type(self).__name__}: frame is {image.dtype} {image.shape}, not mono8")
        if self._last_seq is not None and seq > self._last_seq + 1:
            self.dropped += seq - self._last_seq - 1
        self._last_seq = seq
        self.frames += 1
        return Frame(image, int(stamp_ns), int(seq))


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


def _moved(key: str) -> str:
    return f"[grabber] {key} moved to " + " or ".join(f"[grabber.{name}]" for name in MOVED_KEYS[key])


def grabber_settings(data: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> GrabberSettings:
    """[grabber]'s shared keys from config document ``data``, with the command line's ``overrides``
    (a flat mapping, None: not given; the backends' keys among them are ``backend_settings``'s).

    A key of the old single table is refused with the table it moved to. An override ``source``
    selects the backend that reads it unless ``backend`` is given too: ``replay:FILE`` the replay
    backend, anything else opencv (so a source is never silently ignored by the simulated camera; a
    ``backend`` given with a source it does not read is refused by ``backend_settings``).
    """
    raw = data.get("grabber", {})
    if not isinstance(raw, Mapping):
        raise ConfigError("[grabber] must be a table")
    moved = sorted(set(raw) & set(MOVED_KEYS))
    if moved:
        raise ConfigError("; ".join(_moved(key) for key in moved))
    for name in set(raw) & set(BACKENDS):
        if not isinstance(raw[name], Mapping):
            raise ConfigError(f"[grabber.{name}] must be a table")
    unknown = sorted(set(raw) - SHARED_KEYS - set(BACKENDS))
    if unknown:
        tables = ", ".join(f"[grabber.{name}]" for name in BACKENDS)
        raise ConfigError(
            f"[grabber] has unknown keys {unknown}; known: {sorted(SHARED_KEYS)}, and the tables {tables}"
        )
    given = {k: v for k, v in (overrides or {}).items() if k in SHARED_KEYS}
    source = (overrides or {}).get("source")
    if isinstance(source, str) and given.get("backend") is None:
        # a source on the command line says which backend reads it: no backend would ignore it
        given["backend"] = "replay" if source.startswith(REPLAY_PREFIX) else "opencv"
    shared = {k: v for k, v in raw.items() if k in SHARED_KEYS}
    teach_file = given.get("teach_file") or shared.get("teach_file")
    if teach_file and "target" not in shared and given.get("target") is None:
        for key, value in _taught_target(str(teach_file)).items():
            if key not in shared and given.get(key) is None:
                given[key] = value
    return section(GrabberSettings, {"grabber": shared}, "grabber", given)


def _taught_target(path: str) -> dict[str, Any]:
    """The marker target a teach file was taught with (``target``, ``dictionary``, ``marker_ids``),
    for a [grabber] that names none: a board taught with ``wmr-hil teach --board`` needs no [grabber]
    target. Nothing for dots, or a file that cannot be read (loading the teach file says why)."""
    try:
        with open(path, encoding="utf-8") as f:
            target = json.load(f).get("target", {})
    except (OSError, ValueError, AttributeError):
        return {}
    if not isinstance(target, Mapping) or target.get("kind") not in TARGET_KINDS or target.get("kind") == "dots":
        return {}
    out: dict[str, Any] = {"target": target["kind"]}
    if isinstance(target.get("dictionary"), str):
        out["dictionary"] = target["dictionary"]
    if isinstance(target.get("marker_ids"), list):
        out["marker_ids"] = tuple(int(i) for i in target["marker_ids"])
    return out


def backend_settings(
    grabber: GrabberSettings, data: Mapping[str, Any], overrides: Mapping[str, Any] | None = None
) -> Any:
    """[grabber.<backend>] of ``data`` as the backend's ``settings_type``, with the ``overrides`` that
    are its keys; an override given (not None) that belongs to no key of [grabber] or this table is
    refused, naming the table it belongs to."""
    name = grabber.backend
    cls = camera_backend(name)
    keys = {f.name for f in dataclasses.fields(cls.settings_type)}
    given = {}
    for key, value in (overrides or {}).items():
        if value is None or key in SHARED_KEYS:
            continue
        if key not in keys:
            option = f"--{key.replace('_', '-')}"
            if key not in MOVED_KEYS:
                raise ConfigError(f"{option} is not a camera setting")
            where = " or ".join(f"[grabber.{b}]" for b in MOVED_KEYS[key])
            raise ConfigError(f"{option} is a setting of {where}, not of the {name} backend")
        given[key] = value
    table = f"grabber.{name}"
    raw = data.get("grabber", {})
    return section(cls.settings_type, {table: raw.get(name, {}) if isinstance(raw, Mapping) else {}}, table, given)


def camera_from_config(
    grabber: GrabberSettings,
    data: Mapping[str, Any],
    scene: CameraScene,
    overrides: Mapping[str, Any] | None = None,
) -> Camera:
    """The [grabber] backend built from its table [grabber.<backend>] (``backend_settings``), unconfigured."""
    cls = camera_backend(grabber.backend)
    return cls.from_settings(grabber, backend_settings(grabber, data, overrides), scene)
