"""Zenoh sessions are safe by default and the node lifecycle closes cleanly."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from wmr_hil import topics
from wmr_hil.errors import ConfigError, DeviceError
from wmr_hil.runtime import Node
from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings, open_session, zenoh_config

ROOT = Path(__file__).resolve().parents[1]


def _loopback(endpoint: str) -> bool:
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    return proto in ("tcp", "udp", "quic", "tls") and (address.startswith(("127.0.0.1:", "[::1]:", "localhost:")))


def _wait_for(condition, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_default_config_never_scouts_or_listens_wide() -> None:
    conf = zenoh_config(ZenohSettings())
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    router = zenoh_config(ZenohSettings().as_router())
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(router.get_json("scouting/multicast/enabled")) is False


def _shipped_zenoh_tables() -> dict[str, dict]:
    """The [zenoh] of every config this project ships or writes: deploy, examples, the demo's children."""
    from wmr_hil.closed_loop.scenario import scenario_from_dict
    from wmr_hil.config import load_toml
    from wmr_hil.nodes.demo import demo_scenario_dict, process_config

    tables = {}
    for path in (ROOT / "deploy" / "wmr-hil.toml", *sorted((ROOT / "examples").glob("*.toml"))):
        tables[str(path.relative_to(ROOT))] = load_toml(path).get("zenoh", {})
    data = demo_scenario_dict()
    doc = process_config(data, scenario_from_dict(data), Path("/tmp/run"), "demo1", "tcp/127.0.0.1:7447")
    tables["demo children"] = doc["zenoh"]
    return tables


@pytest.mark.parametrize("name", sorted(_shipped_zenoh_tables()))
def test_shipped_configs_stay_on_this_host(name: str) -> None:
    from wmr_hil.config import section

    settings = section(ZenohSettings, {"zenoh": _shipped_zenoh_tables()[name]}, "zenoh")
    for s in (settings, settings.as_router()):
        conf = zenoh_config(s)
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
        endpoints = [*json.loads(conf.get_json("connect/endpoints")), *json.loads(conf.get_json("listen/endpoints"))]
        assert endpoints and all(_loopback(e) for e in endpoints), endpoints
        assert json.loads(conf.get_json("transport/link/tx/lease")) == 1000


def test_robot_processes_are_peers_that_gossip() -> None:
    from wmr_hil.config import load_toml, section

    for table in (load_toml(ROOT / "deploy" / "wmr-hil.toml")["zenoh"], _shipped_zenoh_tables()["demo children"]):
        settings = section(ZenohSettings, {"zenoh": table}, "zenoh")
        assert settings.mode == "peer" and settings.listen == ROBOT_PEER_LISTEN
        conf = zenoh_config(settings)
        # Zenoh's defaults (null here) gossip and autoconnect peers: the link tests below need it.
        assert json.loads(conf.get_json("scouting/gossip/enabled")) in (None, True)
        assert json.loads(conf.get_json("scouting/gossip/autoconnect")) is None


def _peer(router: ZenohSettings) -> ZenohSettings:
    return ZenohSettings("peer", router.connect, ROBOT_PEER_LISTEN)


def _probe_pair(a, b) -> tuple[object, list[bytes]]:
    got: list[bytes] = []
    sub = b.declare_subscriber("t1/probe", lambda s: got.append(s.payload.to_bytes()))
    pub = a.declare_publisher("t1/probe")
    return (sub, pub), got


def _reaches(pub, got: list[bytes], tag: bytes) -> bool:
    def sent_and_seen() -> bool:
        pub.put(tag)
        return tag in got

    return _wait_for(sent_and_seen)


def test_peers_link_directly_and_outlive_a_router_restart() -> None:
    from tests.conftest import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = open_session(ZenohSettings("router", (), (endpoint,)))
    a = open_session(_peer(ZenohSettings("client", (endpoint,))))
    b = open_session(_peer(ZenohSettings("client", (endpoint,))))
    try:
        entities, got = _probe_pair(a, b)
        assert _reaches(entities[1], got, b"through the router's gossip")
        assert _wait_for(lambda: str(a.zid()) in {str(z) for z in b.info.peers_zid()})  # a direct link
        router.close()
        assert _reaches(entities[1], got, b"router gone")  # the direct link does not need it
        router = open_session(ZenohSettings("router", (), (endpoint,)))  # restarted
        c = open_session(_peer(ZenohSettings("client", (endpoint,))))  # a process started after the restart
        try:
            c_entities, c_got = _probe_pair(a, c)
            assert _reaches(c_entities[1], c_got, b"after the restart")
        finally:
            c.close()
    finally:
        a.close()
        b.close()
        if not router.is_closed():
            router.close()


