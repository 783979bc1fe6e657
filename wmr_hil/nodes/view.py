"""``wmr-hil view``: a Foxglove live view of one robot, a listener beside the stack, never in its loop.

    wmr-hil view --config deploy/wmr-hil.toml [--port 8765] [--host 127.0.0.1] [--no-image]
    wmr-hil view --layout-out wmr-hil.foxglove.json     # the Foxglove layout for these channels

It subscribes over Zenoh to the robot's topics and serves them with foxglove-sdk's WebSocket server
(``foxglove.start_server``, on loopback unless ``[view] allow_remote``): open ``ws://HOST:PORT`` in
Foxglove and import the layout (``docs/view.md``). Channels (``CHANNELS``):

- ``/camera/image`` (``foxglove.RawImage``, mono8): the camera's frames, at most ``image_rate`` Hz.
  The view takes them from the camera's preview key (``topics.preview``), which the camera fills at
  most [grabber] ``preview_rate`` times a second and only while somebody subscribes
  (``wmr_hil.nodes.camera``), and subscribes only while a Foxglove client watches this channel: a
  view nobody looks at costs the camera nothing, a watched one ten frames a second, not every frame.
  With ``image = false`` (``--no-image``), or while no frame comes, a black canvas of the [camera]
  size stands in for it, so the annotations still have an image to sit on.
- ``/camera/annotations`` (``foxglove.ImageAnnotations``): the detected points (green, with their ids),
  the taught points (magenta, from the teach file or [target] seen from F*) and the image error
  between each pair (yellow), stamped with the frame's capture stamp like its image: each image's
  annotations are its own frame's tracks.
- ``/tf`` (``foxglove.FrameTransform``): ``fstar`` (the goal camera frame F*, paper axes: X forward,
  Y left, Z up) to ``robot_estimate`` (from the servo's e_t/x_i* and theta), ``robot_odometry`` (the
  driver's dead reckoning from [start]) and, in simulation, ``robot_true`` (the simulated base's).
- ``/path/estimated``, ``/path/odometry``, ``/path/true`` (``foxglove.PosesInFrame``, in ``fstar``).
- ``/scene`` (``foxglove.SceneUpdate``): the goal, the target's points and outline, the robots' bodies.
- ``/servo/state`` and ``/servo/cmd_vel`` (JSON, ``wmr_hil.ServoState``, ``wmr_hil.VelocityCommand``):
  the errors e_t/x_i* and theta, the mode, v_c and w_c, for Foxglove's Plot panel; ``/sim/errors``
  (``wmr_hil.TrueErrors``): the true |e_t| and e_o in simulation.
- ``/health`` (``wmr_hil.Health``, 1 Hz): each process's level, rate, counters and liveliness;
  ``/log`` (``foxglove.Log``): processes coming and going, servo mode changes.

Why it stays out of the control path: it is its own process and only subscribes (it puts nothing but
its own Health and liveliness token); nothing of the stack waits for it; every callback decodes,
converts and hands the message to foxglove-sdk, whose server encodes and sends from its own threads
with a bounded backlog per client (the oldest dropped); images, annotations and poses are throttled
(poses beyond ``pose_rate`` are not even decoded); the camera's images flow only while watched. What
it still costs a shared host (its CPU, the watched image's copies) is measured by
``bench/view_cost.py``: the camera's and the servo's per-frame cost without and with it (docs/view.md).

The estimated pose is p = -R(theta)^T e_t (eq. 18: e_t = q = -R p), with e_t = (e_t/x_i*) x_i*: x_i*
is O_i's depth in F*, from the [target] points when the config has them (the demo, a bench), else
``[view] x_star``; without either the estimated path is drawn in units of x_i*.

Exit status: 2 for a bad config or option (naming the table and key), 1 for a failure while running.
"""

from __future__ import annotations

import argparse
import collections
import importlib.resources
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import zenoh
from numpy.typing import NDArray

from wmr_hil import sdnotify, topics
from wmr_hil.config import RobotSettings, intrinsics_from_config, load_toml, section
from wmr_hil.errors import ConfigError, MessageError
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import (
    Health,
    HealthLevel,
    ImageMsg,
    LevelCode,
    NormalSourceCode,
    Odometry,
    OdometryCode,
    PointTracks,
    RejectCounter,
    ServoModeCode,
    ServoState,
    TruePose,
    VelocityCommand,
)
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, is_loopback

log = logging.getLogger("wmr_hil.view")

#: The Foxglove frame of the goal camera F* (the world of every path).
WORLD = "fstar"
#: The layout file shipped with the package (deploy/), for ``--layout-out`` and docs/view.md.
LAYOUT_FILE = "foxglove-layout.json"
#: s without a camera frame after which the black canvas stands in for it.
IMAGE_STALE_S = 1.0
#: Tracks kept for the preview frames' annotations: a frame's tracks go out before its image, and at
#: the composed layout's ~1000 frames/s a 300 kB image crosses in a few ms.
RECENT_TRACKS = 32
#: A pose joins a path only this far (m) or turned this much (rad) from the last one kept.
PATH_STEP_M = 0.002
PATH_STEP_RAD = 0.005


class ChannelSpec(NamedTuple):
    """One Foxglove channel: its topic and the schema name a client sees advertised."""

    topic: str
    schema: str


