"""End to end in the real multi-process loop: a frame's capture stamp -> the CAN frame answering it, hop by hop.

Runs ``wmr-hil demo``'s processes (router, simulated base, motor driver, simulated camera, servo) with
a 260x260 camera at the requested frame rate (the paper's 955 frames/s by default) for a few seconds.
The camera, the servo and the motor driver each write a latency log (CLOCK_REALTIME stamps, one line
per frame or command), joined here on the frame's capture stamp:

    capture -> grabbed (render) -> tracks published (detect + track) -> servo received (Zenoh hop)
    -> command published (servo) -> base received (Zenoh hop) -> CAN frame sent (driver)

It prints each hop's median and p99, frame -> CAN, the sustained frame and command rates, the frames
the camera's clock dropped (from its Health) and the frames that got no command, and each process's
CPU share over the run.

    python -m bench.e2e [FPS] [SECONDS] [peer|client] [processes|composed] [CPU_DMA_LATENCY_US]

``peer`` (the default) is the robot's topology: every process a peer of the router, linked directly to
the others; ``client`` routes every message through the router (the layout before peers), for a
before/after comparison. ``composed`` runs ``wmr-hil robot`` (camera, servo and driver in one
process) instead of the three processes: its hops are render, detect + track (the tracks handed to
the servo; they are published after the CAN frame), tracks -> command at driver (the servo) and base
-> CAN. ``CPU_DMA_LATENCY_US`` (default -1: none) is ``[host] cpu_dma_latency_us`` for every process:
0 holds the CPUs out of halting idle states while the run lasts (``wmr_hil.pm_qos``; needs root here).
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.config import dump_toml, load_toml
from wmr_hil.errors import WmrError
from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict
from wmr_hil.transport import ZenohSettings, open_session

#: Hops in loop order: name, (log, column) it starts at, (log, column) it ends at.
HOPS = (
    ("render", ("camera", 0), ("camera", 1)),
    ("detect + track + publish", ("camera", 1), ("camera", 2)),
    ("tracks -> servo", ("camera", 2), ("servo", 1)),
    ("servo", ("servo", 1), ("servo", 2)),
    ("command -> base", ("servo", 2), ("base", 1)),
    ("base -> CAN", ("base", 1), ("base", 2)),
    ("tracks -> command at driver", ("camera", 2), ("base", 1)),
    ("frame -> tracks at servo", ("camera", 0), ("servo", 1)),
    ("frame -> CAN", ("camera", 0), ("base", 2)),
)


class _LoggingDemo(Demo):
    """The demo with the camera's and the servo's latency logs switched on as well as the driver's;
    ``zenoh_mode`` "client" makes every process (and the monitor) a client of the router instead."""

    zenoh_mode = "peer"

    def _extra_args(self, verb: str) -> list[str]:
        if verb in ("camera", "servo"):
            return ["--latency-log", str(self.run_dir / f"{verb}_latency.csv")]
        if verb == "robot":
            return [*super()._extra_args(verb), "--camera-latency-log", str(self.run_dir / "camera_latency.csv")]
        return super()._extra_args(verb)

    def prepare(self) -> Path:
        config = super().prepare()
        if self.zenoh_mode == "client":
            doc = load_toml(config)
            doc["zenoh"] = {"mode": "client", "connect": [self.endpoint]}
            config.write_text(dump_toml(doc))
        return config

    def _open_monitor_session(self) -> Any:
        if self.zenoh_mode != "client":
            return super()._open_monitor_session()
        while True:
            try:
                return open_session(ZenohSettings("client", (self.endpoint,)))
            except WmrError:
                if self._dead_child():
                    raise
                time.sleep(0.1)


def _read_log(path: Path) -> dict[int, tuple[int, ...]]:
    """Rows keyed by their first column, the frame's capture stamp (a cut or empty line is skipped)."""
    rows: dict[int, tuple[int, ...]] = {}
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        try:
            row = tuple(int(v) for v in line.split(","))
        except ValueError:
            continue
        if row and row[0] > 0:
            rows[row[0]] = row
    return rows


