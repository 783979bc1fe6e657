"""``wmr-hil sim-base``: the simulated base process. CAN commands in, CAN feedback out, TruePose over Zenoh.

    wmr-hil sim-base --config scenario.toml [--protocol wmr|cia402|agilex] [--can zenoh:can0] [--robot wmr1]

Tables: [robot] name, [zenoh] (ZenohSettings), [base] protocol (the protocol the simulated base
speaks: the driver's own key, so one config runs both ends), [sim_base] (SimBaseSettings) and the
protocol's table [sim_base.<protocol>], [start] x, y, theta (the start pose in F*, defaults as in
wmr_hil.closed_loop.scenario: -1.0, 0.3, 0.3).
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wmr_hil import sdnotify, topics
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.drivers.base_driver import PROTOCOLS, base_settings
from wmr_hil.drivers.can_bus import parse_bus_spec
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import HealthLevel, TruePose
from wmr_hil.nodes.process import DefaultsFormatter, bus_opener, exits_with
from wmr_hil.runtime import Node
from wmr_hil.sim_backends.sim_base import (
    SimBaseSettings,
    SimulatedBase,
    sim_base_class,
    sim_base_settings,
    sim_options,
)
from wmr_hil.transport import ZenohSettings

log = logging.getLogger("wmr_hil.sim_base")
PROCESS = "sim-base"


@dataclass(frozen=True)
class StartSettings:
    """[start]: the simulated base's start pose in F* (m, rad)."""

    x: float = -1.0
    y: float = 0.3
    theta: float = 0.3


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="wmr-hil sim-base", description=__doc__.split("\n")[0], formatter_class=DefaultsFormatter
    )
    p.add_argument("--config", type=Path, help="TOML with [robot], [zenoh], [sim_base], [start]")
    p.add_argument("--robot", help="override [robot] name")
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), help="override [base] protocol (default wmr)")
    p.add_argument("--can", help="override [sim_base] can (zenoh:can0, socketcan:vcan0, ...)")
    p.add_argument("--kinematics", choices=("synchro", "differential"), help="override [sim_base] kinematics")
    return p.parse_args(argv)


def run(node: Node, sim: SimulatedBase, settings: SimBaseSettings) -> None:
    """Step the base at step_hz with measured dt; publish its true pose at pose_rate_hz."""
    pose_pub = node.publisher(topics.true_pose(node.robot))
    period = 1.0 / settings.step_hz
    last = next_step = next_pose = next_health = time.monotonic()
    seq = 0
    watchdog = sdnotify.Watchdog.from_env()
    sdnotify.ready()  # the bus is open and the base is answering
    while not node.stopping.is_set():
        now = time.monotonic()
        sim.step(now - last)
        last = now
        watchdog.kick()
        if now >= next_pose:
            seq += 1
            p = sim.pose
            pose_pub.put(TruePose(time.time_ns(), seq, p.x, p.y, p.theta).encode())
            node.counters.sent += 1
            next_pose = max(next_pose + 1.0 / settings.pose_rate_hz, now)
        if now >= next_health:
            c, s = node.counters, sim.stats
            c.received, c.rejected, c.dropped = s.accepted, s.rejected, s.send_errors
            node.publish_health(HealthLevel.WARN if sim.timed_out else HealthLevel.OK, settings.step_hz)
            next_health = now + 1.0
        next_step = max(next_step + period, now)
        node.stopping.wait(max(0.0, next_step - time.monotonic()))
    sdnotify.stopping()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with exits_with(2, log):
        data: dict[str, Any] = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot", {"name": args.robot}).name
        zenoh_settings = section(ZenohSettings, data, "zenoh")
        protocol = base_settings(data, {"protocol": args.protocol}).protocol
        settings = sim_base_settings(data, {"can": args.can, "kinematics": args.kinematics})
        parse_bus_spec(settings.can)  # a malformed spec is exit 2 before waiting for the router, not after
        options = sim_options(protocol, data)  # the protocol's simulated base imported: one missing is 2
        start = section(StartSettings, data, "start")
    with (
        exits_with(1, log),
        Node(PROCESS, robot, zenoh_settings) as node,
        bus_opener(settings.can, robot, node.session)() as bus,
    ):
        sim = sim_base_class(protocol).from_settings(bus, settings, options, Pose2D(start.x, start.y, start.theta))
        log.info("simulated %s base (%s protocol) on %s from %s", settings.kinematics, protocol, settings.can, sim.pose)
        run(node, sim, settings)
        log.info("sim base %s, final pose %s", sim.stats, sim.pose)
    return 0
