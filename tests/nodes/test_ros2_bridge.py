"""ROS 2 interop without ROS: the codec against rosbags and rmw_zenoh's design document, the
arbitration's rules, and the bridge with a plain zenoh-python session acting as the ROS 2 side."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from wmr_hil import ros2, topics
from wmr_hil.command_gate import sample_sender
from wmr_hil.errors import ConfigError, MessageError
from wmr_hil.messages import Odometry, ServoState, VelocityCommand
from wmr_hil.nodes import ros2_bridge
from wmr_hil.nodes.ros2_bridge import Bridge, Ros2Settings
from wmr_hil.ros2_arbitration import Arbiter, ArbitrationSettings, Decision, Driver
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, open_session

rosbags_typesys = pytest.importorskip("rosbags.typesys", reason="rosbags holds the hand-written CDR to its bytes")
Stores, get_typestore = rosbags_typesys.Stores, rosbags_typesys.get_typestore

#: The distributions whose rmw_zenoh has the 33-byte attachment: Jazzy (>= 0.2.4), Kilted, Rolling
#: (rosbags' newest store stands for Rolling).
STORES = (Stores.ROS2_JAZZY, Stores.ROS2_KILTED, Stores.LATEST)


@pytest.fixture(scope="module")
def store() -> Any:
    return get_typestore(Stores.ROS2_JAZZY)


# --- rmw_zenoh's design document (docs/design.md, "Topic and Service name mapping", "Graph Cache") ----

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def test_topic_keys_are_the_design_documents_examples() -> None:
    assert ros2.topic_key(0, "/chatter", "std_msgs/msg/String") == (
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    )
    assert ros2.topic_key(0, ros2.fully_qualified("/robot1", "chatter"), "std_msgs/msg/String") == (
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    )
    assert ros2.fully_qualified("", "odom") == "/odom" and ros2.fully_qualified("/ns", "/abs") == "/abs"


def test_liveliness_tokens_are_the_design_documents_examples() -> None:
    assert (
        ros2.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "", "listener")
        == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    )
    sub = ros2.entity_token(
        2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, ros2.SUBSCRIPTION, "", "listener", "/chatter",
        "std_msgs/msg/String", ros2.qos_keyexpr(10),
    )  # fmt: skip
    assert sub == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING_HASH}/::,10:,:,:,,"
    )
    pub = ros2.entity_token(
        2, "8b20917502ee955ac4476e0266340d5c", 0, 10, ros2.PUBLISHER, "", "talker", "/chatter",
        "std_msgs/msg/String", ros2.qos_keyexpr(7),
    )  # fmt: skip
    assert pub == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING_HASH}/::,7:,:,:,,"
    )
    assert ros2.mangle("/wmr1/odom") == "%wmr1%odom" and ros2.mangle("") == "%"


@pytest.mark.parametrize("which", STORES, ids=lambda s: s.name)
def test_type_hashes_are_rosbags_rihs01(which: Any) -> None:
    typestore = get_typestore(which)
    for ros_type, expected in ros2.TYPE_HASHES.items():
        assert typestore.hash_rihs01(ros_type) == expected, ros_type


def test_the_attachment_is_33_bytes_little_endian() -> None:
    gid = bytes(range(16))
    data = ros2.Attachment(7, 1_700_000_000_123_456_789, gid).encode()
    assert len(data) == 33
    assert data[:8] == (7).to_bytes(8, "little") and data[16] == 16 and data[17:] == gid
    assert ros2.Attachment.decode(data) == (7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(MessageError):
        ros2.Attachment.decode(data[:-1])
    with pytest.raises(MessageError):
        ros2.Attachment.decode(data[:16] + b"\x08" + data[17:])


# --- CDR, byte-equal to rosbags ------------------------------------------------------------------------


def _vector3(store: Any, x: float, y: float, z: float) -> Any:
    return store.types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


@pytest.mark.parametrize("values", [(0.0,) * 6, (0.3, 0, 0, 0, 0, -1.2), (1e-300, -2.5, 3, 4, 5, 6e300)])
def test_twist_is_byte_equal_to_rosbags_both_ways(store: Any, values: tuple[float, ...]) -> None:
    msg = store.types["geometry_msgs/msg/Twist"](
        linear=_vector3(store, *values[:3]), angular=_vector3(store, *values[3:])
    )
    theirs = bytes(store.serialize_cdr(msg, "geometry_msgs/msg/Twist"))
    assert ros2.Twist(*values).encode() == theirs and len(theirs) == 52
    assert ros2.Twist.decode(theirs) == values


def test_a_twist_that_is_not_a_little_endian_finite_cdr_twist_is_refused() -> None:
    good = ros2.Twist(0.1).encode()
    for bad in (good[:-1], good + b"\0", b"\x00\x00\x00\x00" + good[4:], ros2.Twist(math.nan).encode()):
        with pytest.raises(MessageError):
            ros2.Twist.decode(bad)


def test_odometry_is_byte_equal_to_rosbags(store: Any) -> None:
    t = store.types
    theta = 0.7
    msg = t["nav_msgs/msg/Odometry"](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=12, nanosec=345), frame_id="odom"),
        child_frame_id="base_link",
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=1.0, y=-2.0, z=0.0),
                orientation=t["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2)
                ),
            ),
            covariance=np.zeros(36),
        ),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=_vector3(store, 0.5, 0, 0), angular=_vector3(store, 0, 0, 0.2)),
            covariance=np.zeros(36),
        ),
    )
    ours = ros2.odometry_cdr(12_000_000_345, "odom", "base_link", 1.0, -2.0, theta, 0.5, 0.2)
    assert ours == bytes(store.serialize_cdr(msg, "nav_msgs/msg/Odometry"))


def test_diagnostic_status_is_byte_equal_to_rosbags(store: Any) -> None:
    t = store.types
    kv = t["diagnostic_msgs/msg/KeyValue"]
    values = {"e_tx": "0.125", "n_points": "4", "": ""}
    msg = t["diagnostic_msgs/msg/DiagnosticStatus"](
        level=1,
        name="wmr1/servo",
        message="LOST",
        hardware_id="wmr1",
        values=[kv(key=k, value=v) for k, v in values.items()],
    )
    ours = ros2.diagnostic_status_cdr(1, "wmr1/servo", "LOST", "wmr1", values)
    assert ours == bytes(store.serialize_cdr(msg, "diagnostic_msgs/msg/DiagnosticStatus"))


# --- arbitration ---------------------------------------------------------------------------------------

ARB = ArbitrationSettings(teleop_timeout=0.5, v_max=0.5, w_max=1.0)


def test_teleop_is_forwarded_whatever_the_servo_does_the_driver_arbitrates() -> None:
    arb = Arbiter(ARB)
    assert arb.on_teleop(ros2.Twist(0.2, 0, 0, 0, 0, 0.1), now=0.0) == Decision(0.2, 0.1, Driver.TELEOP)
    assert arb.driver(0.2) is Driver.TELEOP
    assert arb.driver(0.5) is Driver.NOBODY  # teleop_timeout after its Twist
    assert not arb.refused


def test_a_stop_wins_over_teleop_until_run() -> None:
    arb = Arbiter(ARB)
    arb.on_teleop(ros2.Twist(0.2, 0, 0, 0, 0, 0), now=0.0)
    assert arb.on_mode("stop", now=0.1) == Decision(0.0, 0.0, Driver.STOP)
    assert arb.on_teleop(ros2.Twist(0.2, 0, 0, 0, 0, 0), now=0.2) is None and arb.refused["stopped"] == 1
    assert arb.tick(now=0.3) == Decision(0.0, 0.0, Driver.STOP)  # zero at every tick while stopped
    assert arb.driver(0.4) is Driver.STOP
    assert arb.on_mode("run", now=1.0) is None and arb.driver(1.0) is Driver.NOBODY
    assert arb.tick(now=1.0) is None  # the teleop command held before the stop is not resumed
    assert arb.on_mode("fly", now=1.0) is None and arb.refused["unknown mode 'fly'"] == 1


def test_teleop_is_held_until_its_timeout_then_zero_once() -> None:
    """Changed with issue 19 item 2: the last Twist's command is sent again at every tick until the
    timeout (a keyboard's Twists come slower than the driver's cmd_timeout allows), then one zero."""
    arb = Arbiter(ARB)
    held = arb.on_teleop(ros2.Twist(0.3, 0, 0, 0, 0, 0), now=0.0)
    assert arb.tick(now=0.2) == held == Decision(0.3, 0.0, Driver.TELEOP)
    assert arb.tick(now=0.4) == held
    assert arb.tick(now=0.5) == Decision(0.0, 0.0, Driver.NOBODY)
    assert arb.tick(now=0.6) is None and arb.driver(0.6) is Driver.NOBODY
    newer = arb.on_teleop(ros2.Twist(-0.1, 0, 0, 0, 0, 0.2), now=1.0)  # a new Twist replaces the held one
    assert arb.tick(now=1.3) == newer


def test_a_lost_router_drops_the_held_teleop_command() -> None:
    """A stop Twist put while the router is lost never comes: what the bridge holds from before is not
    sent again when the router is back (found in review); teleop drives again by a new Twist."""
    arb = Arbiter(ARB)
    arb.on_teleop(ros2.Twist(0.3, 0, 0, 0, 0, 0), now=0.0)
    arb.forget_teleop()  # the bridge's loop, on Node.router_lost
    assert arb.tick(now=0.2) is None and arb.driver(0.2) is Driver.NOBODY
    again = arb.on_teleop(ros2.Twist(0.1, 0, 0, 0, 0, 0), now=0.3)
    assert arb.tick(now=0.4) == again


@pytest.mark.parametrize(
    ("linear", "angular", "reason"),
    [
        ((math.nan, 0, 0), (0, 0, 0), "not finite"),
        ((0, 0, 0), (0, 0, math.inf), "not finite"),
        ((0.1, 0.2, 0), (0, 0, 0), "not planar (linear y/z or angular x/y set)"),
        ((0, 0, 0), (0.1, 0, 0), "not planar (linear y/z or angular x/y set)"),
        ((25.0, 0, 0), (0, 0, 0), "beyond the wire's range"),
    ],
)
def test_an_invalid_twist_is_refused_and_counted(linear: Any, angular: Any, reason: str) -> None:
    arb = Arbiter(ARB)
    assert arb.on_teleop(ros2.Twist(*linear, *angular), now=0.0) is None
    assert arb.refused == {reason: 1} and arb.driver(0.0) is Driver.NOBODY


def test_teleop_is_saturated_by_the_one_policy_keeping_the_curvature() -> None:
    arb = Arbiter(ARB)
    d = arb.on_teleop(ros2.Twist(2.0, 0, 0, 0, 0, 1.0), now=0.0)
    assert d is not None and d.v_c == pytest.approx(0.5) and d.w_c == pytest.approx(0.25)


def test_settings_are_checked() -> None:
    with pytest.raises(ConfigError):
        ArbitrationSettings(teleop_timeout=0.0)
    with pytest.raises(ConfigError):
        Ros2Settings(teleop_topic="odom")
    with pytest.raises(ConfigError):
        Ros2Settings(domain_id=300)


# --- the bridge, with a plain Zenoh session as the ROS 2 side ------------------------------------------


def _wait(condition: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


class Collector:
    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self.senders: list[str | None] = []  # the source info's session, as the driver's gate reads it
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), attachment))
            self.senders.append(sample_sender(sample))


@pytest.fixture
def bridge(zenoh_router: ZenohSettings) -> Iterator[Bridge]:
    settings = Ros2Settings(teleop_timeout=0.1)
    with Node(ros2_bridge.PROCESS, "wmr1", zenoh_router, handle_signals=False) as node:
        b = Bridge(node, settings, Arbiter(ArbitrationSettings(0.1, 0.5, 1.0)))
        try:
            yield b
        finally:
            b.close()


def _put_when_matched(session: zenoh.Session, key: str, payload: bytes, attachment: bytes | None = None) -> None:
    pub = session.declare_publisher(key)
    assert _wait(lambda: pub.matching_status.matching), f"nobody subscribes to {key}"
    pub.put(payload, attachment=attachment)
    pub.undeclare()


def test_the_ros_side_finds_the_bridge_and_reads_odometry(
    bridge: Bridge, zenoh_router: ZenohSettings, store: Any
) -> None:
    odom_key = "0/odom/nav_msgs::msg::dds_::Odometry_/" + ros2.TYPE_HASHES["nav_msgs/msg/Odometry"]
    with open_session(zenoh_router) as ros:
        tokens = [str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok]
        sid = bridge.session_id
        assert f"@ros2_lv/0/{sid}/0/0/NN/%/%/wmr_hil_bridge" in tokens
        assert (
            f"@ros2_lv/0/{sid}/0/1/MP/%/%/wmr_hil_bridge/%odom/nav_msgs::msg::dds_::Odometry_/"
            f"{ros2.TYPE_HASHES['nav_msgs/msg/Odometry']}/::,10:,:,:,,"
        ) in tokens
        assert any("/MS/%/%/wmr_hil_bridge/%cmd_vel/geometry_msgs::msg::dds_::Twist_/" in t for t in tokens)
        got = Collector()
        ros.declare_subscriber(odom_key, got)
        _put_when_matched(ros, topics.odometry("wmr1"), Odometry(1_000_000_123, 1, 1.5, -0.5, 0.3, 0.2, -0.1).encode())
        assert _wait(lambda: len(got.samples) == 1)
    _key, payload, attachment = got.samples[0]
    assert attachment is not None and ros2.Attachment.decode(attachment).sequence == 1
    msg = store.deserialize_cdr(payload, "nav_msgs/msg/Odometry")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1, 123, "odom")
    assert (msg.pose.pose.position.x, msg.pose.pose.position.y) == (1.5, -0.5)
    assert 2 * math.atan2(msg.pose.pose.orientation.z, msg.pose.pose.orientation.w) == pytest.approx(0.3)
    assert (msg.twist.twist.linear.x, msg.twist.twist.angular.z) == (0.2, -0.1)


def _servo_state(seq: int) -> bytes:
    now = time.time_ns()
    return ServoState(now, seq, now, 1, 0, True, 4, 0, 0.1, 0.0, -0.5, 0.1, 1, 0, 0, 1, 1, 0).encode()


def test_teleop_reaches_the_driver_topic_validated_and_arbitrated(
    bridge: Bridge, zenoh_router: ZenohSettings, store: Any
) -> None:
    teleop_key = "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/" + ros2.TYPE_HASHES["geometry_msgs/msg/Twist"]
    sent_key = "0/wmr_hil/cmd_vel/geometry_msgs::msg::dds_::Twist_/" + ros2.TYPE_HASHES["geometry_msgs/msg/Twist"]
    attachment = ros2.Attachment(1, time.time_ns(), b"\x01" * 16).encode()
    twist = store.types["geometry_msgs/msg/Twist"](
        linear=_vector3(store, 2.0, 0, 0), angular=_vector3(store, 0, 0, 1.0)
    )  # beyond v_max 0.5: scaled to (0.5, 0.25)
    with open_session(zenoh_router) as ros:
        commands, echoed = Collector(), Collector()
        ros.declare_subscriber(topics.cmd_vel("wmr1"), commands)
        ros.declare_subscriber(sent_key, echoed)
        _put_when_matched(ros, teleop_key, bytes(store.serialize_cdr(twist, "geometry_msgs/msg/Twist")), attachment)
        assert _wait(lambda: len(commands.samples) == 1)
        cmd = VelocityCommand.decode(commands.samples[0][1])
        assert (cmd.v_c, cmd.w_c) == pytest.approx((0.5, 0.25))
        assert _wait(lambda: len(echoed.samples) == 1)  # the command as sent, back on the ROS side
        echo = store.deserialize_cdr(echoed.samples[0][1], "geometry_msgs/msg/Twist")
        assert (echo.linear.x, echo.angular.z) == pytest.approx((0.5, 0.25))
        # teleop quiet for teleop_timeout: one zero command
        time.sleep(0.15)
        bridge.tick()
        assert _wait(lambda: len(commands.samples) == 2)
        assert VelocityCommand.decode(commands.samples[1][1]).v_c == 0.0

        # the bridge holds the teleop role: its token, and each command's source info names its session
        roles = [str(r.ok.key_expr) for r in ros.liveliness().get("wmr/wmr1/role/**", timeout=2.0) if r.ok]
        assert roles == [f"wmr/wmr1/role/teleop/{bridge.session_id}"]
        assert commands.senders == [bridge.session_id] * 2
        # an invalid CDR Twist: rejected before the arbiter
        ros.put(teleop_key, b"\x00\x01\x00\x00" + b"\x00" * 10)
        assert _wait(lambda: bridge.node.counters.rejected == 1)
        # a station's stop: a zero command at once, teleop refused
        _put_when_matched(ros, topics.control("wmr1", "mode"), b"stop")
        assert _wait(lambda: len(commands.samples) == 3)
        ros.put(teleop_key, ros2.Twist(0.1).encode(), attachment=attachment)
        assert _wait(lambda: bridge.arbiter.refused["stopped"] == 1)
    assert all(VelocityCommand.decode(p).v_c == 0.0 for _, p, _ in commands.samples[1:])


def test_the_servo_state_is_a_diagnostic_status(bridge: Bridge, zenoh_router: ZenohSettings, store: Any) -> None:
    key = (
        "0/wmr_hil/servo_state/diagnostic_msgs::msg::dds_::DiagnosticStatus_/"
        + ros2.TYPE_HASHES["diagnostic_msgs/msg/DiagnosticStatus"]
    )
    with open_session(zenoh_router) as ros:
        got = Collector()
        ros.declare_subscriber(key, got)
        _put_when_matched(ros, topics.servo_state("wmr1"), _servo_state(5))
        assert _wait(lambda: len(got.samples) == 1)
    msg = store.deserialize_cdr(got.samples[0][1], "diagnostic_msgs/msg/DiagnosticStatus")
    values = {kv.key: kv.value for kv in msg.values}
    assert (msg.level, msg.name, msg.message) == (0, "wmr1/servo", "RUNNING")
    assert float(values["e_tx"]) == -0.5 and values["n_points"] == "4"


def test_the_verb_refuses_a_bad_ros2_table(tmp_path: Any) -> None:
    config = tmp_path / "bad.toml"
    config.write_text('[ros2]\nteleop_topic = "odom"\n')
    with pytest.raises(SystemExit) as exit_:
        ros2_bridge.main(["--config", str(config)])
    assert exit_.value.code == 2
    assert json.dumps(Ros2Settings().__dict__)  # plain values: the settings print as config keys


def test_the_verb_runs_and_stops_on_sigterm(tmp_path: Any, zenoh_router: ZenohSettings) -> None:
    import signal
    import subprocess
    import sys

    from wmr_hil.config import dump_toml

    config = tmp_path / "robot.toml"
    config.write_text(
        dump_toml(
            {
                "robot": {"name": "wmr7"},
                "zenoh": {"connect": list(zenoh_router.connect)},
                "ros2": {"domain_id": 3, "namespace": "/wmr7"},
                "base": {"v_max": 0.4},
            }
        )
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "wmr_hil.cli", "ros2-bridge", "--config", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with open_session(zenoh_router) as ros:

            def tokens() -> list[str]:
                return [str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/3/**", timeout=1.0) if r.ok]

            assert _wait(lambda: any(t.endswith("/NN/%/%wmr7/wmr_hil_bridge") for t in tokens()), timeout=20)
            # each entity's token is declared after the node's: seen within a liveness bound, not at once
            odom = "/MP/%/%wmr7/wmr_hil_bridge/%wmr7%odom/nav_msgs::msg::dds_::Odometry_/"
            assert _wait(lambda: any(odom in t for t in tokens()), timeout=20)
            commands = Collector()
            ros.declare_subscriber(topics.cmd_vel("wmr7"), commands)
            key = ros2.topic_key(3, "/wmr7/cmd_vel", "geometry_msgs/msg/Twist")
            _put_when_matched(ros, key, ros2.Twist(1.0).encode())
            assert _wait(lambda: len(commands.samples) >= 1)
            assert VelocityCommand.decode(commands.samples[0][1]).v_c == pytest.approx(0.4)  # [base] v_max
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err


def test_the_ros_side_is_told_who_drives_and_why_teleop_is_refused(zenoh_router: ZenohSettings, store: Any) -> None:
    """diagnostic_msgs/msg/DiagnosticStatus on wmr_hil/teleop_state, byte-equal to rosbags' own: teleop
    drives the idle robot; the servo servoing refuses it (WARN, the reason); a station's stop beats both."""
    from wmr_hil.command_gate import ServoRole

    state_key = (
        "0/wmr_hil/teleop_state/diagnostic_msgs::msg::dds_::DiagnosticStatus_/"
        + ros2.TYPE_HASHES["diagnostic_msgs/msg/DiagnosticStatus"]
    )
    teleop_key = "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/" + ros2.TYPE_HASHES["geometry_msgs/msg/Twist"]
    attachment = ros2.Attachment(1, time.time_ns(), b"\x01" * 16).encode()
    kind = "diagnostic_msgs/msg/DiagnosticStatus"

    def told() -> list[Any]:
        messages = [store.deserialize_cdr(p, kind) for _, p, _ in got.samples]
        for (_, payload, _), msg in zip(got.samples, messages, strict=True):
            assert bytes(store.serialize_cdr(msg, kind)) == payload  # CDR held byte-equal to rosbags
        return messages

    def last() -> tuple[int, str, dict[str, str]]:
        msg = told()[-1]
        return msg.level, msg.message, {kv.key: kv.value for kv in msg.values}

    with Node(ros2_bridge.PROCESS, "wmr1", zenoh_router, handle_signals=False) as node:
        bridge = Bridge(node, Ros2Settings(), Arbiter(ArbitrationSettings(5.0, 0.5, 1.0)))
        try:
            with open_session(zenoh_router) as ros, open_session(zenoh_router) as servo:
                got = Collector()
                ros.declare_subscriber(state_key, got)
                servo_pub = servo.declare_publisher(topics.cmd_vel("wmr1"))
                role = ServoRole(servo, "wmr1", servo_pub)
                assert _wait(lambda: bridge.gate.holder == role.sender), "the bridge sees the servo's role"
                _put_when_matched(ros, teleop_key, ros2.Twist(0.2).encode(), attachment)
                assert _wait(lambda: bool(got.samples) and last()[2]["driver"] == "teleop")
                assert last()[:2] == (ros2.DIAG_OK, "teleop drives") and last()[2]["refused"] == ""

                for seq in range(1, 4):  # the servo servoing (no idle mark): teleop's re-sends refused
                    now = time.time_ns()
                    cmd = VelocityCommand(now, seq, 0.05, 0.0, now, seq)
                    servo_pub.put(cmd.encode(), source_info=role.source_info(seq))
                    time.sleep(0.02)
                assert _wait(lambda: last()[2]["driver"] == "servo")
                bridge.tick()
                assert _wait(lambda: last()[2]["refused"] == "the servo is servoing")
                level, message, values = last()
                assert level == ros2.DIAG_WARN and message == "servo drives; teleop refused: the servo is servoing"
                assert int(values["teleop_refused"]) >= 1 and bridge.refused_by_servo >= 1

                _put_when_matched(ros, topics.control("wmr1", "mode"), b"stop")
                assert _wait(lambda: last()[2]["driver"] == "stop")
                assert last()[:2] == (ros2.DIAG_WARN, "stop drives; teleop refused: stopped by a station's stop")
                role.close()
        finally:
            bridge.close()
    names = [m.name for m in told()]
    assert set(names) == {"wmr1/teleop"} and [m.hardware_id for m in told()][-1] == "wmr1"


