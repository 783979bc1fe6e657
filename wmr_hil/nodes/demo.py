"""``wmr-hil demo``: the whole stack on the simulated robot, every part its own process.

From one scenario (the TOML of ``wmr-hil sim`` plus optional process tables) it writes a run folder
with the processes' config and the teach file, starts the router, the simulated base (speaking CAN),
the motor driver, the simulated camera and the servo, shows a live progress line, and stops every
child on convergence, timeout, a child's failure or Ctrl-C. The run folder then holds
``summary.json`` (the keys of ``wmr-hil sim --json`` plus message rates and latencies), ``plot.png``
(with matplotlib, ``wmr-hil[plot]``) and each process's log. Exit status 0 only when the robot
converged.

With ``--layout composed`` (or ``[demo] layout = "composed"``) the motor driver, the camera and the
servo run as one process, ``wmr-hil robot``, as they can on the robot.

With ``--record`` (or ``[demo] record = true``) ``wmr-hil record`` runs too, right after the router,
and writes every topic, images included, to ``run.mcap`` in the run folder; it is stopped first (so
the file is finished while the robot still publishes), and the summary gains ``recording``: the
file and its message counts per key. ``wmr-hil replay run.mcap --check`` then reproduces the run.

With ``--view`` (or ``[demo] view = true``) ``wmr-hil view`` runs too, right after the router: a
Foxglove live view of the run on ws://127.0.0.1:8765 ([view] port; docs/view.md). It only listens;
the camera sends it images only while a Foxglove client watches them.

The parts are in ``wmr_hil.launch``: the supervisor of the processes, the monitor of the topics,
the run folder and its summary; this module holds the run's scenario and config and composes them.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from wmr_hil import topics
from wmr_hil.bundled import resolve_scenario
from wmr_hil.closed_loop.scenario import Scenario, default_scenario_dict, scenario_from_dict
from wmr_hil.closed_loop.simulate import project_target, teach_in_sim
from wmr_hil.config import dump_toml, load_toml, section
from wmr_hil.drivers.base_driver import PROTOCOLS, base_config
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.mount import mount_table
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.launch.monitor import Monitor, ProgressLine, open_monitor_session, wait_for_sample
from wmr_hil.launch.summary import (
    CONVERGED,
    INTERRUPTED,
    RECORDING_FILE,
    TIMEOUT,
    RunFolder,
    health_lines,
    process_failed,
    summarize,
    write_plot,
    write_summary,
)
from wmr_hil.launch.supervisor import Child, Supervisor, stop_on_signals
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.recording.can_log import CandumpLog, zenoh_channel
from wmr_hil.teach import TeachFile, save_teach
from wmr_hil.transport import ROBOT_PEER_LISTEN

log = logging.getLogger("wmr_hil.demo")

#: Start order; stopped in reverse (the recorder, when there is one, first).
PROCESSES = ("router", "sim-base", "base", "camera", "servo")
#: [demo] layout "composed": camera, servo and motor driver as one process (``wmr-hil robot``).
COMPOSED_PROCESSES = ("router", "sim-base", "robot")
LAYOUTS = ("processes", "composed")
#: The recorder starts right after the router, to hear the camera's first frame.
RECORDER = "record"
#: The Foxglove live view (``--view``), started right after the router (and the recorder).
VIEWER = "view"
#: s the recorder has after SIGTERM to finish its file (its footer and summary) before it is killed.
RECORDER_STOP_TIMEOUT = 10.0


def demo_scenario_dict() -> dict[str, Any]:
    """The built-in demo: the paper's law (27)-(28) on the built-in scenario's wall target, from 1.2 m
    straight behind the goal, where it converges (about 11 s) with the whole target in view.

    (The built-in ``wmr-hil sim`` start, (-1, 0.3, 0.3), has one dot outside the 640x480 image at t = 0,
    and from a sideways offset the paper's law turns the target out of view. examples/demo_polar_fov.toml
    runs ``polar_fov`` from 1 m behind and 0.2 m beside the goal: it reaches ~1 cm in 5-6 s, but its
    final turn on the spot can oscillate for tens of seconds in the processes' loop, so it is not the
    default.)
    """
    data = default_scenario_dict()
    data["start"] = {"x": -1.2, "y": 0.0, "theta": 0.0}
    data["controller"] = {"law": "fang2002"}
    return data


@dataclass(frozen=True)
class DemoSettings:
    """[demo]: how long to wait for convergence, and how long to linger after it."""

    timeout: float = 60.0
    settle: float = 0.5
    startup_timeout: float = 30.0
    record: bool = False  # also run `wmr-hil record` into run.mcap
    layout: str = "processes"  # or "composed": `wmr-hil robot` instead of base, camera and servo
    view: bool = False  # also run `wmr-hil view`, the Foxglove live view

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"[demo] layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        for key in ("timeout", "startup_timeout"):  # --timeout -5 started the stack and gave up at once
            if not getattr(self, key) > 0:
                raise ConfigError(f"[demo] {key} (--{key.replace('_', '-')}) must be > 0 s, got {getattr(self, key)}")
        if not self.settle >= 0:
            raise ConfigError(f"[demo] settle must be >= 0 s, got {self.settle}")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def process_config(data: dict[str, Any], scenario: Scenario, run_dir: Path, robot: str, endpoint: str) -> dict:
    """The config every child reads: the scenario's tables plus what the run decides (names, endpoints)."""
    cam = scenario.camera
    doc: dict[str, dict[str, Any]] = {
        "robot": {"name": robot},
        "host": dict(data.get("host", {})),
        # Peers of the router that link to each other directly (gossip), as on the robot.
        "zenoh": {"mode": "peer", "connect": [endpoint], "listen": list(ROBOT_PEER_LISTEN)},
        "camera": {
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "width": cam.width,
            "height": cam.height,
            "skew": cam.skew,
            "dist": list(cam.dist),
        },
        "target": {"points": scenario.target_points.tolist()},
        "start": {"x": scenario.start.x, "y": scenario.start.y, "theta": scenario.start.theta},
        "controller": dict(data.get("controller", {})),
        "servo": {"teach_file": str(run_dir / "teach.json"), **data.get("servo", {})},
        "grabber": {"backend": "sim", **data.get("grabber", {})},
        "base": {"can": "zenoh:can0", **data.get("base", {})},
        "sim_base": {"can": "zenoh:can0", **data.get("sim_base", {})},
    }
    if "view" in data:  # the live view's [view] (its port), only where the scenario has one
        doc["view"] = dict(data["view"])
    if not (scenario.mount.is_paper and scenario.true_mount.is_paper):  # docs/mount.md: believed and true
        doc["mount"] = mount_table(scenario.mount)
        sim = {**doc["grabber"].get("sim", {}), "mount": list(mount_table(scenario.true_mount).values())}
        # the dots identified against the taught image (the mounted camera's), not [target] seen from F*
        doc["grabber"] = {"teach_file": str(run_dir / "teach.json"), **doc["grabber"], "sim": sim}
    return doc


