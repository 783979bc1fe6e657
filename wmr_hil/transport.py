"""Zenoh sessions that are safe by default.

Defaults: multicast scouting off, no listening anywhere but the explicit loopback (or unix-socket)
endpoints, ``scouting/delay`` 0 (else a connecting session waits 500 ms), and a 1 s link lease so a
hung peer is noticed in about a second. A user's own Zenoh config file (``[zenoh] config_file``)
replaces these settings entirely; the project then warns if it scouts by multicast.

The robot's layout (deploy/wmr-hil.toml, ``wmr-hil demo``): one router (``wmr-hil router``, listening
on tcp/127.0.0.1:7447) and every process a peer that connects to it and listens on a loopback port of
its own (``tcp/127.0.0.1:0``, ``ROBOT_PEER_LISTEN``). Gossip scouting through the router tells the
peers each other's (loopback) addresses, so they link directly and a message crosses one TCP hop
instead of two and the router's CPU. A peer opens without the router and keeps retrying it (every
``CONNECT_RETRY_MAX_MS`` at most); links made through it survive its restart. ``mode = "client"``
(the dataclass default, used by tools such as the demo's monitor) routes everything through the
router and fails fast when it is down.

Zenoh runs its I/O on five tokio runtimes (app, acc, tx, rx, net), each with its own reactor thread.
A sample arriving on a link that a process accepted was seen by the acceptor's reactor, which then
woke the rx worker that reads it (strace: acc-0 epoll -> futex -> rx-1): two thread wake-ups before
the sample was even read, and on this VM a wake-up of an idle vCPU costs tens of microseconds.
``runtime = "shared"`` hands the other four to rx (Zenoh's ``ZENOH_RUNTIME`` ``handover``), so one
pool of two workers polls the sockets and runs the tasks it wakes. Measured (4 interleaved rounds
under load): the three-process loop's frame -> CAN p50 762-929 -> 738-837 us, command -> base 149-204
-> 125-134 us; on a quieter machine p50 -5 to +3 % and p99 5-15 % lower (its puts are slower: 33-42
against 17-22 us, paced); ``bench.zenoh_hop`` peer to peer 128-152 -> 101-122 us. It keeps up less
well with a burst (5000 puts back to back into a Python callback: 5-45 % lost against 0-10 % with
Zenoh's layout; a router in it lost frames of a replay at full speed), so "auto", the default, is
"shared" for the robot's paced streams and "separate" (Zenoh's own) for a router; the recorder asks
for "separate".
"""

from __future__ import annotations

import json
import logging
import os
import threading
from dataclasses import dataclass

import zenoh

from wmr_hil.errors import ConfigError, DeviceError

log = logging.getLogger(__name__)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
#: Where a robot process listens as a peer: a free loopback port, advertised to the others by gossip.
ROBOT_PEER_LISTEN = ("tcp/127.0.0.1:0",)
#: Longest pause between a peer's attempts to reach its router (ms): a late or restarted router is
#: joined within about this long (Zenoh's default backs off to 4 s).
CONNECT_RETRY_MAX_MS = 1000

#: ``ZENOH_RUNTIME`` (RON) for ``runtime = "shared"``: every Zenoh runtime handed over to rx.
SHARED_RUNTIME = "(app: (handover: rx), acc: (handover: rx), tx: (handover: rx), net: (handover: rx))"
#: [zenoh] runtime values with a name ("auto" is one of these by mode); anything else is Zenoh's own RON, "(...)".
RUNTIMES = {"shared": SHARED_RUNTIME, "separate": ""}
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"

#: (ZENOH_RUNTIME, from the environment?) this process's Zenoh runtimes were built with, once opened
_runtime_in_use: list[tuple[str, bool]] = []
_runtime_lock = threading.Lock()


