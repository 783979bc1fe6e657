"""wmr-hil record: subscribe to a robot's topics and write them to an MCAP file.

    wmr-hil record --config deploy/wmr-hil.toml --out run.mcap [--duration 60] [--topics tracks,cmd_vel,can]

The file's channels (wmr_hil/recording/mcap_writer.py, docs/recordings.md): each image once, as
``foxglove.RawImage``; every other message as JSON for the viewers and raw for replay; Foxglove's
own schemas beside them where they exist (the points as image annotations, poses, health as log
lines). ``can`` (every CAN channel carried over Zenoh, ``[base] can = "zenoh:..."``) is recorded
only when asked for: the bus runs at hundreds of frames a second. Needs foxglove-sdk (the
``view`` extra): without it, exit 2 naming the extra.

Images are published by the camera only while somebody subscribes: recording them costs the camera
nothing when no recorder runs (``--no-images`` records everything else). The ``--config`` file and
the teach file its [servo] names are stored in the recording (attachments ``config.toml`` and
``teach.json``), so ``wmr-hil replay FILE --check`` needs nothing else. The file is flushed every
``--flush-period`` seconds, so a crash loses at most that much; SIGINT / SIGTERM or the end of
``--duration`` finish the file (summary and footer). The subscriptions' callbacks only queue what
they receive: the recorder's writer thread compresses and writes (``McapRecorder``), so a 4 MB chunk
being compressed never holds a callback; payloads dropped because that queue was full are Health
``dropped``.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from wmr_hil import topics
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.errors import ConfigError
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.recording.mcap_writer import McapRecorder
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, payload_bytes

log = logging.getLogger(__name__)


#: topic name on the command line -> key expression for (robot, camera)
TOPICS: dict[str, Callable[[str, str], str]] = {
    "tracks": lambda robot, camera: topics.tracks(robot, camera),
    "image": lambda robot, camera: topics.image(robot, camera),
    "cmd_vel": lambda robot, _camera: topics.cmd_vel(robot),
    "servo_state": lambda robot, _camera: topics.servo_state(robot),
    "odom": lambda robot, _camera: topics.odometry(robot),
    "base_status": lambda robot, _camera: topics.base_status(robot),
    "true_pose": lambda robot, _camera: topics.true_pose(robot),
    "health": lambda robot, _camera: topics.health_all(robot),
    "can": lambda robot, _camera: topics.can_all(robot),
}
#: what ``--topics`` records by default: every topic but the CAN bus
DEFAULT_TOPICS = tuple(name for name in TOPICS if name != "can")


def selected_keys(robot: str, camera: str, names: list[str]) -> list[str]:
    """Key expressions for topic ``names``; ConfigError naming an unknown one."""
    unknown = sorted(set(names) - set(TOPICS))
    if unknown:
        raise ConfigError(f"unknown topics {unknown}; known: {sorted(TOPICS)}")
    return [TOPICS[name](robot, camera) for name in names]


def record(node: Node, recorder: McapRecorder, keys: list[str], duration: float, flush_period: float) -> None:
    """Subscribe to ``keys`` and record until ``node.stopping`` or ``duration`` s (0: no limit)."""

    def on_sample(sample: zenoh.Sample) -> None:
        received = time.time_ns()
        recorder.write(str(sample.key_expr), payload_bytes(sample), received)
        node.counters.received += 1

    for key in keys:
        node.subscribe(key, on_sample)
    log.info("recording %s", ", ".join(keys))
    end = time.monotonic() + duration if duration > 0 else float("inf")
    last_health = time.monotonic()
    while not node.stopping.wait(min(flush_period, max(end - time.monotonic(), 0.0))):
        recorder.flush()
        now = time.monotonic()
        if now >= end:
            break
        if now - last_health >= 1.0:
            node.counters.rejected = recorder.stats.rejected
            node.counters.dropped = recorder.stats.dropped  # the writer thread's queue was full
            node.publish_health()
            last_health = now


def attach_run_files(recorder: McapRecorder, config: str | None, data: dict, teach: str | None = None) -> None:
    """Store the config file and the servo's teach file (``teach``, else [servo] teach_file) with the
    recording, for ``replay --check``."""
    if config:
        recorder.attach("config.toml", Path(config).read_bytes(), "application/toml")
    teach = teach or data.get("servo", {}).get("teach_file", "/var/lib/wmr-hil/teach.json")
    if teach and Path(teach).is_file():
        recorder.attach("teach.json", Path(teach).read_bytes(), "application/json")
    elif teach:
        log.warning(
            "teach file %s not readable: not stored with the recording (give --teach FILE, the servo's --teach)", teach
        )


def recorder_zenoh_settings(data: dict[str, Any]) -> ZenohSettings:
    """[zenoh] for the recorder: ``runtime = "auto"`` is Zenoh's own layout ("separate"), which keeps
    up with a burst better than the robot's shared pool (``wmr_hil.transport``): a recorder is a sink
    of every stream, where latency does not matter and a lost message would."""
    settings = section(ZenohSettings, data, "zenoh")
    return dataclasses.replace(settings, runtime="separate") if settings.runtime == "auto" else settings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil record", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument("--config", help="TOML config ([robot] name, [zenoh] session)")
    parser.add_argument("--out", required=True, help="MCAP file to write (replaced if it exists)")
    parser.add_argument("--duration", type=float, default=0.0, help="seconds to record (default: until SIGINT)")
    parser.add_argument(
        "--topics",
        default=",".join(DEFAULT_TOPICS),
        help=f"comma-separated topics, of {','.join(TOPICS)} (default all but can)",
    )
    parser.add_argument("--teach", help="teach file to store with the recording (default: [servo] teach_file)")
    parser.add_argument("--no-images", action="store_true", help="leave out the camera images")
    parser.add_argument("--camera", default="cam0", help="camera name in the tracks and image keys")
    parser.add_argument("--flush-period", type=float, default=1.0, help="seconds between flushes (crash loss)")
    args = parser.parse_args(argv)
    with exits_with(2, log):
        data = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot")
        zenoh_settings = recorder_zenoh_settings(data)
        names = [n.strip() for n in args.topics.split(",") if n.strip()]
        if args.no_images:
            names = [n for n in names if n != "image"]
        keys = selected_keys(robot.name, args.camera, names)
        if args.flush_period <= 0 or args.duration < 0:
            raise ConfigError("--flush-period must be positive and --duration not negative")
        try:
            recorder = McapRecorder(args.out)
        except OSError as err:
            raise ConfigError(f"cannot write {args.out}: {err.strerror}") from err
    with exits_with(1, log), recorder, Node("record", robot.name, zenoh_settings) as node:
        attach_run_files(recorder, args.config, data, args.teach)
        record(node, recorder, keys, args.duration, args.flush_period)
    stats = recorder.stats
    log.info("wrote %s: %d messages, %d invalid payloads kept raw", args.out, stats.messages, stats.rejected)
    return 0