def test_peers_started_before_their_router_find_each_other() -> None:
    from tests.conftest import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = open_session(_peer(ZenohSettings("client", (endpoint,))))  # a peer opens without its router
    b = open_session(_peer(ZenohSettings("client", (endpoint,))))
    router = None
    try:
        entities, got = _probe_pair(a, b)
        router = open_session(ZenohSettings("router", (), (endpoint,)))
        assert _reaches(entities[1], got, b"late router")
    finally:
        a.close()
        b.close()
        if router is not None:
            router.close()


def test_bad_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError):
        ZenohSettings(mode="satellite")
    with pytest.raises(ConfigError):
        ZenohSettings(connect=("localhost",))
    with pytest.raises(ConfigError, match="runtime"):
        ZenohSettings(runtime="fast")
    assert ZenohSettings(runtime="(rx: (worker_threads: 3))").runtime.startswith("(rx")


_THREADS = """
import os, sys, time
from pathlib import Path
from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings, open_session
first = open_session(ZenohSettings(sys.argv[2], (), ROBOT_PEER_LISTEN, runtime=sys.argv[1]))
auto = open_session(ZenohSettings("peer", (), ROBOT_PEER_LISTEN))  # "auto": no warning if it differs
second = open_session(ZenohSettings("peer", (), ROBOT_PEER_LISTEN, runtime="separate"))
first.declare_publisher("probe/x").put(b"1")  # the tx side is up too
time.sleep(0.2)
names = sorted({(t / "comm").read_text().strip().split("-")[0] for t in Path("/proc/self/task").iterdir()})
print(" ".join(names) + "|" + os.environ.get("ZENOH_RUNTIME", "-"))
second.close()
auto.close()
first.close()
"""


