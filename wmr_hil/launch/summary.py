"""A run's folder, its outcome and its summary: ``summary.json`` and ``plot.png``.

    RUN/scenario.toml config.toml teach.json   what the processes were given
    RUN/logs/VERB.log                           each process's output
    RUN/frame_to_can.csv                        the motor driver's latency log
    RUN/run.mcap                                every topic, with --record
    RUN/summary.json plot.png                   written at the end

``summary.json`` has the keys of ``wmr-hil sim --json`` (the true errors at the end, the time to
tolerance, the target's visibility) plus ``outcome``, ``rates_hz`` per topic, the frame -> command
and frame -> CAN latencies (p50 / p99 ms), each process's Health (``health``: its level, every
counter of Health version 2 and its rate, ``wmr_hil.health_report``), the non-zero fault counters
alone (``faults``, by process: what went wrong, issue 17's loud failures), ``wall_time`` and, with a
recording, ``recording``. ``health_lines`` is the table ``wmr-hil demo`` prints at its end, the
non-zero faults marked. ``plot.png`` needs matplotlib (``wmr-hil[plot]``); without it the run has
no plot and one log line says so.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wmr_hil.closed_loop.scenario import Scenario
from wmr_hil.closed_loop.simulate import project_target, time_to_tolerance
from wmr_hil.health_report import faults, health_row, table
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.launch.monitor import Monitor, Trace

log = logging.getLogger(__name__)

#: Outcomes (``wmr-hil demo`` exits with 0 only on CONVERGED; see also ``process_failed``).
CONVERGED = "converged"
TIMEOUT = "timeout"
INTERRUPTED = "interrupted"

RECORDING_FILE = "run.mcap"

#: Poses at most checked for the target's visibility (a long run is subsampled to this many).
VISIBILITY_SAMPLES = 2000


def process_failed(verb: str) -> str:
    """The outcome when the process ``verb`` exited before the end."""
    return f"{verb} failed"


@dataclass(frozen=True)
class RunFolder:
    """The files of one run, under ``path``."""

    path: Path

    @property
    def logs(self) -> Path:
        return self.path / "logs"

    @property
    def scenario(self) -> Path:
        return self.path / "scenario.toml"

    @property
    def config(self) -> Path:
        return self.path / "config.toml"

    @property
    def teach(self) -> Path:
        return self.path / "teach.json"

    @property
    def frame_to_can(self) -> Path:
        return self.path / "frame_to_can.csv"

    @property
    def recording(self) -> Path:
        return self.path / RECORDING_FILE

    @property
    def summary(self) -> Path:
        return self.path / "summary.json"

    @property
    def plot(self) -> Path:
        return self.path / "plot.png"


def percentiles(values_ns: list[int]) -> dict[str, float | int | None]:
    """p50 and p99 in ms, and the count."""
    if not values_ns:
        return {"p50_ms": None, "p99_ms": None, "n": 0}
    a = np.asarray(values_ns, dtype=float) * 1e-6
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "n": len(a)}


def frame_to_can_ns(path: Path) -> list[int]:
    """A frame's capture stamp -> the CAN command answering it left the driver, from the driver's
    latency log (``frame_stamp_ns,arrival_ns,sent_ns``); empty when there is no log."""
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


def recording_summary(path: Path) -> dict[str, Any]:
    """The recording's file and its message counts per Zenoh key (read back from the file)."""
    from wmr_hil.nodes.replay import recording_summary as read_summary

    if not path.exists():
        return {"path": str(path), "error": "no recording was written"}
    summary = read_summary(path)
    return {
        "path": str(path),
        "duration_s": summary["duration_s"],
        "messages": summary["messages"],
        "total": sum(summary["messages"].values()),
    }


def summarize(
    scenario: Scenario, monitor: Monitor, outcome: str, wall: float, folder: RunFolder, *, recorded: bool = False
) -> dict[str, Any]:
    """summary.json's content: the run's end as the monitor saw it, and the latency logs."""
    trace = monitor.trace()
    sc = scenario
    if len(trace.t) == 0:
        return {"outcome": outcome, "converged": False, "error": "no pose was ever received"}
    with monitor.lock:
        rows = list(monitor.rows)
        counts = dict(monitor.counts)
        health = dict(monitor.health)
        cmd_latency_ns = list(monitor.cmd_latency_ns)
        rejected = dict(monitor.errors)
    visible = [
        int(project_target(sc.target_points, Pose2D(r.x, r.y, r.theta), sc.camera).visible.sum())
        for r in rows[:: max(1, len(rows) // VISIBILITY_SAMPLES)]
    ]
    duration = float(trace.t[-1])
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
        "converged": outcome == CONVERGED,
        "outcome": outcome,
        "steps": int(counts.get("cmd_vel", 0)),
        "duration": duration,
        "wall_time": wall,
        "rates_hz": {k: v / duration for k, v in counts.items()} if duration > 0 else {},
        "frame_to_command_latency": percentiles(cmd_latency_ns),
        "frame_to_can_latency": percentiles(frame_to_can_ns(folder.frame_to_can)),
        "health": {name: health_row(h) for name, h in health.items()},
        "faults": {name: found for name, h in sorted(health.items()) if (found := faults(health_row(h)))},
        "rejected_by_monitor": rejected,
        **({"recording": recording_summary(folder.recording)} if recorded else {}),
        "run_dir": str(folder.path),
    }


def health_lines(summary: dict[str, Any], *, color: bool = False) -> list[str]:
    """The run's Health as a table, one line per process, its non-zero faults marked (none: no lines)."""
    return table(summary.get("health", {}), color=color)


def write_plot(trace: Trace, scenario: Scenario, path: Path) -> bool:
    """plot.png of the run; without matplotlib no file and one log line saying why. True if written."""
    from wmr_hil.closed_loop.plot import PlotUnavailableError, plot_trace

    if len(trace.t) == 0:
        return False
    try:
        plot_trace(trace, scenario.target_points, path, title=f"wmr-hil demo: law {scenario.servo.law}")
    except PlotUnavailableError as err:
        log.warning("no %s: %s", path.name, err)
        return False
    return True


def write_summary(folder: RunFolder, summary: dict[str, Any]) -> None:
    folder.summary.write_text(json.dumps(summary, indent=1))
