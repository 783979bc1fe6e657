"""``wmr-hil replay``: what a recorded run holds, and ``--check``: does today's code reproduce it?

    wmr-hil replay run.mcap                      # topics, message counts, duration
    wmr-hil replay run.mcap --check [--config run.toml] [--teach teach.json] [--json]

``--check`` is a regression test of the vision and the law against a recording made with images
(``wmr-hil record``): every recorded frame (a ``foxglove.RawImage`` on the image key, or the ImageMsg on
``raw/<image key>`` in recordings of format 1: ``mcap_writer.iter_raw`` reads both) goes through the
camera process's own pipeline (``wmr_hil.nodes.camera.build_pipeline``: the [grabber] target's detector,
KLT, outlier rejection, identified against the same taught image), and the recomputed tracks go through
a fresh ``VisualServo`` built as the servo process builds it (``build_servo``: [controller], the teach
file), with the frames' recorded capture stamps as the law's time. The servo is started on the first
frame the recorded servo answered, and fed every frame from there in sequence order (a frame whose image
was not recorded gets its recorded tracks: a recorder that could not keep up with the images costs
nothing but those frames' track comparison); with version 2 states, only the frames the live servo
answered. The online tilt estimate ([servo] level_estimate) starts from the teach file's tilt: a
recording begun mid-task, after the live servo fitted its own, may then differ. A recording that begins
in the middle of a task (the recorder was started after the servo) resumes the law's clock where the
recorded ServoState says it was (its ``t``), since eq. (27) depends on it. The law gets the base's
motion between two answered frames as the live law got it: the recorded ServoState says it (version 2).
Recordings of version 1 states take it from the recorded odometry (``RecordedOdometry``: the samples the
recorder received before that frame's command, which the live servo had when it answered); a sample that
crossed the command in flight makes the two differ from that frame on, and the check says so. Frames the
servo answered whose image and tracks were both lost are counted (``frames_unrecorded``) and skipped: a
law that remembers past frames may then differ. Reported: per frame, the largest pixel difference
between recomputed and recorded tracks over the ids both have, and frames whose id sets differ; per
command, |v_c - v_c,rec| and |w_c - w_c,rec|; max and median of each. Beyond ``--px-tol`` pixels,
``--cmd-tol`` (m/s, rad/s) or with any id mismatch the exit status is 1.

With KLT between detections (``detect_every`` > 1) the detections are scheduled by frame sequence
number, so the replayed tracker detects on the same frames as the live one; tracks are compared from
the first scheduled detection after the recording's first image (before it, the two trackers have
followed the points from different detections).

The config and the teach file are the recording's own (``wmr-hil record`` attaches ``config.toml``
and ``teach.json``) unless ``--config`` / ``--teach`` are given.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import tomllib
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wmr_hil import topics
from wmr_hil.config import load_toml
from wmr_hil.control.visual_servo import ServoOutput, VisualServo
from wmr_hil.drivers.camera import grabber_settings
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount
from wmr_hil.kinematics.odometry import OdometryIncrement, OdometrySample, OdometryTrack
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import ImageMsg, Odometry, OdometryCode, PointTracks, ServoState, VelocityCommand
from wmr_hil.nodes.camera import build_pipeline, scene_from_config, taught_image, tracks_message
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.nodes.servo import build_servo, odometry_from_state, servo_points
from wmr_hil.recording.mcap_writer import check_recording_file, iter_raw, iter_recorded, read_attachments

log = logging.getLogger("wmr_hil.replay")

CONFIG_ATTACHMENT = "config.toml"
TEACH_ATTACHMENT = "teach.json"


@dataclass(frozen=True)
class ReplayCheck:
    """How far the recomputed tracks and commands are from the recorded ones."""

    images: int  # recorded frames run through the pipeline
    images_missing: int  # frames the servo answered without a recorded image (their recorded tracks used)
    frames_unrecorded: int  # frames the servo answered with neither image nor tracks recorded (skipped)
    frames_compared: int  # of them, with recorded tracks (and past the KLT alignment)
    id_mismatches: int  # frames whose recomputed and recorded id sets differ
    px_max: float
    px_median: float
    commands_compared: int
    v_max: float
    v_median: float
    w_max: float
    w_median: float
    px_tol: float
    cmd_tol: float

    @property
    def passed(self) -> bool:
        return (
            self.frames_compared > 0
            and self.commands_compared > 0
            and self.id_mismatches == 0
            and self.px_max <= self.px_tol
            and max(self.v_max, self.w_max) <= self.cmd_tol
        )

    def summary(self) -> str:
        verdict = "PASS" if self.passed else "FAIL"
        return (
            f"replay check {verdict}: {self.images} images ({self.images_missing} answered frames without "
            f"an image, {self.frames_unrecorded} unrecorded), tracks of {self.frames_compared} frames compared "
            f"({self.id_mismatches} id mismatches): pixel difference max {self.px_max:.3g} median "
            f"{self.px_median:.3g} (tol {self.px_tol:g}); {self.commands_compared} commands: |dv| max "
            f"{self.v_max:.3g} median {self.v_median:.3g}, |dw| max {self.w_max:.3g} median {self.w_median:.3g} "
            f"(tol {self.cmd_tol:g})"
        )


def servo_step(
    servo: VisualServo,
    intrinsics: Intrinsics,
    msg: PointTracks,
    mount: Mount = PAPER_MOUNT,
    odometry: OdometryIncrement | None = None,
    level: Any = None,
) -> ServoOutput:
    """What ``ServoProcess.handle`` computes for one tracks message (without publishing it), given the
    base's motion since the previous answered frame as the servo process measured it; ``level``: the
    online tilt estimate (``ServoSetup.level``, its fits inline)."""
    ids, m = servo_points(servo, level, msg, intrinsics, mount)
    return servo.update(ids, m, msg.stamp_ns * 1e-9, odometry)


class RecordedOdometry:
    """The driver's recorded odometry, handed to the replayed servo as the live one had it.

    The live servo measures the motion between two answered frames' capture stamps from the samples
    that had arrived when it answered the second (``ServoProcess.odometry_increment``). The recorder
    received the servo's command for that frame just after, so the samples it received before that
    command are the ones the servo had (to within the few that crossed in flight: then the command
    differs, and the check says so)."""

    def __init__(self, samples: list[tuple[int, Odometry]]) -> None:
        self._samples = sorted(samples, key=lambda s: s[0])  # by receive time
        self._next = 0
        self._track = OdometryTrack()
        self._last_stamp_ns: int | None = None

    def increment(self, stamp_ns: int, received_before_ns: int | None) -> OdometryIncrement | None:
        """The motion from the previous frame's stamp to ``stamp_ns`` from the samples received before
        ``received_before_ns`` (None: every sample received so far, for a frame whose command is lost)."""
        while self._next < len(self._samples) and (
            received_before_ns is None or self._samples[self._next][0] <= received_before_ns
        ):
            msg = self._samples[self._next][1]
            self._track.add(OdometrySample(msg.stamp_ns, Pose2D(msg.x, msg.y, msg.theta), msg.v, msg.w))
            self._next += 1
        previous, self._last_stamp_ns = self._last_stamp_ns, stamp_ns
        return None if previous is None else self._track.increment(previous, stamp_ns)


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else 0.0


def check_recording(
    path: str | Path, data: dict[str, Any], teach_path: str | None, px_tol: float = 0.01, cmd_tol: float = 1e-6
) -> ReplayCheck:
    """Recompute tracks and commands from the recorded frames (see the module docstring)."""
    grabber = grabber_settings(data, {"teach_file": teach_path} if teach_path else None)
    # the camera used the [target] seen from F* (without [target] it can only have had a teach file: --teach)
    if not data.get("grabber", {}).get("teach_file") and data.get("target", {}).get("points"):
        grabber = grabber_settings(data)
    scene = scene_from_config(data, need_target=not grabber.teach_file)
    taught, intrinsics = taught_image(grabber, scene)
    pipeline = build_pipeline(grabber, taught, intrinsics, mount=scene.mount)
    setup = build_servo(data, teach_path)
    camera = setup.settings.camera
    tracks_key, image_key = f"/camera/{camera}/tracks", f"/camera/{camera}/image"
    cmd_key = topics.cmd_vel("x").removeprefix(topics.root("x"))
    state_key = topics.servo_state("x").removeprefix(topics.root("x"))
    odometry_key = topics.odometry("x").removeprefix(topics.root("x"))

    # pass 1: recorded tracks and commands (frame seq -> message), without keeping images
    recorded: dict[int, PointTracks] = {}
    commands: dict[int, VelocityCommand] = {}
    command_received: dict[int, int] = {}  # frame seq -> when the recorder received its command (ns)
    odometry: list[tuple[int, Odometry]] = []
    states: dict[int, ServoState] = {}  # by frame stamp
    image_seqs: set[int] = set()
    for key, t, msg in iter_raw(path, unfinished=True):
        if key.endswith(tracks_key) and isinstance(msg, PointTracks):
            recorded.setdefault(msg.seq, msg)
        elif key.endswith(cmd_key) and isinstance(msg, VelocityCommand):
            commands.setdefault(msg.frame_seq, msg)
            command_received.setdefault(msg.frame_seq, t)
        elif key.endswith(odometry_key) and isinstance(msg, Odometry):
            odometry.append((t, msg))
        elif key.endswith(state_key) and isinstance(msg, ServoState):
            states.setdefault(msg.frame_stamp_ns, msg)
        elif key.endswith(image_key) and isinstance(msg, ImageMsg):
            image_seqs.add(msg.seq)
    if not commands:
        raise ConfigError(f"{path}: no recorded commands on {cmd_key}: nothing to check")
    servo_start = min(commands)
    pending = sorted(s for s in recorded if s >= servo_start)  # frames the servo is fed, in order
    answered = set(commands)
    unrecorded = len(answered - set(recorded) - image_seqs)
    images_missing = len(answered - image_seqs)
    servo = setup.servo
    first_state = states.get(commands[servo_start].frame_stamp_ns)
    if first_state is not None and first_state.t > 0.0:  # recorded mid-task: the law's clock goes on
        servo.start(commands[servo_start].frame_stamp_ns * 1e-9 - first_state.t)
        log.info("%s begins %.3f s into the task: the law's time resumes there", path, first_state.t)

    px_diffs: list[float] = []
    dv: list[float] = []
    dw: list[float] = []
    mismatches = 0
    images = 0
    compare_from: int | None = None

    base_motion = RecordedOdometry(odometry)

    # Version 2 states say what the live servo did with each frame: the frames it did not answer (stale,
    # older, lost on the way) are not fed, or the law would see views and motion the live one never did.
    says_odometry = any(st.odometry != OdometryCode.UNKNOWN for st in states.values())

    def feed(msg: PointTracks) -> None:
        if says_odometry and msg.seq not in answered:
            return
        state = states.get(msg.stamp_ns)
        if state is not None and state.odometry != OdometryCode.UNKNOWN:
            increment = odometry_from_state(state)  # what the live law got, as its state says
        else:  # a recording of version 1 states: the odometry as the live servo had it, nearly
            increment = base_motion.increment(msg.stamp_ns, command_received.get(msg.seq))
        out = servo_step(servo, setup.intrinsics, msg, setup.mount, increment, setup.level)
        rec = commands.get(msg.seq)
        if rec is not None:
            dv.append(abs(out.v_c - rec.v_c))
            dw.append(abs(out.w_c - rec.w_c))

    for image in iter_recorded(path, ImageMsg, image_key):
        images += 1
        out = pipeline.update(image.as_array(), image.seq)
        mine = tracks_message(out.points, image.stamp_ns, image.seq, image.camera_id)
        if compare_from is None:
            n = grabber.detect_every
            compare_from = image.seq if n == 1 else -(-image.seq // n) * n
        rec = recorded.get(image.seq)
        if rec is not None and image.seq >= compare_from:
            if set(rec.ids) != set(mine.ids):
                mismatches += 1
            found, uv = taught_lookup(rec, mine)
            if found.any():
                px_diffs.append(float(np.linalg.norm(uv[found] - rec.uv[found], axis=1).max()))
        while pending and pending[0] < image.seq:  # frames without a recorded image: their recorded tracks
            feed(recorded[pending.pop(0)])
        if pending and pending[0] == image.seq:
            pending.pop(0)
            feed(mine)
        elif image.seq >= servo_start and rec is None:
            feed(mine)
    for seq in pending:
        feed(recorded[seq])
    return ReplayCheck(
        images=images,
        images_missing=images_missing,
        frames_unrecorded=unrecorded,
        frames_compared=len(px_diffs),
        id_mismatches=mismatches,
        px_max=max(px_diffs, default=0.0),
        px_median=_median(px_diffs),
        commands_compared=len(dv),
        v_max=max(dv, default=0.0),
        v_median=_median(dv),
        w_max=max(dw, default=0.0),
        w_median=_median(dw),
        px_tol=px_tol,
        cmd_tol=cmd_tol,
    )


def taught_lookup(recorded: PointTracks, mine: PointTracks) -> tuple[np.ndarray, np.ndarray]:
    """For each recorded id: whether ``mine`` has it, and its pixel there (NaN where missing)."""
    index = {i: k for k, i in enumerate(mine.ids)}
    found = np.array([i in index for i in recorded.ids], dtype=bool)
    uv = np.full((len(recorded.ids), 2), np.nan)
    for k, i in enumerate(recorded.ids):
        if i in index:
            uv[k] = mine.uv[index[i]]
    return found, uv


def recording_summary(path: str | Path) -> dict[str, Any]:
    """Keys, message counts and the time span of a recording's raw channels."""
    counts: Counter[str] = Counter()
    first = last = None
    for key, t, _msg in iter_raw(path, unfinished=True):
        counts[key] += 1
        first = t if first is None else min(first, t)
        last = t if last is None else max(last, t)
    duration = (last - first) * 1e-9 if first is not None and last is not None else 0.0
    return {"file": str(path), "duration_s": duration, "messages": dict(sorted(counts.items()))}