#: Every channel the view serves, by role; the layout file and the tests read this.
CHANNELS: dict[str, ChannelSpec] = {
    "image": ChannelSpec("/camera/image", "foxglove.RawImage"),
    "annotations": ChannelSpec("/camera/annotations", "foxglove.ImageAnnotations"),
    "tf": ChannelSpec("/tf", "foxglove.FrameTransform"),
    "path_estimated": ChannelSpec("/path/estimated", "foxglove.PosesInFrame"),
    "path_odometry": ChannelSpec("/path/odometry", "foxglove.PosesInFrame"),
    "path_true": ChannelSpec("/path/true", "foxglove.PosesInFrame"),
    "scene": ChannelSpec("/scene", "foxglove.SceneUpdate"),
    "servo_state": ChannelSpec("/servo/state", "wmr_hil.ServoState"),
    "cmd_vel": ChannelSpec("/servo/cmd_vel", "wmr_hil.VelocityCommand"),
    "true_errors": ChannelSpec("/sim/errors", "wmr_hil.TrueErrors"),
    "health": ChannelSpec("/health", "wmr_hil.Health"),
    "log": ChannelSpec("/log", "foxglove.Log"),
}


@dataclass(frozen=True)
class ViewSettings:
    """[view]: where the Foxglove server listens and how much of the streams it forwards."""

    host: str = "127.0.0.1"
    port: int = 8765  # 0: any free port (logged)
    #: True lets ``host`` be beyond loopback: the WebSocket has no authentication of its own.
    allow_remote: bool = False
    #: Forward the camera's images (the camera then publishes them); False: a black canvas instead.
    image: bool = True
    image_rate: float = 10.0  # Hz, at most, of images and annotations to Foxglove
    pose_rate: float = 30.0  # Hz, at most, of each frame transform
    path_rate: float = 2.0  # Hz, at most, of each path
    path_length: int = 5000  # poses kept per path (the oldest go)
    x_star: float = 0.0  # m, O_i's depth in F*; 0: from the [target] points
    message_backlog: int = 256  # messages queued per client before the oldest are dropped

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"[view] port must be in 0..65535, got {self.port}")
        if not self.allow_remote and not is_loopback(f"tcp/{self.host}:{self.port}"):
            raise ConfigError(
                f"[view] host {self.host!r} is beyond loopback and the Foxglove WebSocket has no authentication: "
                "set [view] allow_remote = true to serve it there anyway"
            )
        for key in ("image_rate", "pose_rate", "path_rate"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"[view] {key} must be a finite number of Hz > 0, got {value}")
        if self.path_length < 2:
            raise ConfigError(f"[view] path_length must be >= 2, got {self.path_length}")
        if not (math.isfinite(self.x_star) and self.x_star >= 0):
            raise ConfigError(f"[view] x_star must be >= 0 m (0: from [target]), got {self.x_star}")
        if self.message_backlog < 1:
            raise ConfigError(f"[view] message_backlog must be >= 1, got {self.message_backlog}")


# --- pure conversions -------------------------------------------------------------------------


def estimated_pose(state: ServoState, x_star: float) -> Pose2D | None:
    """The robot's pose in F* from the servo's estimate: p = -R(theta)^T e_t (eq. 18, e_t = q = -R p,
    R of eq. 6), e_t = (e_tx, e_ty) x_i*. None without an estimate."""
    if not state.has_estimate:
        return None
    c, s = math.cos(state.theta), math.sin(state.theta)
    e_x, e_y = state.e_tx * x_star, state.e_ty * x_star
    return Pose2D(-(c * e_x - s * e_y), -(s * e_x + c * e_y), state.theta)


def compose(a: Pose2D, b: Pose2D) -> Pose2D:
    """Pose ``b`` (given in the frame at ``a``) in ``a``'s frame: the odometry, which starts at 0, from [start]."""
    c, s = math.cos(a.theta), math.sin(a.theta)
    return Pose2D(a.x + c * b.x - s * b.y, a.y + s * b.x + c * b.y, a.theta + b.theta)


def true_errors(pose: TruePose) -> dict[str, float]:
    """The true errors of a simulated pose: e_t = q = -R p (eq. 18), |e_t|, and e_o = theta wrapped."""
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    e_x, e_y = -(c * pose.x + s * pose.y), -(-s * pose.x + c * pose.y)
    e_o = (pose.theta + math.pi) % (2 * math.pi) - math.pi
    return {"e_tx": e_x, "e_ty": e_y, "e_t_norm": math.hypot(e_x, e_y), "e_o": e_o, "x": pose.x, "y": pose.y}


def servo_state_json(state: ServoState) -> dict[str, Any]:
    """The servo's state as the plot-able object of ``/servo/state``."""
    return {
        "t": state.t,
        "seq": state.seq,
        "mode": ServoModeCode(state.mode).name,
        "mode_code": state.mode,
        "has_estimate": state.has_estimate,
        "n_points": state.n_points,
        "point": state.point,
        "theta": state.theta,
        "e_tx": state.e_tx,
        "e_ty": state.e_ty,
        "e_t_norm": math.hypot(state.e_tx, state.e_ty),
        "n_star": [state.n_x, state.n_y, state.n_z],
        "normal_source": NormalSourceCode(state.normal_source).name,
        "depth_ratio": state.depth_ratio,
        "depth_ratio_eq15": state.depth_ratio_eq15,
        "disagreement": state.disagreement,
        "frame_to_state_ms": (state.stamp_ns - state.frame_stamp_ns) / 1e6,
        "odometry": OdometryCode(state.odometry).name,
        "level": LevelCode(state.level).name,  # the online tilt estimate (docs/mount.md)
        "level_pitch_deg": math.degrees(state.pitch),
        "level_roll_deg": math.degrees(state.roll),
        "level_pitch_std_deg": math.degrees(state.pitch_std),
        "level_roll_std_deg": math.degrees(state.roll_std),
    }