def _stats_us(values_ns: list[int]) -> dict[str, float | int | None]:
    if not values_ns:
        return {"median": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(values_ns, dtype=float) / 1e3
    return {
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def _cpu_ticks(pid: int) -> int | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[11]) + int(fields[12])  # utime + stime


def _sample_cpu(demo: Demo, done: threading.Event, ticks: dict[str, tuple[int, int]]) -> None:
    """Each child's CPU ticks, first and last seen while it ran (``ticks[verb] = (first, last)``)."""
    while not done.wait(0.25):
        for child in list(demo.children):
            now = _cpu_ticks(child.proc.pid)
            if now is not None and child.proc.poll() is None:
                first = ticks.get(child.verb, (now, now))[0]
                ticks[child.verb] = (first, now)


def run(
    fps: float = 955.0,
    seconds: float = 6.0,
    run_dir: str | None = None,
    zenoh_mode: str = "peer",
    layout: str = "processes",
    cpu_dma_latency_us: int = -1,
) -> dict[str, Any]:
    """``cpu_dma_latency_us`` >= 0: the processes hold that bound on the CPUs' wake-up latency
    ([host], ``wmr_hil.pm_qos``; needs write access to /dev/cpu_dma_latency, else they run without)."""
    data = demo_scenario_dict()
    data["camera"] = {"fx": 260.0, "fy": 260.0, "cx": 130.0, "cy": 130.0, "width": 260, "height": 260}
    data["grabber"] = {"fps": fps}
    data["servo"] = {"newest_only": True}  # live: a servo that falls behind answers the newest frame
    data["host"] = {"cpu_dma_latency_us": cpu_dma_latency_us}
    folder = Path(run_dir or tempfile.mkdtemp(prefix="wmr-hil-e2e-"))
    settings = DemoSettings(timeout=seconds, settle=0.0, layout=layout)
    demo = _LoggingDemo(scenario_from_dict(data), data, folder, settings)
    demo.zenoh_mode = zenoh_mode
    done = threading.Event()
    ticks: dict[str, tuple[int, int]] = {}
    sampler = threading.Thread(target=_sample_cpu, args=(demo, done, ticks), daemon=True)
    load_before = os.getloadavg()[0]
    sampler.start()
    try:
        summary = demo.run()
    finally:
        done.set()
        sampler.join()
    logs = {
        verb: _read_log(folder / name)
        for verb, name in (
            ("camera", "camera_latency.csv"),
            ("servo", "servo_latency.csv"),
            ("base", "frame_to_can.csv"),
        )
    }
    hops = {}
    for name, (log_a, col_a), (log_b, col_b) in HOPS:
        a, b = logs[log_a], logs[log_b]
        hops[name] = _stats_us([b[k][col_b] - a[k][col_a] for k in a.keys() & b.keys()])
    camera_stamps = np.array(sorted(logs["camera"]), dtype=float)
    base_sent = np.array(sorted(row[2] for row in logs["base"].values()), dtype=float)

    def rate(stamps: np.ndarray) -> float:
        return float((stamps.size - 1) / ((stamps[-1] - stamps[0]) * 1e-9)) if stamps.size > 1 else 0.0

    camera = summary.get("health", {}).get("camera", {})
    wall = ticks_wall = seconds
    if camera_stamps.size > 1:
        ticks_wall = (camera_stamps[-1] - camera_stamps[0]) * 1e-9
    hz = os.sysconf("SC_CLK_TCK")
    cpu = {verb: (last - first) / hz / max(ticks_wall, 1e-9) for verb, (first, last) in ticks.items()}
    result = {
        "fps_requested": fps,
        "layout": layout,
        "zenoh_mode": zenoh_mode,
        "cpu_dma_latency_us": cpu_dma_latency_us,
        "frames_rate_hz": rate(camera_stamps),
        "command_rate_hz": rate(base_sent),
        "camera_frames": int(camera_stamps.size),
        "camera_frames_dropped": camera.get("dropped"),
        "frames_without_command": len(logs["camera"].keys() - logs["base"].keys()),
        "commands": len(logs["base"]),
        "hops_us": hops,
        "frame_to_can_us": hops["frame -> CAN"],
        "cpu_share": cpu,
        "load_average_before": load_before,
        "seconds": wall,
        "run_dir": str(folder),
    }
    _print(result)
    return result


def _print(r: dict[str, Any]) -> None:
    print(
        f"end to end at {r['fps_requested']:g} frames/s requested, {r['layout']}, Zenoh {r['zenoh_mode']}s, "
        f"CPU wake-up bound {'none' if r['cpu_dma_latency_us'] < 0 else str(r['cpu_dma_latency_us']) + ' us'} "
        f"(load average before {r['load_average_before']:.2f}): "
        f"camera {r['frames_rate_hz']:.0f} frames/s sustained, dropped {r['camera_frames_dropped']} ticks; "
        f"{r['command_rate_hz']:.0f} commands/s, {r['frames_without_command']} of {r['camera_frames']} frames "
        "without a CAN frame"
    )
    print(f"  {'hop':<26} {'median us':>10} {'p99 us':>10} {'max us':>10} {'n':>7}")
    for name, s in r["hops_us"].items():
        if s["n"]:
            print(f"  {name:<26} {s['median']:10.0f} {s['p99']:10.0f} {s['max']:10.0f} {s['n']:7d}")
    shares = ", ".join(f"{verb} {share * 100:.0f}%" for verb, share in sorted(r["cpu_share"].items()))
    print(f"  CPU (of one core): {shares}")


if __name__ == "__main__":
    import sys

    run(
        float(sys.argv[1]) if len(sys.argv) > 1 else 955.0,
        float(sys.argv[2]) if len(sys.argv) > 2 else 6.0,
        zenoh_mode=sys.argv[3] if len(sys.argv) > 3 else "peer",
        layout=sys.argv[4] if len(sys.argv) > 4 else "processes",
        cpu_dma_latency_us=int(sys.argv[5]) if len(sys.argv) > 5 else -1,
    )
