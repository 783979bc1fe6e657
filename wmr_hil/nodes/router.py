"""``wmr-hil router``: a Zenoh router session for the robot (zenohd is not packaged for pip or Debian).

Every other process connects to it: as a peer (the robot's layout, deploy/wmr-hil.toml), it learns
the other peers' loopback endpoints from the router's gossip and then talks to them directly, so the
router carries only what its clients (if any) subscribe to; as a client, everything goes through it.
It listens only where [zenoh] says the processes connect (tcp/127.0.0.1:7447 by default) and never
scouts by multicast.

Across hosts (docs/across-hosts.md): with [zenoh] ``router_listen`` it also listens for stations and
other robots there, over TLS only, and applies the robot's access control (``transport.
access_control_policy``). Zenoh drops a denied sample inside the router and says so only in its own
trace log; the router reads that log (``DenialCounter``) to count the denials: its Health's
``rejected`` counter, and a warning for the first few of each identity and key.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import threading
from collections import Counter
from typing import NamedTuple

from wmr_hil import sdnotify
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, zenoh_config

log = logging.getLogger("wmr_hil.router")

#: Zenoh's log filter for a router enforcing access control: its warnings, and the access-control
#: decisions (trace: one line per message it checks) that ``DenialCounter`` counts.
ACL_LOG_FILTER = "warn,zenoh::net::routing::interceptor::access_control=trace"

#: One denial in Zenoh's access-control trace: "<zid> on Interface(vr)+CertCommonName(viewer)+...
#: is unauthorized to Put (ingress) on wmr/wmr1/servo/cmd_vel". Only a sample's denial (put,
#: delete, query) is counted; the declarations of a session's key prefixes are logged the same way.
_DENIAL = re.compile(
    r" on (?P<subject>\S+) is unauthorized to (?P<message>Put|Delete|Query) \((?P<flow>ingress|egress)\) "
    r"on (?P<key>\S+)"
)
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_IDENTITY = re.compile(r"(?:CertCommonName|Username)\(([^)]*)\)")

#: Denials of one identity and key logged as warnings before they are only counted.
LOG_FIRST_DENIALS = 3


class Denial(NamedTuple):
    identity: str  # certificate common name or username; "?" when the link proved neither
    message: str  # Put, Delete, Query
    key: str


def parse_denial(line: str) -> Denial | None:
    """The denial a line of Zenoh's access-control trace reports, or None."""
    match = _DENIAL.search(_ANSI.sub("", line))
    if match is None:
        return None
    identity = _IDENTITY.search(match["subject"])
    return Denial(identity.group(1) if identity else "?", match["message"], match["key"])


class DenialCounter:
    """Counts the access-control denials in Zenoh's log of this process.

    Zenoh (Rust) writes its log to file descriptor 2; ``install`` puts a pipe there, and a thread
    reads it line by line: a denial is counted (``total``, ``by_identity_key``) and the first few
    of each identity and key logged, every other line goes on to the real stderr unchanged. Lines
    of this process's Python logging pass through the same pipe, so nothing is reordered."""

    def __init__(self) -> None:
        self.by_identity_key: Counter[tuple[str, str]] = Counter()
        self.total = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def install(self) -> None:
        import zenoh

        read_fd, write_fd = os.pipe()
        real_stderr = os.dup(2)
        os.dup2(write_fd, 2)
        os.close(write_fd)
        self._thread = threading.Thread(target=self._pump, args=(read_fd, real_stderr), name="acl-log", daemon=True)
        self._thread.start()
        zenoh.init_log_from_env_or(ACL_LOG_FILTER)

    def count(self, line: str) -> Denial | None:
        denial = parse_denial(line)
        if denial is not None:
            with self._lock:
                self.total += 1
                self.by_identity_key[denial.identity, denial.key] += 1
                n = self.by_identity_key[denial.identity, denial.key]
            if n <= LOG_FIRST_DENIALS:
                log.warning(
                    "access control denied a %s on %s from %r", denial.message.lower(), denial.key, denial.identity
                )
        return denial

    def _pump(self, read_fd: int, real_stderr: int) -> None:
        with os.fdopen(read_fd, "rb") as pipe, os.fdopen(real_stderr, "wb", buffering=0) as out:
            for raw in pipe:
                line = raw.decode("utf-8", "replace")
                if "access_control" in line:
                    self.count(line)  # the decisions stay out of the journal: a denial is logged above
                    continue
                out.write(raw)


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
        zenoh_config(settings, robot.name)  # certificates, password files, the policy: bad input is 2
    denials = DenialCounter() if settings.router_listen and not settings.config_file else None
    if denials is not None:
        denials.install()
    with exits_with(1, log, config_status=2), Node("router", robot.name, settings, open_timeout=0.0) as node:
        watchdog = sdnotify.Watchdog.from_env()
        sdnotify.ready()
        log.info("router listening on %s", ", ".join(settings.listen))
        while not node.stopping.wait(0.5):
            watchdog.kick()
            if denials is not None:
                node.counters.rejected = denials.total
            node.publish_health()
        sdnotify.stopping()
    return 0