def _resolve(args: argparse.Namespace, workdir: Path) -> tuple[dict[str, Any], str | None]:
    """The config document and teach file: given on the command line, else stored in the recording."""
    stored = read_attachments(args.recording)
    if args.config:
        data = load_toml(args.config)
    elif CONFIG_ATTACHMENT in stored:
        try:
            data = tomllib.loads(stored[CONFIG_ATTACHMENT].decode())
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ConfigError(f"{args.recording}: its stored {CONFIG_ATTACHMENT} is not valid TOML: {err}") from err
        log.info("using the config stored in %s", args.recording)
    else:
        raise ConfigError(f"{args.recording} stores no config: give --config")
    teach = args.teach
    if teach is None and TEACH_ATTACHMENT in stored:
        teach = str(workdir / TEACH_ATTACHMENT)
        Path(teach).write_bytes(stored[TEACH_ATTACHMENT])
        log.info("using the teach file stored in %s", args.recording)
    servo_teach = data.get("servo", {}).get("teach_file", "/var/lib/wmr-hil/teach.json")
    if teach is None and not Path(servo_teach).is_file():
        raise ConfigError(
            f"{args.recording} stores no teach file and its config's [servo] teach_file {servo_teach} cannot be read: "
            "give --teach FILE (the teach file the servo ran with; `wmr-hil record --teach FILE` stores it)"
        )
    return data, teach


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil replay", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument("recording", help="MCAP file written by wmr-hil record")
    parser.add_argument("--check", action="store_true", help="recompute tracks and commands, compare, exit 1 if off")
    parser.add_argument("--config", help="TOML config of the run (default: the one stored in the recording)")
    parser.add_argument("--teach", help="teach file (default: the one stored in the recording, else [servo])")
    parser.add_argument("--px-tol", type=float, default=0.01, help="largest track difference allowed (px)")
    parser.add_argument("--cmd-tol", type=float, default=1e-6, help="largest command difference (m/s, rad/s)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    with exits_with(2, log):
        if not Path(args.recording).is_file():
            raise ConfigError(f"no recording {args.recording}")
        check_recording_file(args.recording)  # an empty or a text file is no 0-second recording
    if not args.check:
        summary = recording_summary(args.recording)
        if args.json:
            print(json.dumps(summary, indent=1))
        else:
            print(f"{summary['file']}: {summary['duration_s']:.2f} s")
            for key, n in summary["messages"].items():
                print(f"  {n:7d}  {key}")
        return 0
    with exits_with(1, log, config_status=2), tempfile.TemporaryDirectory(prefix="wmr-hil-replay-") as workdir:
        data, teach = _resolve(args, Path(workdir))
        result = check_recording(args.recording, data, teach, args.px_tol, args.cmd_tol)
    if args.json:
        print(json.dumps({**asdict(result), "passed": result.passed}, indent=1))
    else:
        print(result.summary())
    return 0 if result.passed else 1
