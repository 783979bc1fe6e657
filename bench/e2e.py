"""End to end in the real multi-process loop: a frame's capture stamp -> the CAN frame answering it.

Runs ``wmr-hil demo``'s processes (router, simulated base, motor driver, simulated camera, servo) with
a 260x260 camera at the paper's 955 frames/s for a few seconds and reads the motor driver's latency
log (capture stamp, command arrival, CAN send, per command) and the camera's health (frames dropped).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict
from wmr_hil.sim.scenario import scenario_from_dict


def run(fps: float = 955.0, seconds: float = 6.0, run_dir: str | None = None) -> dict[str, Any]:
    data = demo_scenario_dict()
    data["camera"] = {"fx": 260.0, "fy": 260.0, "cx": 130.0, "cy": 130.0, "width": 260, "height": 260}
    data["grabber"] = {"fps": fps}
    folder = Path(run_dir or tempfile.mkdtemp(prefix="wmr-hil-e2e-"))
    demo = Demo(scenario_from_dict(data), data, folder, DemoSettings(timeout=seconds, settle=0.0))
    summary = demo.run()
    lat = np.asarray(demo._frame_to_can_ns(), dtype=float) / 1e3
    lines = [line.split(",") for line in (folder / "frame_to_can.csv").read_text().splitlines()]
    arrivals = np.array([int(a) for _, a, _ in lines if _ != ""], dtype=float)
    camera = summary.get("health", {}).get("camera", {})
    duration = (arrivals[-1] - arrivals[0]) / 1e9 if arrivals.size > 1 else 0.0
    result = {
        "fps_requested": fps,
        "commands": int(lat.size),
        "command_rate_hz": float((arrivals.size - 1) / duration) if duration else 0.0,
        "camera_frames_dropped": camera.get("dropped"),
        "camera_frames_sent": camera.get("sent"),
        "frame_to_can_us": {
            "median": float(np.median(lat)) if lat.size else None,
            "p99": float(np.percentile(lat, 99)) if lat.size else None,
            "min": float(lat.min()) if lat.size else None,
            "max": float(lat.max()) if lat.size else None,
        },
        "run_dir": str(folder),
    }
    f = result["frame_to_can_us"]
    if lat.size:
        print(
            f"end to end at {fps:g} frames/s requested: {result['command_rate_hz']:.0f} commands/s sustained, "
            f"camera dropped {result['camera_frames_dropped']} of {result['camera_frames_sent']} frames; "
            f"frame -> CAN median {f['median']:.0f} us, p99 {f['p99']:.0f} us (min {f['min']:.0f} - max {f['max']:.0f})"
        )
    return result


if __name__ == "__main__":
    import sys

    run(float(sys.argv[1]) if len(sys.argv) > 1 else 955.0)
