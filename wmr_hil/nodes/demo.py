"""``wmr-hil demo``: the whole stack on the simulated robot, every part its own process.

From one scenario (the TOML of ``wmr-hil sim`` plus optional process tables) it writes a run folder
with the processes' config and the teach file, starts the router, the simulated base (speaking CAN),
the motor driver, the simulated camera and the servo, shows a live progress line, and stops every
child on convergence, timeout, a child's failure or Ctrl-C. The run folder then holds
``summary.json`` (the keys of ``wmr-hil sim --json`` plus message rates and latencies), ``plot.png``
and each process's log. Exit status 0 only when the robot converged.

With ``--layout composed`` (or ``[demo] layout = "composed"``) the motor driver, the camera and the
servo run as one process, ``wmr-hil robot``, as they can on the robot.

With ``--record`` (or ``[demo] record = true``) ``wmr-hil record`` runs too, right after the router,
and writes every topic, images included, to ``run.mcap`` in the run folder; it is stopped first (so
the file is finished while the robot still publishes), and the summary gains ``recording``: the
file and its message counts per key. ``wmr-hil replay run.mcap --check`` then reproduces the run.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wmr_hil import topics
from wmr_hil.bundled import resolve_scenario
from wmr_hil.closed_loop.scenario import Scenario, default_scenario_dict, scenario_from_dict
from wmr_hil.closed_loop.simulate import project_target, time_to_tolerance
from wmr_hil.config import dump_toml, load_toml
from wmr_hil.errors import ConfigError, WmrError
from wmr_hil.geometry.planar import q_from_pose, wrap_angle
from wmr_hil.messages import (
    Health,
    MessageError,
    ServoModeCode,
    ServoState,
    TruePose,
    VelocityCommand,
)
from wmr_hil.runtime import set_from_signal_handler
from wmr_hil.teach import TeachFile, save_teach
from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings, open_session

log = logging.getLogger("wmr_hil.demo")

#: Start order; stopped in reverse (the recorder, when there is one, first).
PROCESSES = ("router", "sim-base", "base", "camera", "servo")
#: [demo] layout "composed": camera, servo and motor driver as one process (``wmr-hil robot``).
COMPOSED_PROCESSES = ("router", "sim-base", "robot")
LAYOUTS = ("processes", "composed")
#: The recorder starts right after the router, to hear the camera's first frame.
RECORDER = "record"
RECORDING_FILE = "run.mcap"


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

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"[demo] layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")


def _free_port() -> int:
    import socket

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
    return doc


def write_teach_from_scenario(scenario: Scenario, path: Path) -> TeachFile:
    """The desired image: the target's exact projection from the goal F* (as ``teach --from-scenario``)."""
    from wmr_hil.kinematics.unicycle import Pose2D

    img = project_target(scenario.target_points, Pose2D(0.0, 0.0, 0.0), scenario.camera)
    if not img.visible.all():
        raise ConfigError("the target is not entirely in view from the goal pose: nothing to teach")
    teach = TeachFile(tuple(range(len(img.uv))), img.uv, scenario.camera, {"kind": "dots", "source": "scenario"})
    save_teach(teach, path)
    return teach