def write_teach_from_scenario(scenario: Scenario, path: Path) -> TeachFile:
    """The desired image: the target's exact projection from the goal F* (as ``teach --from-scenario``)."""
    img = project_target(scenario.target_points, Pose2D(0.0, 0.0, 0.0), scenario.camera, mount=scenario.true_mount)
    if not img.visible.all():
        raise ConfigError("the target is not entirely in view from the goal pose: nothing to teach")
    # n* as the simulator's teach measures it (its baseline's views at the odometry's poses), as
    # wmr-hil teach stores it: the demo's servo holds it from the start, as the sweep's does
    n_star = teach_in_sim(scenario)[2]
    target = {"kind": "dots", "source": "scenario"}
    teach = TeachFile(tuple(range(len(img.uv))), img.uv, scenario.camera, target, n_star=n_star)
    save_teach(teach, path)
    return teach


class Demo:
    """One run: its folder, its processes (``supervisor``), what the bus shows (``monitor``) and how
    it ended (``run`` returns the summary)."""

    def __init__(self, scenario: Scenario, data: dict[str, Any], run_dir: Path, settings: DemoSettings) -> None:
        self.scenario = scenario
        self.data = data
        self.run_dir = run_dir
        self.folder = RunFolder(run_dir)
        self.settings = settings
        self.supervisor = Supervisor(self.folder.logs)
        self.monitor = Monitor()
        self.stop = threading.Event()
        self.robot = f"demo{os.getpid()}"
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"

    @property
    def children(self) -> list[Child]:
        return self.supervisor.children

    @property
    def recording_path(self) -> Path:
        return self.folder.recording

    @property
    def processes(self) -> tuple[str, ...]:
        """The processes this run starts, in start order."""
        processes = COMPOSED_PROCESSES if self.settings.layout == "composed" else PROCESSES
        extra = (RECORDER,) * self.settings.record + (VIEWER,) * self.settings.view
        return (processes[0], *extra, *processes[1:])

    def _extra_args(self, verb: str) -> list[str]:
        """A process's arguments beyond ``--config`` (a subclass adds latency logs)."""
        if verb in ("base", "robot"):
            return ["--latency-log", str(self.folder.frame_to_can)]
        if verb == RECORDER:
            return ["--out", str(self.folder.recording)]
        return []

    def prepare(self) -> Path:
        """Write the run folder: scenario, teach file and the processes' config. Returns the config."""
        self.folder.logs.mkdir(parents=True, exist_ok=True)
        write_teach_from_scenario(self.scenario, self.folder.teach)
        self.folder.scenario.write_text(dump_toml(self.data))
        config = self.folder.config
        config.write_text(dump_toml(process_config(self.data, self.scenario, self.run_dir, self.robot, self.endpoint)))
        return config

    def start(self, config: Path) -> None:
        """Start every process, the router first. With a recorder, the servo starts once the camera
        publishes tracks: by then the camera has seen the recorder and sends it every image (it
        publishes images only to a subscriber it knows of), so each frame the recorded servo answers
        has its image in the file, and a replay from the first answered frame can begin at it."""
        for verb in self.processes:
            if verb == "servo" and self.settings.record:
                self._wait_for_tracks()
            self.supervisor.spawn(verb, ["--config", str(config), *self._extra_args(verb)])
            if verb == "router":
                time.sleep(0.2)

    def _wait_for_tracks(self) -> None:
        """Until the camera's first tracks, a child's exit or the startup timeout (then _watch says why)."""
        from wmr_hil.nodes.servo import ServoSettings

        camera = self.data.get("servo", {}).get("camera", ServoSettings.camera)
        key = topics.tracks(self.robot, camera)
        wait_for_sample(self.endpoint, key, self.settings.startup_timeout, lambda: self._dead_child() is not None)

    def child(self, verb: str) -> Child:
        return self.supervisor.child(verb)

    def _dead_child(self) -> Child | None:
        return self.supervisor.dead()

    def stop_children(self) -> None:
        """The recorder first and alone (it finishes its file while the rest still runs), then the
        others in reverse start order."""
        recorder = next((c for c in self.children if c.verb == RECORDER), None)
        if recorder is not None and not self.supervisor.stop_one(recorder, RECORDER_STOP_TIMEOUT):
            log.warning("the recorder was killed: %s is unfinished", self.folder.recording)
        self.supervisor.stop_all()

    def _open_monitor_session(self) -> zenoh.Session:
        """The monitor's session (a subclass may open another kind)."""
        return open_monitor_session(
            self.endpoint, self.settings.startup_timeout, lambda: self._dead_child() is not None
        )

    def run(self) -> dict[str, Any]:
        """Prepare, start, watch until the outcome, stop; the summary (also plot.png where it can)."""
        config = self.prepare()
        progress = ProgressLine()
        t_start = time.monotonic()
        outcome = TIMEOUT
        try:
            self.start(config)
            with self._open_monitor_session() as session:
                subscribers = self.monitor.subscribe(session, self.robot)
                can_log = self._can_log(session, config)
                try:
                    outcome = self._watch(progress, t_start)
                finally:
                    for subscriber in subscribers:
                        subscriber.undeclare()
                    if can_log is not None:
                        can_log.close()
        finally:
            progress.end()
            self.stop_children()
        write_plot(self.monitor.trace(), self.scenario, self.folder.plot)
        return summarize(
            self.scenario,
            self.monitor,
            outcome,
            time.monotonic() - t_start,
            self.folder,
            recorded=self.settings.record,
        )

    def _can_log(self, session: zenoh.Session, config: Path) -> CandumpLog | None:
        """``<channel>.log`` in the run folder: the bus the driver and the simulated base share, in
        candump format (wmr_hil/recording/can_log.py); None for a bus not carried over Zenoh."""
        spec = load_toml(config).get("base", {}).get("can", "")
        channel = zenoh_channel(spec)
        if channel is None:
            log.info("no CAN log: the bus %r is not carried over Zenoh", spec)
            return None
        return CandumpLog(session, self.robot, channel, self.folder.path / f"{channel}.log")

    def _watch(self, progress: ProgressLine, t_start: float) -> str:
        """Until convergence (held ``settle`` s), a child's exit, the timeout or ``stop``: the outcome."""
        deadline = t_start + self.settings.startup_timeout + self.settings.timeout
        while not self.stop.wait(0.1):
            dead = self._dead_child()
            if dead is not None:
                progress.end()
                log.error("%s exited with status %s; its log: %s", dead.verb, dead.proc.returncode, dead.log_path)
                return process_failed(dead.verb)
            now = time.monotonic()
            if self.monitor.settled(self.settings.settle, now):
                return CONVERGED
            if now > deadline or self.monitor.driven_for() > self.settings.timeout:
                return TIMEOUT
            progress.update(self.monitor, now)
        return INTERRUPTED


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil demo", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument(
        "--scenario", help="scenario TOML, or a bundled example's name such as polar_fov (default: the built-in demo)"
    )
    parser.add_argument("--run-dir", help="run folder (default: runs/<date-time>)")
    parser.add_argument("--timeout", type=float, help="seconds of simulated driving before giving up")
    parser.add_argument("--json", action="store_true", help="print summary.json on stdout at the end")
    parser.add_argument(
        "--record", action="store_true", default=None, help=f"also record every topic to {RECORDING_FILE}"
    )
    parser.add_argument("--view", action="store_true", default=None, help="also run the Foxglove live view")
    parser.add_argument(
        "--protocol",
        choices=sorted(PROTOCOLS),
        help="the base's protocol, driver and simulated base alike (default: [base] protocol, else wmr)",
    )
    parser.add_argument(
        "--layout",
        choices=LAYOUTS,
        help="processes: base, camera and servo each a process (default); composed: `wmr-hil robot`, one process",
    )
    args = parser.parse_args(argv)
    with exits_with(2, log):
        data = load_toml(resolve_scenario(args.scenario)) if args.scenario else demo_scenario_dict()
        if args.protocol is not None:  # [base] protocol reaches the driver and the simulated base alike
            data = {**data, "base": {**data.get("base", {}), "protocol": args.protocol}}
        base_config(data)  # [base] and its protocol's table, checked before a child starts
        scenario = scenario_from_dict(data)
        overrides = {"timeout": args.timeout, "record": args.record, "layout": args.layout, "view": args.view}
        settings = section(DemoSettings, data, "demo", overrides)
    folder = RunFolder(Path(args.run_dir or Path("runs") / time.strftime("%Y%m%d-%H%M%S")).resolve())
    demo = Demo(scenario, dict(data), folder.path, settings)
    with exits_with(1, log), stop_on_signals(demo.stop):
        summary = demo.run()
    write_summary(folder, summary)
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{summary['outcome']}: |e_t| = {summary.get('e_t_norm', math.nan):.4f} m, "
            f"|e_o| = {math.degrees(abs(summary.get('e_o', math.nan))):.2f} deg after "
            f"{summary.get('duration', 0):.1f} s; run folder {folder.path}"
        )
        for line in health_lines(summary, color=sys.stdout.isatty()):  # each process's Health, its faults marked
            print(line)
    return 0 if summary.get("converged") else 1
