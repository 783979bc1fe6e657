"""``wmr-hil robot``: the camera grabber, the servo and the motor driver in one process.

    wmr-hil robot --config deploy/wmr-hil.toml

The same parts as ``wmr-hil camera``, ``wmr-hil servo`` and ``wmr-hil base``, read from the same
tables, but a frame's answer never leaves the process before it reaches the bus: one thread grabs
a frame, finds its points, runs the servo on them and hands the command to the driver, which
validates it and sends the wheel command at once. Tracks, commands, servo state, odometry and
each part's Health still go out on Zenoh under the three parts' own names (the tracks, the command
and the state after the CAN frame), so the monitor, the recorder and ``replay`` see the robot as
they see the three processes.

Why a second layout: on a small computer the three processes cost two Zenoh hops and two thread
wake-ups per frame, each 0.1-0.3 ms on a loaded 2-core machine (``python -m bench.e2e``), which is
more than the whole in-process path. The three processes remain the layout for parts on separate
hosts, or a camera that may crash without taking the driver down.

Safety is as with three processes: the driver's command watchdog runs in the main thread and stops
the wheels when the frame thread stops answering (a hung camera, a lost target); the systemd
watchdog is kicked only while the frame thread is alive and not stuck in one grab.

Who drives is decided as with three processes (wmr_hil/command_gate.py): a station's stop above all,
this process's servo while it servoes (it holds the servo role in-process, ``IN_PROCESS``: its
commands reach the driver as a function call, never through Zenoh), and teleop (``wmr-hil
ros2-bridge``, the session holding the teleop role) while the servo is idle. So the driver
subscribes to ``cmd_vel`` for teleop's commands (``ComposedCommands``): its own servo's, which it
gets back there after publishing them, are dropped before they are decoded; any other sender's
are the gate's to refuse (WRONG_SENDER, counted in Health ``rejected_sender``). The servo's
commands and teleop's come from two threads (the frame thread and Zenoh's), so one lock takes them
to the driver in turn; teleop's, at the bridge's 20 Hz, hold it for one check and one CAN send.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import zenoh

from wmr_hil import sdnotify, topics
from wmr_hil.command_gate import IN_PROCESS, TELEOP_ROLE, CommandGate, RoleWatcher, sample_sender
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.drivers.base_driver import BaseSettings, base_config, driver_from_settings
from wmr_hil.drivers.camera import Camera, GrabberSettings, SourceLostError, camera_from_config, grabber_settings
from wmr_hil.kinematics.odometry import OdometryTrack
from wmr_hil.messages import HealthLevel, VelocityCommand
from wmr_hil.nodes import base, camera, servo
from wmr_hil.nodes.process import DefaultsFormatter, bus_opener, exits_with
from wmr_hil.pm_qos import CpuLatencyRequest, HostSettings
from wmr_hil.runtime import Node
from wmr_hil.station_stop import StationStop
from wmr_hil.transport import ZenohSettings
from wmr_hil.vision.targets import TargetPipeline

log = logging.getLogger("wmr_hil.robot")

#: s without a new grab before the frame thread counts as stuck (the systemd watchdog is not kicked).
STUCK_AFTER = 1.5


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="wmr-hil robot", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    p.add_argument("--config", type=Path, help="TOML with the tables of camera, servo and base")
    camera.add_grabber_arguments(p)
    p.add_argument("--servo-teach", help="the servo's teach file (overrides [servo] teach_file)")
    p.add_argument("--can", help="override [base] can: socketcan:can0, slcan:/dev/ttyUSB0@500000, zenoh:can0")
    p.add_argument("--stats-period", type=float, default=10.0, help="seconds between driver status logs")
    p.add_argument("--latency-log", type=Path, help="write frame_stamp_ns,arrival_ns,sent_ns per command (CSV)")
    p.add_argument(
        "--camera-latency-log", type=Path, help="write stamp_ns,grabbed_ns,handed_to_servo_ns per frame (CSV)"
    )
    return p.parse_args(argv)


class FrameThread:
    """The camera loop (grab -> points -> servo -> driver) on its own thread, watched by the main loop."""

    def __init__(self, node: Node, process: camera.CameraProcess, servo_process: servo.ServoProcess) -> None:
        self.node = node
        self.process = process
        self.servo = servo_process
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="frames", daemon=True)

    def _run(self) -> None:
        try:
            camera.run(self.node, self.process.camera, self.process, 0, on_tracks=self.servo.take, systemd=False)
        except SourceLostError as err:  # a replayed recording cut short or its medium gone: one line, exit 1
            self.error = err
            log.error("%s: stopping", err)
        except BaseException as err:  # the process must stop (and the wheels with it), never run on half
            self.error = err
            log.exception("the frame thread failed: stopping")
        finally:
            self.node.stopping.set()

    def alive(self) -> bool:
        """Running and not stuck in one grab for more than STUCK_AFTER s."""
        return self.thread.is_alive() and time.monotonic() - self.process.last_step < STUCK_AFTER


class ComposedCommands:
    """The driver's commands in one process: its own servo's handed over by the frame thread
    (``from_servo``), teleop's from Zenoh (``on_sample``), one at a time into ``commands``."""

    def __init__(self, commands: base.CommandInput, own_sender: str) -> None:
        self.commands = commands
        self.own_sender = own_sender  # the servo part's session: its published commands come back here
        self.servo: servo.ServoProcess | None = None  # set once built: it says whether the servo is idle
        self.echoes = 0  # the servo's own commands seen again on cmd_vel, dropped (driven already)
        self._lock = threading.Lock()

    def from_servo(self, cmd: VelocityCommand) -> None:
        """The servo's command, before it is published (ServoProcess's ``on_command``); idle as the
        servo's mode says (``servo.IDLE_MODES``: the mark its published command carries)."""
        out = self.servo.last_output if self.servo is not None else None
        idle = out is not None and out.mode in servo.IDLE_MODES
        with self._lock:
            self.commands.apply(cmd, idle=idle)

    def on_sample(self, sample: zenoh.Sample) -> None:
        """A command on ``cmd_vel`` (Zenoh's thread): teleop's, or anyone's for the gate to refuse."""
        if sample_sender(sample) == self.own_sender:
            self.echoes += 1
            return
        with self._lock:
            self.commands(sample)


