"""``wmr-hil camera``: frames -> target points -> tracks carrying the taught points' ids.

    wmr-hil camera --config deploy/wmr-hil.toml                    # [grabber] says which camera, which target
    wmr-hil camera --config run.toml --source replay:run.mcap --replay-rate 0

Each frame of the [grabber] backend (``sim``, ``opencv`` or ``replay``, its own keys in
[grabber.<backend>]; the options land in the table they belong to) goes through the [grabber]
target's pipeline (``wmr_hil.vision.targets``): dots identified with the taught points, or ArUco /
AprilTag corners with their marker ids; a full detection every ``detect_every`` frames and pyramidal
KLT in between; points off the planar homography to the taught image dropped. The result goes out as
PointTracks on ``topics.tracks(robot, camera)``, stamped with the frame's capture time and sequence
number; frames the source dropped are counted in Health (``dropped``). A camera that fails (a
device unplugged) is logged once ("camera failing", and "camera back after" when it is), counted
in Health ``silent`` (episodes) and reported at ERROR level while its backend reconnects; no tracks
go out meanwhile, and the first frame back is a full detection (nothing followed from before). A
source at its end (a video file, a recording) stops the process. The mono8 frame itself goes out as ImageMsg
on ``topics.image`` only while somebody subscribes (a matching listener: a recorder, which wants every
frame), and on ``topics.preview`` at most [grabber] ``preview_rate`` a second while somebody subscribes
there (a live view, which shows ten a second: a 300 kB frame put at the camera's rate cost the watched
view 1.29x frame -> CAN), so neither costs anything unwatched.
With the ``sim`` backend the camera renders at the simulated base's TruePose (``topics.true_pose``),
the newest one winning, and at [start] until the first arrives.

A camera on a [mount] (docs/mount.md) pitched or rolled is not in planar motion, its virtual level
camera is: the dots are identified, tracked and checked against the taught image through that level
camera (``wmr_hil.vision.level_camera``), and the tracks go out in the camera's own pixels as ever
(the servo levels them itself, ``nodes.servo.level_points``). Without a teach file the [target] is
seen from F* through the mount.

Exit status (``wmr_hil.nodes.process.exits_with``): 2 for a bad config or option, found before the
camera opens; 1 for a failure while running (the camera cannot be opened, the router is gone, a
recording cut short or its medium gone while it played: ``SourceLostError``, one line naming the
file and the last frame played); 0 at a source's end.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import zenoh
from numpy.typing import NDArray

from wmr_hil import sdnotify, topics
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.config import RobotSettings, intrinsics_from_config, load_toml, mount_from_config, section
from wmr_hil.drivers.camera import (
    BACKENDS,
    TARGET_KINDS,
    Camera,
    CameraScene,
    GrabberSettings,
    SourceLostError,
    backend_settings,
    camera_backend,
    grabber_settings,
)
from wmr_hil.errors import ConfigError, DeviceError, EndOfStreamError
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount, level_view
from wmr_hil.geometry.planar import plane_from_points
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import HealthLevel, ImageMsg, PointTracks, RejectCounter, TruePose
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.pm_qos import CpuLatencyRequest, HostSettings
from wmr_hil.runtime import Node
from wmr_hil.teach import load_teach
from wmr_hil.transport import ZenohSettings
from wmr_hil.vision.aruco import ArucoSettings, MarkerDetector
from wmr_hil.vision.dot_blobs import DotDetectorSettings
from wmr_hil.vision.dot_identification import IdentifySettings
from wmr_hil.vision.dot_measurement import warm_up as warm_up_dots_kernel
from wmr_hil.vision.dot_tracking import DotTracker, TrackerSettings
from wmr_hil.vision.klt import KltSettings
from wmr_hil.vision.outliers import OutlierSettings
from wmr_hil.vision.points import ImagePoints
from wmr_hil.vision.targets import DotTargetDetector, TargetDetector, TargetPipeline

log = logging.getLogger("wmr_hil.camera")

#: s a replay waits for a subscriber before its first frame (a live camera's frames do not wait).
REPLAY_WAIT_FOR_SUBSCRIBER = 10.0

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
    """[camera] intrinsics, [target] points (F*, paper frame), [start] and [mount] of a config document."""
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
    return CameraScene(intrinsics, points, Pose2D(start.x, start.y, start.theta), mount_from_config(data))


def nominal_image(
    scene: CameraScene, pose: Pose2D = GOAL, point_ids: tuple[int, ...] | None = None
) -> tuple[tuple[int, ...], NDArray[np.float64]]:
    """Ids and exact pixels of the [target] points in view from ``pose`` (the robot's, the camera on
    the scene's [mount]); ids are ``point_ids`` (one per [target] row, ``GrabberSettings.target_point_ids``),
    by default the row indices."""
    img = project_target(scene.points_star, pose, scene.intrinsics, mount=scene.mount)
    ids = point_ids if point_ids is not None else tuple(range(scene.points_star.shape[0]))
    return tuple(int(ids[i]) for i in np.flatnonzero(img.visible)), img.uv[img.visible]


def taught_image(settings: GrabberSettings, scene: CameraScene) -> tuple[ImagePoints, Intrinsics]:
    """The image the tracks are identified with and checked against: the teach file's, or without one
    the [target] points seen from F* through [camera]."""
    if settings.teach_file:
        teach = load_teach(settings.teach_file)
        return ImagePoints(teach.ids, teach.uv), teach.intrinsics
    ids, uv = nominal_image(scene, GOAL, settings.target_point_ids(scene.points_star.shape[0]))
    return ImagePoints(ids, uv), scene.intrinsics


def build_pipeline(
    settings: GrabberSettings,
    taught: ImagePoints,
    intrinsics: Intrinsics,
    outliers: bool = True,
    mount: Mount = PAPER_MOUNT,
) -> TargetPipeline:
    """The [grabber] target's detector, KLT every ``detect_every`` frames, and outlier rejection, their
    planar-motion model the [mount]'s level camera's (the scene's ``mount``; module docstring)."""
    if not mount.is_level:  # a taught point the level camera cannot see is never identified
        seen = set(level_view(taught.ids, m_from_pixels(taught.uv, intrinsics), mount).ids)
        if len(seen) < len(taught):
            log.warning("taught points %s have no image point in [mount]'s level camera: not tracked",
                        sorted(set(taught.ids) - seen))  # fmt: skip
            taught = taught.subset([i in seen for i in taught.ids])
    detector: TargetDetector
    if settings.target == "dots":
        if len(taught) < 4:
            raise ConfigError(f"only {len(taught)} dots are taught (or in view from F*): identification needs 4")
        tracking = TrackerSettings(gate_px=settings.gate_px, identify=IdentifySettings(tol_px=settings.tol_px))
        dots = DotDetectorSettings(threshold=settings.threshold)
        detector = DotTargetDetector(dots, DotTracker(taught.ids, taught.uv, intrinsics, tracking, mount))
        # numba's kernel compiled (~4 s) or loaded from its cache (~0.3 s) now, before READY=1 arms the
        # watchdog and before the first frame; once per process
        t0 = time.monotonic()
        if warm_up_dots_kernel():
            log.info("dots: the compiled kernel is in use (ready in %.2f s)", time.monotonic() - t0)
    else:
        aruco = ArucoSettings(settings.marker_dictionary, tuple(settings.marker_ids), settings.refine)
        detector = MarkerDetector(aruco)
    rejection = OutlierSettings(threshold_px=settings.outlier_px) if outliers and settings.outlier_px > 0 else None
    klt = KltSettings(detect_every=settings.detect_every)
    return TargetPipeline(detector, klt, taught, intrinsics, rejection, mount)


def tracks_message(points: ImagePoints, stamp_ns: int, seq: int, camera_id: int) -> PointTracks:
    """The PointTracks of one frame's points, ids ascending (uv a copy: the message owns its pixels)."""
    ids = points.ids
    if all(a < b for a, b in itertools.pairwise(ids)):  # the detectors' usual order: no index array needed
        return PointTracks(stamp_ns, seq, camera_id, tuple(ids), points.uv.copy())
    order = sorted(range(len(ids)), key=ids.__getitem__)  # stable, as np.argsort(kind="stable") was
    return PointTracks(stamp_ns, seq, camera_id, tuple(ids[k] for k in order), points.uv[order])


@dataclass(frozen=True)
class MeasuredFrame:
    """One frame's tracks before they are published, with what publishing them needs."""

    tracks: PointTracks
    image: NDArray[np.uint8]
    grabbed_ns: int  # CLOCK_REALTIME when the grab returned


class CameraProcess:
    """The grab -> detect/track -> publish loop body, apart from main() so tests can drive it."""

    def __init__(
        self,
        node: Node,
        camera: Camera,
        pipeline: TargetPipeline,
        settings: GrabberSettings,
        latency_log: TextIO | None = None,
    ) -> None:
        self.node = node
        self.latency_log = latency_log
        self.camera = camera
        self.pipeline = pipeline
        self.settings = settings
        self.rejects = RejectCounter(log)
        robot = node.robot
        self._tracks = node.publisher(topics.tracks(robot, settings.camera), express=True)
        self._image = node.publisher(topics.image(robot, settings.camera))
        self._image_wanted = threading.Event()
        if self._image.matching_status.matching:
            self._image_wanted.set()
        self._listener = self._image.declare_matching_listener(self._on_matching)
        self.images_sent = 0
        self._preview = node.publisher(topics.preview(robot, settings.camera))
        self._preview_wanted = threading.Event()
        if self._preview.matching_status.matching:
            self._preview_wanted.set()
        self._preview_listener = self._preview.declare_matching_listener(self._on_preview_matching)
        self._preview_period_ns = int(1e9 / settings.preview_rate)
        self._preview_due_ns = 0  # capture stamp from which the next preview frame may go
        self.previews_sent = 0
        self.detect_seconds = 0.0  # time spent in the pipeline, for the frame-rate figures
        self.last_step = time.monotonic()  # when a grab last began: a loop stuck in one shows here
        if camera.follows_pose:
            node.subscribe(topics.true_pose(robot), self._on_pose)

    def wait_for_subscriber(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a subscriber of the tracks; False if none came (or stopping).

        A put that no subscriber matches yet goes nowhere, and a peer's declarations reach the others
        a few ms after it opens: a recording replayed into a servo would lose its first frames."""
        deadline = time.monotonic() + timeout
        while not self._tracks.matching_status.matching:
            if time.monotonic() >= deadline or self.node.stopping.wait(0.01):
                return False
        return True

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        if status.matching:
            self._image_wanted.set()
            log.info("image subscriber present: publishing frames")
        else:
            self._image_wanted.clear()
            log.info("no image subscriber: frames stay local")

    def _on_preview_matching(self, status: zenoh.MatchingStatus) -> None:
        if status.matching:
            self._preview_wanted.set()
            log.info("preview subscriber present: publishing %g frames/s", self.settings.preview_rate)
        else:
            self._preview_wanted.clear()
            log.info("no preview subscriber")

    def _on_pose(self, sample: zenoh.Sample) -> None:
        msg = self.rejects.decode(TruePose, sample.payload.to_bytes(), str(sample.key_expr))
        self.node.counters.received += 1
        if msg is None:
            self.node.counters.rejected = self.rejects.total
            return
        self.camera.set_pose(Pose2D(msg.x, msg.y, msg.theta))

    def step(self) -> PointTracks:
        """One frame: grab (DeviceError passes through), points, PointTracks published (and the image if watched)."""
        frame = self.measure()
        self.publish(frame)
        return frame.tracks

    def measure(self) -> MeasuredFrame:
        """Grab a frame (DeviceError passes through) and find its points: the tracks, not yet published."""
        self.last_step = time.monotonic()
        frame = self.camera.grab()
        grabbed_ns = time.time_ns()
        t0 = time.perf_counter()
        out = self.pipeline.update(frame.image, frame.seq)
        self.detect_seconds += time.perf_counter() - t0
        msg = tracks_message(out.points, frame.stamp_ns, frame.seq, self.settings.camera_id)
        return MeasuredFrame(msg, frame.image, grabbed_ns)

    def publish(self, frame: MeasuredFrame, handed_ns: int | None = None) -> None:
        """Publish a measured frame's tracks (and its image while somebody watches it).

        ``handed_ns``: when the tracks were handed to a consumer in this process before this (the
        latency log's third column then; else the time they were published)."""
        msg = frame.tracks
        self._tracks.put(msg.encode())
        if self.latency_log is not None:
            self.latency_log.write(f"{msg.stamp_ns},{frame.grabbed_ns},{handed_ns or time.time_ns()}\n")
        self.node.counters.sent += 1
        self.node.counters.dropped = self.camera.dropped
        if msg.stamp_ns < self._preview_due_ns - 2 * self._preview_period_ns:
            self._preview_due_ns = 0  # stamps went back (a replay started again, a clock step): anew
        preview = self._preview_wanted.is_set() and msg.stamp_ns >= self._preview_due_ns
        if self._image_wanted.is_set() or preview:
            h, w = frame.image.shape
            payload = ImageMsg(msg.stamp_ns, msg.seq, self.settings.camera_id, w, h, frame.image.tobytes()).encode()
            if self._image_wanted.is_set():
                self._image.put(payload)
                self.images_sent += 1
            if preview:
                self._preview.put(payload)
                self.previews_sent += 1
                # By capture stamp, so a replayed or faster-than-real-time source is thinned alike; half
                # a period of slack keeps a jittered 30 Hz source at 10 a second, not 7.5.
                period = self._preview_period_ns
                self._preview_due_ns = max(self._preview_due_ns + period, msg.stamp_ns + period // 2)

    def close(self) -> None:
        self._listener.undeclare()
        self._preview_listener.undeclare()


def _marker_ids(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"marker ids must be comma-separated integers, got {text!r}") from err


#: The camera options of the command line, by setting name: [grabber]'s, or the backend's own table's
#: ([grabber.<backend>]); each lands in its table (``wmr_hil.drivers.camera.grabber_settings``).
GRABBER_KEYS = (
    "backend",
    "source",
    "fps",
    "camera",
    "teach_file",
    "blur",
    "noise",
    "dot_radius",
    "seed",
    "target",
    "dictionary",
    "marker_ids",
    "detect_every",
    "replay_rate",
)


def grabber_overrides(args: argparse.Namespace, keys: tuple[str, ...] = GRABBER_KEYS) -> dict[str, Any]:
    """The camera settings given on the command line (None: not given), by setting name."""
    return {k: getattr(args, k) for k in keys}


def add_grabber_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=tuple(BACKENDS), help="camera backend ([grabber] backend)")
    parser.add_argument(
        "--source",
        help="[grabber.opencv] source: device index, /dev/videoN, video file, URL or GStreamer pipeline; "
        "replay:FILE.mcap: the replay backend's [grabber.replay] source",
    )
    parser.add_argument("--fps", type=float, help="frame rate (sim: the frame clock; 0 = as fast as possible)")
    parser.add_argument("--camera", help="camera name in the topics")
    parser.add_argument("--teach", dest="teach_file", help="teach file whose ids the tracks carry")
    parser.add_argument("--blur", type=float, help="[grabber.sim] Gaussian blur sigma (px)")
    parser.add_argument("--noise", type=float, help="[grabber.sim] Gaussian noise sigma (grey levels)")
    parser.add_argument("--dot-radius", type=float, help="[grabber.sim] dot radius (m)")
    parser.add_argument("--seed", type=int, help="[grabber.sim] noise seed")
    parser.add_argument("--target", choices=TARGET_KINDS, help="target kind ([grabber] target)")
    parser.add_argument("--dictionary", help="markers: cv2.aruco dictionary, e.g. DICT_4X4_50")
    parser.add_argument("--marker-ids", type=_marker_ids, help="markers: comma-separated marker ids")
    parser.add_argument("--detect-every", type=int, help="full detection every n-th frame, KLT in between")
    parser.add_argument(
        "--replay-rate",
        type=float,
        help="[grabber.replay] / [grabber.opencv] (a video file): speed-up of the recorded timing (0: at once)",
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil camera", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument(
        "--config",
        help="TOML config ([robot], [zenoh], [camera], [mount], [target], [start], [grabber], [grabber.<backend>])",
    )
    add_grabber_arguments(parser)
    parser.add_argument("--frames", type=int, default=0, help="stop after this many frames (0: run until stopped)")
    parser.add_argument(
        "--latency-log", type=Path, help="write stamp_ns,grabbed_ns,published_ns per frame (CSV, CLOCK_REALTIME)"
    )
    args = parser.parse_args(argv)
    with exits_with(2, log):
        data = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot")
        host = section(HostSettings, data, "host")
        zenoh_settings = section(ZenohSettings, data, "zenoh")
        overrides = grabber_overrides(args)
        settings = grabber_settings(data, overrides)
        own = backend_settings(settings, data, overrides)  # [grabber.<backend>]: its keys checked first too
        scene = scene_from_config(data, need_target=not settings.teach_file)
        taught, intrinsics = taught_image(settings, scene)
        pipeline = build_pipeline(settings, taught, intrinsics, mount=scene.mount)
        camera = camera_backend(settings.backend).from_settings(settings, own, scene)
    process_name = "camera" if settings.camera == "cam0" else f"camera-{settings.camera}"
    latency_log = open(args.latency_log, "w") if args.latency_log else None  # noqa: SIM115
    try:
        with (
            exits_with(1, log),
            CpuLatencyRequest(host.cpu_dma_latency_us),
            Node(process_name, robot.name, zenoh_settings) as node,
            camera,
        ):
            process = CameraProcess(node, camera, pipeline, settings, latency_log)
            try:
                run(node, camera, process, args.frames)
            finally:
                process.close()
    finally:
        if latency_log is not None:
            latency_log.close()
    return 0


def run(
    node: Node,
    camera: Camera,
    process: CameraProcess,
    max_frames: int,
    *,
    on_tracks: Callable[[PointTracks], None] | None = None,
    systemd: bool = True,
) -> None:
    """Step until stopped: a failing camera is logged and reported (Health ERROR) while it recovers;
    a source at its end (a file, a recording) ends the loop. ``on_tracks`` gets each frame's tracks
    (a servo in this process); ``systemd=False`` leaves READY and the watchdog to the process's main loop."""
    watchdog = sdnotify.Watchdog.from_env() if systemd else sdnotify.Watchdog(None)
    if systemd:
        sdnotify.ready()
    # wake a grab waiting for its frame as soon as we are asked to stop
    threading.Thread(target=lambda: (node.stopping.wait(), camera.stop_waiting()), daemon=True).start()
    settings = process.settings
    log.info(
        "camera %s up: %s backend, target %s, %d taught points, detection every %d frame(s)",
        settings.camera,
        settings.backend,
        settings.target,
        len(process.pipeline.taught),
        settings.detect_every,
    )
    if settings.backend == "replay" and not process.wait_for_subscriber(REPLAY_WAIT_FOR_SUBSCRIBER):
        log.warning("nobody subscribes to the tracks after %.0f s: replaying anyway", REPLAY_WAIT_FOR_SUBSCRIBER)
    last_health = time.monotonic()
    frames_at_health = 0
    last_ids: tuple[int, ...] = ()
    failing: str | None = None
    while not node.stopping.is_set():
        try:
            frame = process.measure()
        except SourceLostError:
            raise  # over before its end (a recording cut short, its medium gone): main exits 1 with its line
        except EndOfStreamError as err:
            log.info("%s: stopping", err)
            break
        except DeviceError as err:
            if failing is None:  # an episode begins: logged once, counted (Health silent), no tracks meanwhile
                log.warning("camera failing: %s (retrying)", err)
                node.counters.silent += 1
                # the first frame back is a full detection: nothing is followed from before the outage
                process.pipeline.tracker.reset()
            failing = str(err)
            node.stopping.wait(0.05)
        else:
            msg = frame.tracks
            if on_tracks is None:
                process.publish(frame)
            else:  # the wheels first: the servo and driver of this process answer before anybody hears of it
                handed_ns = time.time_ns()
                on_tracks(msg)
                process.publish(frame, handed_ns)
            if failing is not None:
                log.info("camera back after: %s", failing)
                failing = None
            if msg.ids != last_ids:
                log.info("tracking ids %s", list(msg.ids))
                last_ids = msg.ids
        now = time.monotonic()
        if now - last_health >= 1.0:
            rate = (camera.frames - frames_at_health) / (now - last_health)
            router = node.check_router()  # a lost router is logged once, and its return
            level = HealthLevel.OK if last_ids and router else HealthLevel.WARN
            if failing is not None:
                level = HealthLevel.ERROR
            node.counters.dropped = camera.dropped
            node.publish_health(level, rate)
            watchdog.kick()
            last_health, frames_at_health = now, camera.frames
        if max_frames and camera.frames >= max_frames:
            break
    if systemd:
        sdnotify.stopping()