def command_json(cmd: VelocityCommand) -> dict[str, Any]:
    """A velocity command as ``/servo/cmd_vel``: v_c, w_c and the frame it answers."""
    latency = (cmd.stamp_ns - cmd.frame_stamp_ns) / 1e6 if cmd.frame_stamp_ns else None
    return {"v_c": cmd.v_c, "w_c": cmd.w_c, "seq": cmd.seq, "frame_seq": cmd.frame_seq, "frame_to_command_ms": latency}


def _object_schema(title: str, **properties: str) -> dict[str, Any]:
    """A JSON schema of an object whose fields are of the given JSON types (what Foxglove's panels list)."""
    return {"type": "object", "title": title, "properties": {k: {"type": v} for k, v in properties.items()}}


JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "servo_state": _object_schema(
        "wmr_hil.ServoState",
        t="number",
        seq="integer",
        mode="string",
        mode_code="integer",
        has_estimate="boolean",
        n_points="integer",
        point="integer",
        theta="number",
        e_tx="number",
        e_ty="number",
        e_t_norm="number",
        n_star="array",
        normal_source="string",
        depth_ratio="number",
        depth_ratio_eq15="number",
        disagreement="number",
        frame_to_state_ms="number",
        odometry="string",
        level="string",
        level_pitch_deg="number",
        level_roll_deg="number",
        level_pitch_std_deg="number",
        level_roll_std_deg="number",
    ),
    "cmd_vel": _object_schema(
        "wmr_hil.VelocityCommand",
        v_c="number",
        w_c="number",
        seq="integer",
        frame_seq="integer",
        frame_to_command_ms="number",
    ),
    "true_errors": _object_schema(
        "wmr_hil.TrueErrors", e_tx="number", e_ty="number", e_t_norm="number", e_o="number", x="number", y="number"
    ),
    "health": _object_schema("wmr_hil.Health", processes="object", alive="array"),
}


class Throttle:
    """At most ``rate_hz`` yeses a second: ``ready(now)`` is True once the next one is due.

    ``slack`` (a fraction of the period) keeps the cadence of a source that is already thinned to the
    rate with jitter (the camera's preview frames, 67-99 ms apart at 10 a second): the next is due a
    period after the last due one, but at least (1 - slack) periods after now. Without it such a source
    lost every frame that came a little early (6 images a second of 10). Times that go back by more
    than a period (a replay started again) start the cadence anew instead of waiting for the old one."""

    def __init__(self, rate_hz: float, slack: float = 0.0) -> None:
        self.period = 1.0 / rate_hz
        self.slack = slack
        self._due = -math.inf

    def ready(self, now: float) -> bool:
        if now < self._due - 2 * self.period:  # went back: a new cadence
            self._due = -math.inf
        if now < self._due:
            return False
        self._due = max(self._due + self.period, now + self.period * (1.0 - self.slack))
        return True


class PathTrace:
    """The newest ``length`` poses of one path, a pose kept only once it moved PATH_STEP_M or turned
    PATH_STEP_RAD, each with its ``foxglove.PosesInFrame`` field encoded once (``encode``)."""

    def __init__(self, length: int) -> None:
        self.poses: collections.deque[Pose2D] = collections.deque(maxlen=length)
        self._fields: collections.deque[bytes] = collections.deque(maxlen=length)
        self.changed = False

    def add(self, pose: Pose2D) -> None:
        if self.poses:
            last = self.poses[-1]
            if (
                math.hypot(pose.x - last.x, pose.y - last.y) < PATH_STEP_M
                and abs(pose.theta - last.theta) < PATH_STEP_RAD
            ):
                return
        self.poses.append(pose)
        self._fields.append(pose_field(pose))
        self.changed = True

    def encode(self, stamp_ns: int) -> bytes:
        """The path as ``foxglove.PosesInFrame`` protobuf bytes, equal to ``poses_in_frame(stamp_ns,
        self.poses).encode()`` (the reference): building the SDK's objects anew costs ~25 us a pose
        (15 ms for 600, a path every 0.5 s), the cached fields a join."""
        return poses_in_frame(stamp_ns, ()).encode() + b"".join(self._fields)


def target_depths(data: Mapping[str, Any]) -> dict[int, float]:
    """x_i* by point id from the config's [target] points (F*, paper frame: x forward), ids as the
    camera gives them (``GrabberSettings.target_point_ids``); empty without [target] points."""
    from wmr_hil.drivers.camera import grabber_settings

    points = np.asarray(data.get("target", {}).get("points", []), dtype=float).reshape(-1, 3)
    if points.shape[0] == 0:
        return {}
    ids = grabber_settings(data).target_point_ids(points.shape[0])
    return {int(i): float(p[0]) for i, p in zip(ids, points, strict=True)}


def taught_points(data: Mapping[str, Any]) -> tuple[tuple[int, ...], NDArray[np.float64]]:
    """The taught image the annotations show: the [servo] teach file's, else [target] seen from F*."""
    from wmr_hil.teach import load_teach

    teach_file = data.get("servo", {}).get("teach_file", "")
    if teach_file and Path(teach_file).is_file():
        teach = load_teach(teach_file)
        return tuple(teach.ids), np.asarray(teach.uv, dtype=float)
    if data.get("target", {}).get("points"):
        from wmr_hil.drivers.camera import grabber_settings
        from wmr_hil.nodes.camera import nominal_image, scene_from_config

        scene = scene_from_config(dict(data))
        return nominal_image(scene, point_ids=grabber_settings(data).target_point_ids(scene.points_star.shape[0]))
    return (), np.empty((0, 2))


