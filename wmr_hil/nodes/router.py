"""``wmr-hil router``: a Zenoh router session for the robot (zenohd is not packaged for pip or Debian).

Every other process connects to it: as a peer (the robot's layout, deploy/wmr-hil.toml), it learns
the other peers' loopback endpoints from the router's gossip and then talks to them directly, so the
router carries only what its clients (if any) subscribe to; as a client, everything goes through it.
It listens only where [zenoh] says the processes connect (tcp/127.0.0.1:7447 by default) and never
scouts by multicast.
"""

from __future__ import annotations

import argparse
import logging

from wmr_hil import sdnotify
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings

log = logging.getLogger("wmr_hil.router")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil router", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument("--config", help="TOML config ([robot], [zenoh])")
    parser.add_argument("--listen", action="append", help="endpoint to listen on (repeatable)")
    args = parser.parse_args(argv)
    with exits_with(2, log):
        data = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot")
        settings = section(ZenohSettings, data, "zenoh").as_router(tuple(args.listen) if args.listen else None)
    with exits_with(1, log), Node("router", robot.name, settings, open_timeout=0.0) as node:
        watchdog = sdnotify.Watchdog.from_env()
        sdnotify.ready()
        log.info("router listening on %s", ", ".join(settings.listen))
        while not node.stopping.wait(0.5):
            watchdog.kick()
            node.publish_health()
        sdnotify.stopping()
    return 0
