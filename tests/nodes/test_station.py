"""wmr-hil station on loopback: what it prints of a robot, and its stop (tests/test_across_hosts.py
runs it across a network-namespace link, over TLS, against the robot's access control)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

from wmr_hil import topics
from wmr_hil.config import dump_toml
from wmr_hil.messages import Health, HealthLevel, Odometry, ServoState, VelocityCommand
from wmr_hil.nodes.station import RobotView, format_summary
from wmr_hil.transport import ZenohSettings, open_session


def _config(tmp_path: Path, router: ZenohSettings) -> Path:
    path = tmp_path / "station.toml"
    path.write_text(dump_toml({"robot": {"name": "wmr1"}, "zenoh": {"connect": list(router.connect)}}))
    return path


def _station(config: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "wmr_hil.cli", "station", "--config", str(config), "--json", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_the_station_prints_what_it_sees(tmp_path: Path, zenoh_router: ZenohSettings) -> None:
    stop = threading.Event()

    def robot() -> None:
        with open_session(zenoh_router) as s:
            seq = 0
            while not stop.is_set():
                seq += 1
                now = time.time_ns()
                s.put(topics.odometry("wmr1"), Odometry(now, seq, 0.5, -0.25, 0.1, 0.2, 0.0).encode())
                state = ServoState(now, seq, now, 2, 1, True, 4, 0, 1.0, 0.0, 0.01, -0.02, 1, 0, 0, 1, 1, 0)
                s.put(topics.servo_state("wmr1"), state.encode())
                s.put(topics.health("wmr1", "base"), Health(now, seq, 0, b"base", 1, 2, 0, 0, 50.0).encode())
                s.put(topics.odometry("wmr1"), b"garbage")
                stop.wait(0.05)

    thread = threading.Thread(target=robot, daemon=True)
    thread.start()
    try:
        out, err = _station(_config(tmp_path, zenoh_router), "--duration", "2", "--period", "0.4").communicate(60)
    finally:
        stop.set()
        thread.join(5)
    last = json.loads(out.strip().splitlines()[-1])
    assert last["linked"] and last["samples"] > 10 and last["rejected"] > 0, err
    assert last["odometry"]["x"] == 0.5 and last["servo"]["mode"] == "CONVERGED"
    assert last["health"]["base"] == {  # every counter of Health version 2 (issue 17)
        "level": "OK",
        "received": 1,
        "sent": 2,
        "rejected": 0,
        "dropped": 0,
        "rejected_sender": 0,
        "silent": 0,
        "frozen": 0,
        "rate_hz": 50.0,
    }


def test_stop_sends_a_zero_command_and_the_stop_mode(tmp_path: Path, zenoh_router: ZenohSettings) -> None:
    got: list[tuple[str, bytes]] = []
    with open_session(zenoh_router) as s:
        s.declare_subscriber(topics.cmd_vel("wmr1"), lambda x: got.append((str(x.key_expr), x.payload.to_bytes())))
        s.declare_subscriber(topics.control_all("wmr1"), lambda x: got.append((str(x.key_expr), x.payload.to_bytes())))
        proc = _station(_config(tmp_path, zenoh_router), "--stop", "--duration", "0")
        _, err = proc.communicate(60)
        assert proc.returncode == 0, err
        deadline = time.monotonic() + 5
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
    (cmd_key, cmd), (mode_key, mode) = got
    assert cmd_key == topics.cmd_vel("wmr1") and (VelocityCommand.decode(cmd).v_c, VelocityCommand.decode(cmd).w_c) == (
        0,
        0,
    )
    assert (mode_key, mode) == (topics.control("wmr1", "mode"), b"stop")


def test_without_a_router_the_station_exits_1(tmp_path: Path) -> None:
    config = _config(tmp_path, ZenohSettings(connect=("tcp/127.0.0.1:9",)))
    proc = _station(config, "--duration", "0")
    _, err = proc.communicate(60)
    assert proc.returncode == 1 and "cannot open a Zenoh session" in err


def test_the_text_line() -> None:
    view = RobotView()
    line = format_summary(view.summary("wmr1") | {"linked": False})
    assert line == "wmr1: 0 samples"


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = type("Payload", (), {"to_bytes": lambda _self: payload})()


def test_the_line_shows_the_drivers_stop_latch() -> None:
    from wmr_hil.station_stop import HELD, RUNNING, held_key

    view = RobotView()
    assert "held" not in view.summary("wmr1")  # not heard yet
    view.on_sample(_Sample(held_key("wmr1"), HELD))
    summary = view.summary("wmr1")
    assert summary["held"] is True and "HELD by a station's stop" in format_summary(summary)
    view.on_sample(_Sample(held_key("wmr1"), RUNNING))
    assert view.summary("wmr1")["held"] is False and "HELD" not in format_summary(view.summary("wmr1"))


def test_the_line_shows_each_processs_faults_marked_and_json_every_counter() -> None:
    """Issue 17: the loud failures' counters where the station's user sees them (synthetic Health)."""
    view = RobotView()
    now = time.time_ns()
    health = {
        "camera": Health(now, 1, int(HealthLevel.ERROR), b"camera", 0, 350, 0, 2, 30.0, 0, 1, 0),
        "servo": Health(now, 1, int(HealthLevel.OK), b"servo", 350, 340, 0, 0, 0.0),
        "base": Health(now, 1, int(HealthLevel.WARN), b"base", 500, 1000, 4, 0, 50.0, 7, 2, 1),
    }
    for name, msg in health.items():
        view.on_sample(_Sample(topics.health("wmr1", name), msg.encode()))
    view.on_sample(_Sample(topics.base_status("wmr1"), health["base"].encode()))
    summary = view.summary("wmr1")
    assert summary["health"]["camera"]["silent"] == 1 and summary["health"]["base"]["rejected_sender"] == 7
    assert set(summary["health"]) == {"base", "base/status", "camera", "servo"}
    line = format_summary(summary)
    assert "camera ERROR! 30Hz dropped 2! silent 1!" in line
    assert line.endswith(", servo OK 0Hz")  # no fault: nothing after its rate
    assert "base WARN! 50Hz rejected 4! rejected_sender 7! silent 2! frozen 1!" in line
    assert "received" not in line and "sent" not in line  # traffic, not faults
    assert "\x1b[1;31m" in format_summary(summary, color=True) and "\x1b" not in line
