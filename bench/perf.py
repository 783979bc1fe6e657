"""``wmr-hil bench perf``: every speed figure of the stack in one run, printed and returned for JSON.

Figures are medians and tails (p99, min-max) over thousands of samples: this machine is shared and
noisy, so compare runs by medians and ratios, never by one number.
"""

from __future__ import annotations

import os
import platform
import time
from typing import Any


def machine() -> dict[str, Any]:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "load_average": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def run_all(quick: bool = False) -> dict[str, Any]:
    from bench import e2e, frame_path, servo_math, vision_bench, zenoh_hop

    n = 500 if quick else 3000
    results: dict[str, Any] = {"machine": machine()}
    print(f"== machine: {results['machine']}")
    print("== servo math per update")
    results["servo_math"] = servo_math.run(frames=n)
    print("== camera side per frame")
    results["vision"] = vision_bench.run(frames=min(n, 2000))
    print("== the frame -> CAN path alone (one thread, no Zenoh)")
    results["frame_path"] = {
        "955_fps": frame_path.run(fps=955.0, frames=n),
        "back_to_back": frame_path.run(fps=0.0, frames=n),
    }
    print("== Zenoh hop")
    results["zenoh_hop"] = zenoh_hop.run(n=n)
    seconds = 3.0 if quick else 6.0
    print("== end to end: camera, servo and driver as three processes")
    results["end_to_end"] = {f"{fps:g}_fps": e2e.run(fps=fps, seconds=seconds) for fps in (100.0, 955.0)}
    print("== end to end: camera, servo and driver as one process (wmr-hil robot)")
    for fps in (100.0, 955.0):
        results["end_to_end"][f"{fps:g}_fps_composed"] = e2e.run(fps=fps, seconds=seconds, layout="composed")
    return results
