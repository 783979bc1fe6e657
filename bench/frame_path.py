"""The frame -> CAN path alone: what the stack's own code costs per frame in one thread, with no Zenoh
and no other process, as ``wmr-hil robot`` runs it (the simulated camera at its frame clock, the dot
pipeline, the servo, the motor driver on a python-can virtual bus).

    python -m bench.frame_path [FPS] [FRAMES]      # FPS 0: back to back

It prints each stage's wall and CPU time (median, p99) and capture stamp -> CAN frame sent. Set beside
``bench.e2e``, it splits the end-to-end latency into the code's own cost and what the processes and
Zenoh add; set beside the microbenchmarks (``bench.servo_math``, ``bench.vision_bench``), it shows what
the same code costs when every stage runs once per frame instead of thousands of times in a row.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from itertools import pairwise
from pathlib import Path
from typing import Any

import can
import numpy as np
from wmr_hil.drivers.base_driver import driver_from_settings
from wmr_hil.drivers.can_bus import open_bus

from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.geometry.camera import m_from_pixels
from wmr_hil.nodes import camera as camera_node
from wmr_hil.nodes import robot
from wmr_hil.nodes.demo import demo_scenario_dict, process_config, write_teach_from_scenario

STAGES = ("grab (clock + render)", "pipeline + tracks", "servo", "driver -> CAN", "frame -> CAN")
WARMUP = 100


def _parts(fps: float, folder: Path, channel: str) -> robot.RobotParts:
    """bench.e2e's robot: 260x260 camera at ``fps``, the demo's target and law, a virtual bus."""
    data = demo_scenario_dict()
    data["camera"] = {"fx": 260.0, "fy": 260.0, "cx": 130.0, "cy": 130.0, "width": 260, "height": 260}
    data["grabber"] = {"fps": fps}
    scenario = scenario_from_dict(data)
    write_teach_from_scenario(scenario, folder / "teach.json")
    doc = process_config(data, scenario, folder, "frame-path", "tcp/127.0.0.1:1")
    doc["base"]["can"] = f"virtual:{channel}"
    args = argparse.Namespace(**dict.fromkeys(camera_node.GRABBER_KEYS), servo_teach=None, can=None)
    return robot.build_parts(doc, args)


def run(fps: float = 955.0, frames: int = 3000) -> dict[str, Any]:
    channel = f"frame-path-{time.monotonic_ns()}"
    parts = _parts(fps, Path(tempfile.mkdtemp(prefix="wmr-hil-frame-path-")), channel)
    wall: dict[str, list[float]] = {s: [] for s in STAGES}
    cpu: dict[str, list[float]] = {s: [] for s in STAGES}
    drain = can.Bus(interface="virtual", channel=channel)  # the bus keeps what nobody reads
    bus = open_bus(f"virtual:{channel}")
    servo, intrinsics = parts.servo.servo, parts.servo.intrinsics
    try:
        with (
            parts.camera as cam,
            driver_from_settings(parts.base, bus, options=parts.base_options) as driver,
        ):  # both configured and active
            for k in range(frames + WARMUP):
                marks = [(time.perf_counter_ns(), time.thread_time_ns())]
                frame = cam.grab()
                marks.append((time.perf_counter_ns(), time.thread_time_ns()))
                out = parts.pipeline.update(frame.image, frame.seq)
                msg = camera_node.tracks_message(out.points, frame.stamp_ns, frame.seq, 0)
                marks.append((time.perf_counter_ns(), time.thread_time_ns()))
                m = m_from_pixels(msg.uv, intrinsics)
                step = servo.update(msg.ids, m.reshape(-1, 3), msg.stamp_ns * 1e-9)
                marks.append((time.perf_counter_ns(), time.thread_time_ns()))
                driver.command(step.v_c, step.w_c, frame_stamp_ns=msg.stamp_ns, arrival_ns=time.time_ns())
                marks.append((time.perf_counter_ns(), time.thread_time_ns()))
                sent_ns = time.time_ns()
                while drain.recv(0) is not None:
                    pass
                if k < WARMUP:
                    continue
                for stage, (a, b) in zip(STAGES, pairwise(marks), strict=False):
                    wall[stage].append((b[0] - a[0]) / 1e3)
                    cpu[stage].append((b[1] - a[1]) / 1e3)
                wall["frame -> CAN"].append((sent_ns - frame.stamp_ns) / 1e3)
                cpu["frame -> CAN"].append((marks[-1][1] - marks[0][1]) / 1e3)
    finally:
        drain.shutdown()
        bus.shutdown()
    result: dict[str, Any] = {"fps_requested": fps, "frames": frames}
    print(f"the frame path in one thread, no Zenoh, {fps:g} frames/s requested (0: back to back), {frames} frames")
    print(f"  {'stage':<24} {'wall median':>12} {'p99':>8} {'CPU median':>11}   (us)")
    for stage in STAGES:
        w, c = np.asarray(wall[stage]), np.asarray(cpu[stage])
        result[stage] = {
            "wall_median_us": float(np.median(w)),
            "wall_p99_us": float(np.percentile(w, 99)),
            "cpu_median_us": float(np.median(c)),
        }
        print(f"  {stage:<24} {np.median(w):12.0f} {np.percentile(w, 99):8.0f} {np.median(c):11.0f}")
    return result


if __name__ == "__main__":
    import sys

    run(float(sys.argv[1]) if len(sys.argv) > 1 else 955.0, int(sys.argv[2]) if len(sys.argv) > 2 else 3000)
