"""wmr-hil view: its conversions, its settings, its layout, and the process itself served to a
WebSocket client speaking the Foxglove WebSocket protocol while synthetic messages flow on loopback."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import free_tcp_port
from wmr_hil import topics
from wmr_hil.config import dump_toml
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.planar import q_from_pose
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import (
    Health,
    ImageMsg,
    Odometry,
    PointTracks,
    ServoState,
    TruePose,
    VelocityCommand,
)
from wmr_hil.nodes import view
from wmr_hil.transport import ZenohSettings, open_session

pytest.importorskip("foxglove", reason="foxglove-sdk is the view's extra: pip install 'wmr-hil[view]'")
websockets = pytest.importorskip("websockets", reason="the test's WebSocket client: pip install 'wmr-hil[view]'")

ROBOT = "wmr1"
#: What the client offers: foxglove-sdk 0.30 serves the protocol as "foxglove.sdk.v1" and refuses a
#: handshake offering only "foxglove.websocket.v1", the protocol's first name (measured here).
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
#: Liveness bound of the whole exchange (a loaded host), never a performance claim.
WAIT_S = 60.0
TARGET = [[2.0, -0.3, 0.2], [2.0, 0.3, 0.2], [2.0, 0.3, -0.2], [2.0, -0.3, -0.2]]


def test_estimated_pose_inverts_eq_18() -> None:
    """e_t = q = -R(theta) p (eq. 18); the servo sends e_t/x_i*: the view's pose is p again."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, y, theta = rng.uniform(-2, 0), rng.uniform(-1, 1), rng.uniform(-3, 3)
        x_star = rng.uniform(0.5, 3)
        q = q_from_pose(x, y, theta)
        state = ServoState(1, 1, 1, 1, 1, True, 4, 0, 0.0, theta, q[0] / x_star, q[1] / x_star, 1, 0, 0, 1, 1, 0)
        pose = view.estimated_pose(state, x_star)
        assert pose is not None and (pose.x, pose.y, pose.theta) == pytest.approx((x, y, theta), abs=1e-12)
    no_estimate = ServoState(1, 1, 1, 0, 0, False, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert view.estimated_pose(no_estimate, 1.0) is None


def test_true_errors_are_q_and_the_wrapped_heading() -> None:
    msg = TruePose(1, 1, -1.2, 0.3, 2 * math.pi + 0.1)
    q = q_from_pose(msg.x, msg.y, msg.theta)
    errors = view.true_errors(msg)
    assert (errors["e_tx"], errors["e_ty"]) == pytest.approx((q[0], q[1]))
    assert errors["e_t_norm"] == pytest.approx(math.hypot(q[0], q[1]))
    assert errors["e_o"] == pytest.approx(0.1)


def test_odometry_is_drawn_from_the_start_pose() -> None:
    start = Pose2D(-1.0, 0.5, math.pi / 2)
    # 1 m forward from a start facing +Y ends 1 m further along +Y
    pose = view.compose(start, Pose2D(1.0, 0.0, 0.1))
    assert (pose.x, pose.y, pose.theta) == pytest.approx((-1.0, 1.5, math.pi / 2 + 0.1))


def test_a_path_keeps_the_newest_poses_that_moved() -> None:
    trace = view.PathTrace(3)
    for k in range(10):
        trace.add(Pose2D(0.001 * (k % 2), 0.0, 0.0))  # 1 mm jitter: below PATH_STEP_M
    assert len(trace.poses) == 1
    for k in range(5):
        trace.add(Pose2D(0.1 * k, 0.0, 0.0))
    assert [p.x for p in trace.poses] == pytest.approx([0.2, 0.3, 0.4])


def test_a_paths_cached_encoding_equals_the_sdks() -> None:
    """PathTrace.encode joins each pose's field encoded once; byte for byte the SDK's PosesInFrame."""
    rng = np.random.default_rng(0)
    trace = view.PathTrace(50)
    trace.add(Pose2D(0.0, 0.0, 0.0))  # zeros: fields protobuf leaves out
    for _ in range(80):  # more than the trace keeps: the oldest go from both
        trace.add(Pose2D(*rng.uniform(-2, 2, 2), rng.uniform(-math.pi, math.pi)))
    for stamp in (0, 1, 1_797_933_546_664_357_227):
        assert trace.encode(stamp) == view.poses_in_frame(stamp, trace.poses).encode()


def test_annotations_show_detected_and_taught_points_and_the_error_between_them() -> None:
    """Field numbers of foxglove.ImageAnnotations (circles 1, points 2, texts 3), CircleAnnotation
    (position 2) and PointsAnnotation (points 3) as the SDK encodes them; Point2 x, y are doubles."""
    taught = ((0, 1, 2), np.array([[11.0, 21.0], [31.0, 41.0], [99.0, 99.0]]))
    detected = np.array([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    fields = _repeated(view.image_annotations(5, (0, 1, 7), detected, taught).encode())
    circles, lines, texts = fields[1], fields[2], fields[3]
    assert (len(circles), len(lines), len(texts)) == (6, 1, 3)  # 3 taught + 3 detected, one line list, 3 ids

    def xy(point: bytes) -> tuple[float, ...]:
        coords = _repeated(point)
        return tuple(struct.unpack("<d", coords[k][0])[0] if k in coords else 0.0 for k in (1, 2))

    # OpenCV's pixel centres are Foxglove's (u + 0.5, v + 0.5); taught first, then detected
    positions = [xy(_repeated(c)[2][0]) for c in circles]
    assert positions == [(u + 0.5, v + 0.5) for u, v in (*taught[1], *detected)]
    # the error only where an id is both taught and detected (0 and 1; 7 is not taught): 2 segments
    ends = [xy(p) for p in _repeated(lines[0])[3]]
    assert ends == [(11.5, 21.5), (10.5, 20.5), (31.5, 41.5), (30.5, 40.5)]


def test_the_image_throttle_keeps_the_cameras_cadence_and_starts_anew_when_times_go_back() -> None:
    """The camera thins its preview to 10 a second with half a period of slack (frames 67-99 ms apart
    at 30 frames/s); the view's image throttle with the same slack shows all of them, a plain one
    only about 6 a second (found in review). Stamps that go back (a replay started again) do not
    freeze it."""
    rng = np.random.default_rng(1)
    due, sent = 0.0, []
    for k in range(900):  # the camera's rule (nodes/camera.py) at 30 frames/s, 0.5 ms jitter
        t = k / 30 + float(rng.uniform(-0.0005, 0.0005))
        if t >= due:
            sent.append(t)
            due = max(due + 0.1, t + 0.05)
    span = sent[-1] - sent[0]
    slack = view.Throttle(10.0, slack=0.5)
    assert len([t for t in sent if slack.ready(t)]) == len(sent) and len(sent) / span <= 10.1
    plain = view.Throttle(10.0)
    assert len([t for t in sent if plain.ready(t)]) / span < 7.0
    again = view.Throttle(10.0, slack=0.5)
    assert again.ready(100.0) and not again.ready(100.01)
    assert again.ready(5.0) and not again.ready(5.01) and again.ready(5.1)


class _Sink:
    """A Foxglove channel stand-in: every logged message and its log time."""

    def __init__(self) -> None:
        self.logged: list[tuple[Any, int]] = []

    def has_sinks(self) -> bool:
        return True

    def log(self, msg: Any, log_time: int) -> None:
        self.logged.append((msg, log_time))


class _Sample:
    def __init__(self, payload: bytes) -> None:
        self.payload = type("P", (), {"to_bytes": lambda _self: payload})()
        self.key_expr = "wmr/wmr1/camera/cam0/x"


def test_each_preview_frame_goes_out_with_its_own_frames_annotations() -> None:
    """The camera thins its preview frames; the view annotates each with the tracks of that frame (its
    seq and stamp), not of whichever frame its throttle picked."""
    fox = type("Fox", (), {})()
    fox.annotations, fox.image = _Sink(), _Sink()
    taught = ((0, 1, 2), np.array([[100.0, 50.0], [120.0, 50.0], [120.0, 70.0]]))
    settings = view.ViewSettings(image_rate=100.0)
    live = view.LiveView(fox, settings, (160, 120), taught, np.zeros((3, 3)), {}, Pose2D(0.0, 0.0, 0.0))
    t0 = 1_700_000_000_000_000_000
    stamp = {seq: t0 + seq * 33_000_000 for seq in range(1, 13)}
    for seq in range(1, 13):  # 30 frames/s of tracks; every third one's image follows, as the camera sends them
        uv = taught[1] + seq
        live.on_tracks(_Sample(PointTracks(stamp[seq], seq, 0, (0, 1, 2), uv).encode()))
        if seq % 3 == 0:
            live.on_image(_Sample(ImageMsg(stamp[seq], seq, 0, 160, 120, bytes(160 * 120)).encode()))
    images = [t for _msg, t in fox.image.logged]
    annotated = [t for _msg, t in fox.annotations.logged]
    flowing = [stamp[seq] for seq in (6, 9, 12)]  # from the first image on, each image carries its own frame's
    assert images[-3:] == flowing and annotated[-3:] == flowing


def test_settings_refuse_a_host_beyond_loopback_unless_allowed() -> None:
    with pytest.raises(ConfigError, match=r"\[view\] host"):
        view.ViewSettings(host="0.0.0.0")
    assert view.ViewSettings(host="0.0.0.0", allow_remote=True).host == "0.0.0.0"
    for bad in ({"port": 70000}, {"image_rate": 0.0}, {"path_length": 1}, {"x_star": -1.0}):
        with pytest.raises(ConfigError, match=r"\[view\] " + next(iter(bad))):
            view.ViewSettings(**bad)


def test_the_layout_shows_the_views_channels(tmp_path: Path) -> None:
    """Every topic the shipped layout names is one the view serves, and the panels cover the image,
    its annotations, the 3D paths and scene, the plots of the errors and the command, and the health."""
    text = view.layout_text()
    layout = json.loads(text)
    served = {spec.topic for spec in view.CHANNELS.values()}
    named: set[str] = set()

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                if isinstance(key, str) and key.startswith("/"):
                    named.add(key)
                walk(value)
        elif isinstance(node, list):
            for item in node:
                walk(item)
        elif isinstance(node, str) and node.startswith("/"):
            named.add(node.split(".", 1)[0])

    walk(layout["configById"])
    assert named <= served, named - served
    # the 3D panel reads every FrameTransform it is sent, named or not
    assert served - named == {view.CHANNELS["tf"].topic}, "a channel no panel shows"
    assert set(layout["configById"]) >= {"Image!camera", "3D!world", "Plot!errors", "Plot!command"}
    out = tmp_path / "layout.json"
    done = subprocess.run(
        [sys.executable, "-m", "wmr_hil.cli", "view", "--layout-out", str(out)], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert out.read_text() == text


def test_the_robots_config_is_accepted_and_serves_on_loopback() -> None:
    """deploy/wmr-hil.toml (what wmr-hil-view.service reads) through the view's own checks: no [view]
    table, so loopback; no [target] on a real robot, so no x_i* and the taught points from the teach file."""
    from wmr_hil.config import load_toml, section

    data = load_toml(Path(__file__).resolve().parents[2] / "deploy" / "wmr-hil.toml")
    settings = section(view.ViewSettings, data, "view")
    assert (settings.host, settings.port, settings.allow_remote) == ("127.0.0.1", 8765, False)
    inputs = view.view_inputs(data)
    assert inputs.camera_size == (data["camera"]["width"], data["camera"]["height"]) and inputs.depths == {}


def test_bad_view_settings_exit_2_naming_the_key(tmp_path: Path) -> None:
    for table, says in (({"host": "0.0.0.0"}, "[view] host"), ({"portt": 1}, "[view] has unknown keys ['portt']")):
        config = tmp_path / "bad.toml"
        config.write_text(dump_toml({"view": table}))
        done = subprocess.run(
            [sys.executable, "-m", "wmr_hil.cli", "view", "--config", str(config)],
            capture_output=True,
            text=True,
            timeout=WAIT_S,
        )
        assert done.returncode == 2, done.stderr
        assert says in done.stderr and "Traceback" not in done.stderr


def test_a_port_taken_exits_2_before_zenoh_opens(tmp_path: Path) -> None:
    """No router runs here: the view gives up on the port at once instead of waiting for one."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        config = tmp_path / "view.toml"
        config.write_text(dump_toml({"view": {"port": taken.getsockname()[1]}}))
        done = subprocess.run(
            [sys.executable, "-m", "wmr_hil.cli", "view", "--config", str(config)],
            capture_output=True,
            text=True,
            timeout=WAIT_S,
        )
    assert done.returncode == 2, done.stderr
    assert "[view] host, port: cannot serve on 127.0.0.1" in done.stderr and "Traceback" not in done.stderr


async def _collect(port: int, want: set[str], deadline: float) -> tuple[str, dict[str, str], dict[str, bytes]]:
    """Subscribe to every advertised channel; the negotiated subprotocol, each topic's schema name and
    its first message's payload, until each topic of ``want`` has one or ``deadline``."""
    uri = f"ws://127.0.0.1:{port}"
    while True:  # the server starts a moment after the process does
        try:
            ws = await websockets.connect(uri, subprotocols=SUBPROTOCOLS, compression=None, proxy=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    schemas: dict[str, str] = {}
    by_subscription: dict[int, str] = {}
    first: dict[str, bytes] = {}
    async with ws:
        while set(first) < want and time.monotonic() < deadline:
            try:
                msg = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(msg, str):
                op = json.loads(msg)
                if op["op"] == "advertise":
                    subscriptions = []
                    for channel in op["channels"]:
                        schemas[channel["topic"]] = channel["schemaName"]
                        sub_id = len(by_subscription) + 1
                        by_subscription[sub_id] = channel["topic"]
                        subscriptions.append({"id": sub_id, "channelId": channel["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
                continue
            opcode, sub_id, _log_time = struct.unpack_from("<BIQ", msg)
            assert opcode == 1  # Message Data
            first.setdefault(by_subscription[sub_id], bytes(msg[13:]))
        return ws.subprotocol or "", schemas, first


class _Robot:
    """Synthetic messages on every topic the view reads, as the stack would send them (20 Hz),
    preview images only while somebody subscribes to them (as the camera does), and a camera that comes
    and goes."""

    def __init__(self, settings: ZenohSettings) -> None:
        self.settings = settings
        self.stop = threading.Event()
        self.image_subscribed: list[bool] = []
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        with open_session(self.settings) as s:
            image_pub = s.declare_publisher(topics.preview(ROBOT))
            seq, token = 0, None
            while not self.stop.wait(0.05):
                seq += 1
                now = time.time_ns()
                uv = np.array([[100.0 + seq % 5, 50.0], [120.0, 50.0], [120.0, 70.0]])
                s.put(topics.tracks(ROBOT), PointTracks(now, seq, 0, (0, 1, 2), uv).encode())
                watched = image_pub.matching_status.matching
                self.image_subscribed.append(watched)
                if watched:
                    image_pub.put(ImageMsg(now, seq, 0, 160, 120, bytes(160 * 120)).encode())
                x = -1.0 + 0.01 * seq
                q = q_from_pose(x, 0.1, 0.05)
                state = ServoState(
                    now, seq, now, 1, 1, True, 3, 0, 0.05 * seq, 0.05, q[0] / 2, q[1] / 2, 1, 0, 0, 1, 1, 0
                )
                s.put(topics.servo_state(ROBOT), state.encode())
                s.put(topics.cmd_vel(ROBOT), VelocityCommand(now, seq, 0.2, -0.1, now, seq).encode())
                s.put(topics.odometry(ROBOT), Odometry(now, seq, 0.01 * seq, 0.0, 0.0, 0.2, 0.0).encode())
                s.put(topics.true_pose(ROBOT), TruePose(now, seq, x, 0.1, 0.05).encode())
                s.put(topics.health(ROBOT, "servo"), Health(now, seq, 0, b"servo", seq, seq, 0, 0, 20.0).encode())
                if seq % 10 == 0:  # a camera that comes and goes: the view logs it on /log
                    if token is None:
                        token = s.liveliness().declare_token(topics.alive(ROBOT, "camera"))
                    else:
                        token.undeclare()
                        token = None
            if token is not None:
                token.undeclare()


def test_the_view_serves_every_channel_to_a_foxglove_client(tmp_path: Path, zenoh_router: ZenohSettings) -> None:
    port = free_tcp_port()
    config = tmp_path / "view.toml"
    config.write_text(
        dump_toml(
            {
                "robot": {"name": ROBOT},
                "zenoh": {"connect": list(zenoh_router.connect)},
                "camera": {"fx": 160.0, "fy": 160.0, "cx": 80.0, "cy": 60.0, "width": 160, "height": 120},
                "target": {"points": TARGET},
                "start": {"x": -1.0, "y": 0.1, "theta": 0.0},
                "view": {"port": port, "image_rate": 20.0, "path_rate": 5.0},
            }
        )
    )
    robot = _Robot(zenoh_router)
    proc = subprocess.Popen(
        [sys.executable, "-m", "wmr_hil.cli", "view", "--config", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    robot.thread.start()
    try:
        deadline = time.monotonic() + WAIT_S
        # before any client: the view does not subscribe to the images, so the camera would send none
        while len(robot.image_subscribed) < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert robot.image_subscribed and not any(robot.image_subscribed)
        want = {spec.topic for spec in view.CHANNELS.values()}
        subprotocol, schemas, first = asyncio.run(_collect(port, want, deadline))
        while_watched = list(robot.image_subscribed)
        # then every key put under wmr/wmr1/** for 2.5 s and until the view's health came (a subscriber that
        # makes the images flow too)
        keys_seen: set[str] = set()
        with open_session(zenoh_router) as watcher:
            watcher.declare_subscriber(topics.everything(ROBOT), lambda sample: keys_seen.add(str(sample.key_expr)))
            view_health = topics.health(ROBOT, "view")
            until = time.monotonic() + 2.5  # the view's health goes out each second: two of them at least
            while (time.monotonic() < until or view_health not in keys_seen) and time.monotonic() < deadline:
                time.sleep(0.1)
    finally:
        robot.stop.set()
        robot.thread.join(10)
        proc.terminate()
        out, _ = proc.communicate(timeout=WAIT_S)
    assert subprotocol in SUBPROTOCOLS
    assert {name: schemas.get(spec.topic) for name, spec in view.CHANNELS.items()} == {
        name: spec.schema for name, spec in view.CHANNELS.items()
    }, out
    assert set(first) == want, f"no message on {sorted(want - set(first))}\n{out}"
    assert any(while_watched), "the camera's images were never subscribed to while a client watched"
    assert proc.returncode == 0, out
    # the view puts nothing on the robot's topics but its own health: it is never in the control path
    ours = {
        topics.tracks(ROBOT),
        topics.preview(ROBOT),
        topics.servo_state(ROBOT),
        topics.cmd_vel(ROBOT),
        topics.odometry(ROBOT),
        topics.true_pose(ROBOT),
        topics.health(ROBOT, "servo"),
    }
    assert keys_seen - ours == {topics.health(ROBOT, "view")}
    servo = json.loads(first["/servo/state"])
    assert servo["mode"] == "RUNNING" and servo["e_tx"] == pytest.approx(servo["e_tx"])
    command = json.loads(first["/servo/cmd_vel"])
    assert (command["v_c"], command["w_c"]) == (0.2, -0.1)
    health = json.loads(first["/health"])
    assert "servo" in health["processes"]
    image = _protobuf_fields(first["/camera/image"])
    width, height = (int.from_bytes(image[k], "little") for k in (2, 3))  # fixed32 fields
    assert (width, height, image[4], image[6]) == (160, 120, b"mono8", bytes(160 * 120))


def _protobuf_fields(payload: bytes) -> dict[int, int | bytes]:
    """The top-level fields of a protobuf message by number, the last of a repeated one (see _repeated)."""
    return {number: values[-1] for number, values in _repeated(payload).items()}


def _repeated(payload: bytes) -> dict[int, list[int | bytes]]:
    """Every top-level field of a protobuf message, by number, in order: varints as ints, fixed32,
    fixed64 and length-delimited ones as bytes. Enough to read Foxglove's messages without protobuf."""
    fields: dict[int, list[int | bytes]] = {}
    i = 0

    def varint() -> int:
        nonlocal i
        value = shift = 0
        while True:
            byte = payload[i]
            i += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                return value

    while i < len(payload):
        key = varint()
        number, wire = key >> 3, key & 7
        value: int | bytes
        if wire == 0:
            value = varint()
        elif wire in (1, 5):  # fixed64 (doubles), fixed32 (RawImage's width, height, step)
            size = 8 if wire == 1 else 4
            value = payload[i : i + size]
            i += size
        elif wire == 2:
            n = varint()
            value = payload[i : i + n]
            i += n
        else:
            raise AssertionError(f"field {number}: wire type {wire} not expected")
        fields.setdefault(number, []).append(value)
    return fields


@pytest.mark.slow
def test_demo_with_the_view_converges_and_serves_every_channel(tmp_path: Path) -> None:
    """``wmr-hil demo --view``: the whole simulated stack with the view beside it; a client sees every
    channel (the simulated camera's images included) and the robot still converges."""
    from wmr_hil.nodes.demo import demo_scenario_dict

    port = free_tcp_port()
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(dump_toml({**demo_scenario_dict(), "view": {"port": port}}))
    args = ["demo", "--view", "--scenario", str(scenario), "--json", "--run-dir", str(tmp_path / "run")]
    demo = subprocess.Popen(
        [sys.executable, "-m", "wmr_hil.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        want = {spec.topic for spec in view.CHANNELS.values()}
        _, schemas, first = asyncio.run(_collect(port, want, time.monotonic() + 2 * WAIT_S))
        out, err = demo.communicate(timeout=3 * WAIT_S)
    finally:
        if demo.poll() is None:
            demo.terminate()
            demo.communicate(timeout=WAIT_S)
    view_log = (tmp_path / "run" / "logs" / "view.log").read_text()
    assert set(first) == want, f"no message on {sorted(want - set(first))}\n{view_log}"
    assert all(schemas[spec.topic] == spec.schema for spec in view.CHANNELS.values())
    summary = json.loads(out.strip().splitlines()[-1])
    assert demo.returncode == 0 and summary["converged"], err[-3000:]
    assert "view" in summary["health"], summary["health"].keys()
    image = _protobuf_fields(first["/camera/image"])
    width, height = (int.from_bytes(image[k], "little") for k in (2, 3))
    assert (width, height, image[4], len(image[6])) == (640, 480, b"mono8", 640 * 480)
