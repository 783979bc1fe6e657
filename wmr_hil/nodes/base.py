"""``wmr-hil base``: the motor driver process. VelocityCommand in, CAN wheel commands out, odometry back.

    wmr-hil base --config deploy/wmr-hil.toml [--protocol wmr|cia402|agilex] [--can socketcan:can0] [--robot wmr1]

Tables: [robot] name, [zenoh] (ZenohSettings), [base] (wmr_hil.drivers.base_driver.BaseSettings) and
the table of its protocol, [base.<protocol>] (docs/drives.md): every protocol's driver is a
``BaseDriver``, so what follows holds for each. Each valid
command is sent on the bus at once (then at [base] rate_hz); commands wait in a ring of two
(``Node.subscribe_latest``), so a driver that falls behind applies the newest ones and counts the
ones it skipped (sequence gaps) as ``dropped`` in its Health, with the failed sends. Each command's
frame_stamp_ns -> CAN send time is logged as p50/p99 every ``--stats-period`` s and at exit, and with
``--latency-log PATH`` written per command as CSV (frame_stamp_ns,arrival_ns,sent_ns).

The driver watches its base (``BaseWatch``): a base that sends no feedback for [base]
``feedback_timeout`` while it is commanded is **silent** (a dead or frozen base, a bus with nobody
on it): logged once per episode, counted in Health ``silent``, the wheel command cut to zero at
once (a zero frame the same loop period, ``BaseDriver.cut``: a category-0 stop) and every command
refused meanwhile (the safe reaction: nothing says what the wheels do). While the CAN link is down
(a failed send: the interface down, the tx queue full) commands are refused too, counted as "the
CAN link is down", and the Health level is ERROR. A base whose odometry stays unchanged for ``FROZEN_AFTER`` while
the wheel command is non-zero is **frozen** (stalled wheels, drives disabled, a dead encoder): logged
once per episode and counted in Health ``frozen``; commands go on (the camera still sees the robot).
Commands are obeyed from two roles (wmr_hil/command_gate.py): the session holding the servo role,
and the one holding the teleop role (``wmr-hil ros2-bridge``) while the servo is idle; a station's
stop (wmr_hil/station_stop.py) drives every accepted one as zero while held. Commands refused
because their sender holds neither role, and CAN frames on the Zenoh medium from a sender that does
not own their identifier, are Health ``rejected_sender``; an intruder's commands interleaved with
the servo's are one episode in the log until none came for ``INTRUDER_QUIET_NS``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import zenoh

from wmr_hil import sdnotify, topics
from wmr_hil.command_gate import (
    IN_PROCESS,
    TELEOP_ROLE,
    CommandGate,
    RoleWatcher,
    Verdict,
    sample_idle,
    sample_sender,
)
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.drivers.base_driver import (
    LINK_DOWN,
    PROTOCOLS,
    BaseDriver,
    CommandError,
    base_config,
    driver_from_settings,
)
from wmr_hil.drivers.can_bus import parse_bus_spec
from wmr_hil.errors import WmrError
from wmr_hil.fault_reset import FaultResetServer
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import Health, HealthLevel, Odometry, RejectCounter, VelocityCommand
from wmr_hil.nodes.process import DefaultsFormatter, bus_opener, exits_with
from wmr_hil.runtime import EpisodeLog, Node
from wmr_hil.station_stop import StationStop
from wmr_hil.transport import ZenohSettings, payload_bytes

log = logging.getLogger("wmr_hil.base")
PROCESS = "base"
#: GIL switch interval (default 5 ms): a command callback waits at most this long for the loop thread.
SWITCH_INTERVAL = 0.0005
#: s the base's odometry may stay unchanged while the wheel command is non-zero before it counts as
#: frozen: longer than a base takes to start its wheels from a standstill (a Scout: ~0.1 s).
FROZEN_AFTER = 1.0
#: |v| (m/s) or |w| (rad/s) of the wheel command above which the odometry must change: 1 mm in FROZEN_AFTER
#: at the slowest is 20 encoder counts of drivers/wmr_base.dbc (0.1 mm).
MOVING_V = 0.002
MOVING_W = 0.005
#: why a command the gate accepted was not driven: the base is silent (BaseWatch)
BASE_SILENT = "the base is silent"
#: ns without a refused sender's command before its episode may end: the servo's commands, accepted
#: between an intruder's, would otherwise end it and log each of its commands as a new episode.
INTRUDER_QUIET_NS = 1_000_000_000


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="wmr-hil base", description=__doc__.split("\n")[0], formatter_class=DefaultsFormatter
    )
    p.add_argument("--config", type=Path, help="TOML with [robot], [zenoh], [base]")
    p.add_argument("--robot", help="override [robot] name")
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), help="override [base] protocol (default wmr)")
    p.add_argument(
        "--can", help="override [base] can: socketcan:can0, slcan:/dev/ttyUSB0@500000, virtual:X, zenoh:can0"
    )
    p.add_argument("--kinematics", choices=("synchro", "differential"), help="override [base] kinematics")
    p.add_argument("--cmd-timeout", type=float, help="override [base] cmd_timeout (s)")
    p.add_argument("--rate", type=float, dest="rate_hz", help="override [base] rate_hz")
    p.add_argument("--stats-period", type=float, default=10.0, help="seconds between status logs (default 10)")
    p.add_argument("--latency-log", type=Path, help="write frame_stamp_ns,arrival_ns,sent_ns per command (CSV)")
    return p.parse_args(argv)


class BaseWatch:
    """Whether the base answers the driver: silent (no feedback while commanded) or frozen (odometry
    unchanged while the wheels are commanded). Pure: the loop hands it what the driver shows, with
    the time on the driver's clock; each kind is an episode, logged when it begins and when it ends,
    and counted once (``silent``, ``frozen``: Health's counters of the same names).

    silent: ``commanding`` (a valid command within cmd_timeout) and the last feedback (or, before any,
    the first ``update``) more than ``feedback_timeout`` ago. It ends when feedback comes again,
    commanded or not. ``silent_now`` tells CommandInput to refuse commands meanwhile.
    frozen: fresh feedback, a ``moving`` wheel command, and the same pose for more than ``frozen_after``
    (the time counts from when the command began to move or the pose last changed). It ends when the
    pose changes or the base falls silent."""

    def __init__(self, feedback_timeout: float, frozen_after: float = FROZEN_AFTER) -> None:
        self.feedback_timeout = feedback_timeout
        self.frozen_after = frozen_after
        self.silent = 0
        self.frozen = 0
        self.silent_now = False
        self.frozen_now = False
        self._started: float | None = None
        self._pose: Pose2D | None = None
        self._still_since: float | None = None  # pose unchanged and the command moving since then

    def update(
        self, now: float, commanding: bool, last_feedback: float | None, moving: bool, pose: Pose2D | None
    ) -> None:
        if self._started is None:
            self._started = now
        since = last_feedback if last_feedback is not None else self._started
        fresh = now - since <= self.feedback_timeout
        if not self.silent_now and commanding and not fresh:
            self.silent_now = True
            self.silent += 1
            log.warning(
                "the base is silent: no feedback for %.3f s while commanded (%s): commands refused, wheels to zero",
                now - since,
                "none since the start: nobody on the bus?" if last_feedback is None else "a dead or frozen base?",
            )
        elif self.silent_now and fresh:
            self.silent_now = False
            log.info("the base answers again: commands accepted")
        if pose != self._pose or not moving or not fresh:
            self._pose = pose
            self._still_since = now
            if self.frozen_now:
                self.frozen_now = False
                log.info("the base's odometry moves again")
        elif not self.frozen_now and self._still_since is not None and now - self._still_since > self.frozen_after:
            self.frozen_now = True
            self.frozen += 1
            log.warning(
                "the base's odometry is frozen: the pose unchanged for %.1f s while the wheels are commanded "
                "(stalled wheels, drives disabled, an encoder?)",
                now - self._still_since,
            )

    def observe(self, driver: BaseDriver, now: float) -> None:
        """``update`` from what ``driver`` shows (``now`` on its clock: time.monotonic by default); a
        silent episode that begins cuts the driver's wheel command at once (``BaseDriver.cut``)."""
        was_silent = self.silent_now
        odometry = driver.odometry
        out = driver.output
        moving = abs(out.v) > MOVING_V or abs(out.w) > MOVING_W
        heard = None if odometry is None else odometry.stamp
        back = driver.link_back_at  # nothing could be heard while the CAN link was down: not the base's silence
        if back is not None and (heard is None or back > heard):
            heard = back
        self.update(now, not driver.timed_out, heard, moving, None if odometry is None else odometry.pose)
        if self.silent_now and not was_silent:
            driver.cut()


class CommandInput:
    """Decodes VelocityCommand samples into the driver: invalid ones are counted, logged and dropped.

    ``gate`` (wmr_hil.command_gate) says which decoded commands are obeyed: fresh, in sequence, from
    the servo role's holder (by default the process's own servo, ``IN_PROCESS``) or the teleop
    role's, teleop only while the servo is idle; a refused one is counted by reason and logged once
    per episode (until a command is accepted again). An idle servo's command set aside while teleop
    drives (``Verdict.YIELDED``) is no refusal: counted in ``yielded`` only."""

    def __init__(
        self, node: Node, driver: BaseDriver, latency_log: TextIO | None, gate: CommandGate | None = None
    ) -> None:
        self.node = node
        self.driver = driver
        self.gate = gate if gate is not None else CommandGate(holder=IN_PROCESS)
        self.rejects = RejectCounter(log)
        self._refusals = {
            v: EpisodeLog(log, f"commands dropped: {v.value}")
            for v in Verdict
            if v not in (Verdict.ACCEPTED, Verdict.YIELDED)
        }
        self.yielded = 0  # an idle servo's commands set aside while teleop drove
        self.latency_log = latency_log
        self.skipped = 0  # commands never applied: gaps in their sequence numbers (each role counts its own)
        self._last_seq: dict[str | None, int] = {}
        self._intruder_ns: int | None = None  # arrival of the last command refused as WRONG_SENDER
        self._key = topics.cmd_vel(node.robot)
        self.watch: BaseWatch | None = None  # the base's watch: commands refused while it is silent
        self.stop: StationStop | None = None  # a station's stop latch: accepted commands driven as zero while held

    def __call__(self, sample: zenoh.Sample) -> None:
        arrival_ns = time.time_ns()
        self.node.counters.received += 1
        cmd = self.rejects.decode(VelocityCommand, payload_bytes(sample), self._key)
        if cmd is None:
            self.node.counters.rejected += 1
            return
        self.apply(cmd, arrival_ns, sample_sender(sample), idle=sample_idle(sample))

    def apply(
        self, cmd: VelocityCommand, arrival_ns: int | None = None, sender: str | None = IN_PROCESS, idle: bool = False
    ) -> None:
        """Drive ``cmd`` (a decoded command, or one handed over in this process) if the gate accepts
        it; out-of-range or non-finite values are counted, logged and dropped by the driver's validation."""
        if arrival_ns is None:
            arrival_ns = time.time_ns()
            self.node.counters.received += 1
        verdict = self.gate.check(sender, cmd.seq, cmd.stamp_ns, cmd.frame_stamp_ns, arrival_ns, idle)
        if verdict is Verdict.YIELDED:
            self.yielded += 1
            return
        if verdict is not Verdict.ACCEPTED:
            self.node.counters.rejected += 1
            self.rejects.count(verdict.value)
            self._refusals[verdict].start(f"first: seq {cmd.seq} from {sender}")
            if verdict is Verdict.WRONG_SENDER:
                self._intruder_ns = arrival_ns
            return
        role = self.gate.role_of(sender)
        intruder_quiet = self._intruder_ns is None or arrival_ns - self._intruder_ns >= INTRUDER_QUIET_NS
        for kind, episode in self._refusals.items():
            # teleop refused while the servo servos is one episode however many servo commands pass meanwhile
            if kind is Verdict.SERVO_ACTIVE and role != TELEOP_ROLE:
                continue
            if kind is Verdict.WRONG_SENDER and not intruder_quiet:
                continue
            episode.end()
        if self.watch is not None and self.watch.silent_now:  # logged by the watch, once per episode
            self.node.counters.rejected += 1
            self.rejects.count(BASE_SILENT)
            return
        if self.driver.link_down:  # logged by the driver, once per episode
            self.node.counters.rejected += 1
            self.rejects.count(LINK_DOWN)
            return
        last = self._last_seq.get(role)
        if last is not None and cmd.seq > last + 1:
            self.skipped += cmd.seq - last - 1
        self._last_seq[role] = cmd.seq
        v_c, w_c = (cmd.v_c, cmd.w_c) if self.stop is None else self.stop.twist(cmd.v_c, cmd.w_c)
        try:
            sent_ns = self.driver.command(v_c, w_c, frame_stamp_ns=cmd.frame_stamp_ns, arrival_ns=arrival_ns)
        except (CommandError, WmrError) as err:  # CommandError, or LifecycleError while stopping
            self.node.counters.rejected += 1
            if self.rejects.count(str(err)):  # the first few of each reason_key, then at powers of ten
                log.warning("command seq %d dropped: %s", cmd.seq, err)
            return
        if self.latency_log is not None and sent_ns is not None:  # a frame that was not sent has no line
            self.latency_log.write(f"{cmd.frame_stamp_ns},{arrival_ns},{sent_ns}\n")

    @property
    def rejected_sender(self) -> int:
        """Commands refused for their sender: not the servo role's holder, or nobody holding it."""
        return sum(self.rejects.by_reason[v.value] for v in (Verdict.WRONG_SENDER, Verdict.NO_HOLDER))


def _health_level(driver: BaseDriver) -> HealthLevel:
    if driver.link_down or (driver.status is not None and driver.status.faults):
        return HealthLevel.ERROR
    if driver.timed_out or driver.feedback_stale():
        return HealthLevel.WARN
    return HealthLevel.OK


def _status(
    driver: BaseDriver,
    seq: int,
    rate_hz: float,
    rejected_messages: int,
    rejected_sender: int = 0,
    watch: BaseWatch | None = None,
) -> Health:
    s = driver.stats
    return Health(
        time.time_ns(),
        seq,
        int(_health_level(driver)),
        PROCESS.encode("ascii"),
        s.commands,
        s.frames_sent,
        s.rejected + s.feedback_rejected + rejected_messages,
        s.send_errors + s.feedback_lost,
        rate_hz,
        rejected_sender,
        0 if watch is None else watch.silent,
        0 if watch is None else watch.frozen,
    )


def _frames_rejected_sender(driver: BaseDriver) -> int:
    """CAN frames the driver's bus dropped for their sender (the Zenoh medium: not the owner of
    their identifier, ``ZenohCanBus.rejected_sender``); 0 on a bus that has no senders (SocketCAN)."""
    return int(getattr(getattr(driver, "bus", None), "rejected_sender", 0))


def log_latency(driver: BaseDriver) -> None:
    summary = driver.latency.summary()
    if summary["samples"]:
        log.info(
            "command -> CAN latency over %d commands: arrival p50 %.0f us p99 %.0f us; "
            "camera frame p50 %.0f us p99 %.0f us",
            summary["samples"],
            summary["arrival_to_can_p50_us"],
            summary["arrival_to_can_p99_us"],
            summary["frame_to_can_p50_us"],
            summary["frame_to_can_p99_us"],
        )


def run(
    node: Node,
    driver: BaseDriver,
    stats_period: float,
    latency_log: TextIO | None,
    *,
    commands: CommandInput | None = None,
    alive: Callable[[], bool] | None = None,
    on_status: Callable[[], None] | None = None,
) -> None:
    """The loop: feedback -> odometry -> publish; commands arrive in Zenoh's thread.

    ``driver`` is active (``with driver:`` configures and activates it). With ``commands`` given, they
    come from this process (``CommandInput.apply``) and nothing is subscribed: one source of commands
    only. The systemd watchdog is kicked only while ``alive()`` says the process's other loops run, so
    a stuck one gets the process restarted. ``on_status`` is called with each status (1 Hz): the
    Health of the process's other parts."""
    robot = node.robot
    odom_pub = node.publisher(topics.odometry(robot))
    status_pub = node.publisher(topics.base_status(robot))
    driver.require_active("the base loop")
    if commands is None:
        commands = CommandInput(node, driver, latency_log, CommandGate())
        commands.stop = StationStop(node, driver)  # before the first command: a stop that stood holds it
        RoleWatcher(node.session, robot, commands.gate)  # undeclared with the session
        RoleWatcher(node.session, robot, commands.gate, TELEOP_ROLE)  # ros2-bridge: drives while the servo is idle
        node.subscribe_latest(topics.cmd_vel(robot), commands)
    if commands.stop is None:
        commands.stop = StationStop(node, driver)  # wmr_hil/station_stop.py: a station's stop holds
    resets = FaultResetServer(node, driver)  # the operator's fault reset (wmr-hil drive reset-fault)
    watch = commands.watch = BaseWatch(driver.settings.feedback_timeout)
    odom_seq = status_seq = 0
    next_status = next_log = time.monotonic()
    sent_before = 0
    watchdog = sdnotify.Watchdog.from_env()
    ready = False
    while not node.stopping.is_set():
        sample = driver.spin_once(max_wait=0.05)
        resets.serve()
        watch.observe(driver, time.monotonic())
        if alive is None or alive():
            watchdog.kick()
        if sample is not None and not ready:
            sdnotify.ready()  # READY=1 only once the bus is open and the base has answered
            log.info("first feedback from the base: ready")
            ready = True
        if sample is not None:
            odom_seq += 1
            p, tw = sample.pose, sample.twist
            odom_pub.put(Odometry(time.time_ns(), odom_seq, p.x, p.y, p.theta, tw.v, tw.w).encode())
            node.counters.sent += 1
        now = time.monotonic()
        if now >= next_status:
            status_seq += 1
            rate = (driver.stats.frames_sent - sent_before) / 1.0 if status_seq > 1 else 0.0
            sent_before = driver.stats.frames_sent
            by_sender = commands.rejected_sender + _frames_rejected_sender(driver)
            health = _status(driver, status_seq, rate, commands.rejects.total, by_sender, watch)
            status_pub.put(health.encode())
            node.counters.dropped = driver.stats.send_errors + commands.skipped
            # the health key carries base/status's counts of faults too (the run summary reads it): its
            # rejected with the CAN frames refused, and version 2's counters
            c = node.counters
            c.rejected, c.rejected_sender, c.silent, c.frozen = (
                health.rejected,
                health.rejected_sender,
                health.silent,
                health.frozen,
            )
            node.publish_health(HealthLevel(health.level), rate)
            if on_status is not None:
                on_status()
            next_status = now + 1.0
        if now >= next_log:
            log.info("driver %s", driver.stats)
            log_latency(driver)
            next_log = now + stats_period
    sdnotify.stopping()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    sys.setswitchinterval(SWITCH_INTERVAL)
    with exits_with(2, log):
        data: dict[str, Any] = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot", {"name": args.robot}).name
        zenoh_settings = section(ZenohSettings, data, "zenoh")
        overrides = {
            "protocol": args.protocol,
            "can": args.can,
            "kinematics": args.kinematics,
            "cmd_timeout": args.cmd_timeout,
            "rate_hz": args.rate_hz,
        }
        settings, options = base_config(data, overrides)  # the protocol's driver imported: one missing is 2
        parse_bus_spec(settings.can)  # a malformed spec is bad input too, found before anything moved
    latency_log = open(args.latency_log, "w", buffering=1) if args.latency_log else None  # noqa: SIM115
    try:
        with exits_with(1, log), Node(PROCESS, robot, zenoh_settings) as node:
            open_can = bus_opener(settings.can, robot, node.session)
            driver = driver_from_settings(settings, open_can(), options=options, reopen=open_can)
            with driver:  # configured and active
                log.info(
                    "driving %s base (%s protocol) on %s at %.0f Hz",
                    settings.kinematics,
                    settings.protocol,
                    settings.can,
                    settings.rate_hz,
                )
                try:
                    run(node, driver, args.stats_period, latency_log)
                finally:
                    log_latency(driver)
                    log.info("driver %s", driver.stats)
    finally:
        if latency_log is not None:
            latency_log.close()
    return 0