def _zenoh_threads(runtime: str, env_runtime: str | None, mode: str) -> tuple[set[str], str, str]:
    """Thread name prefixes of a process whose first session (a ``mode``) asks for ``runtime`` (and a
    second one for "separate"), the ZENOH_RUNTIME it is left with, and its log."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if env_runtime is not None:
        env["ZENOH_RUNTIME"] = env_runtime
    out = subprocess.run(
        [sys.executable, "-c", "import logging; logging.basicConfig()\n" + _THREADS, runtime, mode],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    names, left = out.stdout.strip().split("|")
    return set(names.split()), left, out.stderr


@pytest.mark.parametrize(
    ("runtime", "env_runtime", "mode", "threads", "absent"),
    [
        ("shared", None, "peer", {"rx"}, {"acc", "app", "net", "tx"}),  # one pool: no reactor-to-worker wake
        ("auto", None, "peer", {"rx"}, {"acc", "app", "net", "tx"}),  # the default for the robot's processes
        ("auto", None, "router", {"acc", "app", "net"}, set()),  # a router keeps Zenoh's layout
        ("separate", None, "peer", {"acc", "app", "net"}, set()),  # Zenoh's five runtimes
        ("(app: (handover: net))", None, "peer", {"acc", "net"}, {"app"}),  # a RON value is passed through
        ("shared", "(app: (handover: net))", "peer", {"acc", "net"}, {"app", "rx"}),  # the environment wins
    ],
)
def test_zenoh_runtime_is_the_first_sessions_and_not_inherited(
    runtime: str, env_runtime: str | None, mode: str, threads: set[str], absent: set[str]
) -> None:
    names, left, err = _zenoh_threads(runtime, env_runtime, mode)
    assert threads <= names and not absent & names, names
    assert left == (env_runtime or "-")  # set for the first open only: children read their own config
    # The explicit "separate" of the second session is warned about when it differs from the first's
    # runtime; "auto" (a peer's shared pool) differing is not; nothing is when the environment decided.
    first_is_separate = ZenohSettings(mode, runtime=runtime).zenoh_runtime == ""
    expected = 0 if env_runtime is not None or first_is_separate else 1
    assert err.count("ignored: this process's Zenoh runtime is") == expected, err


def test_client_without_router_fails_fast_with_device_error() -> None:
    from tests.conftest import free_tcp_port

    with pytest.raises(DeviceError, match="cannot open a Zenoh session"):
        open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{free_tcp_port()}",)))


def test_node_declares_liveliness_and_withdraws_it(zenoh_router: ZenohSettings) -> None:
    watcher = open_session(zenoh_router)
    events: list[tuple[str, str]] = []
    seen = threading.Event()

    def on_live(sample) -> None:
        events.append((str(sample.kind), str(sample.key_expr)))
        seen.set()

    sub = watcher.liveliness().declare_subscriber(topics.alive_all("t1"), on_live, history=True)
    try:
        with Node("servo", "t1", zenoh_router, handle_signals=False):
            assert seen.wait(5)
            seen.clear()
        assert seen.wait(5)
    finally:
        sub.undeclare()
        watcher.close()
    assert events[0] == ("SampleKind.PUT", "wmr/t1/alive/servo")
    assert events[-1] == ("SampleKind.DELETE", "wmr/t1/alive/servo")


def test_node_process_exits_on_sigterm(zenoh_router: ZenohSettings, tmp_path) -> None:
    # A process with a callback subscriber must still exit promptly on SIGTERM (zenoh.md pitfall).
    script = tmp_path / "node.py"
    script.write_text(
        "import sys\n"
        "from wmr_hil.runtime import Node\n"
        "from wmr_hil.transport import ZenohSettings\n"
        f"s = ZenohSettings(connect=({zenoh_router.connect[0]!r},))\n"
        "with Node('probe', 't1', s) as n:\n"
        "    n.subscribe('wmr/t1/**', lambda s: None)\n"
        "    print('up', flush=True)\n"
        "    n.stopping.wait()\n"
        "print('clean', flush=True)\n"
    )
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "clean" in out


def test_node_waits_for_a_late_router() -> None:
    from tests.conftest import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    client = ZenohSettings(connect=(endpoint,))
    box: dict[str, object] = {}

    def start_router() -> None:
        time.sleep(0.3)
        box["router"] = open_session(client.as_router())

    t = threading.Thread(target=start_router)
    t.start()
    try:
        with Node("late", "t1", client, open_timeout=10, handle_signals=False) as node:
            assert node.session is not None
    finally:
        t.join()
        box["router"].close()  # type: ignore[attr-defined]


def test_a_failed_first_open_still_fixes_the_runtime() -> None:
    # Zenoh builds its runtimes while it tries to reach the router: what that first, failed open
    # asked for is what the process has, and a later session asking for another is told so.
    script = (
        "import logging, sys, time\n"
        "from pathlib import Path\n"
        "logging.basicConfig()\n"
        "from wmr_hil.errors import DeviceError\n"
        "from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings, open_session\n"
        "try:\n"
        "    open_session(ZenohSettings(connect=(sys.argv[1],)))\n"
        "except DeviceError:\n"
        "    pass\n"
        "s = open_session(ZenohSettings('peer', (), ROBOT_PEER_LISTEN, runtime='separate'))\n"
        "s.declare_publisher('probe/x').put(b'1')\n"
        "time.sleep(0.2)\n"
        "tasks = Path('/proc/self/task').iterdir()\n"
        "print(' '.join(sorted({(t / 'comm').read_text().strip().split('-')[0] for t in tasks})))\n"
        "s.close()\n"
    )
    from tests.conftest import free_tcp_port

    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    out = subprocess.run(
        [sys.executable, "-c", script, f"tcp/127.0.0.1:{free_tcp_port()}"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert set(out.stdout.split()) == {"python", "rx"}, out.stdout  # the shared pool of the failed open
    assert "runtime '' ignored" in out.stderr


# --- across hosts: TLS, identities and access control (tests/test_across_hosts.py runs them for real) -----


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.8.9.1:7447", True),
        ("tcp/[::1]:7447", True),
        ("tls/localhost:7448", True),
        ("unixsock-stream//run/wmr-hil/zenoh.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/192.168.1.20:7447", False),
        ("tls/robot.local:7448", False),
        ("udp/10.0.0.1:7447#iface=eth0", False),
    ],
)
def test_what_counts_as_loopback(endpoint: str, loopback: bool) -> None:
    from wmr_hil.transport import is_loopback

    assert is_loopback(endpoint) is loopback


@pytest.mark.parametrize(
    "kwargs",
    [
        {"router_listen": ("tcp/192.168.1.20:7447",)},
        {"listen": ("tcp/0.0.0.0:7447",)},
        {"connect": ("tcp/[::]:7447",)},
        {"mode": "peer", "listen": ("udp/10.1.2.3:7447",)},
    ],
)
def test_plain_endpoints_beyond_loopback_are_refused_naming_the_key(kwargs: dict) -> None:
    with pytest.raises(ConfigError, match="allow_plain_tcp") as err:
        ZenohSettings(**kwargs)
    assert f"[zenoh] {next(k for k in kwargs if k != 'mode')}" in str(err.value)


def test_plain_tcp_beyond_loopback_only_when_allowed_and_warned(caplog: pytest.LogCaptureFixture) -> None:
    settings = ZenohSettings(router_listen=("tcp/192.168.1.20:7447",), allow_plain_tcp=True).as_router()
    with caplog.at_level("WARNING", logger="wmr_hil.transport"):
        zenoh_config(settings, "wmr1")
    assert "allow_plain_tcp = true" in caplog.text


def test_tls_beyond_loopback_needs_certificates_and_an_identity_check() -> None:
    with pytest.raises(ConfigError, match="tls_root_ca, tls_certificate and tls_private_key"):
        ZenohSettings(router_listen=("tls/192.168.1.20:7448",))
    with pytest.raises(ConfigError, match=re.escape("connect: tls/192.168.1.20:7448 needs")):
        ZenohSettings(connect=("tls/192.168.1.20:7448",))
    files = {"tls_root_ca": "ca.pem", "tls_certificate": "r.pem", "tls_private_key": "r.key"}
    with pytest.raises(ConfigError, match="would accept anyone"):
        ZenohSettings(router_listen=("tls/192.168.1.20:7448",), tls_mtls=False, **files)
    ZenohSettings(router_listen=("tls/192.168.1.20:7448",), **files)
    ZenohSettings(connect=("tls/192.168.1.20:7448",), tls_root_ca="ca.pem")
    with pytest.raises(ConfigError, match="auth_user and auth_password_file"):
        ZenohSettings(auth_user="station1")
    with pytest.raises(ConfigError, match="identity"):
        ZenohSettings(commanders=("station*",))


def test_a_router_listening_beyond_loopback_gets_the_robots_access_control() -> None:
    from wmr_hil.transport import access_control_policy

    files = {"tls_root_ca": "ca.pem", "tls_certificate": "r.pem", "tls_private_key": "r.key"}
    settings = ZenohSettings(
        mode="peer", router_listen=("tls/192.168.1.20:7448",), commanders=("station1",), **files
    ).as_router()
    assert settings.listen == ("tcp/127.0.0.1:7447", "tls/192.168.1.20:7448") and settings.connect == ()
    conf = zenoh_config(settings, "wmr1")
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert json.loads(conf.get_json("transport/link/tls/listen_certificate")) == "r.pem"
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    policy = access_control_policy("wmr1", settings)
    granted = {tuple(p["subjects"]): p["rules"] for p in policy["policies"]}
    assert granted[("commanders-cn",)][:3] == ["read-all-ask", "read-all-get", "command"]  # ROS 2: test_across_hosts
    command = next(r for r in policy["rules"] if r["id"] == "command")
    assert command["key_exprs"] == ["wmr/wmr1/servo/cmd_vel", "wmr/wmr1/control/**"] and command["messages"] == ["put"]
    # a loopback-only router (the robot's layout) has no access control to get in its way
    assert json.loads(zenoh_config(ZenohSettings().as_router()).get_json("access_control/enabled")) is False


def test_the_shipped_policy_is_the_generated_one_and_the_station_config_loads() -> None:
    from wmr_hil.config import load_toml, section
    from wmr_hil.transport import access_control_policy

    text = (ROOT / "deploy" / "zenoh-acl.json5").read_text()
    shipped = json.loads("\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//")))
    expected = access_control_policy(
        "wmr1", ZenohSettings(commanders=("station1",), observers=("viewer",), fleet=("wmr2",))
    )
    assert shipped == expected
    files = {"tls_root_ca": "ca.pem", "tls_certificate": "r.pem", "tls_private_key": "r.key"}
    router = ZenohSettings(
        router_listen=("tls/192.168.1.20:7448",), acl_file=str(ROOT / "deploy" / "zenoh-acl.json5"), **files
    )
    conf = zenoh_config(router.as_router(), "wmr1")  # Zenoh parses the shipped file as its access_control
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"
    station = section(ZenohSettings, load_toml(ROOT / "deploy" / "station.toml"), "zenoh")
    assert station.mode == "client" and all(e.startswith("tls/") for e in station.connect)


def test_user_password_from_a_dictionary_file(tmp_path: Path) -> None:
    """The router's dictionary ("user:password" lines) refuses a session without the right password,
    and one without any: every session, the robot's own included, then needs auth_user."""
    from tests.conftest import free_tcp_port

    (tmp_path / "dictionary").write_text("station1:secret1\nwmr1:robotpw\n")
    (tmp_path / "good").write_text("secret1\n")
    (tmp_path / "bad").write_text("secret2\n")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = ZenohSettings(connect=(endpoint,), auth_dictionary_file=str(tmp_path / "dictionary")).as_router()
    with open_session(router):
        client = ZenohSettings(connect=(endpoint,), auth_user="station1", auth_password_file=str(tmp_path / "good"))
        open_session(client).close()
        for refused in (
            ZenohSettings(connect=(endpoint,)),
            ZenohSettings(connect=(endpoint,), auth_user="station1", auth_password_file=str(tmp_path / "bad")),
        ):
            with pytest.raises(DeviceError):
                open_session(refused).close()
    with pytest.raises(ConfigError, match="auth_password_file"):
        zenoh_config(ZenohSettings(auth_user="station1", auth_password_file=str(tmp_path / "missing")))


