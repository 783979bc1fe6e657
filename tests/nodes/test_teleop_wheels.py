"""Teleop drives the wheels under the arbitration of issue 19 item 2 (wmr_hil/command_gate.py).

The driver's command path first, without processes: an idle servo's zeros set aside while teleop
drives, teleop's refusals counted and logged once per episode, and a switch from the servo to
teleop going through the driver's ramp. Then at the wheels, on loopback: ``wmr-hil router``,
``sim-base``, ``base`` (the CAN bus over Zenoh) and ``ros2-bridge`` on the demo's config, a servo
stand-in holding the servo role, and a plain Zenoh session playing a ROS 2 teleop node: a CDR
geometry_msgs/msg/Twist on rmw_zenoh's key with its 33-byte attachment. The base's odometry (the
simulated base's wheel feedback over CAN) says what the wheels do.
"""

from __future__ import annotations

import itertools
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from wmr_hil.drivers.base_driver import BaseSettings, LoopbackBase

from wmr_hil import topics
from wmr_hil.command_gate import IDLE_MARK, IN_PROCESS, TELEOP_ROLE, CommandGate, ServoRole, Verdict, sample_sender
from wmr_hil.messages import Health, VelocityCommand
from wmr_hil.station_stop import HELD
from wmr_hil.transport import open_session

from .test_station_stop import _Node, _Robot, _spawn, _stop, _Watch

# --- the driver's command path ---------------------------------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class _Driver:
    """What CommandInput uses of a driver: the commands it drives."""

    link_down = False

    def __init__(self) -> None:
        self.commands: list[tuple[float, float]] = []

    def command(self, v: float, w: float, **_: Any) -> int:
        self.commands.append((v, w))
        return time.time_ns()


def _command_input(driver: Any) -> Any:
    from wmr_hil.nodes.base import CommandInput

    gate = CommandGate(holder=IN_PROCESS)
    gate.set_holder("bridge", TELEOP_ROLE)
    return CommandInput(_Node(), driver, None, gate)  # type: ignore[arg-type]



def _a_station_stop_holds(config, watch) -> None:
    """A station's stop: the driver reports the latch, the wheels reach zero and stay exactly zero 1 s."""
    _station(config, "--stop")
    watch.wait(lambda: HELD in watch.states, 10, "the driver reports the latch")
    mark = watch.mark()
    watch.wait(lambda: any(abs(v) < 1e-6 for v in watch.since(mark)), 10, "the wheels reach zero")
    zero_at = mark + next(i for i, v in enumerate(watch.since(mark)) if abs(v) < 1e-6)
    time.sleep(1.0)
    assert max(abs(v) for v in watch.since(zero_at)) < 1e-6, "teleop moved a held robot"

def test_teleop_refused_while_the_servo_servos_is_counted_and_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    driver = _Driver()
    commands = _command_input(driver)
    with caplog.at_level(logging.WARNING, logger="wmr_hil.base"):
        for seq in range(1, 21):  # interleaved: the servo servoing, teleop trying
            now = time.time_ns()
            commands.apply(VelocityCommand(now, seq, 0.1, 0.0, now, seq), now)
            commands.apply(VelocityCommand(now, seq, 0.5, 0.0, now, 0), now + 1, sender="bridge")
    assert driver.commands == [(0.1, 0.0)] * 20  # teleop's never drove
    assert commands.rejects.by_reason[Verdict.SERVO_ACTIVE.value] == 20 and commands.node.counters.rejected == 20
    lines = [r for r in caplog.records if Verdict.SERVO_ACTIVE.value in r.getMessage()]
    assert len(lines) == 1, "one line per episode, however many servo commands pass meanwhile"
    # the servo goes idle: teleop drives at once, and the idle servo's zeros are set aside, not refused
    now = time.time_ns()
    commands.apply(VelocityCommand(now, 21, 0.0, 0.0, now, 21), now, idle=True)
    commands.apply(VelocityCommand(now, 21, 0.5, 0.0, now, 0), now + 1, sender="bridge")
    commands.apply(VelocityCommand(now, 22, 0.0, 0.0, now, 22), now + 2, idle=True)
    assert driver.commands[-2:] == [(0.0, 0.0), (0.5, 0.0)]
    assert commands.yielded == 1 and commands.node.counters.rejected == 20


