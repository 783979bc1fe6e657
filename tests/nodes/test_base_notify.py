"""The motor driver tells systemd READY=1 only once the base answers, then feeds the watchdog."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time

import pytest

from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict

pytestmark = pytest.mark.slow


def _spawn(verb: str, config, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "wmr_hil.cli", verb, "--config", str(config)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, **(env or {})},
    )


def _messages(sock: socket.socket, seconds: float, until: str | None = None) -> list[str]:
    """What arrives within ``seconds`` (or up to and including the first message containing ``until``)."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        with contextlib.suppress(TimeoutError):
            out.append(sock.recv(4096).decode())
            if until is not None and until in out[-1]:
                break
    return out


def test_base_is_ready_only_after_first_feedback_and_kicks_the_watchdog(tmp_path) -> None:
    data = demo_scenario_dict()
    demo = Demo(scenario_from_dict(data), data, tmp_path, DemoSettings())
    config = demo.prepare()
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.1)
    procs = []
    try:
        procs.append(_spawn("router", config))
        env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"}
        base = _spawn("base", config, env)
        procs.append(base)
        # Generous deadlines: a loaded machine takes seconds to start Python and open Zenoh.
        before = _messages(sock, 20.0, until="WATCHDOG=1")
        before += _messages(sock, 1.0)
        assert any("WATCHDOG=1" in m for m in before), "the loop must feed the watchdog while waiting"
        assert not any("READY=1" in m for m in before), "READY before any feedback from the base"
        procs.append(_spawn("sim-base", config))
        after = _messages(sock, 20.0, until="READY=1")
        assert any("READY=1" in m for m in after)
        kicks = [m for m in _messages(sock, 2.0) if "WATCHDOG=1" in m]
        assert len(kicks) >= 5  # every 0.2 s (half of WatchdogSec): about 10 in 2 s
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(10)
        sock.close()
