"""``wmr-hil ros2-bridge``: the robot as a ROS 2 node over rmw_zenoh, without ROS installed.

    wmr-hil ros2-bridge --config deploy/wmr-hil.toml [--robot wmr1] [--domain-id 0]

Publishes, in the ROS graph of domain [ros2] ``domain_id`` (``wmr_hil.ros2``: rmw_zenoh's keys,
liveliness tokens, attachments and CDR):

- nav_msgs/msg/Odometry on ``odom_topic`` ("odom"), from the motor driver's odometry;
- geometry_msgs/msg/Twist on ``commands_topic`` ("wmr_hil/cmd_vel"): every command sent to the
  driver, the servo's and teleop's alike, as sent;
- diagnostic_msgs/msg/DiagnosticStatus on ``servo_state_topic`` ("wmr_hil/servo_state"): the
  servo's mode as the message, its errors, normal and depth ratios as key/value pairs;
- diagnostic_msgs/msg/DiagnosticStatus on ``teleop_state_topic`` ("wmr_hil/teleop_state"): who
  drives now (``driver``: stop, servo, teleop, nobody) and why teleop is refused (``refused``: the
  servo is servoing, a station's stop, a Twist out of range), WARN while it is; sent when either
  changes and every second. The driver decides (wmr_hil/command_gate.py); the bridge tells what
  the same rule says of the same commands: it runs a ``CommandGate`` of its own on the servo's
  commands it sees on the command topic (the servo-role holder by its token, active or idle by
  ``IDLE_MARK``) and on each command it sends (``teleop_status``);

and accepts geometry_msgs/msg/Twist on ``teleop_topic`` ("cmd_vel", where teleop_twist_keyboard and
Nav2's controller publish). Its session holds the **teleop role** (``command_gate.TeleopRole``) and
puts teleop's commands on the driver's own command topic as VelocityCommand, each stamped with its
source info and seq, so the driver checks them as it checks the servo's (sender, freshness,
sequence) and arbitrates (wmr_hil/command_gate.py): a station's stop beats everything, the servo
while it is servoing next, teleop when the servo is idle or not running. The bridge validates and
saturates each Twist, sends teleop's last command again at ``rate_hz`` until ``teleop_timeout``
after it, then one zero (``wmr_hil.ros2_arbitration``).

Why a process of its own rather than an option of the servo or the driver: the control path stays
free of CDR and ROS traffic (a busy Python thread in a process costs its other threads milliseconds
of GIL, docs: shared/notes/zenoh.md), a ROS-side flood or a bug here cannot stop the servo or the
driver (the driver's watchdog stops the robot if this process dies while teleop drives), and the
servo's commands do not pass through it: a bridge that hangs costs teleop, never the servo. The
arbitration itself is the driver's, the one process that sees every command and touches the
motors; a bridge that forwarded the servo's commands would put this process on the servo's path.
ROS 2 nodes using rmw_zenoh connect to the robot's router (rmw_zenohd's
default, tcp/localhost:7447, is ``wmr-hil router``'s), so no second router is needed.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import zenoh

from wmr_hil import ros2, sdnotify, topics
from wmr_hil.command_gate import (
    SERVO_ROLE,
    TELEOP_ROLE,
    CommandGate,
    RoleWatcher,
    TeleopRole,
    Verdict,
    sample_idle,
    sample_sender,
)
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.drivers.base_driver import base_settings
from wmr_hil.errors import ConfigError, MessageError
from wmr_hil.messages import (
    HealthLevel,
    Odometry,
    RejectCounter,
    ServoModeCode,
    ServoState,
    VelocityCommand,
)
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.ros2_arbitration import Arbiter, ArbitrationSettings, Decision, Driver
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, payload_bytes

log = logging.getLogger("wmr_hil.ros2_bridge")
PROCESS = "ros2-bridge"


@dataclass(frozen=True)
class Ros2Settings:
    """[ros2]: the ROS 2 side of the robot (topics relative to ``namespace``; s, Hz)."""

    domain_id: int = 0
    namespace: str = ""
    node: str = "wmr_hil_bridge"
    odom_topic: str = "odom"
    commands_topic: str = "wmr_hil/cmd_vel"
    teleop_topic: str = "cmd_vel"
    servo_state_topic: str = "wmr_hil/servo_state"
    teleop_state_topic: str = "wmr_hil/teleop_state"
    frame_id: str = "odom"
    child_frame_id: str = "base_link"
    teleop_timeout: float = 0.5
    rate_hz: float = 20.0

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise ConfigError(f"[ros2] domain_id must be within 0..232, got {self.domain_id}")
        if not 1.0 <= self.rate_hz <= 200.0:
            raise ConfigError(f"[ros2] rate_hz must be within 1..200, got {self.rate_hz}")
        keys = ("odom_topic", "commands_topic", "teleop_topic", "servo_state_topic", "teleop_state_topic")
        names = {k: getattr(self, k) for k in keys}
        for key, name in names.items():
            if not name or any(c in name for c in "*$#? "):
                raise ConfigError(f"[ros2] {key} {name!r} is not a ROS topic name")
        if self.teleop_topic in (self.commands_topic, self.odom_topic, self.servo_state_topic, self.teleop_state_topic):
            raise ConfigError("[ros2] teleop_topic must differ from the topics the bridge publishes")
        if not self.node or "/" in self.node:
            raise ConfigError(f"[ros2] node {self.node!r} is not a ROS node name")


class RosPublisher:
    """One ROS 2 publisher: its Zenoh publisher, liveliness token, GID and sequence numbers."""

    def __init__(self, session: zenoh.Session, token: str, key: str) -> None:
        self.key = key
        self.gid = hashlib.blake2b(token.encode(), digest_size=16).digest()
        self.sequence = 0
        self._pub = session.declare_publisher(key)
        self._token = session.liveliness().declare_token(token)

    def publish(self, payload: bytes) -> None:
        self.sequence += 1
        attachment = ros2.Attachment(self.sequence, time.time_ns(), self.gid).encode()
        self._pub.put(payload, attachment=attachment)

    def undeclare(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


class TeleopStatus(NamedTuple):
    """What the ROS side is told of teleop: who drives now, and why teleop is refused ("": it is not)."""

    driver: str  # "stop", "servo", "teleop" or "nobody"
    refused: str


class Bridge:
    """The bridge's entities on ``node``'s session and what each sample does."""

    def __init__(self, node: Node, settings: Ros2Settings, arbiter: Arbiter) -> None:
        self.node = node
        self.settings = settings
        self.arbiter = arbiter
        self.rejects = RejectCounter(log)
        self.commands_sent = 0
        self.refused_by_servo = 0  # teleop commands the driver refuses while the servo servoes (by its rule)
        self._lock = threading.Lock()  # the arbiter and the command sequence, from several Zenoh threads
        self._seq = 0
        self._publishers: list[RosPublisher] = []
        self._tokens: list[Any] = []
        s, robot = settings, node.robot
        session = node.session
        self.session_id = str(session.zid())
        self._cmd_pub = node.publisher(topics.cmd_vel(robot))
        # The driver obeys this session's commands as teleop's, by its token and each command's source info.
        self.role = TeleopRole(session, robot, self._cmd_pub)
        self._node_token = session.liveliness().declare_token(
            ros2.node_token(s.domain_id, self.session_id, 0, s.namespace, s.node)
        )
        self.odom = self._ros_publisher(1, s.odom_topic, "nav_msgs/msg/Odometry")
        self.commands = self._ros_publisher(2, s.commands_topic, "geometry_msgs/msg/Twist")
        self.servo_state = self._ros_publisher(3, s.servo_state_topic, "diagnostic_msgs/msg/DiagnosticStatus")
        self.teleop_state = self._ros_publisher(5, s.teleop_state_topic, "diagnostic_msgs/msg/DiagnosticStatus")
        # The driver's rule on the commands the bridge sees and sends, to tell the ROS side what it decides.
        self.gate = CommandGate()
        self.gate.set_holder(self.session_id, TELEOP_ROLE)
        self._servo_watch = RoleWatcher(session, robot, self.gate, SERVO_ROLE)
        self._refused = ""  # why teleop's last command or Twist was refused
        self._told: TeleopStatus | None = None
        self._told_at = 0.0
        teleop_fq = ros2.fully_qualified(s.namespace, s.teleop_topic)
        self.teleop_key = ros2.topic_key(s.domain_id, teleop_fq, "geometry_msgs/msg/Twist")
        self._tokens.append(
            session.liveliness().declare_token(
                ros2.entity_token(
                    s.domain_id, self.session_id, 0, 4, ros2.SUBSCRIPTION, s.namespace, s.node,
                    teleop_fq, "geometry_msgs/msg/Twist", ros2.qos_keyexpr(),
                )
            )
        )  # fmt: skip
        node.subscribe(self.teleop_key, self.on_teleop)
        node.subscribe(topics.odometry(robot), self.on_odometry)
        node.subscribe(topics.cmd_vel(robot), self.on_command)
        node.subscribe(topics.servo_state(robot), self.on_servo_state)
        node.subscribe(topics.control(robot, "mode"), self.on_mode)

    def _ros_publisher(self, entity_id: int, topic: str, ros_type: str) -> RosPublisher:
        s = self.settings
        fq = ros2.fully_qualified(s.namespace, topic)
        token = ros2.entity_token(
            s.domain_id, self.session_id, 0, entity_id, ros2.PUBLISHER, s.namespace, s.node, fq, ros_type,
            ros2.qos_keyexpr(),
        )  # fmt: skip
        pub = RosPublisher(self.node.session, token, ros2.topic_key(s.domain_id, fq, ros_type))
        self._publishers.append(pub)
        return pub

    def close(self) -> None:
        for pub in self._publishers:
            pub.undeclare()
        for token in (*self._tokens, self._node_token):
            token.undeclare()
        self._servo_watch.close()
        self.role.close()

    # --- the robot -> ROS ---------------------------------------------------------------------------

    def on_odometry(self, sample: zenoh.Sample) -> None:
        odom = self.rejects.decode(Odometry, payload_bytes(sample), str(sample.key_expr))
        if odom is None:
            return
        s = self.settings
        self.odom.publish(
            ros2.odometry_cdr(odom.stamp_ns, s.frame_id, s.child_frame_id, odom.x, odom.y, odom.theta, odom.v, odom.w)
        )

    def on_command(self, sample: zenoh.Sample) -> None:
        cmd = self.rejects.decode(VelocityCommand, payload_bytes(sample), str(sample.key_expr))
        if cmd is None:
            return
        self.commands.publish(ros2.Twist(linear_x=cmd.v_c, angular_z=cmd.w_c).encode())
        sender = sample_sender(sample)
        if sender == self.session_id:  # its own: checked as it was sent
            return
        with self._lock:  # the servo's (or anyone's: the gate says whose) moves the servo's side of the rule
            self.gate.check(sender, cmd.seq, cmd.stamp_ns, cmd.frame_stamp_ns, time.time_ns(), sample_idle(sample))
            self._tell()

    def on_servo_state(self, sample: zenoh.Sample) -> None:
        state = self.rejects.decode(ServoState, payload_bytes(sample), str(sample.key_expr))
        if state is None:
            return
        mode = ServoModeCode(state.mode)
        level = ros2.DIAG_OK if mode in (ServoModeCode.RUNNING, ServoModeCode.CONVERGED) else ros2.DIAG_WARN
        values = {
            "t": f"{state.t:.4f}",
            "theta": f"{state.theta:.6f}",
            "e_tx": f"{state.e_tx:.6f}",
            "e_ty": f"{state.e_ty:.6f}",
            "n_star": f"{state.n_x:.4f} {state.n_y:.4f} {state.n_z:.4f}",
            "depth_ratio": f"{state.depth_ratio:.6f}",
            "n_points": str(state.n_points),
            "frame_stamp_ns": str(state.frame_stamp_ns),
        }
        payload = ros2.diagnostic_status_cdr(level, f"{self.node.robot}/servo", mode.name, self.node.robot, values)
        self.servo_state.publish(payload)

    # --- ROS and the stations -> the driver ---------------------------------------------------------

    def on_teleop(self, sample: zenoh.Sample) -> None:
        self.node.counters.received += 1
        try:
            twist = ros2.Twist.decode(payload_bytes(sample))
        except MessageError as err:
            self.node.counters.rejected += 1
            if self.rejects.count(str(err)):
                log.warning("rejected a teleop Twist on %s: %s", self.teleop_key, err)
            return
        with self._lock:
            before = sum(self.arbiter.refused.values())
            decision = self.arbiter.on_teleop(twist, time.monotonic())
            if decision is None and sum(self.arbiter.refused.values()) > before:
                self.node.counters.rejected += 1
                self._refused = self.arbiter.last_refused
            self._send(decision)
            self._tell()

    def on_mode(self, sample: zenoh.Sample) -> None:
        mode = payload_bytes(sample).decode("ascii", "replace").strip()
        with self._lock:
            was = self.arbiter.stopped
            self._send(self.arbiter.on_mode(mode, time.monotonic()))
            if was and not self.arbiter.stopped:
                self._refused = ""  # the stop lifted: what it refused is refused no longer
            self._tell()
            if self.arbiter.stopped != was:
                log.warning("mode %s from a station: %s", mode, "stopped" if self.arbiter.stopped else "running")

    def tick(self) -> None:
        with self._lock:
            self._send(self.arbiter.tick(time.monotonic()))
            self._tell()

    def forget_teleop(self) -> None:
        """The router is lost: teleop's held command is not sent again when it is back."""
        with self._lock:
            self.arbiter.forget_teleop()

    def teleop_status(self, now_ns: int) -> TeleopStatus:
        """Who drives by the driver's rule on what the bridge saw; why teleop is refused. Lock held."""
        if self.arbiter.stopped:
            driver = "stop"
        elif self.gate.driving(SERVO_ROLE, now_ns):
            driver = "servo"
        elif self.gate.driving(TELEOP_ROLE, now_ns):
            driver = "teleop"
        else:
            driver = "nobody"
        return TeleopStatus(driver, "stopped by a station's stop" if self.arbiter.stopped else self._refused)

    def _tell(self) -> None:
        """Publish the teleop status when it changed, and every second (called with the lock held)."""
        status = self.teleop_status(time.time_ns())
        now = time.monotonic()
        if status == self._told and now - self._told_at < 1.0:
            return
        self._told, self._told_at = status, now
        level = ros2.DIAG_WARN if status.refused else ros2.DIAG_OK
        message = f"{status.driver} drives" + (f"; teleop refused: {status.refused}" if status.refused else "")
        values = {
            "driver": status.driver,
            "refused": status.refused,
            "teleop_commands": str(self.commands_sent),
            "teleop_refused": str(sum(self.arbiter.refused.values()) + self.refused_by_servo),
        }
        name = f"{self.node.robot}/teleop"
        self.teleop_state.publish(ros2.diagnostic_status_cdr(level, name, message, self.node.robot, values))

    def _send(self, decision: Decision | None) -> None:
        """Publish ``decision`` on the driver's command topic (called with the lock held)."""
        if decision is None:
            return
        self._seq += 1
        now = time.time_ns()
        cmd = VelocityCommand(now, self._seq, decision.v_c, decision.w_c, now, 0)  # encode validates them
        self._cmd_pub.put(cmd.encode(), source_info=self.role.source_info(self._seq))
        self.commands_sent += 1
        self.node.counters.sent += 1
        verdict = self.gate.check(self.session_id, self._seq, now, now, now)  # what the driver will say of it
        if decision.driver is Driver.TELEOP:
            if verdict is Verdict.SERVO_ACTIVE:
                self.refused_by_servo += 1
                self._refused = "the servo is servoing"
            elif verdict is Verdict.ACCEPTED:
                self._refused = ""
        elif decision.driver is Driver.NOBODY:
            self._refused = ""  # teleop fell quiet: nothing to refuse
        if decision.driver is Driver.NOBODY:
            log.info("teleop quiet for %.2f s: zero command sent", self.arbiter.settings.teleop_timeout)