@dataclass(frozen=True)
class RobotParts:
    """What the config builds, before anything is opened."""

    robot: str
    host: HostSettings
    zenoh: ZenohSettings
    grabber: GrabberSettings
    pipeline: TargetPipeline
    servo: servo.ServoSetup
    base: BaseSettings
    camera: Camera
    base_options: Any = None  # [base.<protocol>] (None: its defaults)


def build_parts(data: dict[str, Any], args: argparse.Namespace) -> RobotParts:
    """The three parts from one config document, as their own processes would build them."""
    overrides = camera.grabber_overrides(args)
    grabber = grabber_settings(data, overrides)
    scene = camera.scene_from_config(data, need_target=not grabber.teach_file)
    taught, intrinsics = camera.taught_image(grabber, scene)
    drive = base_config(data, {"can": args.can})
    return RobotParts(
        robot=section(RobotSettings, data, "robot").name,
        host=section(HostSettings, data, "host"),
        zenoh=section(ZenohSettings, data, "zenoh"),
        grabber=grabber,
        pipeline=camera.build_pipeline(grabber, taught, intrinsics, mount=scene.mount),
        servo=servo.build_servo(data, args.servo_teach),
        base=drive.settings,
        camera=camera_from_config(grabber, data, scene, overrides),
        base_options=drive.options,
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    sys.setswitchinterval(base.SWITCH_INTERVAL)
    with exits_with(1, log, config_status=2):  # bad config 2; a part that cannot be built (its device) 1
        parts = build_parts(load_toml(args.config) if args.config else {}, args)
    with exits_with(1, log), contextlib.ExitStack() as stack:
        latency_log = _open_log(stack, args.latency_log)
        return serve(parts, stack, args.stats_period, latency_log, _open_log(stack, args.camera_latency_log))


def _open_log(stack: contextlib.ExitStack, path: Path | None) -> TextIO | None:
    return stack.enter_context(open(path, "w", buffering=1)) if path else None


def serve(
    parts: RobotParts,
    stack: contextlib.ExitStack,
    stats_period: float = 10.0,
    latency_log: TextIO | None = None,
    camera_log: TextIO | None = None,
) -> int:
    """Open the nodes, the camera and the bus (onto ``stack``), run until stopped; 1 if the frame thread failed."""
    # Three nodes, one per part, so Health, liveliness and counters read as with three processes;
    # the driver's node handles SIGINT/SIGTERM and its stop flag stops the others.
    stack.enter_context(CpuLatencyRequest(parts.host.cpu_dma_latency_us))
    driver_node = stack.enter_context(Node(base.PROCESS, parts.robot, parts.zenoh))
    stopping = driver_node.stopping
    grabber = parts.grabber
    camera_name = "camera" if grabber.camera == "cam0" else f"camera-{grabber.camera}"

    def part_node(name: str) -> Node:
        return stack.enter_context(Node(name, parts.robot, parts.zenoh, handle_signals=False, stopping=stopping))

    camera_node = part_node(camera_name)
    servo_node = part_node("servo")
    frames = stack.enter_context(parts.camera)
    open_can = bus_opener(parts.base.can, parts.robot, driver_node.session)
    driver = stack.enter_context(
        driver_from_settings(parts.base, open_can(), options=parts.base_options, reopen=open_can)
    )
    gate = CommandGate(holder=IN_PROCESS)  # the servo role: this process's servo, by function call
    commands = base.CommandInput(driver_node, driver, latency_log, gate)
    composed = ComposedCommands(commands, str(servo_node.session.zid()))
    setup = parts.servo
    servo_process = composed.servo = servo.ServoProcess(
        servo_node,
        setup.servo,
        setup.intrinsics,
        grabber.camera,
        subscribe=False,
        on_command=composed.from_servo,
        max_track_age=setup.settings.max_track_age,
        odometry=OdometryTrack(kinematics=parts.base.drive_kinematics()),  # the driver's odometry, via Zenoh
        mount=setup.mount,  # [mount]: the frames' points through its level camera
        level=setup.level,  # [servo] level_estimate: the online tilt estimate, its fits on a worker thread
    )
    commands.stop = StationStop(driver_node, driver)  # before the first command: a stop that stood holds it
    RoleWatcher(driver_node.session, parts.robot, gate, TELEOP_ROLE)  # ros2-bridge: while the servo is idle
    driver_node.subscribe(topics.cmd_vel(parts.robot), composed.on_sample)
    camera_process = camera.CameraProcess(camera_node, frames, parts.pipeline, grabber, camera_log)
    stack.callback(camera_process.close)
    frame_thread = FrameThread(camera_node, camera_process, servo_process)
    log.info(
        "robot up: camera %s (%s backend), law %s, %s base on %s, all in one process",
        grabber.camera,
        grabber.backend,
        setup.servo.config.law,
        parts.base.kinematics,
        parts.base.can,
    )
    try:
        frame_thread.thread.start()
        base.run(
            driver_node,
            driver,
            stats_period,
            latency_log,
            commands=commands,
            alive=frame_thread.alive,
            on_status=lambda: servo_node.publish_health(HealthLevel.OK if frame_thread.alive() else HealthLevel.ERROR),
        )
    finally:
        stopping.set()
        sdnotify.stopping()  # closing the camera, the bus and three sessions has no loop to kick the watchdog
        frame_thread.thread.join(5.0)
        if setup.level is not None and setup.level.executor is not None:  # as ``wmr-hil servo`` does
            setup.level.close()  # a fit still running is not waited for beyond its own end
            setup.level.executor.shutdown(wait=False, cancel_futures=True)
        base.log_latency(driver)
        log.info("driver %s", driver.stats)
    return 1 if frame_thread.error is not None else 0
