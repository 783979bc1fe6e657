"""``wmr-hil station``: the control station's side of a robot: watch it across the network, stop it.

    wmr-hil station --config deploy/station.toml [--robot wmr1] [--period 1] [--json] [--stop | --mode run]

The station is a Zenoh client of the robot's router (``[zenoh] connect = ["tls/ROBOT:7448"]``, its
own certificate in ``tls_certificate``/``tls_private_key``: its common name is the identity the
robot's access control knows, docs/across-hosts.md). Every ``--period`` s it prints what it saw of
the robot: the servo's mode and errors, the odometry, each process's health: its level and rate with
its non-zero fault counters marked (``--json``: one object a line, every Health counter of each
process, ``wmr_hil.health_report``). ``--stop`` sends a zero velocity command and the ``stop``
mode request, ``--mode run`` lifts it: the motor driver latches the stop and drives every command
as zero until then, the servo's included (``wmr_hil.station_stop``; the ROS 2 bridge's arbiter
refuses teleop the same way), and the line shows ``held`` while it stands. The robot's router lets
them through only from a commander, and a denied one changes nothing but the router's denial
count. ``--duration`` ends the watch (0: send and leave).

A lost link is logged once; the station keeps its session and Zenoh reconnects it when the robot is
back; a session whose router stays away ``REOPEN_AFTER`` s is closed and opened again, so a station
started before the robot, or one whose robot's router restarted, finds it. The robot never depends
on the station: its processes talk to each other on loopback, and its motor driver stops on its own
command timeout whatever the network does.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh

from wmr_hil import topics
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.errors import DeviceError, MessageError
from wmr_hil.health_report import brief, health_row
from wmr_hil.messages import (
    Health,
    Odometry,
    ServoModeCode,
    ServoState,
    VelocityCommand,
)
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.runtime import EpisodeLog, set_from_signal_handler
from wmr_hil.station_stop import HELD, held_key
from wmr_hil.transport import ZenohSettings, open_session, payload_bytes

log = logging.getLogger("wmr_hil.station")

#: Mode requests a station may send on ``topics.control(robot, "mode")`` (ASCII payloads).
MODES = ("run", "stop")
#: s without a router after which the session is closed and opened anew.
REOPEN_AFTER = 3.0
#: s a request waits for the robot's subscriber before it is sent anyway.
MATCH_WAIT = 3.0
#: s the session stays open after a request: Zenoh's close does not wait for what is still queued
#: (a stop sent by ``--duration 0`` was lost 1 time in 1 before it).
LINGER = 0.5


@dataclass
class RobotView:
    """The newest of each thing the station has seen of a robot, and how many samples came."""

    odometry: Odometry | None = None
    servo: ServoState | None = None
    health: dict[str, Health] = field(default_factory=dict)
    held: bool | None = None  # the driver's stop latch (None: not heard yet)
    samples: int = 0
    rejected: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            with self._lock:
                self.samples += 1
                if key.endswith("/base/odom"):
                    self.odometry = Odometry.decode(payload_bytes(sample))
                elif key.endswith("/base/held"):
                    self.held = payload_bytes(sample) == HELD
                elif key.endswith("/servo/state"):
                    self.servo = ServoState.decode(payload_bytes(sample))
                elif "/health/" in key or key.endswith("/base/status"):
                    health = Health.decode(payload_bytes(sample))
                    name = key.rsplit("/", 1)[-1] if "/health/" in key else "base/status"
                    self.health[name] = health
        except MessageError:
            self.rejected += 1

    def summary(self, robot: str) -> dict[str, Any]:
        """What the station prints, as a JSON-ready dict."""
        with self._lock:
            out: dict[str, Any] = {"robot": robot, "samples": self.samples, "rejected": self.rejected}
            if self.held is not None:
                out["held"] = self.held
            if self.odometry is not None:
                o = self.odometry
                out["odometry"] = {"x": o.x, "y": o.y, "theta": o.theta, "v": o.v, "w": o.w, "seq": o.seq}
            if self.servo is not None:
                s = self.servo
                out["servo"] = {"mode": ServoModeCode(s.mode).name, "e_tx": s.e_tx, "e_ty": s.e_ty, "theta": s.theta}
            out["health"] = {name: health_row(h) for name, h in sorted(self.health.items())}
            return out


def format_summary(summary: dict[str, Any], *, color: bool = False) -> str:
    """One line for a person at the station: each process's level and rate with its non-zero fault
    counters, marked (``wmr_hil.health_report.brief``; bold red with ``color``, a terminal's)."""
    parts = [f"{summary['robot']}: {summary['samples']} samples"]
    if summary.get("held"):
        parts.append("HELD by a station's stop")
    servo = summary.get("servo")
    if servo:
        parts.append(
            f"servo {servo['mode']} e_t=({servo['e_tx']:+.3f}, {servo['e_ty']:+.3f}) theta {servo['theta']:+.3f}"
        )
    odom = summary.get("odometry")
    if odom:
        parts.append(
            f"odom ({odom['x']:+.3f}, {odom['y']:+.3f}, {odom['theta']:+.3f}) v {odom['v']:+.3f} w {odom['w']:+.3f}"
        )
    if summary["health"]:
        parts.append(", ".join(brief(n, h, color=color) for n, h in summary["health"].items()))
    return " | ".join(parts)


class Station:
    """A client session to one robot's router: its subscribers, its requests, its reconnection."""

    def __init__(self, robot: str, settings: ZenohSettings, view: RobotView) -> None:
        self.robot = robot
        self.settings = settings
        self.view = view
        self.session: zenoh.Session | None = None
        self.link = EpisodeLog(log, f"lost the link to {robot}'s router")
        self._no_router_since: float | None = None
        self._subscribers: list[Any] = []

    def open(self) -> None:
        self.session = open_session(self.settings)
        for key in (
            topics.odometry(self.robot),
            topics.servo_state(self.robot),
            topics.base_status(self.robot),
            topics.health_all(self.robot),
            held_key(self.robot),
        ):
            self._subscribers.append(self.session.declare_subscriber(key, self.view.on_sample))

    def close(self) -> None:
        session, self.session = self.session, None
        self._subscribers.clear()
        if session is not None:
            session.close()

    def check_link(self) -> bool:
        """True with a router; a session without one for REOPEN_AFTER s is opened anew."""
        connected = False
        if self.session is not None:
            try:
                connected = any(True for _ in self.session.info.routers_zid())
            except Exception:  # a session failing underneath: as good as no router
                connected = False
        now = time.monotonic()
        if connected:
            self._no_router_since = None
            self.link.end()
            return True
        self.link.start(", ".join(self.settings.connect))
        if self._no_router_since is None:
            self._no_router_since = now
        if now - self._no_router_since >= REOPEN_AFTER:
            self._no_router_since = now
            self.close()
            try:
                self.open()
            except DeviceError as err:
                log.debug("robot still away: %s", err)
        return False

    def request(self, mode: str | None, stop: bool) -> None:
        """Send the stop (a zero command, then the stop mode) or a mode change."""
        if self.session is None:
            raise DeviceError("no session to the robot")
        if stop:
            cmd = VelocityCommand(time.time_ns(), 0, 0.0, 0.0, 0, 0)
            self._put(topics.cmd_vel(self.robot), cmd.encode())
            mode = "stop"
        if mode is not None:
            self._put(topics.control(self.robot, "mode"), mode.encode("ascii"))
            log.info("sent mode %s to %s", mode, self.robot)

    def _put(self, key: str, payload: bytes) -> None:
        assert self.session is not None
        pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + MATCH_WAIT
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        pub.put(payload)
        time.sleep(LINGER)
        pub.undeclare()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="wmr-hil station", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    p.add_argument("--config", type=Path, help="TOML with [robot] (the robot watched) and [zenoh] (its router)")
    p.add_argument("--robot", help="override [robot] name")
    p.add_argument("--period", type=float, default=1.0, help="seconds between two lines of what was seen")
    p.add_argument("--duration", type=float, help="seconds to watch (default: until SIGINT/SIGTERM)")
    p.add_argument("--json", action="store_true", help="one JSON object a line instead of text")
    p.add_argument("--stop", action="store_true", help="send a zero command and the stop mode")
    p.add_argument("--mode", choices=MODES, help="send this mode request")
    args = p.parse_args(argv)
    if args.period <= 0:
        p.error("--period must be > 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with exits_with(2, log):
        data = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot", {"name": args.robot}).name
        settings = section(ZenohSettings, data, "zenoh", {"mode": "client"})
    stopping = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        set_from_signal_handler(stopping)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    view = RobotView()
    station = Station(robot, settings, view)
    with exits_with(1, log):
        try:
            station.open()
            if args.stop or args.mode:
                station.request(args.mode, args.stop)
            deadline = None if args.duration is None else time.monotonic() + args.duration
            while deadline is None or time.monotonic() < deadline:
                remaining = args.period if deadline is None else min(args.period, deadline - time.monotonic())
                if stopping.wait(max(0.0, remaining)):
                    break
                linked = station.check_link()
                summary = view.summary(robot) | {"linked": linked}
                line = json.dumps(summary) if args.json else format_summary(summary, color=sys.stdout.isatty())
                print(line, flush=True)
        finally:
            station.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
