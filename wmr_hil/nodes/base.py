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
from wmr_hil.command_gate import IN_PROCESS, CommandGate, RoleWatcher, Verdict, sample_sender
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.drivers.base_driver import PROTOCOLS, BaseDriver, CommandError, base_config, driver_from_settings
from wmr_hil.drivers.can_bus import parse_bus_spec
from wmr_hil.errors import WmrError
from wmr_hil.fault_reset import FaultResetServer
from wmr_hil.messages import Health, HealthLevel, Odometry, RejectCounter, VelocityCommand
from wmr_hil.nodes.process import DefaultsFormatter, bus_opener, exits_with
from wmr_hil.runtime import EpisodeLog, Node
from wmr_hil.station_stop import StationStop
from wmr_hil.transport import ZenohSettings, payload_bytes

log = logging.getLogger("wmr_hil.base")
PROCESS = "base"
#: GIL switch interval (default 5 ms): a command callback waits at most this long for the loop thread.
SWITCH_INTERVAL = 0.0005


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


class CommandInput:
    """Decodes VelocityCommand samples into the driver: invalid ones are counted, logged and dropped.

    ``gate`` (wmr_hil.command_gate) says which decoded commands are obeyed: fresh, in sequence, from
    the servo role's holder (by default the process's own servo, ``IN_PROCESS``); a refused one is
    counted by reason and logged once per episode (until a command is accepted again)."""

    def __init__(
        self, node: Node, driver: BaseDriver, latency_log: TextIO | None, gate: CommandGate | None = None
    ) -> None:
        self.node = node
        self.driver = driver
        self.gate = gate if gate is not None else CommandGate(holder=IN_PROCESS)
        self.rejects = RejectCounter(log)
        self._refusals = {
            v: EpisodeLog(log, f"commands dropped: {v.value}") for v in Verdict if v is not Verdict.ACCEPTED
        }
        self.latency_log = latency_log
        self.skipped = 0  # commands never applied: gaps in their sequence numbers
        self._last_seq: int | None = None
        self._key = topics.cmd_vel(node.robot)
        self.stop: StationStop | None = None  # a station's stop latch: accepted commands driven as zero while held

    def __call__(self, sample: zenoh.Sample) -> None:
        arrival_ns = time.time_ns()
        self.node.counters.received += 1
        cmd = self.rejects.decode(VelocityCommand, payload_bytes(sample), self._key)
        if cmd is None:
            self.node.counters.rejected += 1
            return
        self.apply(cmd, arrival_ns, sample_sender(sample))

    def apply(self, cmd: VelocityCommand, arrival_ns: int | None = None, sender: str | None = IN_PROCESS) -> None:
        """Drive ``cmd`` (a decoded command, or one handed over in this process) if the gate accepts
        it; out-of-range or non-finite values are counted, logged and dropped by the driver's validation."""
        if arrival_ns is None:
            arrival_ns = time.time_ns()
            self.node.counters.received += 1
        verdict = self.gate.check(sender, cmd.seq, cmd.stamp_ns, cmd.frame_stamp_ns, arrival_ns)
        if verdict is not Verdict.ACCEPTED:
            self.node.counters.rejected += 1
            self.rejects.count(verdict.value)
            self._refusals[verdict].start(f"first: seq {cmd.seq} from {sender}")
            return
        for episode in self._refusals.values():
            episode.end()
        if self._last_seq is not None and cmd.seq > self._last_seq + 1:
            self.skipped += cmd.seq - self._last_seq - 1
        self._last_seq = cmd.seq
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


def _health_level(driver: BaseDriver) -> HealthLevel:
    if driver.stats.send_errors or (driver.status is not None and driver.status.faults):
        return HealthLevel.ERROR
    if driver.timed_out or driver.feedback_stale():
        return HealthLevel.WARN
    return HealthLevel.OK


def _status(driver: BaseDriver, seq: int, rate_hz: float, rejected_messages: int) -> Health:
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
    )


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
        RoleWatcher(node.session, robot, commands.gate)  # undeclared with the session
        node.subscribe_latest(topics.cmd_vel(robot), commands)
    if commands.stop is None:
        commands.stop = StationStop(node, driver)  # wmr_hil/station_stop.py: a station's stop holds
    resets = FaultResetServer(node, driver)  # the operator's fault reset (wmr-hil drive reset-fault)
    odom_seq = status_seq = 0
    next_status = next_log = time.monotonic()
    sent_before = 0
    watchdog = sdnotify.Watchdog.from_env()
    ready = False
    while not node.stopping.is_set():
        sample = driver.spin_once(max_wait=0.05)
        resets.serve()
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
            health = _status(driver, status_seq, rate, commands.rejects.total)
            status_pub.put(health.encode())
            node.counters.dropped = driver.stats.send_errors + commands.skipped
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
