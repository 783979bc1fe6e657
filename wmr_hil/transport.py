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
"""

from __future__ import annotations

import json
import logging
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


@dataclass(frozen=True)
class ZenohSettings:
    """[zenoh]: session mode and endpoints. ``config_file``, if set, is used instead of the rest."""

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER_ENDPOINT,)
    listen: tuple[str, ...] = ()
    lease_ms: int = 1000
    config_file: str = ""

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

    def as_router(self, listen: tuple[str, ...] | None = None) -> ZenohSettings:
        """The router's settings for this robot: listen where the clients connect."""
        return ZenohSettings("router", (), listen or self.connect, self.lease_ms, self.config_file)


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
        return zenoh.open(zenoh_config(settings))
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
