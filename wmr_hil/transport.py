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

Across hosts (docs/across-hosts.md): the router alone listens beyond loopback, on ``router_listen``
endpoints, and only over TLS with an identity check (mutual TLS: each side's certificate from
``tls_root_ca``; or user/password from ``auth_dictionary_file``) and an access-control policy
(Zenoh 1.x ``access_control``, ``access_control_policy``): the robot's own processes reach the
router on loopback and may do anything; a station named in ``commanders`` reads every topic of the
robot and may put commands and control requests; one named in ``observers`` reads every topic and
puts nothing; another robot named in ``fleet`` reads the robot's odometry, servo state, health and
liveliness, never its commands; any other identity is denied everything. The ROS 2 graph of domain
``ros2_domain_id`` (``wmr-hil ros2-bridge``, rmw_zenoh's keys ``<domain>/...`` and tokens
``@ros2_lv/<domain>/...``): commanders and observers read its topics and its graph and may declare
their own nodes' tokens in it; only a commander may put, and only a geometry_msgs/msg/Twist on the
teleop topic ``ros2_teleop_topic`` (the bridge's [ros2] teleop_topic, which drives the robot while
its servo is idle); the fleet reads none of it (it reads the same odometry on the robot's own keys).
A plain ``tcp``/``udp``/``ws`` endpoint beyond loopback, a TLS one without certificates or identity
check, is a ConfigError (exit 2) naming the key, unless ``allow_plain_tcp = true`` (logged as a warning).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import logging
import os
import threading
from dataclasses import dataclass
from typing import Any

import zenoh

from wmr_hil import ros2, topics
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


#: Protocols that carry traffic in the clear: refused beyond loopback unless ``allow_plain_tcp``.
PLAIN_PROTOCOLS = ("tcp", "udp", "ws")
#: Protocols that never leave the host.
LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")


def endpoint_host(endpoint: str) -> str:
    """The host part of ``proto/host:port[#config]`` ("" for a unix socket)."""
    proto, _, address = endpoint.partition("/")
    if proto in LOCAL_PROTOCOLS:
        return ""
    address = address.split("#", 1)[0].split("?", 1)[0]
    if address.startswith("["):
        return address[1 : address.find("]")]
    return address.rsplit(":", 1)[0]


def is_loopback(endpoint: str) -> bool:
    """True when ``endpoint`` cannot be reached from another host (127.0.0.0/8, ::1, localhost,
    a unix socket); an unspecified address (0.0.0.0, [::]) listens on every interface: False."""
    if endpoint.partition("/")[0] in LOCAL_PROTOCOLS:
        return True
    host = endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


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
    #: Endpoints the router listens on besides ``connect`` (the robot's own loopback one), for
    #: stations and other hosts: "tls/192.168.1.20:7448".
    router_listen: tuple[str, ...] = ()
    #: True lets plain tcp/udp/ws endpoints reach beyond loopback (a warning at every start).
    allow_plain_tcp: bool = False
    #: PEM files: the certificate authority both sides trust, and this side's certificate and key.
    tls_root_ca: str = ""
    tls_certificate: str = ""
    tls_private_key: str = ""
    #: The router asks each TLS client for its certificate (mutual TLS): its common name is its identity.
    tls_mtls: bool = True
    #: The router's user/password dictionary ("user:password" lines): usernames are identities too.
    auth_dictionary_file: str = ""
    #: A client's user name and the file holding its password (never the password in this file).
    auth_user: str = ""
    auth_password_file: str = ""
    #: Identities (certificate common names or usernames) the router lets put commands, teach and mode changes.
    commanders: tuple[str, ...] = ()
    #: Identities that may read every topic of the robot and put nothing.
    observers: tuple[str, ...] = ()
    #: Other robots' identities: they read odometry, servo state, health and liveliness, never commands.
    fleet: tuple[str, ...] = ()
    #: A JSON5 file holding a Zenoh ``access_control`` object, instead of the policy built from the above.
    acl_file: str = ""
    #: The ROS 2 domain and the fully qualified teleop topic the router's policy grants (see above):
    #: the bridge's [ros2] domain_id and teleop_topic; ``wmr-hil ros2-bridge`` refuses to start when
    #: they differ and the router listens beyond loopback.
    ros2_domain_id: int = 0
    ros2_teleop_topic: str = "/cmd_vel"

    def __post_init__(self) -> None:
        if self.mode not in ("client", "peer", "router"):
            raise ConfigError(f"[zenoh] mode must be client, peer or router, got {self.mode!r}")
        if self.mode == "client" and not self.connect and not self.config_file:
            raise ConfigError("[zenoh] a client needs at least one connect endpoint")
        for key in ("connect", "listen", "router_listen"):
            for endpoint in getattr(self, key):
                if "/" not in endpoint:
                    raise ConfigError(f"[zenoh] endpoint {endpoint!r} is not of the form proto/address")
                self._check_reach(key, endpoint)
        if self.lease_ms < 100:
            raise ConfigError("[zenoh] lease_ms must be at least 100")
        if self.runtime not in (*RUNTIMES, "auto") and not (
            self.runtime.startswith("(") and self.runtime.endswith(")")
        ):
            names = ", ".join((*RUNTIMES, "auto"))
            raise ConfigError(f"[zenoh] runtime must be {names} or a ZENOH_RUNTIME value '(...)', got {self.runtime!r}")
        if bool(self.auth_user) != bool(self.auth_password_file):
            raise ConfigError("[zenoh] auth_user and auth_password_file go together")
        if not 0 <= self.ros2_domain_id <= 232:
            raise ConfigError(f"[zenoh] ros2_domain_id must be within 0..232, got {self.ros2_domain_id}")
        topic = self.ros2_teleop_topic
        if not topic.startswith("/") or topic == "/" or any(c in topic for c in "*$#? "):
            raise ConfigError(f"[zenoh] ros2_teleop_topic {topic!r} is not a fully qualified ROS topic (/cmd_vel)")
        for name in (*self.commanders, *self.observers, *self.fleet):
            if not name or any(c in name for c in '*$#?"\n'):
                raise ConfigError(f"[zenoh] identity {name!r} in commanders/observers/fleet is empty or not plain text")

    def _check_reach(self, key: str, endpoint: str) -> None:
        """Beyond loopback: TLS with certificates and an identity check, or plain only when allowed."""
        if is_loopback(endpoint):
            return
        proto = endpoint.partition("/")[0]
        if proto in PLAIN_PROTOCOLS:
            if not self.allow_plain_tcp:
                raise ConfigError(
                    f"[zenoh] {key}: {endpoint} is plain {proto} beyond loopback (anyone on the network may read "
                    "and command the robot); use tls/... with tls_root_ca, tls_certificate, tls_private_key, "
                    "or set [zenoh] allow_plain_tcp = true"
                )
            return
        if proto != "tls" and proto != "quic":
            return
        listening = key != "connect"
        if not self.tls_root_ca or (listening and not (self.tls_certificate and self.tls_private_key)):
            need = "tls_root_ca, tls_certificate and tls_private_key" if listening else "tls_root_ca"
            raise ConfigError(f"[zenoh] {key}: {endpoint} needs [zenoh] {need}")
        if listening and not (self.tls_mtls or self.auth_dictionary_file):
            raise ConfigError(
                f"[zenoh] {key}: {endpoint} would accept anyone: set [zenoh] tls_mtls = true (client "
                "certificates) or auth_dictionary_file (user/password)"
            )

    @property
    def reaches_beyond_loopback(self) -> bool:
        return not all(is_loopback(e) for e in (*self.connect, *self.listen, *self.router_listen))

    def as_router(self, listen: tuple[str, ...] | None = None) -> ZenohSettings:
        """The router's settings for this robot: listen where the clients connect, and on ``router_listen``."""
        return dataclasses.replace(
            self,
            mode="router",
            connect=(),
            listen=tuple(dict.fromkeys((*(listen or self.connect), *self.router_listen))),
        )

    @property
    def zenoh_runtime(self) -> str:
        """The ``ZENOH_RUNTIME`` value this asks for ("" for Zenoh's default layout)."""
        if self.runtime == "auto":
            return RUNTIMES["separate" if self.mode == "router" else "shared"]
        return RUNTIMES.get(self.runtime, self.runtime)


#: What a reader of a topic sends the router (ingress): its subscriber's and liveliness
#: subscriber's declarations and queries; and what the router forwards it (egress): the samples,
#: tokens and replies, and the declarations of the subscribers behind the router. A Zenoh client
#: sends a put only where the router declared a subscriber: without those declarations a station's
#: put (a commander's stop) would never leave it, and an observer's would never reach the router to
#: be denied and counted. A put from a reader is not among them: reading never lets a station command.
_READ_INGRESS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]
_READ_EGRESS = ["put", "delete", "liveliness_token", "reply", "declare_subscriber"]


