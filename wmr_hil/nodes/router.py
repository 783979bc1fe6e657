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

#: One access-control decision in Zenoh's trace: "<zid> on Interface(vr)+CertCommonName(viewer)+...
#: is unauthorized to Put (ingress) on wmr/wmr1/servo/cmd_vel", or for a key already checked
#: "Using cached result: <zid> is unauthorized to Put (ingress) on ...", which names no identity:
#: the zid's is remembered from its first decision.
_DECISION = re.compile(
    r"(?:Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? is (?P<verdict>un)?authorized to "
    r"(?P<kind>.+?) on (?P<key>\S+)\s*$"
)
#: Zenoh checks a key expression for every kind of message when a session declares it, and logs
#: each decision as it does a sample's, after this line; those are not samples, so not counted.
_CACHING = re.compile(r"ACL \((?P<flow>ingress|egress)\): caching permissions for `(?P<key>[^`]*)`")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_IDENTITY = re.compile(r"(?:CertCommonName|Username)\(([^)]*)\)")
#: The kinds of a sample's decision that are counted: a put, a delete, a query.
_SAMPLE_KINDS = ("Put (ingress)", "Delete (ingress)", "Query (ingress)")

#: Denials of one identity and key logged as warnings before they are only counted.
LOG_FIRST_DENIALS = 3


class Denial(NamedTuple):
    identity: str  # certificate common name or username; "?" when the link proved neither
    message: str  # Put, Delete, Query
    key: str


class DenialCounter:
    """Counts the access-control denials in Zenoh's log of this process.

    Zenoh (Rust) writes its log to standard output (file descriptor 1, not 2); ``install`` puts a
    pipe there, and a thread reads it line by line: a denial is counted (``total``,
    ``by_identity_key``) and the first few of each identity and key logged (Python logging, on
    stderr); the access-control decisions stay out of the journal, and every other line goes on
    to the real stdout unchanged."""

    def __init__(self) -> None:
        self.by_identity_key: Counter[tuple[str, str]] = Counter()
        self.total = 0
        self.parse_errors = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        #: Zenoh thread -> the key whose declaration it is checking, the flow, and the kinds checked so far
        self._caching: dict[str, tuple[str, str, set[str]]] = {}
        self._identities: dict[str, str] = {}  # session zid -> its certificate common name or username

    def install(self) -> None:
        import zenoh

        read_fd, write_fd = os.pipe()
        real_stdout = os.dup(1)
        os.dup2(write_fd, 1)
        os.close(write_fd)
        self._thread = threading.Thread(target=self._pump, args=(read_fd, real_stdout), name="acl-log", daemon=True)
        self._thread.start()
        zenoh.init_log_from_env_or(ACL_LOG_FILTER)

    def count(self, line: str) -> Denial | None:
        """Count ``line`` if it is a sample's denial (not one of a declaration's checks)."""
        line = _ANSI.sub("", line)
        thread_match = _THREAD.search(line)
        thread = thread_match.group(1) if thread_match else ""
        caching = _CACHING.search(line)
        if caching is not None:
            self._caching[thread] = (caching["key"], caching["flow"], set())
            return None
        decision = _DECISION.search(line)
        if decision is None:
            return None
        if decision["subject"]:
            identity = _IDENTITY.search(decision["subject"])
            self._identities[decision["zid"]] = identity.group(1) if identity else "?"
        check = self._caching.get(thread)
        if check is not None:
            key, flow, kinds = check
            # A declaration's checks: one per kind of message of its flow, on its key, never from the
            # cache; a kind seen again, another flow, a cached result is a sample's.
            if (
                decision["key"] == key
                and decision["kind"].endswith(f"({flow})")
                and decision["kind"] not in kinds
                and "Using cached result" not in line
            ):
                kinds.add(decision["kind"])
                return None
            del self._caching[thread]
        if not decision["verdict"] or decision["kind"] not in _SAMPLE_KINDS:
            return None
        denial = Denial(self._identities.get(decision["zid"], "?"), decision["kind"].split()[0], decision["key"])
        with self._lock:
            self.total += 1
            self.by_identity_key[denial.identity, denial.key] += 1
            n = self.by_identity_key[denial.identity, denial.key]
        if n <= LOG_FIRST_DENIALS:
            log.warning("access control denied a %s on %s from %r", denial.message.lower(), denial.key, denial.identity)
        return denial

    def _pump(self, read_fd: int, real_stdout: int) -> None:
        with os.fdopen(read_fd, "rb") as pipe, os.fdopen(real_stdout, "wb", buffering=0) as out:
            for raw in pipe:
                line = raw.decode("utf-8", "replace")
                if "access_control" not in line:
                    out.write(raw)
                    continue
                try:  # the decisions stay out of the journal: a denial is logged by count
                    self.count(line)
                except Exception:  # never end the thread: a full pipe would block Zenoh's logging, and routing
                    self.parse_errors += 1
                    if self.parse_errors <= 3:
                        log.exception("cannot read Zenoh's access-control line %r", line[:200])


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