@dataclass(frozen=True)
class ZenohSettings:
    """[zenoh]: session mode and endpoints. ``config_file``, if set, is used instead of the rest."""

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = ()
    lease_ms: int = 1000
    config_file: str = ""
    #: Zenoh's thread pools: "shared" (one pool, see above), "separate" (Zenoh's five), "auto"
    #: (separate for a router, else shared) or a RON ``ZENOH_RUNTIME`` value. Process-wide, fixed by
    #: the first session; ZENOH_RUNTIME set in the environment wins over it.
    runtime: str = "auto"

    def __post_init__(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ConfigError(f"[zenoh] mode must be client, peer or router, got {self.mode!r}")
        if self.mode == "client" and not self.connect and not self.config_file:
            raise ConfigError("[zenoh] a client needs at least one connect endpoint")
        for endpoint in (*self.connect, *self.listen):
            if "/" not in endpoint:
                raise ConfigError(f"[zenoh] endpoint {endpoint!r} is not of the form proto/address")
        if self.lease_ms < 100:
            raise ConfigError("[zenoh] lease_ms must be at least 100")
        if self.runtime not in (*RUNTIMES, "auto") and not (
            self.runtime.startswith("(") and self.runtime.endswith(")")
        ):
            names = ", ".join((*RUNTIMES, "auto"))
            raise ConfigError(f"[zenoh] runtime must be {names} or a ZENOH_RUNTIME value '(...)', got {self.runtime!r}")

    def as_router(self, listen: tuple[str, ...] | None = None) -> ZenohSettings:
        """The router's settings for this robot: listen where the clients connect."""
        return ZenohSettings("router", (), listen or self.connect, self.lease_ms, self.config_file, self.runtime)

    @property
    def zenoh_runtime(self) -> str:
        """The ``ZENOH_RUNTIME`` value this asks for ("" for Zenoh's default layout)."""
        if self.runtime == "auto":
            return RUNTIMES["separate" if self.mode == "router" else "shared"]
        return RUNTIMES.get(self.runtime, self.runtime)


def _open_with_runtime(config: zenoh.Config, wanted: str, explicit: bool = True) -> zenoh.Session:
    """zenoh.open with this process's runtime (``wanted``: a ``ZENOH_RUNTIME`` value, "" for Zenoh's;
    ``explicit``: a user's choice, not "auto"'s).

    Zenoh reads ``ZENOH_RUNTIME`` once, when the process's first session opens: that session's
    setting decides, and a later one explicitly asking for another gets a warning (a process holding
    a router and peers, such as the benches, gets what its first session asked for). The variable is
    set for that first open only, so child processes do not inherit it and each follows its own
    config; one that was in the environment already wins (it is Zenoh's own knob) and is left there."""
    with _runtime_lock:  # two threads opening the process's first sessions at once agree on it
        if not _runtime_in_use:
            from_env = ZENOH_RUNTIME_ENV in os.environ
            in_use = os.environ.get(ZENOH_RUNTIME_ENV, wanted)
            if from_env and in_use != wanted:
                log.info("%s=%s from the environment, not [zenoh] runtime %r", ZENOH_RUNTIME_ENV, in_use, wanted)
            if not from_env and in_use:
                os.environ[ZENOH_RUNTIME_ENV] = in_use
            try:
                return zenoh.open(config)
            finally:  # a failed open (no router yet) has built the runtimes all the same
                if not from_env and in_use:
                    del os.environ[ZENOH_RUNTIME_ENV]
                _runtime_in_use.append((in_use, from_env))
    in_use, from_env = _runtime_in_use[0]
    if wanted != in_use and not from_env:
        level = logging.WARNING if explicit else logging.DEBUG
        log.log(level, "[zenoh] runtime %r ignored: this process's Zenoh runtime is %r", wanted, in_use)
    return zenoh.open(config)


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """A zenoh.Config for ``settings``; ConfigError for an unreadable user config file."""
    if settings.config_file:
        try:
            conf = zenoh.Config.from_file(settings.config_file)
        except Exception as err:  # zenoh raises its own ZError for any bad file
            raise ConfigError(f"cannot load Zenoh config {settings.config_file}: {err}") from err
        if "true" in str(conf.get_json("scouting/multicast/enabled")).lower():
            log.warning("Zenoh config %s scouts by multicast: traffic leaves this host", settings.config_file)
        return conf
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("transport/link/tx/lease", str(settings.lease_ms))
    # Gossip scouting stays at Zenoh's defaults (on; a peer learns the others' listen endpoints from
    # the router and connects to them; tests/test_transport.py checks that peers link directly).
    conf.insert_json5(
        "connect/retry", f"{{period_init_ms: 100, period_max_ms: {CONNECT_RETRY_MAX_MS}, period_increase_factor: 2}}"
    )
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session; DeviceError when the router cannot be reached or an endpoint is taken."""
    try:
        return _open_with_runtime(zenoh_config(settings), settings.zenoh_runtime, settings.runtime != "auto")
    except ConfigError:
        raise
    except Exception as err:  # zenoh.ZError
        raise DeviceError(
            f"cannot open a Zenoh session ({settings.mode}, connect {settings.connect}, "
            f"listen {settings.listen}): {err}"
        ) from err


def payload_bytes(sample: zenoh.Sample) -> bytes:
    """A sample's payload as bytes (ZBytes has no buffer protocol: this copies once)."""
    return sample.payload.to_bytes()