def test_the_router_counts_a_samples_denial_not_a_declarations_checks() -> None:
    """Lines of Zenoh 1.10's access-control trace (ANSI colours as it writes them to a pipe)."""
    from wmr_hil.nodes.router import Denial, DenialCounter

    zid = "292cc06815d5a6f89916ab6cb18dd988"
    subject = f"{zid} on Interface(vr)+CertCommonName(viewer)+Transport(Tls)+{zid}"
    head = "\x1b[2m2026-12-22T08:01:52.688866Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-0 ThreadId(10) \x1b[2mzenoh::net::routing"
    head += "::interceptor::access_control\x1b[0m\x1b[2m:\x1b[0m "
    key = "wmr/wmr1/servo/cmd_vel"
    lines = [
        f"ACL (ingress): caching permissions for `{key}` ...",
        f"{subject} is authorized to Query (ingress) on {key}",
        f"{subject} is unauthorized to Reply (ingress) on {key}",
        f"{subject} is unauthorized to Put (ingress) on {key}",
        f"{subject} is unauthorized to Delete (ingress) on {key}",
        f"ACL (egress): caching permissions for `{key}` ...",
        f"{subject} is authorized to Put (egress) on {key}",
        f"Using cached result: {zid} is unauthorized to Put (ingress) on {key}",  # a sample: counted
        f"Using cached result: {zid} is authorized to Put (egress) on {key}",
        f"{subject} is unauthorized to Put (ingress) on wmr/wmr1/can/can0",  # a key never declared: counted
    ]
    counter = DenialCounter()
    found = [counter.count(head + line + "\n") for line in lines]
    assert [d for d in found if d is not None] == [
        Denial("viewer", "Put", key),
        Denial("viewer", "Put", "wmr/wmr1/can/can0"),
    ]
    assert counter.total == 2 and counter.by_identity_key[("viewer", key)] == 1
