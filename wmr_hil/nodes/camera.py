"""``wmr-hil camera``: frames -> dots -> tracks carrying the taught points' ids.

Each frame of the [grabber] backend (``sim`` or ``opencv``) is searched for dots, the dots are
identified with the taught points and tracked (``wmr_hil.vision.dots``), and the result goes out as
PointTracks on ``topics.tracks(robot, camera)``, stamped with the frame's capture time and sequence
number; frames the source dropped are counted in Health. The mono8 frame itself goes out as ImageMsg
on ``topics.image`` only while somebody subscribes (a matching listener), so it costs nothing else.
With the ``sim`` backend the camera renders at the simulated base's TruePose (``topics.true_pose``),
the newest one winning, and at [start] until the first arrives.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from drivers.camera import Camera, CameraScene, GrabberSettings, camera_backend
from wmr_hil import sdnotify, topics
from wmr_hil.config import RobotSettings, intrinsics_from_config, load_toml, section
from wmr_hil.errors import ConfigError, WmrError
from wmr_hil.geometry.planar import plane_from_points
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import HealthLevel, ImageMsg, PointTracks, RejectCounter, TruePose
from wmr_hil.runtime import Node
from wmr_hil.sim.closed_loop import project_target
from wmr_hil.teach import load_teach
from wmr_hil.transport import ZenohSettings
from wmr_hil.vision.dots import DotDetectorSettings, DotTracker, IdentifySettings, TrackerSettings, detect_dots

log = logging.getLogger("wmr_hil.camera")

#: The goal pose: F* itself.
GOAL = Pose2D(0.0, 0.0, 0.0)


@dataclass(frozen=True)
class _TargetTable:
    points: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class _StartTable:
    x: float = -1.0
    y: float = 0.3
    theta: float = 0.3


def scene_from_config(data: dict[str, Any], need_target: bool = True) -> CameraScene:
    """[camera] intrinsics, [target] points (F*, paper frame) and [start] of a config document."""
    intrinsics = intrinsics_from_config(data)
    points = np.array(section(_TargetTable, data, "target").points, dtype=float).reshape(-1, 3)
    if need_target:
        if points.shape[0] < 3:
            raise ConfigError("[target] points must list at least 3 points [x, y, z] in F* (metres)")
        try:
            plane_from_points(points)
        except ValueError as err:
            raise ConfigError(f"[target] points: {err}") from err
    start = section(_StartTable, data, "start")
    return CameraScene(intrinsics, points, Pose2D(start.x, start.y, start.theta))


def nominal_image(scene: CameraScene, pose: Pose2D = GOAL) -> tuple[tuple[int, ...], NDArray[np.float64]]:
    """Ids (indices of [target] points) and exact pixels of the points in view from ``pose``."""
    img = project_target(scene.points_star, pose, scene.intrinsics)
    ids = tuple(int(i) for i in np.flatnonzero(img.visible))
    return ids, img.uv[img.visible]


def tracker_settings(settings: GrabberSettings) -> tuple[DotDetectorSettings, TrackerSettings]:
    return DotDetectorSettings(threshold=settings.threshold), TrackerSettings(
        gate_px=settings.gate_px, identify=IdentifySettings(tol_px=settings.tol_px)
    )


def build_tracker(settings: GrabberSettings, scene: CameraScene) -> DotTracker:
    """A tracker whose ids are the teach file's, or without one the [target] points seen from F*."""
    _, tracking = tracker_settings(settings)
    if settings.teach_file:
        teach = load_teach(settings.teach_file)
        return DotTracker(teach.ids, teach.uv, teach.intrinsics, tracking)
    ids, uv = nominal_image(scene)
    if len(ids) < 4:
        raise ConfigError(f"only {len(ids)} [target] points are in view from F*: identification needs 4")
    return DotTracker(ids, uv, scene.intrinsics, tracking)