# --- the Foxglove side ------------------------------------------------------------------------


class FoxgloveChannels:
    """The view's foxglove-sdk channels, in a Context of their own (no global state), and its server."""

    def __init__(self, settings: ViewSettings, robot: str) -> None:
        import foxglove
        from foxglove import channels as fc
        from foxglove.channel import Channel
        from foxglove.messages import PosesInFrame

        self.context = foxglove.Context()
        ctx = self.context
        meta = {"robot": robot}
        self.image = fc.RawImageChannel(CHANNELS["image"].topic, context=ctx, metadata=meta)
        self.annotations = fc.ImageAnnotationsChannel(CHANNELS["annotations"].topic, context=ctx, metadata=meta)
        self.tf = fc.FrameTransformChannel(CHANNELS["tf"].topic, context=ctx, metadata=meta)
        # the paths go out as bytes (PathTrace.encode): a protobuf channel of the SDK's own schema
        poses_schema = PosesInFrame.get_schema()
        self.paths = {
            name: Channel(
                CHANNELS[f"path_{name}"].topic,
                schema=poses_schema,
                message_encoding="protobuf",
                context=ctx,
                metadata=meta,
            )
            for name in ("estimated", "odometry", "true")
        }
        self.scene = fc.SceneUpdateChannel(CHANNELS["scene"].topic, context=ctx, metadata=meta)
        self.json = {
            name: Channel(CHANNELS[name].topic, schema=schema, context=ctx, metadata=meta)
            for name, schema in JSON_SCHEMAS.items()
        }
        self.log = fc.LogChannel(CHANNELS["log"].topic, context=ctx, metadata=meta)
        #: Set while at least one client subscribes to the image channel.
        self.image_watched = threading.Event()
        image_topic, watched = CHANNELS["image"].topic, self.image_watched
        watchers: set[int] = set()
        lock = threading.Lock()

        class Listener:
            """Who watches the image: the view subscribes to the camera's frames only while somebody does."""

            def on_subscribe(self, client: Any, channel: Any) -> None:
                if channel.topic == image_topic:
                    with lock:
                        watchers.add(client.id)
                        watched.set()

            def on_unsubscribe(self, client: Any, channel: Any) -> None:
                if channel.topic == image_topic:
                    with lock:
                        watchers.discard(client.id)
                        if not watchers:
                            watched.clear()

        self.server = foxglove.start_server(
            name=f"wmr-hil view {robot}",
            host=settings.host,
            port=settings.port,
            context=ctx,
            server_listener=Listener(),
            message_backlog_size=settings.message_backlog,
        )

    @property
    def port(self) -> int:
        return int(self.server.port)

    def close(self) -> None:
        self.server.stop()


def _stamp(ns: int) -> Any:
    from foxglove.messages import Timestamp

    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _yaw(theta: float) -> Any:
    from foxglove.messages import Quaternion

    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _pose3(pose: Pose2D, z: float = 0.0) -> Any:
    from foxglove.messages import Pose, Vector3

    return Pose(position=Vector3(x=pose.x, y=pose.y, z=z), orientation=_yaw(pose.theta))


def _color(r: float, g: float, b: float, a: float = 1.0) -> Any:
    from foxglove.messages import Color

    return Color(r=r, g=g, b=b, a=a)


#: OpenCV's pixel (0, 0) centre in Foxglove's image coordinates (``image_annotations``).
PIXEL_CENTRE = 0.5
DETECTED = (0.1, 0.9, 0.2)
TAUGHT = (0.9, 0.2, 0.9)
ERROR = (1.0, 0.85, 0.1)
#: Each robot frame's body colour in the scene.
BODIES = {"robot_estimate": (0.2, 0.5, 1.0), "robot_odometry": (0.6, 0.6, 0.6), "robot_true": (0.1, 0.8, 0.3)}


def image_annotations(
    stamp_ns: int, ids: tuple[int, ...], uv: NDArray[np.float64], taught: tuple[tuple[int, ...], NDArray[np.float64]]
) -> Any:
    """The detected points, the taught ones and the image error between each pair, as ImageAnnotations.

    Pixel coordinates: wmr-hil's (u, v) is OpenCV's, the top-left pixel's centre at (0, 0); Foxglove's
    annotations put that pixel's top-left corner there, so each point is drawn at (u + 0.5, v + 0.5)."""
    from foxglove.messages import (
        CircleAnnotation,
        ImageAnnotations,
        Point2,
        PointsAnnotation,
        PointsAnnotationType,
        TextAnnotation,
    )

    ts = _stamp(stamp_ns)
    taught_ids, taught_uv = taught
    taught_uv = np.asarray(taught_uv, dtype=float) + PIXEL_CENTRE
    uv = np.asarray(uv, dtype=float) + PIXEL_CENTRE
    circles = [
        CircleAnnotation(
            timestamp=ts,
            position=Point2(x=float(u), y=float(v)),
            diameter=16.0,
            thickness=2.0,
            outline_color=_color(*TAUGHT),
            fill_color=_color(*TAUGHT, 0.0),
        )
        for u, v in taught_uv
    ]
    circles += [
        CircleAnnotation(
            timestamp=ts,
            position=Point2(x=float(u), y=float(v)),
            diameter=8.0,
            thickness=2.0,
            outline_color=_color(*DETECTED),
            fill_color=_color(*DETECTED, 0.5),
        )
        for u, v in uv
    ]
    texts = [
        TextAnnotation(
            timestamp=ts,
            position=Point2(x=float(u) + 8.0, y=float(v) - 8.0),
            text=str(i),
            font_size=14.0,
            text_color=_color(*DETECTED),
            background_color=_color(0.0, 0.0, 0.0, 0.5),
        )
        for i, (u, v) in zip(ids, uv, strict=True)
    ]
    where = {i: k for k, i in enumerate(taught_ids)}
    pairs = [
        Point2(x=float(p[0]), y=float(p[1]))
        for i, (u, v) in zip(ids, uv, strict=True)
        if i in where
        for p in (taught_uv[where[i]], (u, v))
    ]
    points = []
    if pairs:
        points.append(
            PointsAnnotation(
                timestamp=ts,
                type=PointsAnnotationType.LineList,
                points=pairs,
                outline_color=_color(*ERROR),
                thickness=1.5,
            )
        )
    return ImageAnnotations(circles=circles, points=points, texts=texts)