def command_keys(robot: str) -> list[str]:
    """Key expressions whose samples move the robot or change what it does: the commanders' only puts."""
    return [topics.cmd_vel(robot), topics.control_all(robot)]


def ros2_teleop_key(settings: ZenohSettings) -> str:
    """The one ROS 2 key a commander may put on: geometry_msgs/msg/Twist on the teleop topic (rmw_zenoh's key)."""
    return ros2.topic_key(settings.ros2_domain_id, settings.ros2_teleop_topic, "geometry_msgs/msg/Twist")


def _rule(rule_id: str, flows: list[str], messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": key_exprs}


def access_control_policy(robot: str, settings: ZenohSettings) -> dict[str, Any]:
    """The router's Zenoh 1.x ``access_control`` object for ``robot`` (see the module docstring).

    Default deny. The loopback interface ("lo": the robot's own processes) may do anything; the
    commanders read ``wmr/<robot>/**`` and put on ``command_keys``; observers read it; the fleet
    reads the state topics only, and must subscribe to them by name (a subscriber on
    ``wmr/<robot>/**`` is wider than what it may read: denied). Commanders and observers read the
    ROS 2 domain's topics and graph and declare their nodes' tokens there; commanders put a Twist
    on ``ros2_teleop_key`` and nothing else of ROS. A subject's fields are AND-ed;
    one subject per kind of identity (certificate common name, username), so either proves who a
    station is."""
    everything = [topics.everything(robot)]
    state = [
        topics.odometry(robot),
        topics.servo_state(robot),
        topics.base_status(robot),
        topics.health_all(robot),
        topics.alive_all(robot),
    ]
    ros_domain = [f"{settings.ros2_domain_id}/**", f"@ros2_lv/{settings.ros2_domain_id}/**"]
    every_message = [*_READ_INGRESS, *_READ_EGRESS, "declare_queryable"]
    rules: list[dict[str, Any]] = [
        _rule("local-all", ["ingress", "egress"], every_message, ["**", "@ros2_lv/**"]),
        _rule("read-all-ask", ["ingress"], _READ_INGRESS, everything),
        _rule("read-all-get", ["egress"], _READ_EGRESS, everything),
        _rule("command", ["ingress"], ["put"], command_keys(robot)),
        _rule("read-state-ask", ["ingress"], _READ_INGRESS, state),
        _rule("read-state-get", ["egress"], _READ_EGRESS, state),
        _rule("ros2-read-ask", ["ingress"], _READ_INGRESS, ros_domain),
        _rule("ros2-read-get", ["egress"], _READ_EGRESS, ros_domain),
        # a ROS node's own tokens (node, publishers, subscriptions): it appears in the robot's graph,
        # which no robot process acts on (the bridge obeys data on its teleop key, not tokens)
        _rule("ros2-graph", ["ingress"], ["liveliness_token"], [f"@ros2_lv/{settings.ros2_domain_id}/**"]),
        _rule("ros2-teleop", ["ingress"], ["put"], [ros2_teleop_key(settings)]),
    ]
    ros_reader = ["ros2-read-ask", "ros2-read-get", "ros2-graph"]
    subjects: list[dict[str, Any]] = [{"id": "local", "interfaces": ["lo"]}]
    policies: list[dict[str, Any]] = [{"rules": ["local-all"], "subjects": ["local"]}]
    for kind, names, granted in (
        ("commanders", settings.commanders, ["read-all-ask", "read-all-get", "command", *ros_reader, "ros2-teleop"]),
        ("observers", settings.observers, ["read-all-ask", "read-all-get", *ros_reader]),
        ("fleet", settings.fleet, ["read-state-ask", "read-state-get"]),
    ):
        if not names:
            continue
        ids = [f"{kind}-cn"]
        subjects.append({"id": f"{kind}-cn", "cert_common_names": list(names)})
        if settings.auth_dictionary_file:
            subjects.append({"id": f"{kind}-user", "usernames": list(names)})
            ids.append(f"{kind}-user")
        policies.append({"rules": granted, "subjects": ids})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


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


def zenoh_config(settings: ZenohSettings, robot: str = "") -> zenoh.Config:
    """A zenoh.Config for ``settings``; ConfigError for an unreadable user config file. A router
    listening beyond loopback gets ``access_control_policy(robot, settings)`` (or ``acl_file``)."""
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
    _insert_security(conf, settings, robot)
    return conf


def _read_text(path: str, key: str) -> str:
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"[zenoh] {key}: cannot read {path}: {err}") from err