class CameraProcess:
    """The grab -> detect -> track -> publish loop body, apart from main() so tests can drive it."""

    def __init__(
        self,
        node: Node,
        camera: Camera,
        tracker: DotTracker,
        settings: GrabberSettings,
        detector: DotDetectorSettings,
    ) -> None:
        self.node = node
        self.camera = camera
        self.tracker = tracker
        self.settings = settings
        self.detector = detector
        self.rejects = RejectCounter(log)
        robot = node.robot
        self._tracks = node.publisher(topics.tracks(robot, settings.camera), express=True)
        self._image = node.publisher(topics.image(robot, settings.camera))
        self._image_wanted = threading.Event()
        if self._image.matching_status.matching:
            self._image_wanted.set()
        self._listener = self._image.declare_matching_listener(self._on_matching)
        self.images_sent = 0
        if camera.follows_pose:
            node.subscribe(topics.true_pose(robot), self._on_pose)

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        if status.matching:
            self._image_wanted.set()
            log.info("image subscriber present: publishing frames")
        else:
            self._image_wanted.clear()
            log.info("no image subscriber: frames stay local")

    def _on_pose(self, sample: zenoh.Sample) -> None:
        msg = self.rejects.decode(TruePose, sample.payload.to_bytes(), str(sample.key_expr))
        self.node.counters.received += 1
        if msg is None:
            self.node.counters.rejected = self.rejects.total
            return
        self.camera.set_pose(Pose2D(msg.x, msg.y, msg.theta))

    def step(self) -> PointTracks:
        frame = self.camera.grab()
        dots = detect_dots(frame.image, self.detector)
        tracks = self.tracker.update(dots.uv)
        msg = PointTracks(frame.stamp_ns, frame.seq, self.settings.camera_id, tracks.ids, tracks.uv)
        self._tracks.put(msg.encode())
        self.node.counters.sent += 1
        self.node.counters.dropped = self.camera.dropped
        if self._image_wanted.is_set():
            h, w = frame.image.shape
            image = ImageMsg(frame.stamp_ns, frame.seq, self.settings.camera_id, w, h, frame.image.tobytes())
            self._image.put(image.encode())
            self.images_sent += 1
        return msg

    def close(self) -> None:
        self._listener.undeclare()


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    keys = ("backend", "source", "fps", "camera", "teach_file", "blur", "noise", "dot_radius", "seed")
    return {k: getattr(args, k) for k in keys}


def add_grabber_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("sim", "opencv"), help="camera backend ([grabber] backend)")
    parser.add_argument("--source", help="opencv: device index, video file or URL")
    parser.add_argument("--fps", type=float, help="frame rate (sim: the frame clock; 0 = as fast as possible)")
    parser.add_argument("--camera", help="camera name in the topics")
    parser.add_argument("--teach", dest="teach_file", help="teach file whose ids the tracks carry")
    parser.add_argument("--blur", type=float, help="sim: Gaussian blur sigma (px)")
    parser.add_argument("--noise", type=float, help="sim: Gaussian noise sigma (grey levels)")
    parser.add_argument("--dot-radius", type=float, help="sim: dot radius (m)")
    parser.add_argument("--seed", type=int, help="sim: noise seed")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="wmr-hil camera", description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="TOML config ([robot], [zenoh], [camera], [target], [start], [grabber])")
    add_grabber_arguments(parser)
    parser.add_argument("--frames", type=int, default=0, help="stop after this many frames (0: run until stopped)")
    args = parser.parse_args(argv)
    try:
        data = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot")
        zenoh_settings = section(ZenohSettings, data, "zenoh")
        settings = section(GrabberSettings, data, "grabber", _overrides(args))
        scene = scene_from_config(data, need_target=settings.backend == "sim" or not settings.teach_file)
        detector, _ = tracker_settings(settings)
        tracker = build_tracker(settings, scene)
        camera = camera_backend(settings.backend).from_settings(settings, scene)
    except ConfigError as err:
        print(f"wmr-hil camera: {err}", file=sys.stderr)
        return 2
    except WmrError as err:
        print(f"wmr-hil camera: {err}", file=sys.stderr)
        return 1
    process_name = "camera" if settings.camera == "cam0" else f"camera-{settings.camera}"
    try:
        with Node(process_name, robot.name, zenoh_settings) as node, camera:
            process = CameraProcess(node, camera, tracker, settings, detector)
            try:
                _run(node, camera, process, args.frames)
            finally:
                process.close()
    except WmrError as err:
        print(f"wmr-hil camera: {err}", file=sys.stderr)
        return 1
    return 0


def _run(node: Node, camera: Camera, process: CameraProcess, max_frames: int) -> None:
    watchdog = sdnotify.Watchdog.from_env()
    sdnotify.ready()
    # wake a grab waiting for its frame as soon as we are asked to stop
    threading.Thread(target=lambda: (node.stopping.wait(), camera.stop_waiting()), daemon=True).start()
    log.info(
        "camera %s up: %s backend, %d taught points",
        process.settings.camera,
        process.settings.backend,
        len(process.tracker.taught_ids),
    )
    last_health = time.monotonic()
    frames_at_health = 0
    last_ids: tuple[int, ...] = ()
    while not node.stopping.is_set():
        msg = process.step()
        if msg.ids != last_ids:
            log.info("tracking ids %s", list(msg.ids))
            last_ids = msg.ids
        now = time.monotonic()
        if now - last_health >= 1.0:
            rate = (camera.frames - frames_at_health) / (now - last_health)
            level = HealthLevel.OK if msg.ids else HealthLevel.WARN
            node.publish_health(level, rate)
            watchdog.kick()
            last_health, frames_at_health = now, camera.frames
        if max_frames and camera.frames >= max_frames:
            break
    sdnotify.stopping()
