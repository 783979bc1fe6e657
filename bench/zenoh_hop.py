"""Zenoh hop latency between processes, for tracks and commands: one way = RTT/2.

Both topologies: two clients of a router (every message crosses two TCP hops and the router), and two
peers of it that link directly through gossip (the robot's layout, deploy/wmr-hil.toml).
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from bench.stats import fmt, summarize_ns
from wmr_hil.messages import PointTracks, VelocityCommand
from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings, open_session

_ECHO = """
import sys, threading
from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings, open_session
peer = sys.argv[2] == "peer"
s = open_session(ZenohSettings(sys.argv[2], (sys.argv[1],), ROBOT_PEER_LISTEN if peer else ()))
pub = s.declare_publisher("bench/pong")
sub = s.declare_subscriber("bench/ping", lambda m: pub.put(m.payload.to_bytes()))
print("up", flush=True)
sys.stdin.read()
s.close()
"""


def _free_endpoint() -> str:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def run(n: int = 3000) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for mode, label in (("client", "via router"), ("peer", "peer to peer")):
        for name, s in _run_mode(mode, n).items():
            results[f"{name} {label}"] = s
            print(fmt(f"Zenoh one way {label}, {name}", s))
    return results


def _run_mode(mode: str, n: int) -> dict[str, Any]:
    endpoint = _free_endpoint()
    client = ZenohSettings(connect=(endpoint,))
    router = open_session(client.as_router())
    echo = subprocess.Popen(
        [sys.executable, "-c", _ECHO, endpoint, mode], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    results: dict[str, Any] = {}
    try:
        assert echo.stdout is not None and echo.stdout.readline().strip() == "up"
        session = open_session(ZenohSettings(mode, (endpoint,), ROBOT_PEER_LISTEN if mode == "peer" else ()))
        got = threading.Event()
        sub = session.declare_subscriber("bench/pong", lambda _m: got.set())
        pub = session.declare_publisher("bench/ping")
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        payloads = {
            "tracks (4 points)": PointTracks(1, 1, 0, (0, 1, 2, 3), np.zeros((4, 2))).encode(),
            "tracks (16 points)": PointTracks(1, 1, 0, tuple(range(16)), np.zeros((16, 2))).encode(),
            "command": VelocityCommand(1, 1, 0.1, 0.2, 1, 1).encode(),
        }
        for name, payload in payloads.items():
            samples = []
            for k in range(n + 100):
                got.clear()
                t0 = time.perf_counter_ns()
                pub.put(payload)
                if not got.wait(1.0):
                    continue
                if k >= 100:
                    samples.append((time.perf_counter_ns() - t0) // 2)
            results[name] = summarize_ns(samples)
        sub.undeclare()
        session.close()
    finally:
        if echo.stdin:
            echo.stdin.close()
        echo.wait(10)
        router.close()
    return results


if __name__ == "__main__":
    run()