def scene_update(target: NDArray[np.float64], robot_frames: tuple[str, ...]) -> Any:
    """The goal (an arrow along X at F*'s origin), the target's points and outline, and a body per robot frame."""
    from foxglove.messages import (
        ArrowPrimitive,
        CubePrimitive,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        SpherePrimitive,
        TextPrimitive,
        Vector3,
    )

    origin = Pose2D(0.0, 0.0, 0.0)
    entities = [
        SceneEntity(
            frame_id=WORLD,
            id="goal",
            arrows=[
                ArrowPrimitive(
                    pose=_pose3(origin),
                    shaft_length=0.25,
                    shaft_diameter=0.02,
                    head_length=0.08,
                    head_diameter=0.05,
                    color=_color(*TAUGHT),
                )
            ],
            texts=[
                TextPrimitive(
                    pose=_pose3(origin, 0.12),
                    billboard=True,
                    font_size=14.0,
                    scale_invariant=True,
                    color=_color(*TAUGHT),
                    text="goal",
                )
            ],
        )
    ]
    if target.shape[0]:
        identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        spheres = [
            SpherePrimitive(
                pose=Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=identity),
                size=Vector3(x=0.04, y=0.04, z=0.04),
                color=_color(1.0, 1.0, 1.0),
            )
            for p in target
        ]
        outline = [Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in (*target, target[0])]
        entities.append(
            SceneEntity(
                frame_id=WORLD,
                id="target",
                spheres=spheres,
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineStrip,
                        pose=_pose3(origin),
                        thickness=0.01,
                        points=outline,
                        color=_color(1.0, 1.0, 1.0, 0.6),
                    )
                ],
            )
        )
    for frame in robot_frames:
        entities.append(
            SceneEntity(
                frame_id=frame,
                id=f"body/{frame}",
                frame_locked=True,
                cubes=[
                    CubePrimitive(
                        pose=_pose3(origin, 0.05), size=Vector3(x=0.3, y=0.2, z=0.1), color=_color(*BODIES[frame], 0.5)
                    )
                ],
                arrows=[
                    ArrowPrimitive(
                        pose=_pose3(origin, 0.12),
                        shaft_length=0.15,
                        shaft_diameter=0.01,
                        head_length=0.05,
                        head_diameter=0.03,
                        color=_color(*BODIES[frame]),
                    )
                ],
            )
        )
    return SceneUpdate(entities=entities)


def poses_in_frame(stamp_ns: int, poses: collections.abc.Iterable[Pose2D]) -> Any:
    """A path as the SDK's PosesInFrame in ``fstar``: the reference ``PathTrace.encode`` is held equal to."""
    from foxglove.messages import PosesInFrame

    return PosesInFrame(timestamp=_stamp(stamp_ns), frame_id=WORLD, poses=[_pose3(p) for p in poses])


#: PosesInFrame's ``poses`` (field 3, length-delimited): the tag before each encoded Pose.
_POSES_TAG = bytes([3 << 3 | 2])


def pose_field(pose: Pose2D) -> bytes:
    """One pose as it stands among a PosesInFrame's ``poses``: tag, length, the Pose's own encoding
    (protobuf's repeated message field; a Pose is at most 67 bytes, so its length is one varint byte)."""
    body = _pose3(pose).encode()
    return _POSES_TAG + bytes([len(body)]) + body


def frame_transform(stamp_ns: int, child: str, pose: Pose2D) -> Any:
    from foxglove.messages import FrameTransform, Vector3

    return FrameTransform(
        timestamp=_stamp(stamp_ns),
        parent_frame_id=WORLD,
        child_frame_id=child,
        translation=Vector3(x=pose.x, y=pose.y, z=0.0),
        rotation=_yaw(pose.theta),
    )


# --- the process ------------------------------------------------------------------------------


@dataclass
class ProcessSeen:
    """What the view knows of one process: its newest Health, when it came, and its liveliness."""

    health: Health | None = None
    received: float = 0.0  # monotonic s of the newest Health
    alive: bool = False