def _die_with_parent() -> None:
    """In the child before exec: get SIGTERM if the demo itself dies (Linux prctl PR_SET_PDEATHSIG)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)


@dataclass
class Child:
    verb: str
    proc: subprocess.Popen
    log_path: Path


@dataclass
class Monitor:
    """What the demo sees on the bus: the true path, commands, servo state, rates and latencies."""

    tolerance: tuple[float, float]
    rows: list[tuple[float, ...]] = field(default_factory=list)  # t, x, y, theta, v, w
    counts: Counter = field(default_factory=Counter)
    cmd_latency_ns: list[int] = field(default_factory=list)
    mode: int = ServoModeCode.IDLE
    converged_at: float | None = None
    last_cmd: tuple[float, float] = (0.0, 0.0)
    health: dict[str, Health] = field(default_factory=dict)
    errors: Counter = field(default_factory=Counter)
    t0_ns: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_pose(self, payload: bytes) -> None:
        msg = TruePose.decode(payload)
        with self.lock:
            self.counts["true_pose"] += 1
            if not self.t0_ns:
                self.t0_ns = msg.stamp_ns
            self.rows.append(((msg.stamp_ns - self.t0_ns) * 1e-9, msg.x, msg.y, msg.theta, *self.last_cmd))

    def on_cmd(self, payload: bytes) -> None:
        msg = VelocityCommand.decode(payload)
        with self.lock:
            self.counts["cmd_vel"] += 1
            self.last_cmd = (msg.v_c, msg.w_c)
            self.cmd_latency_ns.append(msg.stamp_ns - msg.frame_stamp_ns)

    def on_state(self, payload: bytes) -> None:
        msg = ServoState.decode(payload)
        with self.lock:
            self.counts["servo_state"] += 1
            self.mode = msg.mode
            if msg.mode == ServoModeCode.CONVERGED and self.converged_at is None:
                self.converged_at = time.monotonic()

    def on_health(self, payload: bytes) -> None:
        msg = Health.decode(payload)
        with self.lock:
            self.health[msg.process_name] = msg

    def subscriber(self, name: str, handler: Any) -> Any:
        def callback(sample: Any) -> None:
            self.counts[name + "_rx"] += 0
            try:
                handler(sample.payload.to_bytes())
            except MessageError as err:
                self.errors[f"{name}: {err}"] += 1

        return callback

    def errors_now(self) -> tuple[float, float, float]:
        with self.lock:
            if not self.rows:
                return math.nan, math.nan, 0.0
            t, x, y, th = self.rows[-1][:4]
        q = q_from_pose(x, y, th)
        return math.hypot(q[0], q[1]), wrap_angle(th), t


@dataclass(frozen=True)
class Trace:
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    w: np.ndarray
    e_t: np.ndarray
    e_o: np.ndarray


def _trace(rows: list[tuple[float, ...]]) -> Trace:
    a = np.array(rows, dtype=float).reshape(-1, 6)
    e_t = np.array([math.hypot(*q_from_pose(x, y, th)[:2]) for _, x, y, th, _, _ in a]) if len(a) else np.zeros(0)
    e_o = np.array([wrap_angle(th) for th in a[:, 3]]) if len(a) else np.zeros(0)
    return Trace(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], e_t, e_o)


def _percentiles(values_ns: list[int]) -> dict[str, float | None]:
    if not values_ns:
        return {"p50_ms": None, "p99_ms": None, "n": 0}
    a = np.asarray(values_ns, dtype=float) * 1e-6
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "n": len(a)}


class Demo:
    def __init__(self, scenario: Scenario, data: dict[str, Any], run_dir: Path, settings: DemoSettings) -> None:
        self.scenario = scenario
        self.data = data
        self.run_dir = run_dir
        self.settings = settings
        self.children: list[Child] = []
        self.stop = threading.Event()
        self.robot = f"demo{os.getpid()}"
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"

    def _extra_args(self, verb: str) -> list[str]:
        if verb in ("base", "robot"):
            return ["--latency-log", str(self.run_dir / "frame_to_can.csv")]
        if verb == RECORDER:
            return ["--out", str(self.recording_path)]
        return []

    @property
    def recording_path(self) -> Path:
        return self.run_dir / RECORDING_FILE

    @property
    def processes(self) -> tuple[str, ...]:
        """The processes this run starts, in start order."""
        processes = COMPOSED_PROCESSES if self.settings.layout == "composed" else PROCESSES
        if not self.settings.record:
            return processes
        return (processes[0], RECORDER, *processes[1:])

    def _spawn(self, verb: str, config: Path) -> Child:
        log_path = self.run_dir / "logs" / f"{verb}.log"
        out = open(log_path, "wb")  # noqa: SIM115 - handed to the child, closed with it
        proc = subprocess.Popen(
            [sys.executable, "-m", "wmr_hil.cli", verb, "--config", str(config), *self._extra_args(verb)],
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # Ctrl-C reaches the demo only; it stops the children in order
            preexec_fn=_die_with_parent,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        out.close()
        return Child(verb, proc, log_path)

    def stop_children(self) -> None:
        """The recorder first and alone (it finishes its file while the rest still runs), then the
        others in reverse start order."""
        recorder = next((c for c in self.children if c.verb == RECORDER), None)
        if recorder is not None and recorder.proc.poll() is None:
            recorder.proc.send_signal(signal.SIGTERM)
            try:
                recorder.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                log.warning("the recorder did not stop on SIGTERM: killing it (%s unfinished)", self.recording_path)
                recorder.proc.kill()
                recorder.proc.wait()
        for child in reversed(self.children):
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for child in reversed(self.children):
            try:
                child.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop on SIGTERM: killing it", child.verb)
                child.proc.kill()
                child.proc.wait()

    def _dead_child(self) -> Child | None:
        return next((c for c in self.children if c.proc.poll() is not None), None)

    def prepare(self) -> Path:
        """Write the run folder: scenario, teach file and the processes' config. Returns the config."""
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        write_teach_from_scenario(self.scenario, self.run_dir / "teach.json")
        (self.run_dir / "scenario.toml").write_text(dump_toml(self.data))
        config = self.run_dir / "config.toml"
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
            self.children.append(self._spawn(verb, config))
            if verb == "router":
                time.sleep(0.2)

    def _wait_for_tracks(self) -> None:
        """Until the camera's first tracks, a child's exit or the startup timeout (then _watch says why)."""
        from wmr_hil.nodes.servo import ServoSettings

        camera = self.data.get("servo", {}).get("camera", ServoSettings.camera)
        seen = threading.Event()
        deadline = time.monotonic() + self.settings.startup_timeout
        with open_session(ZenohSettings("peer", (self.endpoint,), ROBOT_PEER_LISTEN)) as session:
            session.declare_subscriber(topics.tracks(self.robot, camera), lambda _sample: seen.set())
            while not seen.wait(0.05) and self._dead_child() is None and time.monotonic() < deadline:
                pass

    def child(self, verb: str) -> Child:
        return next(c for c in self.children if c.verb == verb)

    def run(self) -> dict[str, Any]:
        config = self.prepare()
        monitor = Monitor((self.scenario.sim.tol_position, self.scenario.sim.tol_angle))
        t_start = time.monotonic()
        outcome = "timeout"
        session = None
        subs = []
        try:
            self.start(config)
            session = self._open_monitor_session()
            subs = [
                session.declare_subscriber(
                    topics.true_pose(self.robot), monitor.subscriber("true_pose", monitor.on_pose)
                ),
                session.declare_subscriber(topics.cmd_vel(self.robot), monitor.subscriber("cmd_vel", monitor.on_cmd)),
                session.declare_subscriber(
                    topics.servo_state(self.robot), monitor.subscriber("servo_state", monitor.on_state)
                ),
                session.declare_subscriber(
                    topics.health_all(self.robot), monitor.subscriber("health", monitor.on_health)
                ),
            ]
            outcome = self._watch(monitor, t_start)
        finally:
            for sub in subs:
                sub.undeclare()
            if session is not None:
                session.close()
            self.stop_children()
        return self._summary(monitor, outcome, time.monotonic() - t_start)

    def _open_monitor_session(self) -> Any:
        deadline = time.monotonic() + self.settings.startup_timeout
        while True:
            try:
                # A peer like the children: they send it what it watches directly, not through the router.
                return open_session(ZenohSettings("peer", (self.endpoint,), ROBOT_PEER_LISTEN))
            except WmrError:
                if time.monotonic() > deadline or self._dead_child():
                    raise
                time.sleep(0.1)

    def _watch(self, monitor: Monitor, t_start: float) -> str:
        tty = sys.stderr.isatty()
        last_print = 0.0
        deadline = t_start + self.settings.startup_timeout + self.settings.timeout
        while not self.stop.wait(0.1):
            dead = self._dead_child()
            if dead is not None:
                log.error("%s exited with status %s; its log: %s", dead.verb, dead.proc.returncode, dead.log_path)
                return f"{dead.verb} failed"
            now = time.monotonic()
            if monitor.converged_at is not None and now - monitor.converged_at >= self.settings.settle:
                return "converged"
            if now > deadline or (monitor.rows and monitor.rows[-1][0] > self.settings.timeout):
                return "timeout"
            if now - last_print >= (0.2 if tty else 2.0):
                e_t, e_o, t = monitor.errors_now()
                rate = monitor.counts["cmd_vel"] / max(t, 1e-9) if t else 0.0
                line = (
                    f"t={t:6.2f} s  |e_t|={e_t:7.4f} m  |e_o|={math.degrees(abs(e_o)):6.2f} deg  "
                    f"cmd {rate:6.1f}/s  mode {ServoModeCode(monitor.mode).name.lower()}"
                )
                print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
                last_print = now
        return "interrupted"

    def _frame_to_can_ns(self) -> list[int]:
        """Capture stamp of a frame -> the CAN command answering it left the driver (base's latency log)."""
        path = self.run_dir / "frame_to_can.csv"
        if not path.exists():
            return []
        out = []
        for line in path.read_text().splitlines():
            try:
                frame, _arrival, sent = (int(v) for v in line.split(","))
            except ValueError:
                continue  # a header, or a line cut short when the driver was stopped
            if frame > 0:
                out.append(sent - frame)
        return out

    def _summary(self, monitor: Monitor, outcome: str, wall: float) -> dict[str, Any]:
        trace = _trace(monitor.rows)
        sc = self.scenario
        if len(trace.t) == 0:
            return {"outcome": outcome, "converged": False, "error": "no pose was ever received"}
        from wmr_hil.closed_loop.plot import plot_trace

        plot_trace(trace, sc.target_points, self.run_dir / "plot.png", title=f"wmr-hil demo: law {sc.servo.law}")
        visible = [
            int(project_target(sc.target_points, _pose(r), sc.camera).visible.sum())
            for r in monitor.rows[:: max(1, len(monitor.rows) // 2000)]
        ]
        duration = float(trace.t[-1])
        rates = {k: v / duration for k, v in monitor.counts.items() if not k.endswith("_rx")} if duration > 0 else {}
        health = {
            name: {
                "received": h.received,
                "sent": h.sent,
                "rejected": h.rejected,
                "dropped": h.dropped,
                "rate_hz": h.rate_hz,
            }
            for name, h in monitor.health.items()
        }
        return {
            "law": sc.servo.law,
            "start": {"x": sc.start.x, "y": sc.start.y, "theta": sc.start.theta},
            "final_pose": {"x": float(trace.x[-1]), "y": float(trace.y[-1]), "theta": float(trace.theta[-1])},
            "e_t_norm": float(trace.e_t[-1]),
            "e_o": float(trace.e_o[-1]),
            "time_to_tolerance": time_to_tolerance(trace, sc.sim.tol_position, sc.sim.tol_angle),  # type: ignore[arg-type]
            "tol_position": sc.sim.tol_position,
            "tol_angle": sc.sim.tol_angle,
            "target_visible": bool(min(visible) == len(sc.target_points)),
            "min_points_visible": int(min(visible)),
            "converged": outcome == "converged",
            "outcome": outcome,
            "steps": int(monitor.counts["cmd_vel"]),
            "duration": duration,
            "wall_time": wall,
            "rates_hz": rates,
            "frame_to_command_latency": _percentiles(monitor.cmd_latency_ns),
            "frame_to_can_latency": _percentiles(self._frame_to_can_ns()),
            "health": health,
            "rejected_by_monitor": dict(monitor.errors),
            **({"recording": self._recording_summary()} if self.settings.record else {}),
            "run_dir": str(self.run_dir),
        }

    def _recording_summary(self) -> dict[str, Any]:
        """The recording's file and its message counts per Zenoh key (read back from the file)."""
        from wmr_hil.nodes.replay import recording_summary

        if not self.recording_path.exists():
            return {"path": str(self.recording_path), "error": "no recording was written"}
        summary = recording_summary(self.recording_path)
        return {
            "path": str(self.recording_path),
            "duration_s": summary["duration_s"],
            "messages": summary["messages"],
            "total": sum(summary["messages"].values()),
        }


def _pose(row: tuple[float, ...]) -> Any:
    from wmr_hil.kinematics.unicycle import Pose2D

    return Pose2D(row[1], row[2], row[3])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="wmr-hil demo", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--scenario", help="scenario TOML, or a bundled example's name such as polar_fov (default: the built-in demo)"
    )
    parser.add_argument("--run-dir", help="run folder (default: runs/<date-time>)")
    parser.add_argument("--timeout", type=float, help="seconds of simulated driving before giving up")
    parser.add_argument("--json", action="store_true", help="print summary.json on stdout at the end")
    parser.add_argument(
        "--record", action="store_true", default=None, help=f"also record every topic to {RECORDING_FILE}"
    )
    parser.add_argument(
        "--layout",
        choices=LAYOUTS,
        help="processes: base, camera and servo each a process (default); composed: `wmr-hil robot`, one process",
    )
    args = parser.parse_args(argv)
    try:
        data = load_toml(resolve_scenario(args.scenario)) if args.scenario else demo_scenario_dict()
        scenario = scenario_from_dict(data)
        from wmr_hil.config import section

        overrides = {"timeout": args.timeout, "record": args.record, "layout": args.layout}
        settings = section(DemoSettings, data, "demo", overrides)
    except ConfigError as err:
        print(f"wmr-hil demo: {err}", file=sys.stderr)
        return 2
    run_dir = Path(args.run_dir or Path("runs") / time.strftime("%Y%m%d-%H%M%S")).resolve()
    demo = Demo(scenario, dict(data), run_dir, settings)
    previous = signal.signal(signal.SIGINT, lambda *_: set_from_signal_handler(demo.stop))
    signal.signal(signal.SIGTERM, lambda *_: set_from_signal_handler(demo.stop))
    try:
        summary = demo.run()
    except WmrError as err:
        print(f"\nwmr-hil demo: {err}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGINT, previous)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    print(file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{summary['outcome']}: |e_t| = {summary.get('e_t_norm', math.nan):.4f} m, "
            f"|e_o| = {math.degrees(abs(summary.get('e_o', math.nan))):.2f} deg after "
            f"{summary.get('duration', 0):.1f} s; run folder {run_dir}"
        )
    return 0 if summary.get("converged") else 1