def check_router_policy(settings: Ros2Settings, zenoh_settings: ZenohSettings) -> None:
    """ConfigError when the router listens beyond loopback and its policy grants another ROS 2 teleop
    key than this bridge's: a commander's Twist would be denied there, or another topic granted."""
    if not zenoh_settings.router_listen:
        return
    teleop = ros2.fully_qualified(settings.namespace, settings.teleop_topic)
    granted = (zenoh_settings.ros2_domain_id, zenoh_settings.ros2_teleop_topic)
    if granted != (settings.domain_id, teleop):
        raise ConfigError(
            f"[zenoh] ros2_domain_id, ros2_teleop_topic {granted} are what the router's access control grants "
            f"commanders; [ros2] domain_id and teleop_topic make ({settings.domain_id}, {teleop!r}): set them alike"
        )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="wmr-hil ros2-bridge", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    p.add_argument("--config", type=Path, help="TOML with [robot], [zenoh], [base] (v_max, w_max), [ros2]")
    p.add_argument("--robot", help="override [robot] name")
    p.add_argument("--domain-id", type=int, help="override [ros2] domain_id")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with exits_with(2, log):
        data: dict[str, Any] = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot", {"name": args.robot}).name
        zenoh_settings = section(ZenohSettings, data, "zenoh")
        settings = section(Ros2Settings, data, "ros2", {"domain_id": args.domain_id})
        base = base_settings(data)
        arbitration = ArbitrationSettings(settings.teleop_timeout, base.v_max, base.w_max)
        check_router_policy(settings, zenoh_settings)
    with exits_with(1, log), Node(PROCESS, robot, zenoh_settings) as node:
        bridge = Bridge(node, settings, Arbiter(arbitration))
        try:
            sdnotify.ready()
            log.info(
                "ROS 2 domain %d: %s teleop on %s, odometry on %s",
                settings.domain_id,
                settings.node,
                bridge.teleop_key,
                bridge.odom.key,
            )
            watchdog = sdnotify.Watchdog.from_env()
            next_health = time.monotonic()
            while not node.stopping.wait(1.0 / settings.rate_hz):
                node.check_router()
                if node.router_lost:  # a Twist put meanwhile (a stop) is lost: hold nothing from before
                    bridge.forget_teleop()
                bridge.tick()
                watchdog.kick()
                if time.monotonic() >= next_health:
                    node.publish_health(HealthLevel.WARN if bridge.arbiter.stopped else HealthLevel.OK)
                    next_health += 1.0
            sdnotify.stopping()
        finally:
            bridge.close()
            if bridge.arbiter.refused:
                log.info("teleop refused: %s", dict(bridge.arbiter.refused))
    return 0
