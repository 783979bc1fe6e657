"""Zenoh sessions are safe by default and the node lifecycle closes cleanly."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from wmr_hil import topics
from wmr_hil.errors import ConfigError, DeviceError
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, open_session, zenoh_config


def test_default_config_never_scouts_or_listens_wide() -> None:
    conf = zenoh_config(ZenohSettings())
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    router = zenoh_config(ZenohSettings().as_router())
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(router.get_json("scouting/multicast/enabled")) is False


def test_bad_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError):
        ZenohSettings(mode="satellite")
    with pytest.raises(ConfigError):
        ZenohSettings(connect=("localhost",))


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
