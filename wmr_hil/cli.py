"""The ``wmr-hil`` console command: one verb per process or tool, each a module with ``main(argv)``.

Verbs are imported lazily so that a missing optional dependency of one (a camera SDK, a CAN adapter
library) breaks only that verb.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys

from wmr_hil import __version__

#: verb -> (module with main(argv) -> int, one-line help)
VERBS: dict[str, tuple[str, str]] = {
    "sim": ("wmr_hil.closed_loop.cli", "closed-loop simulation in one process (no transport)"),
    "demo": ("wmr_hil.nodes.demo", "the whole stack on the simulated robot, a process per part (or --layout composed)"),
    "router": ("wmr_hil.nodes.router", "a Zenoh router session for the robot"),
    "ros2-bridge": ("wmr_hil.nodes.ros2_bridge", "the robot as a ROS 2 node over rmw_zenoh: odom, commands, teleop"),
    "station": ("wmr_hil.nodes.station", "the control station: watch a robot across the network (TLS), stop it"),
    "camera": ("wmr_hil.nodes.camera", "camera grabber: frames -> target points -> tracks"),
    "servo": ("wmr_hil.nodes.servo", "servo: tracks + taught points -> velocity commands"),
    "base": ("wmr_hil.nodes.base", "motor driver: velocity commands -> CAN wheel commands, odometry"),
    "robot": ("wmr_hil.nodes.robot", "camera, servo and motor driver in one process: the shortest frame -> CAN path"),
    "drive": ("wmr_hil.nodes.drive", "operator commands to the running motor driver: reset-fault"),
    "sim-base": ("wmr_hil.nodes.sim_base", "simulated base speaking the CAN protocol"),
    "sim-drive": ("wmr_hil.nodes.sim_drive", "simulated CiA 402 wheel drives alone on a CAN bus, for a bench"),
    "teach": ("wmr_hil.nodes.teach", "record the desired image at the goal pose"),
    "record": ("wmr_hil.nodes.record", "record a robot's topics to MCAP"),
    "replay": ("wmr_hil.nodes.replay", "replay or check a recorded MCAP run"),
    "view": ("wmr_hil.nodes.view", "a Foxglove live view of a robot (WebSocket): image, points, paths, plots, health"),
    "calibrate": ("wmr_hil.nodes.calibrate", "camera intrinsics from chessboard / ChArUco images"),
    "target": ("wmr_hil.nodes.target", "a printable target (SVG at 1:1 + board file); --check a photo of the print"),
    "bench": ("wmr_hil.nodes.bench", "benchmarks and the CAN bench test"),
}


#: What WMR_HIL_LOG may say (any case): the logging module's level names.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def _usage() -> str:
    usage = "usage: wmr-hil VERB [options]   (wmr-hil VERB --help for a verb's options; wmr-hil --version)"
    lines = [usage, "", "verbs:"]
    lines += [f"  {verb:<10} {help_}" for verb, (_, help_) in VERBS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        print(f"wmr-hil {__version__}")
        return 0
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"wmr-hil: unknown verb {verb!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    level = os.environ.get("WMR_HIL_LOG", "INFO").strip().upper()
    if level not in LOG_LEVELS:
        print(
            f"wmr-hil: WMR_HIL_LOG={level.lower()!r} is not a log level; one of {', '.join(LOG_LEVELS)}",
            file=sys.stderr,
        )
        return 2
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    module_name, _ = VERBS[verb]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        print(f"wmr-hil {verb}: not available ({err})", file=sys.stderr)
        return 2
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