def test_the_bridge_refuses_a_ros2_table_the_router_s_policy_does_not_grant(tmp_path: Any) -> None:
    config = tmp_path / "robot.toml"
    zenoh = (
        '[zenoh]\nrouter_listen = ["tls/192.168.1.20:7448"]\ntls_root_ca = "ca.pem"\n'
        'tls_certificate = "r.pem"\ntls_private_key = "r.key"\n'
    )
    config.write_text(zenoh + "[ros2]\ndomain_id = 3\n")
    with pytest.raises(SystemExit) as exit_:
        ros2_bridge.main(["--config", str(config)])
    assert exit_.value.code == 2
    ros2_bridge.check_router_policy(Ros2Settings(), ZenohSettings())  # loopback only: no policy to agree with
    router = ZenohSettings(
        router_listen=("tls/192.168.1.20:7448",), tls_root_ca="a", tls_certificate="b", tls_private_key="c",
        ros2_domain_id=3, ros2_teleop_topic="/robot1/cmd_vel",
    )  # fmt: skip
    ros2_bridge.check_router_policy(Ros2Settings(domain_id=3, namespace="robot1"), router)
    with pytest.raises(ConfigError, match="ros2_teleop_topic"):
        ros2_bridge.check_router_policy(Ros2Settings(domain_id=3), router)
    with pytest.raises(ConfigError, match="ros2_teleop_topic"):
        ZenohSettings(ros2_teleop_topic="cmd_vel")
    with pytest.raises(ConfigError, match="ros2_domain_id"):
        ZenohSettings(ros2_domain_id=233)