def test_an_intruder_interleaved_with_the_servo_is_one_episode_until_it_falls_quiet(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import logging

    from wmr_hil.nodes.base import INTRUDER_QUIET_NS

    driver = _Driver()
    commands = _command_input(driver)
    now = time.time_ns()
    with caplog.at_level(logging.INFO, logger="wmr_hil.base"):
        for seq in range(1, 31):  # the servo at 30 Hz, an intruder's command between each two
            t = now + seq * 33_000_000
            commands.apply(VelocityCommand(t, seq, 0.1, 0.0, t, seq), t)
            commands.apply(VelocityCommand(t, seq, 0.5, 0.0, t, 0), t + 1, sender="mallory")
        later = now + 31 * 33_000_000 + INTRUDER_QUIET_NS  # no intruder for INTRUDER_QUIET_NS: over
        commands.apply(VelocityCommand(later, 31, 0.1, 0.0, later, 31), later)
        commands.apply(VelocityCommand(later, 32, 0.5, 0.0, later, 0), later + 1, sender="mallory")
    assert driver.commands == [(0.1, 0.0)] * 31
    assert commands.rejected_sender == 31
    wrong = Verdict.WRONG_SENDER.value
    starts = [r for r in caplog.records if r.levelno == logging.WARNING and wrong in r.getMessage()]
    ends = [r for r in caplog.records if r.getMessage().startswith("over after") and wrong in r.getMessage()]
    assert len(starts) == 2 and len(ends) == 1, "one episode, then a second after it fell quiet"


def test_each_role_counts_its_own_sequence_gaps() -> None:
    driver = _Driver()
    commands = _command_input(driver)
    now = time.time_ns()
    commands.apply(VelocityCommand(now, 500, 0.0, 0.0, now, 500), now, idle=True)  # the idle servo at seq 500
    commands.apply(VelocityCommand(now, 1, 0.2, 0.0, now, 0), now + 1, sender="bridge")  # teleop from 1
    commands.apply(VelocityCommand(now, 2, 0.2, 0.0, now, 0), now + 2, sender="bridge")
    commands.apply(VelocityCommand(now, 4, 0.2, 0.0, now, 0), now + 3, sender="bridge")  # teleop's 3 missed
    assert driver.commands[-1] == (0.2, 0.0) and commands.skipped == 1


def test_a_switch_from_the_servo_to_teleop_goes_through_the_driver_s_ramp() -> None:
    clock = _Clock()
    settings = BaseSettings(a_max=1.0, alpha_max=4.0, rate_hz=50.0, cmd_timeout=0.5)
    with LoopbackBase(settings, clock=clock) as driver:
        commands = _command_input(driver)
        speeds = []
        for k in range(1, 151):  # 3 s at 50 Hz: servo forward, idle, teleop backward
            clock.t += 0.02
            now = time.time_ns()
            if k <= 50:
                commands.apply(VelocityCommand(now, k, 0.4, 0.0, now, k), now)
            elif k <= 52:
                commands.apply(VelocityCommand(now, k, 0.0, 0.0, now, k), now, idle=True)
            else:
                commands.apply(VelocityCommand(now, k, -0.4, 1.0, now, 0), now, sender="bridge")
            driver.update()
            speeds.append(driver.output)
    assert speeds[49].v == pytest.approx(0.4) and speeds[-1].v == pytest.approx(-0.4)
    steps = [(b.v - a.v, b.w - a.w) for a, b in itertools.pairwise(speeds)]
    assert max(abs(dv) for dv, _ in steps) <= 1.0 * 0.02 + 1e-9  # a_max per 20 ms, never a jump
    assert max(abs(dw) for _, dw in steps) <= 4.0 * 0.02 + 1e-9


# --- at the wheels ---------------------------------------------------------------------------------------

#: rmw_zenoh's key of geometry_msgs/msg/Twist on /cmd_vel in domain 0, written out (design document form).
TWIST_KEY = (
    "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
)
TELEOP_V = 0.2  # m/s teleop asks for
SERVO_V = 0.05  # m/s the servo stand-in drives while servoing
#: Hz of the teleop node's Twists: a period (0.2 s) twice the driver's cmd_timeout (0.1 s), so the
#: wheels pass 0.15 m/s (0.15 s of the 1 m/s^2 ramp) only if the bridge holds teleop's command between them.
TELEOP_HZ = 5.0


def _twist_cdr(linear_x: float, angular_z: float) -> bytes:
    """geometry_msgs/msg/Twist as CDR little-endian: the encapsulation header, then six float64."""
    return b"\x00\x01\x00\x00" + struct.pack("<6d", linear_x, 0.0, 0.0, 0.0, 0.0, angular_z)


class _Teleop:
    """A ROS 2 teleop node as rmw_zenoh puts it: CDR, its key, the 33-byte attachment (seq, stamp, GID)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.v: float | None = None
        self._pub = session.declare_publisher(TWIST_KEY)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(1.0 / TELEOP_HZ):
            if self.v is not None:
                seq += 1
                attachment = struct.pack("<qqB16s", seq, time.time_ns(), 16, b"\x42" * 16)
                self._pub.put(_twist_cdr(self.v, 0.0), attachment=attachment)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


#: s between the servo stand-in's commands: 20 Hz, as many as the bridge's re-sends of teleop, so
#: teleop's commands, if they got through while the servo servoes, would pull the wheels well above SERVO_V.
SERVO_PERIOD = 0.05


class _Servo:
    """The servo's stream holding the servo role: "active" (SERVO_V), "idle" (zeros with IDLE_MARK,
    as the servo sends at the goal or with no goal), or "off" (its token undeclared)."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.mode = "idle"
        self._pub = session.declare_publisher(topics.cmd_vel(robot))
        self._role: ServoRole | None = ServoRole(session, robot, self._pub)
        self.sender = self._role.sender
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(SERVO_PERIOD):
            if self._role is None:
                continue
            seq += 1
            now = time.time_ns()
            active = self.mode == "active"
            cmd = VelocityCommand(now, seq, SERVO_V if active else 0.0, 0.0, now, seq)
            self._pub.put(
                cmd.encode(), source_info=self._role.source_info(seq), attachment=None if active else IDLE_MARK
            )

    def off(self) -> None:
        role, self._role = self._role, None
        if role is not None:
            time.sleep(2 * SERVO_PERIOD)  # its thread's last put done
            role.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.off()