class LiveView:
    """The Zenoh callbacks -> Foxglove messages. Callbacks run in Zenoh's threads; the state they
    share with ``tick`` (the main loop's 1 Hz work) is behind ``_lock``."""

    def __init__(
        self,
        fox: FoxgloveChannels,
        settings: ViewSettings,
        camera_size: tuple[int, int],
        taught: tuple[tuple[int, ...], NDArray[np.float64]],
        target: NDArray[np.float64],
        depths: Mapping[int, float],
        start: Pose2D,
    ) -> None:
        self.fox = fox
        self.settings = settings
        self.taught = taught
        self.target = target
        self.depths = dict(depths)
        self.start = start
        self.rejects = RejectCounter(log)
        self.received = 0
        self._lock = threading.Lock()
        self._canvas = bytes(camera_size[0] * camera_size[1])
        self._canvas_size = camera_size
        self._annotations = Throttle(settings.image_rate)  # on the canvas, while no frame comes
        self._images = Throttle(settings.image_rate, slack=0.5)  # the camera's own cadence (nodes/camera.py)
        #: the newest tracks payloads, undecoded: a preview frame's annotations are its own frame's
        self._recent_tracks: collections.deque[bytes] = collections.deque(maxlen=RECENT_TRACKS)
        self._last_image = -math.inf
        self._pose_throttles = {frame: Throttle(settings.pose_rate) for frame in BODIES}
        self._path_throttle = Throttle(settings.path_rate)
        self.paths = {name: PathTrace(settings.path_length) for name in ("estimated", "odometry", "true")}
        self.processes: dict[str, ProcessSeen] = {}
        self._robot_frames: set[str] = set()
        self._mode: int | None = None
        self._warned_scale = False

    def _decode(self, cls: type, sample: zenoh.Sample) -> Any:
        self.received += 1
        return self.rejects.decode(cls, sample.payload.to_bytes(), str(sample.key_expr))

    # Zenoh callbacks

    def on_tracks(self, sample: zenoh.Sample) -> None:
        """A frame's points. While the camera's preview frames flow, each goes out with its own frame's
        annotations (``on_image``), so the recent tracks are kept undecoded; otherwise image_rate of
        them a second (the others are not decoded) go out as annotations on the canvas."""
        images_flow = self.settings.image and time.monotonic() - self._last_image <= IMAGE_STALE_S
        if images_flow:
            self._recent_tracks.append(sample.payload.to_bytes())
            self.received += 1
            return
        if not self._annotations.ready(time.monotonic()):
            self.received += 1
            return
        msg: PointTracks | None = self._decode(PointTracks, sample)
        if msg is None:
            return
        self._log_annotations(msg)
        if self.fox.image.has_sinks():
            self._log_image(msg.stamp_ns, *self._canvas_size, self._canvas)

    def on_image(self, sample: zenoh.Sample) -> None:
        """A preview frame (the camera thins them to [grabber] preview_rate), image_rate of them a
        second: the image and its own frame's annotations, with the same stamp."""
        msg: ImageMsg | None = self._decode(ImageMsg, sample)
        if msg is None:
            return
        self._last_image = time.monotonic()
        if not self._images.ready(msg.stamp_ns * 1e-9):  # by capture stamp, as the camera thins them
            return
        self._log_image(msg.stamp_ns, msg.width, msg.height, msg.pixels)
        tracks = self._tracks_of(msg.seq)
        if tracks is not None:
            self._log_annotations(tracks)

    def _tracks_of(self, seq: int) -> PointTracks | None:
        """The kept tracks of frame ``seq`` (the camera puts a frame's tracks before its image)."""
        for payload in reversed(list(self._recent_tracks)):
            try:
                tracks = PointTracks.decode(payload)
            except MessageError:
                continue  # a malformed payload annotates nothing; the camera's own Health counts its sends
            if tracks.seq == seq:
                return tracks
        return None

    def _log_annotations(self, msg: PointTracks) -> None:
        if self.fox.annotations.has_sinks():
            annotations = image_annotations(msg.stamp_ns, msg.ids, msg.uv, self.taught)
            self.fox.annotations.log(annotations, log_time=msg.stamp_ns)

    def _log_image(self, stamp_ns: int, width: int, height: int, pixels: bytes) -> None:
        from foxglove.messages import RawImage

        image = RawImage(
            timestamp=_stamp(stamp_ns),
            frame_id="camera",
            width=width,
            height=height,
            encoding="mono8",
            step=width,
            data=pixels,
        )
        self.fox.image.log(image, log_time=stamp_ns)

    def on_servo_state(self, sample: zenoh.Sample) -> None:
        msg: ServoState | None = self._decode(ServoState, sample)
        if msg is None:
            return
        self.fox.json["servo_state"].log(servo_state_json(msg), log_time=msg.stamp_ns)
        if msg.mode != self._mode:
            if self._mode is not None:
                self._log_line(f"servo mode {ServoModeCode(self._mode).name} -> {ServoModeCode(msg.mode).name}")
            self._mode = msg.mode
        x_star = self.settings.x_star or self.depths.get(msg.point, 0.0)
        if x_star <= 0:
            x_star = 1.0
            if not self._warned_scale:
                log.warning("no [target] points and no [view] x_star: the estimated path is in units of x_i*")
                self._warned_scale = True
        pose = estimated_pose(msg, x_star)
        if pose is not None and self._pose_due("robot_estimate"):
            self._pose("robot_estimate", "estimated", msg.stamp_ns, pose)

    def on_command(self, sample: zenoh.Sample) -> None:
        msg: VelocityCommand | None = self._decode(VelocityCommand, sample)
        if msg is not None:
            self.fox.json["cmd_vel"].log(command_json(msg), log_time=msg.stamp_ns)

    def on_odometry(self, sample: zenoh.Sample) -> None:
        if not self._pose_due("robot_odometry"):
            self.received += 1
            return
        msg: Odometry | None = self._decode(Odometry, sample)
        if msg is not None:
            self._pose("robot_odometry", "odometry", msg.stamp_ns, compose(self.start, Pose2D(msg.x, msg.y, msg.theta)))

    def on_true_pose(self, sample: zenoh.Sample) -> None:
        if not self._pose_due("robot_true"):
            self.received += 1
            return
        msg: TruePose | None = self._decode(TruePose, sample)
        if msg is not None:
            self._pose("robot_true", "true", msg.stamp_ns, Pose2D(msg.x, msg.y, msg.theta))
            self.fox.json["true_errors"].log(true_errors(msg), log_time=msg.stamp_ns)

    def _pose_due(self, frame: str) -> bool:
        """At most pose_rate poses a second of a frame are read at all (the simulated base sends 100 Hz,
        the odometry its feedback rate): the rest are left undecoded."""
        return self._pose_throttles[frame].ready(time.monotonic())

    def _pose(self, frame: str, path: str, stamp_ns: int, pose: Pose2D) -> None:
        """The frame's transform and the pose into its path."""
        with self._lock:
            self.paths[path].add(pose)
            self._robot_frames.add(frame)
        self.fox.tf.log(frame_transform(stamp_ns, frame, pose), log_time=stamp_ns)

    def on_health(self, sample: zenoh.Sample) -> None:
        msg: Health | None = self._decode(Health, sample)
        if msg is None:
            return
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            seen = self.processes.setdefault(name, ProcessSeen())
            seen.health, seen.received = msg, time.monotonic()

    def on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            seen = self.processes.setdefault(name, ProcessSeen())
            changed, seen.alive = seen.alive != alive, alive
        if changed:
            self._log_line(f"{name} {'is up' if alive else 'is gone'}", warn=not alive)

    def _log_line(self, text: str, warn: bool = False) -> None:
        from foxglove.messages import Log, LogLevel

        now = time.time_ns()
        level = LogLevel.Warning if warn else LogLevel.Info
        self.fox.log.log(Log(timestamp=_stamp(now), level=level, message=text, name="wmr-hil view"), log_time=now)

    # the main loop's 1 Hz work

    def health_json(self) -> dict[str, Any]:
        """Every process seen: its level, rate and counters, the Health's age and its liveliness."""
        now = time.monotonic()
        out: dict[str, Any] = {}
        with self._lock:
            for name, seen in sorted(self.processes.items()):
                h = seen.health
                entry: dict[str, Any] = {"alive": seen.alive}
                if h is not None:
                    entry |= {
                        "level": HealthLevel(h.level).name,
                        "rate_hz": h.rate_hz,
                        "received": h.received,
                        "sent": h.sent,
                        "rejected": h.rejected,
                        "dropped": h.dropped,
                        "age_s": now - seen.received,
                    }
                out[name] = entry
        return {"processes": out, "alive": sorted(n for n, e in out.items() if e["alive"])}

    def log_paths(self) -> None:
        """The paths that changed since the last call (a whole path a message: throttled to path_rate)."""
        now_ns = time.time_ns()
        with self._lock:
            changed = {name: p.encode(now_ns) for name, p in self.paths.items() if p.changed}
            for name in changed:
                self.paths[name].changed = False
        for name, payload in changed.items():
            self.fox.paths[name].log(payload, log_time=now_ns)

    def tick(self) -> None:
        """The scene (again each second, so a client joining late gets it) and the health."""
        now_ns = time.time_ns()
        with self._lock:
            frames = tuple(sorted(self._robot_frames))
        self.fox.scene.log(scene_update(self.target, frames), log_time=now_ns)
        self.fox.json["health"].log(self.health_json(), log_time=now_ns)

    def paths_due(self) -> bool:
        return self._path_throttle.ready(time.monotonic())


