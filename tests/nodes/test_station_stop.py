"""A station's stop holds against a running servo (wmr_hil/station_stop.py).

The rule alone (StopLatch), the driver's command path with the latch (CommandInput on a recording
driver), and end to end on loopback: ``wmr-hil router``, ``wmr-hil base`` and ``wmr-hil sim-base``
on the demo's config (the CAN bus carried over Zenoh), a servo stand-in holding the servo role and
putting 0.3 m/s at 50 Hz, and ``wmr-hil station --stop`` / ``--mode run``. The identity check (an
observer's ``run`` denied by the router's access control) is tests/test_across_hosts.py's.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from wmr_hil import topics
from wmr_hil.command_gate import IN_PROCESS, CommandGate, ServoRole
from wmr_hil.config import load_toml, section
from wmr_hil.messages import Odometry, VelocityCommand
from wmr_hil.ros2 import Twist
from wmr_hil.ros2_arbitration import Arbiter, ArbitrationSettings, Driver
from wmr_hil.station_stop import (
    HELD,
    RUN,
    RUNNING,
    STOP,
    Change,
    HeldWatcher,
    StationStop,
    StopLatch,
    held_key,
    request_text,
)
from wmr_hil.transport import ZenohSettings, open_session

ROBOT = "wmr1"


# --- the rule --------------------------------------------------------------------------------------


def test_stop_holds_until_run_and_nothing_else_lifts_it() -> None:
    latch = StopLatch()
    assert not latch.held
    assert latch.on_request(STOP) == Change(True, True)
    assert latch.on_request(STOP) == Change(True, False)  # a second stop changes nothing
    for other in ("", "resume", "RUN", "stop now", "\x00run"):
        assert latch.on_request(other) is None
    assert latch.held and latch.unknown == 5 and latch.stops == 1
    assert latch.on_request(RUN) == Change(False, True)
    assert latch.on_request(RUN) == Change(False, False)
    assert not latch.held


def test_request_text_is_short_ascii_stripped() -> None:
    assert request_text(b" stop\n") == "stop"
    assert request_text(b"run" + b" " * 20) == ""  # longer than a request: none
    assert request_text(b"\xffrun") != "run"


def test_the_ros2_arbiter_holds_by_the_same_latch() -> None:
    arbiter = Arbiter(ArbitrationSettings())
    assert arbiter.on_mode("stop", 0.0) is not None and arbiter.stopped
    assert arbiter.on_mode("resume", 0.1) is None and arbiter.stopped  # only "run" lifts it
    assert arbiter.on_teleop(Twist(linear_x=0.2), 0.2) is None and arbiter.refused["stopped"] == 1
    assert arbiter.tick(0.3).driver is Driver.STOP
    arbiter.on_mode("run", 0.4)
    assert not arbiter.stopped and arbiter.on_teleop(Twist(linear_x=0.2), 0.5).driver is Driver.TELEOP


# --- the driver's command path ---------------------------------------------------------------------


class _Publisher:
    def __init__(self) -> None:
        self.puts: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.puts.append(payload)


class _Node:
    """What StationStop and CommandInput use of a Node."""

    robot = ROBOT

    def __init__(self) -> None:
        from wmr_hil.runtime import Counters

        self.counters = Counters()
        self.published: dict[str, _Publisher] = {}
        self.subscribed: dict[str, Any] = {}

    def publisher(self, key: str, **_: Any) -> _Publisher:
        return self.published.setdefault(key, _Publisher())

    def subscribe(self, key: str, callback: Any) -> None:
        self.subscribed[key] = callback


class _Driver:
    link_down = False  # CommandInput refuses commands while the CAN link is down (issue 17)

    def __init__(self) -> None:
        self.commands: list[tuple[float, float]] = []

    def command(self, v: float, w: float, **_: Any) -> int:
        self.commands.append((v, w))
        return time.time_ns()


def test_while_held_every_accepted_command_is_driven_as_zero() -> None:
    from wmr_hil.nodes.base import CommandInput

    node, driver = _Node(), _Driver()
    commands = CommandInput(node, driver, None, CommandGate(holder=IN_PROCESS))  # type: ignore[arg-type]
    commands.stop = StationStop(node, driver, recall=False)  # type: ignore[arg-type]
    assert topics.control(ROBOT, "mode") in node.subscribed

    def servo(seq: int) -> None:
        now = time.time_ns()
        commands.apply(VelocityCommand(now, seq, 0.3, 0.1, now, seq))

    servo(1)
    commands.stop.request(STOP)  # the zero at once, then the servo's commands as zero
    servo(2)
    servo(3)
    commands.stop.request("go")  # not a request: still held
    servo(4)
    commands.stop.request(RUN)
    servo(5)
    assert driver.commands == [(0.3, 0.1), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.3, 0.1)]
    assert commands.stop.zeroed == 3
    states = node.published[held_key(ROBOT)].puts
    assert states == [HELD, HELD, HELD, HELD, RUNNING]  # the stop, each zeroed command, the resume
    # a command the gate refuses is still refused while held (the latch is behind the gate)
    commands.stop.request(STOP)
    now = time.time_ns()
    commands.apply(VelocityCommand(now, 5, 0.3, 0.0, now, 5))  # seq not newer
    assert driver.commands[-1] == (0.0, 0.0) and commands.rejects.total == 1


# --- end to end on loopback ------------------------------------------------------------------------


def _spawn(verb: str, config: Path, log: Path, *args: str) -> subprocess.Popen:
    with open(log, "w") as err:
        return subprocess.Popen(
            [sys.executable, "-m", "wmr_hil.cli", verb, "--config", str(config), *args],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


class _Watch:
    """The driver's odometry speeds and latch states as they arrive."""

    def __init__(self) -> None:
        self.v: list[float] = []
        self.arrived: list[float] = []  # monotonic s, per odometry sample
        self.states: list[bytes] = []
        self.held_at: float | None = None  # monotonic s the first "held" arrived
        self.lock = threading.Lock()

    def on_odom(self, sample: Any) -> None:
        with self.lock:
            self.v.append(Odometry.decode(sample.payload.to_bytes()).v)
            self.arrived.append(time.monotonic())

    def on_held(self, sample: Any) -> None:
        with self.lock:
            self.states.append(sample.payload.to_bytes())
            if self.held_at is None and self.states[-1] == HELD:
                self.held_at = time.monotonic()

    def mark(self) -> int:
        with self.lock:
            return len(self.v)

    def since(self, mark: int) -> list[float]:
        with self.lock:
            return self.v[mark:]

    def wait(self, condition: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return
            time.sleep(0.05)
        raise AssertionError(f"{what}: not within {timeout} s (last speeds {self.v[-5:]}, states {self.states[-3:]})")


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class _Robot:
    """``wmr-hil router``, ``sim-base`` and ``base`` on the demo's config; the base can be restarted."""

    def __init__(self, folder: Path) -> None:
        from wmr_hil.closed_loop.scenario import scenario_from_dict
        from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict

        scenario = demo_scenario_dict()
        self.folder = folder
        self.config = Demo(scenario_from_dict(scenario), scenario, folder, DemoSettings()).prepare()
        data = load_toml(self.config)
        self.name: str = data["robot"]["name"]
        self.settings = section(ZenohSettings, data, "zenoh")
        self.procs = {"router": _spawn("router", self.config, folder / "router.log")}
        time.sleep(0.3)
        for verb in ("sim-base", "base"):
            self.procs[verb] = _spawn(verb, self.config, folder / f"{verb}.log")

    def restart_base(self) -> None:
        _stop(self.procs["base"])
        self.procs["base"] = _spawn("base", self.config, self.folder / "base-restarted.log")

    def close(self) -> None:
        for proc in reversed(self.procs.values()):
            _stop(proc)


class _SessionNode:
    """What HeldWatcher uses of a Node, on a plain session: the servo stand-in's memory of the latch."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.session, self.robot = session, robot

    def subscribe(self, key: str, callback: Any) -> None:
        self.session.declare_subscriber(key, callback)


@pytest.fixture
def robot(tmp_path: Path) -> Iterator[_Robot]:
    world = _Robot(tmp_path)
    try:
        yield world
    finally:
        world.close()


@pytest.mark.slow
def test_a_station_stop_holds_against_a_running_servo_and_a_driver_restart_until_run(robot: _Robot) -> None:
    config, name = robot.config, robot.name
    watch = _Watch()
    stop_servo = threading.Event()
    with open_session(robot.settings) as session:
        session.declare_subscriber(topics.odometry(name), watch.on_odom)
        session.declare_subscriber(held_key(name), watch.on_held)
        pub = session.declare_publisher(topics.cmd_vel(name))
        role = ServoRole(session, name, pub)
        memory = HeldWatcher(_SessionNode(session, name))  # type: ignore[arg-type]  # as the servo holds it

        def servo() -> None:  # the servo's stream: 0.3 m/s on every "frame", whatever happens
            seq = 0
            while not stop_servo.wait(0.02):
                seq += 1
                now = time.time_ns()
                pub.put(VelocityCommand(now, seq, 0.3, 0.0, now, seq).encode(), source_info=role.source_info(seq))

        thread = threading.Thread(target=servo, daemon=True)
        thread.start()
        try:
            # Liveness bounds only (a loaded host takes seconds to start Python and Zenoh).
            watch.wait(lambda: any(v > 0.25 for v in watch.since(0)), 60, "the servo drives the base")
            stop = subprocess.run(
                [sys.executable, "-m", "wmr_hil.cli", "station", "--config", str(config), "--stop", "--duration", "0"],
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert stop.returncode == 0, stop.stderr
            watch.wait(lambda: HELD in watch.states, 10, "the driver reports the latch")
            mark = watch.mark()
            watch.wait(lambda: any(abs(v) < 1e-6 for v in watch.since(mark)), 10, "the wheels reach zero")
            zero_at = mark + next(i for i, v in enumerate(watch.since(mark)) if abs(v) < 1e-6)
            assert watch.held_at is not None
            # A figure, printed: from the latch's first "held" to the first odometry at zero and below 0.25 m/s.
            first = next(i for i, t in enumerate(watch.arrived) if t >= watch.held_at)
            zero = next(i for i in range(first, len(watch.v)) if abs(watch.v[i]) < 1e-6)
            slower = next(i for i in range(first, len(watch.v)) if watch.v[i] < 0.25)
            after_ms = [(watch.arrived[i] - watch.held_at) * 1e3 for i in (slower, zero)]
            print(f"\nafter 'held': odometry below 0.25 m/s in {after_ms[0]:.0f} ms, zero in {after_ms[1]:.0f} ms")
            held_from = watch.mark()
            time.sleep(2.0)  # the servo keeps putting 0.3 m/s meanwhile
            held = watch.since(zero_at)
            assert len(watch.since(held_from)) > 10, "odometry kept coming while held"
            assert max(abs(v) for v in held) < 1e-6, "a servo command moved a held robot"
            assert watch.states[-1] == HELD  # put again with the servo's commands, zeroed
            # the driver restarted (systemd, a crash) while held: it asks, the servo remembers, it holds
            assert memory.held
            robot.restart_base()
            restarted = watch.mark()
            watch.wait(lambda: len(watch.since(restarted)) > 50, 60, "the restarted driver's odometry")
            time.sleep(1.0)  # the servo keeps putting 0.3 m/s
            assert max(abs(v) for v in watch.since(restarted)) < 1e-6, "a restarted driver forgot the stop"
            assert "stood before this driver started" in (robot.folder / "base-restarted.log").read_text()
            station = [sys.executable, "-m", "wmr_hil.cli", "station", "--config", str(config)]
            run = subprocess.run(
                [*station, "--mode", "run", "--duration", "0"],
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert run.returncode == 0, run.stderr
            mark = watch.mark()
            watch.wait(lambda: any(v > 0.25 for v in watch.since(mark)), 10, "the servo drives again after run")
            assert watch.states[-1] == RUNNING
        finally:
            stop_servo.set()
            thread.join(5)
            role.close()


def test_the_servo_reports_held_by_station_once_per_episode(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    node = _Node()
    watcher = HeldWatcher(node, logging.getLogger("wmr_hil.servo"), answer=False)  # type: ignore[arg-type]
    assert held_key(ROBOT) in node.subscribed and not watcher.held
    with caplog.at_level(logging.INFO, logger="wmr_hil.servo"):
        for state in (HELD, HELD, HELD, RUNNING, HELD):
            watcher.set(state)
    assert watcher.held
    held_lines = [r for r in caplog.records if r.levelno == logging.WARNING and "held by station" in r.getMessage()]
    assert len(held_lines) == 2  # two episodes, one line each