class _Seen:
    """The driver's Health and the zero commands of senders other than the servo."""

    def __init__(self, servo_sender: str) -> None:
        self.rejected = 0
        self.bridge_zeros = 0
        self._servo = servo_sender
        self.lock = threading.Lock()

    def on_status(self, sample: Any) -> None:
        with self.lock:
            self.rejected = Health.decode(sample.payload.to_bytes()).rejected

    def on_cmd(self, sample: Any) -> None:
        cmd = VelocityCommand.decode(sample.payload.to_bytes())
        if sample_sender(sample) != self._servo and cmd.v_c == 0.0 and cmd.w_c == 0.0:
            with self.lock:
                self.bridge_zeros += 1


@pytest.fixture
def robot(tmp_path: Path) -> Iterator[_Robot]:
    world = _Robot(tmp_path)
    world.procs["ros2-bridge"] = _spawn("ros2-bridge", world.config, tmp_path / "ros2-bridge.log")
    try:
        yield world
    finally:
        world.close()


def _station(config: Path, *args: str) -> None:
    cmd = [sys.executable, "-m", "wmr_hil.cli", "station", "--config", str(config), *args, "--duration", "0"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


@pytest.mark.slow
def test_a_ros2_twist_moves_the_wheels_only_when_the_servo_is_idle_and_a_stop_beats_it(robot: _Robot) -> None:
    name = robot.name
    watch = _Watch()
    with open_session(robot.settings) as session:
        servo = _Servo(session, name)
        seen = _Seen(servo.sender)
        session.declare_subscriber(topics.odometry(name), watch.on_odom)
        session.declare_subscriber(topics.base_status(name), seen.on_status)
        session.declare_subscriber(topics.cmd_vel(name), seen.on_cmd)
        from wmr_hil.station_stop import held_key

        session.declare_subscriber(held_key(name), watch.on_held)
        teleop = _Teleop(session)
        try:
            # Bounds on waits are liveness bounds (a loaded host takes seconds to start Python and Zenoh).
            teleop.v = TELEOP_V
            watch.wait(lambda: any(v > 0.15 for v in watch.since(0)), 60, "teleop drives the idle servo's robot")

            # the servo servoing: its commands drive, teleop's are refused and counted
            servo.mode = "active"
            mark = watch.mark()
            watch.wait(lambda: _settled(watch.since(mark), SERVO_V), 10, "the servo takes over")
            with seen.lock:
                rejected_before = seen.rejected
            held_from = watch.mark()
            time.sleep(1.5)  # teleop keeps asking for 0.2 m/s meanwhile
            assert max(watch.since(held_from)) < 0.1, "teleop moved the wheels while the servo servoed"
            watch.wait(lambda: seen.rejected > rejected_before, 5, "the driver counts teleop's refusals")
            refusals = (robot.folder / "base.log").read_text().count("teleop while the servo is servoing")
            assert refusals == 1, "refusals logged once per episode"

            # idle again (at the goal): teleop drives
            servo.mode = "idle"
            mark = watch.mark()
            watch.wait(lambda: any(v > 0.15 for v in watch.since(mark)), 10, "teleop drives once the servo is idle")

            # a station's stop beats teleop, until run
            _a_station_stop_holds(robot.config, watch)
            _station(robot.config, "--mode", "run")
            mark = watch.mark()
            watch.wait(lambda: any(v > 0.15 for v in watch.since(mark)), 10, "teleop drives after run")

            # no servo running at all: teleop drives; then teleop falls silent: zero
            servo.off()
            mark = watch.mark()
            time.sleep(0.5)
            watch.wait(lambda: any(v > 0.15 for v in watch.since(mark)), 10, "teleop drives with no servo")
            with seen.lock:
                zeros_before = seen.bridge_zeros
            teleop.v = None
            mark = watch.mark()
            watch.wait(lambda: any(abs(v) < 1e-6 for v in watch.since(mark)), 10, "silence: the wheels to zero")
            watch.wait(lambda: seen.bridge_zeros > zeros_before, 5, "the bridge's zero after teleop_timeout")
            zero_at = mark + next(i for i, v in enumerate(watch.since(mark)) if abs(v) < 1e-6)
            time.sleep(0.5)
            assert max(abs(v) for v in watch.since(zero_at)) < 1e-6
        finally:
            teleop.close()
            servo.close()
    for proc in robot.procs.values():
        assert proc.poll() is None, f"a process exited: {proc.args}"
    _stop(robot.procs.pop("ros2-bridge"))


def _settled(speeds: list[float], target: float, n: int = 10) -> bool:
    """The last ``n`` odometry speeds within 0.02 m/s of ``target``."""
    return len(speeds) >= n and all(abs(v - target) < 0.02 for v in speeds[-n:])


# --- at the wheels, composed: ``wmr-hil robot`` (camera, servo and driver in one process) -----------------


@pytest.mark.slow
def test_composed_robot_teleop_drives_only_when_its_servo_is_idle_and_a_stop_beats_it(tmp_path: Path) -> None:
    """``wmr-hil demo --layout composed``'s processes (router, sim-base, robot) and ``ros2-bridge``: the
    robot's own servo servoes from 0.6 m behind the goal while teleop asks to reverse (refused, logged
    once, the servo converges), then teleop reverses the converged (idle) robot, and a station's stop
    holds it at zero. An intruder's commands meanwhile (no role) are refused and counted."""
    from wmr_hil.closed_loop.scenario import scenario_from_dict
    from wmr_hil.messages import ServoModeCode, ServoState
    from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict
    from wmr_hil.station_stop import held_key
    from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings

    data = demo_scenario_dict()
    data["start"] = {"x": -0.6, "y": 0.0, "theta": 0.0}
    demo = Demo(scenario_from_dict(data), data, tmp_path, DemoSettings(layout="composed"))
    config = demo.prepare()
    modes: list[int] = []
    watch = _Watch()
    bridge = None
    try:
        demo.start(config)
        bridge = _spawn("ros2-bridge", config, tmp_path / "ros2-bridge.log")
        with open_session(ZenohSettings("peer", (demo.endpoint,), ROBOT_PEER_LISTEN)) as session:
            session.declare_subscriber(topics.odometry(demo.robot), watch.on_odom)
            session.declare_subscriber(held_key(demo.robot), watch.on_held)
            session.declare_subscriber(
                topics.servo_state(demo.robot),
                lambda s: modes.append(ServoState.decode(s.payload.to_bytes()).mode),
            )
            rejected_sender: list[int] = []
            session.declare_subscriber(
                topics.base_status(demo.robot),
                lambda s: rejected_sender.append(Health.decode(s.payload.to_bytes()).rejected_sender),
            )
            intruder = session.declare_publisher(topics.cmd_vel(demo.robot))
            teleop = _Teleop(session)
            try:
                # Bounds on waits are liveness bounds (a loaded host takes seconds to start Python and Zenoh).
                watch.wait(lambda: ServoModeCode.RUNNING in modes, 60, "the servo servoes")
                teleop.v = -TELEOP_V  # reverse, where the servo drives forward
                log = tmp_path / "logs" / "robot.log"
                refusal = "teleop while the servo is servoing"
                watch.wait(lambda: refusal in log.read_text(), 30, "the driver refuses teleop while the servo servoes")
                for seq in range(1, 6):  # no role: the gate's WRONG_SENDER, in the servo's own stream
                    now = time.time_ns()
                    intruder.put(VelocityCommand(now, seq, 0.5, 0.0, now, seq).encode())
                    time.sleep(0.05)
                watch.wait(lambda: ServoModeCode.CONVERGED in modes, 60, "the servo converges despite teleop")
                assert min(watch.since(0)) > -0.05, "teleop reversed the robot while the servo servoed"
                warned = [line for line in log.read_text().splitlines() if "WARNING" in line and refusal in line]
                assert len(warned) == 1, "refusals logged once per episode"
                watch.wait(lambda: rejected_sender and rejected_sender[-1] >= 5, 10, "the intruder counted")

                mark = watch.mark()  # converged: idle, teleop drives
                watch.wait(lambda: any(v < -0.15 for v in watch.since(mark)), 20, "teleop reverses the idle robot")

                _a_station_stop_holds(config, watch)
            finally:
                teleop.close()
        assert demo.supervisor.dead() is None, "a process exited"
    finally:
        if bridge is not None:
            _stop(bridge)
        demo.stop_children()