class ImageSubscription:
    """The Zenoh subscriber of the camera's frames, declared only while a Foxglove client watches them
    (``watched``, set from foxglove-sdk's thread; the camera publishes images only while somebody
    subscribes); ``apply`` declares or undeclares it in the main loop."""

    def __init__(
        self, node: Node, key: str, callback: Callable[[zenoh.Sample], None], watched: threading.Event, enabled: bool
    ) -> None:
        self.node = node
        self.key = key
        self.callback = callback
        self.enabled = enabled
        self._wanted = watched
        self._subscriber: Any = None
        self._thread: threading.Thread | None = None

    @property
    def active(self) -> bool:
        return self._subscriber is not None

    def apply(self) -> None:
        wanted = self.enabled and self._wanted.is_set()
        if wanted and self._subscriber is None:
            self._subscriber = self.node.session.declare_subscriber(self.key, zenoh.handlers.RingChannel(1))
            self._thread = threading.Thread(target=self._drain, args=(self._subscriber.handler,), daemon=True)
            self._thread.start()
            log.info("a client watches the image: subscribed to %s", self.key)
        elif not wanted and self._subscriber is not None:
            subscriber, self._subscriber = self._subscriber, None
            subscriber.undeclare()  # its channel closes: the thread's recv() raises and it returns
            if self._thread is not None:
                self._thread.join(2.0)  # not left in Zenoh's recv() at interpreter exit: that aborts
            log.info("nobody watches the image: unsubscribed from %s", self.key)

    def _drain(self, handler: Any) -> None:
        """The newest frame only (a ring of one): a view slower than the camera skips, never queues."""
        while True:
            try:
                sample = handler.recv()
            except zenoh.ZError:  # undeclared
                return
            try:
                self.callback(sample)
            except Exception:
                log.exception("image callback failed")

    def close(self) -> None:
        self.enabled = False
        self.apply()


class ViewInputs(NamedTuple):
    """What the view draws besides the streams, read from the config before anything opens."""

    camera_size: tuple[int, int]  # [camera] width, height: the canvas
    taught: tuple[tuple[int, ...], NDArray[np.float64]]
    target: NDArray[np.float64]  # [target] points in F*, (N, 3)
    depths: dict[int, float]  # x_i* by point id
    start: Pose2D  # [start]: where the odometry's 0 is