def _insert_security(conf: zenoh.Config, settings: ZenohSettings, robot: str) -> None:
    """TLS, user/password and access control, as [zenoh] asks; the warning for plain TCP."""
    if settings.allow_plain_tcp and settings.reaches_beyond_loopback:
        log.warning("[zenoh] allow_plain_tcp = true: plain endpoints beyond loopback carry the robot in the clear")
    tls: dict[str, Any] = {}
    if settings.tls_root_ca:
        tls["root_ca_certificate"] = settings.tls_root_ca
    if settings.tls_certificate:
        side = "listen" if settings.mode == "router" else "connect"
        tls[f"{side}_certificate"] = settings.tls_certificate
        tls[f"{side}_private_key"] = settings.tls_private_key
    if tls:
        tls["enable_mtls"] = settings.tls_mtls
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if settings.auth_dictionary_file:
        _read_text(settings.auth_dictionary_file, "auth_dictionary_file")  # a missing file: exit 2, not 1
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(settings.auth_dictionary_file))
    if settings.auth_user:
        password = _read_text(settings.auth_password_file, "auth_password_file").strip()
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(settings.auth_user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if settings.mode != "router" or not settings.reaches_beyond_loopback:
        return
    if settings.acl_file:
        text = _read_text(settings.acl_file, "acl_file")
        try:
            conf.insert_json5("access_control", text)
        except Exception as err:  # zenoh.ZError for a bad policy
            raise ConfigError(
                f"[zenoh] acl_file {settings.acl_file}: not a Zenoh access_control object: {err}"
            ) from err
        return
    if not robot:
        raise ConfigError("a router listening beyond loopback needs its robot's name for its access control")
    if not (settings.commanders or settings.observers or settings.fleet):
        log.warning(
            "[zenoh] router_listen is set but commanders, observers and fleet are empty: every remote is denied"
        )
    conf.insert_json5("access_control", json.dumps(access_control_policy(robot, settings)))


def open_session(settings: ZenohSettings, robot: str = "") -> zenoh.Session:
    """Open a session; DeviceError when the router cannot be reached or an endpoint is taken.
    ``robot`` names the robot whose access control a router listening beyond loopback applies."""
    try:
        return _open_with_runtime(zenoh_config(settings, robot), settings.zenoh_runtime, settings.runtime != "auto")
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