def view_inputs(data: Mapping[str, Any]) -> ViewInputs:
    """The config's [camera], teach file or [target], and [start] (ConfigError naming a bad key)."""
    from wmr_hil.nodes.camera import _StartTable  # the [start] the simulated camera and base read

    intrinsics = intrinsics_from_config(data)
    target = np.asarray(data.get("target", {}).get("points", []), dtype=float).reshape(-1, 3)
    start = section(_StartTable, data, "start") if "start" in data else Pose2D(0.0, 0.0, 0.0)
    return ViewInputs(
        (intrinsics.width, intrinsics.height),
        taught_points(data),
        target,
        target_depths(data),
        Pose2D(start.x, start.y, start.theta),
    )


def build_view(
    node: Node, fox: FoxgloveChannels, inputs: ViewInputs, settings: ViewSettings, camera: str
) -> tuple[LiveView, ImageSubscription]:
    """The view's Zenoh subscriptions on ``node``'s session, feeding ``fox``."""
    robot = node.robot
    view = LiveView(fox, settings, *inputs)
    images = ImageSubscription(node, topics.preview(robot, camera), view.on_image, fox.image_watched, settings.image)
    node.subscribe(topics.tracks(robot, camera), view.on_tracks)
    node.subscribe(topics.servo_state(robot), view.on_servo_state)
    node.subscribe(topics.cmd_vel(robot), view.on_command)
    node.subscribe(topics.odometry(robot), view.on_odometry)
    node.subscribe(topics.true_pose(robot), view.on_true_pose)
    node.subscribe(topics.health_all(robot), view.on_health)
    return view, images


def layout_text() -> str:
    """The Foxglove layout shipped with the package (``deploy/foxglove-layout.json``)."""
    return importlib.resources.files("wmr_hil.deploy").joinpath(LAYOUT_FILE).read_text(encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil view", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument("--config", help="TOML config ([robot], [zenoh], [camera], [target], [start], [servo], [view])")
    parser.add_argument("--host", help="[view] host the Foxglove WebSocket listens on")
    parser.add_argument("--port", type=int, help="[view] port (0: any free one)")
    parser.add_argument(
        "--no-image",
        dest="image",
        action="store_false",
        default=None,
        help="a black canvas instead of the camera's frames ([view] image = false)",
    )
    parser.add_argument("--camera", default="cam0", help="camera name in the tracks and image keys")
    parser.add_argument("--duration", type=float, default=0.0, help="seconds to serve (0: until SIGINT/SIGTERM)")
    parser.add_argument("--layout-out", type=Path, help="write the Foxglove layout to this file and exit")
    args = parser.parse_args(argv)
    if args.layout_out is not None:
        with exits_with(2, log):
            try:
                args.layout_out.write_text(layout_text())
            except OSError as err:
                raise ConfigError(f"cannot write {args.layout_out}: {err.strerror}") from err
        return 0
    with exits_with(2, log):
        data = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot")
        zenoh_settings = section(ZenohSettings, data, "zenoh")
        settings = section(ViewSettings, data, "view", {"host": args.host, "port": args.port, "image": args.image})
        topics.image(robot.name, args.camera)  # the camera name checked before anything opens
        if args.duration < 0:
            raise ConfigError("--duration must not be negative")
        inputs = view_inputs(data)
        try:  # the server first: a port taken is bad input (exit 2), found before Zenoh opens
            fox = FoxgloveChannels(settings, robot.name)
        except RuntimeError as err:  # foxglove-sdk's FoxgloveError: "Failed to bind port: ..."
            raise ConfigError(f"[view] host, port: cannot serve on {settings.host}:{settings.port}: {err}") from err
    try:
        with exits_with(1, log), Node("view", robot.name, zenoh_settings) as node:
            view, images = build_view(node, fox, inputs, settings, args.camera)
            alive = node.session.liveliness().declare_subscriber(
                topics.alive_all(robot.name), view.on_alive, history=True
            )
            try:
                serve(node, view, images, args.duration)
            finally:
                alive.undeclare()
                images.close()
    finally:
        fox.close()
    return 0


def serve(node: Node, view: LiveView, images: ImageSubscription, duration: float) -> None:
    """The main loop: image subscription on demand (0.1 s), scene, paths and health (1 Hz), READY and watchdog."""
    port = view.fox.port
    log.info("Foxglove live view of %s on ws://%s:%d", node.robot, view.settings.host, port)
    watchdog = sdnotify.Watchdog.from_env()
    sdnotify.ready()
    end = time.monotonic() + duration if duration > 0 else math.inf
    last_tick, received_at_tick = -math.inf, 0
    while not node.stopping.wait(0.1) and time.monotonic() < end:
        images.apply()
        watchdog.kick()  # sends only when due (half of WatchdogSec)
        now = time.monotonic()
        if view.paths_due():
            view.log_paths()
        if now - last_tick >= 1.0:
            view.tick()
            received = view.received
            rate = (received - received_at_tick) / (now - last_tick) if math.isfinite(last_tick) else 0.0
            node.counters.received = received
            node.counters.rejected = view.rejects.total
            # its rate: the messages it reads a second (the layout plots it beside the loop's rates)
            node.publish_health(HealthLevel.OK if node.check_router() else HealthLevel.WARN, rate)
            last_tick, received_at_tick = now, received
    sdnotify.stopping()
