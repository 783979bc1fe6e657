"""``wmr-hil servo``: point tracks + the taught desired image -> velocity commands and servo state.

Each PointTracks message is decoded, validated, turned into normalized points (eq. 4) as the [mount]'s
virtual level camera sees them (``level_points``, docs/mount.md; the default mount: as before) and handed to
``VisualServo``; the command and the state are published at once from the subscriber callback, so a
frame's answer leaves within one hop. Every frame is answered in order by default (``replay --check``
and a replay at full speed need that); with [servo] ``newest_only`` the tracks wait in a ring of two
(``Node.subscribe_latest``), so a servo that falls behind a live camera answers the newest frames
instead of a growing backlog. The frames it never answered (gaps in the tracks' sequence numbers:
skipped here, lost on the way or never captured) are counted as ``dropped`` in its Health. Time
for the law (eq. 27's sin(t)) is the frames' capture stamps, counted from the first frame answered,
so a replayed stream gives the same commands; the servo answers its first frame only once somebody
subscribes to its commands or its state (at most ``STARTUP_WAIT`` s), so a recording holds the
frame its clock started at. A missing target, degenerate geometry or an inconsistent depth ratio publishes a zero
command and a state that says why; no tracks at all publishes nothing, and the motor driver's
watchdog stops the robot.

Only fresh tracks are answered (``TrackFreshness``): after a stall (a SIGSTOP, a loaded host) the
frames queued meanwhile arrive in a burst, and answering them would put commands for a view up to
the stall's length old onto CAN. A frame is stale when it reaches the servo more than [servo]
``max_track_age`` (0.2 s) later than the stream's fastest delivery so far; a frame not newer than
the last one answered is never answered after it. Both are dropped, counted in Health ``dropped``
and logged once per episode. Tracks that stop coming, and a lost router, are logged once when they
start and once when they end.

The base driver's odometry (``topics.odometry``) is subscribed to in both layouts: the motion between
two answered frames, measured at their capture stamps (``kinematics.odometry.OdometryTrack``), goes
to the servo step with the second frame. Missing or stale odometry gives the law None (it predicts
with the twist it sent): counted in ``odometry_missing``, logged once as "odometry: missing", and
Health WARN meanwhile.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import zenoh

from wmr_hil import sdnotify, topics
from wmr_hil.command_gate import IDLE_MARK, MAX_AHEAD_NS, ServoRole
from wmr_hil.config import RobotSettings, intrinsics_from_config, load_toml, mount_from_config, section
from wmr_hil.control.mounted_law import mounted_servo
from wmr_hil.control.online_level import LevelEstimate, LevelSettings, OnlineLevel
from wmr_hil.control.settings import ActuatorModel, servo_config_from_table
from wmr_hil.control.visual_servo import ServoMode, ServoOutput, VisualServo
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount, level_view
from wmr_hil.kinematics.odometry import OdometryIncrement, OdometrySample, OdometryTrack
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import (
    U64_MAX,
    HealthLevel,
    LevelCode,
    NormalSourceCode,
    Odometry,
    OdometryCode,
    PointTracks,
    RejectCounter,
    ServoModeCode,
    ServoState,
    VelocityCommand,
)
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.runtime import EpisodeLog, Node
from wmr_hil.station_stop import HeldWatcher
from wmr_hil.teach import TeachFile, load_teach
from wmr_hil.transport import ZenohSettings

log = logging.getLogger("wmr_hil.servo")

#: s the servo holds its first answer for a subscriber of its commands (see ServoProcess).
STARTUP_WAIT = 2.0

#: s without tracks after which the servo logs that they are missing (once, and again when they return).
TRACKS_MISSING_AFTER = 0.5

#: [servo] max_track_age's allowed range (s): below a frame period at 50 fps every frame of a loaded
#: host would be dropped; above 1 s (the largest command timeout the driver accepts) it bounds nothing.
MAX_TRACK_AGE_RANGE = (0.02, 1.0)

#: s of receive time during which every frame was stale after which the stream's delivery floor is
#: measured anew (a camera restarted with another clock, a forged frame stamped in the future): a
#: stall's burst arrives within milliseconds, so it is still dropped whole.
REBASE_AFTER = 1.0

#: ns a frame's capture stamp may be ahead of the servo's clock (the driver's bound on a command's
#: stamps, ``command_gate.MAX_AHEAD_NS``): beyond it the frame is refused and counted, before
#: ``TrackFreshness`` sees it, so a forged frame stamped in the future neither holds the servo for a
#: rebase nor moves the law's clock (issue 17).
MAX_TRACK_AHEAD_NS = MAX_AHEAD_NS

#: The modes in which the servo is idle (no goal, at it, given up on it, stopped by its envelope): its
#: commands carry ``IDLE_MARK`` and the driver lets teleop drive (wmr_hil/command_gate.py). Lost,
#: degenerate and inconsistent views are not idle: the servo is on its task, holding the robot.
IDLE_MODES = frozenset({ServoMode.IDLE, ServoMode.CONVERGED, ServoMode.NOT_CONVERGED, ServoMode.STOPPED})

_SOURCE_CODES = {
    "": NormalSourceCode.NONE,
    "held": NormalSourceCode.HELD,
    "unique": NormalSourceCode.UNIQUE,
    "prior": NormalSourceCode.PRIOR,
    "best-fit": NormalSourceCode.BEST_FIT,
}


@dataclass(frozen=True)
class ServoSettings(LevelSettings):
    """[servo]: where the taught image is, which camera to follow, and whether to use [camera]; the
    online estimate of the camera's residual tilt (level_estimate, level_period, level_views:
    ``control.online_level.LevelSettings``)."""

    teach_file: str = "/var/lib/wmr-hil/teach.json"
    camera: str = "cam0"
    use_config_intrinsics: bool = False  # True: [camera] (a newer calibration) instead of the teach file's
    newest_only: bool = False  # True: answer the newest tracks when behind (live), not every frame (replay)
    max_track_age: float = 0.2  # s a frame may arrive later than the stream's fastest; older ones are dropped

    def __post_init__(self) -> None:
        super().__post_init__()
        low, high = MAX_TRACK_AGE_RANGE
        if not low <= self.max_track_age <= high:
            raise ConfigError(f"[servo] max_track_age must be within {low}..{high} s, got {self.max_track_age}")


class TrackFreshness:
    """Which frames are fresh enough to answer, from their capture stamps and arrival times alone.

    ``lateness = (received_ns - stamp_ns) - floor``, where ``floor`` is the smallest ``received_ns -
    stamp_ns`` of the stream so far: its delivery latency when nothing waits (a few ms live). The
    floor is relative, so a replay that keeps its recorded stamps (days old, at rate 1 or faster) is
    fresh, and a stall is seen as the lateness it adds. Verdicts: "fresh", "stale" (lateness above
    ``max_age_ns``), "older" (a stamp not newer than the last fresh frame's: never answered after
    it). After ``rebase_ns`` of arrivals without a fresh frame the floor and the last stamp are
    forgotten: one frame stamped in the future holds the servo for at most that long."""

    def __init__(self, max_age_ns: int, rebase_ns: int = int(REBASE_AFTER * 1e9)) -> None:
        self.max_age_ns = max_age_ns
        self.rebase_ns = rebase_ns
        self.floor_ns: int | None = None
        self.last_stamp_ns: int | None = None
        self._unfresh_since_ns: int | None = None

    def judge(self, stamp_ns: int, received_ns: int) -> str:
        """The verdict: "fresh" (answer it; it becomes the last frame), "stale" or "older" (drop it)."""
        offset = received_ns - stamp_ns
        if self._unfresh_since_ns is not None and received_ns - self._unfresh_since_ns > self.rebase_ns:
            self.floor_ns = self.last_stamp_ns = None
        if self.last_stamp_ns is not None and stamp_ns <= self.last_stamp_ns:
            verdict = "older"
        elif self.floor_ns is not None and offset - self.floor_ns > self.max_age_ns:
            verdict = "stale"
        else:
            self.floor_ns = offset if self.floor_ns is None else min(self.floor_ns, offset)
            self.last_stamp_ns = stamp_ns
            self._unfresh_since_ns = None
            return "fresh"
        if self._unfresh_since_ns is None:
            self._unfresh_since_ns = received_ns
        return verdict


#: Modes whose output carries the view's measurement (a stop by the envelope or short of the goal too).
_MEASURED_MODES = (
    ServoMode.RUNNING, ServoMode.CONVERGED, ServoMode.INCONSISTENT, ServoMode.STOPPED, ServoMode.NOT_CONVERGED,
)  # fmt: skip


def state_message(
    out: ServoOutput,
    seq: int,
    frame_stamp_ns: int,
    odometry: OdometryIncrement | None = None,
    level: LevelEstimate | None = None,
) -> ServoState:
    """The ServoState for one servo output (zeros where nothing was measured), with the base's motion
    the law got with the frame (``odometry``: None, it got none) and the online tilt estimate (``level``:
    None, there is none)."""
    has = out.mode in _MEASURED_MODES and not math.isnan(out.theta)

    def val(x: float) -> float:
        return float(x) if has and not math.isnan(x) else 0.0

    return ServoState(
        stamp_ns=time.time_ns(),
        seq=seq,
        frame_stamp_ns=frame_stamp_ns,
        mode=int(ServoModeCode[out.mode.name]),
        normal_source=int(_SOURCE_CODES.get(out.normal_source, NormalSourceCode.NONE)),
        has_estimate=bool(has),
        n_points=out.n_points,
        point=max(out.point, 0),
        t=float(out.t),
        theta=val(out.theta),
        e_tx=val(out.e_tx),
        e_ty=val(out.e_ty),
        n_x=val(out.n_star[0]),
        n_y=val(out.n_star[1]),
        n_z=val(out.n_star[2]),
        depth_ratio=val(out.depth_ratio),
        depth_ratio_eq15=val(out.depth_ratio_eq15),
        disagreement=val(out.disagreement),
        **_odometry_fields(odometry),
        **_level_fields(level),
    )


def _odometry_fields(odometry: OdometryIncrement | None) -> dict[str, Any]:
    if odometry is None:
        return {"odometry": OdometryCode.NONE}
    return {
        "odometry": OdometryCode.MEASURED,
        "ds": odometry.ds,
        "dtheta": odometry.dtheta,
        "dt": odometry.dt,
        "ds_std": odometry.ds_std,
        "dtheta_std": odometry.dtheta_std,
    }


def _level_fields(level: LevelEstimate | None) -> dict[str, Any]:
    if level is None:
        return {}

    def std(x: float) -> float:
        return 0.0 if math.isnan(x) else float(x)  # 0 on the wire: not estimated

    return {
        "level": LevelCode.RESOLVED if level.resolved else LevelCode.UNRESOLVED,
        "pitch": float(level.pitch),
        "roll": float(level.roll),
        "pitch_std": std(level.pitch_std),
        "roll_std": std(level.roll_std),
    }


def odometry_from_state(state: ServoState) -> OdometryIncrement | None:
    """The base's motion a version 2 state says its law got (None: it got none); ValueError for a
    version 1 state, which does not say."""
    if state.odometry == OdometryCode.UNKNOWN:
        raise ValueError("a version 1 ServoState does not say what odometry the law got")
    if state.odometry == OdometryCode.NONE:
        return None
    return OdometryIncrement(state.ds, state.dtheta, state.dt, state.ds_std, state.dtheta_std)


class ServoProcess:
    """The servo's callback-driven core, separate from main() so tests can drive it directly."""

    def __init__(
        self,
        node: Node,
        servo: VisualServo,
        intrinsics: Intrinsics,
        camera: str,
        latency_log: TextIO | None = None,
        newest_only: bool = False,
        *,
        subscribe: bool = True,
        on_command: Callable[[VelocityCommand], None] | None = None,
        max_track_age: float = ServoSettings.max_track_age,
        odometry: OdometryTrack | None = None,
        mount: Mount = PAPER_MOUNT,
        level: OnlineLevel | None = None,
    ) -> None:
        """``subscribe=False``: tracks come from ``handle`` calls only (a camera in this process).
        ``mount``: the camera's [mount]: each frame's points are seen through its level camera.
        ``on_command``: gets each command before it is published (a motor driver in this process).
        ``max_track_age``: s a frame may arrive later than the stream's fastest (TrackFreshness).
        ``odometry``: the base driver's odometry (subscribed to in either case), measured between two
        answered frames' capture stamps and given to the servo step; default an ``OdometryTrack``
        with the default error model. ``level``: the online tilt estimate ([servo] level_estimate,
        ``build_servo``), its fits moved to a worker thread here (off the frame loop)."""
        self.node = node
        self.latency_log = latency_log
        self.servo = servo
        self.intrinsics = intrinsics
        self.mount = mount
        self.level = level
        if level is not None and level.executor is None:
            # One worker: a fit is never started while one runs (OnlineLevel), so one is all it needs.
            level.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="level-fit")
        self.rejects = RejectCounter(log)
        self.freshness = TrackFreshness(int(max_track_age * 1e9))
        #: frames not answered, by why: "stale", "older" (TrackFreshness), "failed" (the step raised),
        #: "ahead" (stamped beyond MAX_TRACK_AHEAD_NS)
        self.not_answered: Counter[str] = Counter()
        self._stale_episode = EpisodeLog(log, "tracks arrive late or out of order (a stall?): dropping them")
        self._failures = RejectCounter(log)
        self.last_tracks_ns: int | None = None  # monotonic arrival of the last tracks
        self._cmd = node.publisher(topics.cmd_vel(node.robot), express=True)
        # The driver obeys the session holding the servo role, told by its token and each command's source info.
        self._role = ServoRole(node.session, node.robot, self._cmd)
        self._state = node.publisher(topics.servo_state(node.robot))
        self._seq = 0
        self._last_mode: ServoMode | None = None
        self._published_ns = 0  # when the last command went out
        self._lock = threading.Lock()
        self.last_output: ServoOutput | None = None
        self.odometry = odometry if odometry is not None else OdometryTrack()
        self.odometry_missing = 0  # frames answered without odometry (stale or none): None to the law
        self.odometry_episode = EpisodeLog(log, "odometry: missing, the law predicts with the twist it sent")
        self._odometry_rejects = RejectCounter(log)
        self._odometry_lock = threading.Lock()  # samples arrive in Zenoh's thread, frames in another
        self._odometry_seq: int | None = None
        self._last_frame_stamp_ns: int | None = None  # capture stamp of the last frame answered
        self._last_frame_seq: int | None = None
        self._on_command = on_command
        # The task's clock starts at the first frame answered. A peer learns the others' subscriptions
        # a few ms after it opens, and a command put before then reaches nobody (not even a recorder
        # that was there first): a recording would miss the frame the clock started at. So frames
        # wait (dropped, counted) until somebody subscribes to the commands or the state (a driver, a
        # recorder, a viewer of a replay), at most STARTUP_WAIT s;
        # a driver in this process (on_command) listens from the start.
        self._listened = on_command is not None
        self._startup_deadline = time.monotonic() + STARTUP_WAIT
        if subscribe:
            declare = node.subscribe_latest if newest_only else node.subscribe
            declare(topics.tracks(node.robot, camera), self.on_tracks)
        node.subscribe(topics.odometry(node.robot), self.on_odometry)
        self.held = HeldWatcher(node, log)  # the driver's stop latch: logs "held by station", Health WARN

    def on_tracks(self, sample: zenoh.Sample) -> None:
        received_ns = time.time_ns()
        self.node.counters.received += 1
        msg = self.rejects.decode(PointTracks, sample.payload.to_bytes(), str(sample.key_expr))
        if msg is None:
            self.node.counters.rejected = self.rejects.total
            return
        self.take(msg, received_ns)

    def on_odometry(self, sample: zenoh.Sample) -> None:
        msg = self._odometry_rejects.decode(Odometry, sample.payload.to_bytes(), str(sample.key_expr))
        if msg is not None:
            self.add_odometry(msg)

    def add_odometry(self, msg: Odometry) -> None:
        """One odometry message from the base driver; a sequence that starts again (a restarted
        driver, its pose anew) forgets the samples before it."""
        with self._odometry_lock:
            newest = self.odometry.newest_ns
            if self._odometry_seq is not None and msg.seq < self._odometry_seq and (newest or 0) < msg.stamp_ns:
                self.odometry.clear()  # a lower seq, newer stamp: the driver restarted (a reordered one is older)
            self._odometry_seq = msg.seq
            self.odometry.add(OdometrySample(msg.stamp_ns, Pose2D(msg.x, msg.y, msg.theta), msg.v, msg.w))

    def odometry_increment(self, stamp_ns: int) -> OdometryIncrement | None:
        """The base's motion from the last answered frame's capture stamp to ``stamp_ns`` (None: the
        first frame, or odometry missing or stale, counted in ``odometry_missing`` and logged once)."""
        previous, self._last_frame_stamp_ns = self._last_frame_stamp_ns, stamp_ns
        if previous is None:
            return None
        with self._odometry_lock:
            increment = self.odometry.increment(previous, stamp_ns)
        if increment is None:
            self.odometry_missing += 1
            self.odometry_episode.start(f"frame stamped {stamp_ns}")
        else:
            self.odometry_episode.end()
        return increment

    def take(self, msg: PointTracks, received_ns: int | None = None) -> None:
        """Answer one frame's tracks (decoded here, or handed over by a camera in this process),
        counting the frames never seen (sequence gaps) as dropped."""
        if received_ns is None:
            received_ns = time.time_ns()
            self.node.counters.received += 1
        if not self._listened:
            heard = self._cmd.matching_status.matching or self._state.matching_status.matching
            if not heard and time.monotonic() < self._startup_deadline:
                self.node.counters.dropped += 1
                return
            self._listened = True
        with self._lock:
            self.last_tracks_ns = time.monotonic_ns()
            if msg.stamp_ns - received_ns > MAX_TRACK_AHEAD_NS:  # never answered, never a rebase
                self.not_answered["ahead"] += 1
                if self.rejects.count("tracks stamped ahead of this clock"):
                    ahead = (msg.stamp_ns - received_ns) * 1e-9
                    log.warning("tracks seq %d stamped %.3g s ahead of this clock: refused", msg.seq, ahead)
                self.node.counters.rejected = self.rejects.total
                return
            verdict = self.freshness.judge(msg.stamp_ns, received_ns)
            if verdict != "older":  # frames never seen: the gap before this one (Health saturates it)
                if self._last_frame_seq is not None and msg.seq > self._last_frame_seq + 1:
                    self.node.counters.dropped += msg.seq - self._last_frame_seq - 1
                self._last_frame_seq = msg.seq
            if verdict != "fresh":
                self.not_answered[verdict] += 1
                self.node.counters.dropped += 1
                self._stale_episode.start(f"frame seq {msg.seq} {verdict}")
                return
            self._stale_episode.end()
            try:
                self.handle(msg)
            except Exception as err:  # a bug or a case the law does not cover: this frame unanswered, not the process
                self.not_answered["failed"] += 1
                self.node.counters.dropped += 1
                if self._failures.count(f"{type(err).__name__}: {err}"):
                    log.exception("frame seq %d not answered", msg.seq)
                return
            if self.latency_log is not None:
                self.latency_log.write(f"{msg.stamp_ns},{received_ns},{self._published_ns}\n")

    def handle(self, msg: PointTracks) -> ServoOutput:
        ids, m = servo_points(self.servo, self.level, msg, self.intrinsics, self.mount)
        odometry = self.odometry_increment(msg.stamp_ns)
        out = self.servo.update(ids, m, msg.stamp_ns * 1e-9, odometry)
        self._seq = (self._seq + 1) & U64_MAX  # wraps after 2**64 commands (never, at any frame rate)
        cmd = VelocityCommand(time.time_ns(), self._seq, out.v_c, out.w_c, msg.stamp_ns, msg.seq)
        self.last_output = out  # before on_command: a driver in this process reads the mode (idle or not) here
        if self._on_command is not None:
            self._on_command(cmd)  # the wheels first: observers can wait a few microseconds
        idle = IDLE_MARK if out.mode in IDLE_MODES else None  # teleop may drive while the servo is idle
        self._cmd.put(cmd.encode(), source_info=self._role.source_info(self._seq), attachment=idle)
        self._published_ns = time.time_ns()
        level = self.level.estimate() if self.level is not None else None
        self._state.put(state_message(out, self._seq, msg.stamp_ns, odometry, level).encode())
        self.node.counters.sent += 1
        if out.mode is not self._last_mode:
            log.info("mode %s%s", out.mode.value, f": {out.reason}" if out.reason else "")
            self._last_mode = out.mode
        return out


def servo_points(
    servo: VisualServo, level: OnlineLevel | None, msg: PointTracks, intrinsics: Intrinsics, mount: Mount
) -> tuple[list[int], Any]:
    """``level_points`` of a frame, then (with the online tilt estimate) its correction
    (``OnlineLevel.step``, which keeps ``servo``'s taught points and n* hold in step with it)."""
    ids, m = level_points(msg, intrinsics, mount)
    if level is not None:
        m = level.step(servo, ids, m, msg.stamp_ns * 1e-9)
    return ids, m


def level_points(msg: PointTracks, intrinsics: Intrinsics, mount: Mount) -> tuple[list[int], Any]:
    """The one place the servo turns a frame's pixels into normalized points (eq. 4), seen through
    the mount's virtual level camera (``geometry.mount.level_view``: points with no level image point
    are not seen); for the paper's camera the frame's ids and m (N, 3) as before."""
    m = m_from_pixels(msg.uv, intrinsics) if msg.ids else msg.uv.reshape(0, 2)
    if mount.is_level or not msg.ids:
        return msg.ids, m.reshape(-1, 3)
    return level_view(msg.ids, m, mount)


@dataclass(frozen=True)
class ServoSetup:
    servo: VisualServo
    intrinsics: Intrinsics
    settings: ServoSettings
    teach: TeachFile
    mount: Mount = PAPER_MOUNT
    level: OnlineLevel | None = None  # [servo] level_estimate on: the online tilt estimate (fits inline)


def build_servo(data: dict[str, Any], teach_override: str | None = None) -> ServoSetup:
    """The servo from a config document: [servo], the teach file, [controller] and maybe [camera]."""
    settings = section(ServoSettings, data, "servo", {"teach_file": teach_override})
    mount = mount_from_config(data)
    teach = load_teach(settings.teach_file)
    intrinsics = intrinsics_from_config(data) if settings.use_config_intrinsics else teach.intrinsics
    actuator = None
    if "base" in data:
        # The motor driver's ramps on this robot: a law that predicts with its own twist must know them.
        from wmr_hil.drivers.base_driver import base_settings

        base = base_settings(data)  # [base]'s own keys; its protocols' tables are the driver's
        actuator = ActuatorModel(a_max=base.a_max, alpha_max=base.alpha_max, lag=None)
    config = servo_config_from_table(data.get("controller", {}), intrinsics, actuator)
    if config.point not in teach.ids:
        raise ConfigError(f"[controller] point {config.point} is not a taught point id {list(teach.ids)}")
    # the taught points as the mount's level camera sees them; a camera off the axle: control.mounted_law
    ids, m_star = level_view(teach.ids, teach.m_star(intrinsics), mount)
    # n* measured at teach time (the teach file's n_star, if any): the servo holds or prefers it
    servo = mounted_servo(ids, m_star, config, mount, taught_normal=teach.n_star)
    level = None
    if settings.enabled(mount):
        level = OnlineLevel(
            ids, m_star, intrinsics.fy, reference_frames=max(teach.frames, 1), period=settings.level_period,
            max_views=settings.level_views, initial=teach.level_tilt,
        )  # fmt: skip
        servo.set_taught_points(level.ids_star, level.taught_points())  # the teach's pitch, if resolved
        servo.normal_hold_allowed = level.resolved
        log.info(
            "level: the online tilt estimate is on ([servo] level_estimate %s), the correction from %s",
            settings.level_estimate, "the teach's pitch" if level.source == "teach" else "the views, once resolved",
        )  # fmt: skip
    return ServoSetup(servo, intrinsics, settings, teach, mount, level)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil servo", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument("--config", help="TOML config ([robot], [zenoh], [servo], [controller], [camera], [mount])")
    parser.add_argument("--teach", help="teach file (overrides [servo] teach_file)")
    parser.add_argument(
        "--latency-log",
        type=Path,
        help="write frame_stamp_ns,received_ns,published_ns per command (CSV, CLOCK_REALTIME)",
    )
    args = parser.parse_args(argv)
    with exits_with(2, log):
        data = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot")
        zenoh_settings = section(ZenohSettings, data, "zenoh")
        setup = build_servo(data, args.teach)
    latency_log = open(args.latency_log, "w") if args.latency_log else None  # noqa: SIM115
    try:
        with exits_with(1, log), Node("servo", robot.name, zenoh_settings) as node:
            process = ServoProcess(
                node,
                setup.servo,
                setup.intrinsics,
                setup.settings.camera,
                latency_log,
                setup.settings.newest_only,
                max_track_age=setup.settings.max_track_age,
                mount=setup.mount,
                level=setup.level,
            )
            watchdog = sdnotify.Watchdog.from_env()
            sdnotify.ready()
            log.info("servo up: %d taught points, law %s", len(setup.teach.ids), setup.servo.config.law)
            last_health = 0.0
            missing = EpisodeLog(log, f"no tracks from {setup.settings.camera}")
            started_ns = time.monotonic_ns()
            while not node.stopping.wait(0.1):
                watchdog.kick()
                now = time.monotonic()
                node.check_router()
                since = process.last_tracks_ns or started_ns
                if time.monotonic_ns() - since > TRACKS_MISSING_AFTER * 1e9:
                    if missing.start(f"for {TRACKS_MISSING_AFTER} s") and process.last_tracks_ns is not None:
                        node.counters.silent += 1  # the camera fell silent (waiting for its first tracks is none)
                elif process.last_tracks_ns is not None:
                    missing.end()
                if now - last_health >= 1.0:
                    quiet = process.rejects.total == 0 and not missing.active and not node.router_lost
                    quiet = quiet and not process.odometry_episode.active  # "odometry: missing" is WARN
                    quiet = quiet and not process.held.held  # held by a station's stop
                    node.publish_health(HealthLevel.OK if quiet else HealthLevel.WARN)
                    last_health = now
            sdnotify.stopping()
    finally:
        if setup.level is not None and setup.level.executor is not None:
            setup.level.close()  # a fit still running is not waited for beyond its own end
            setup.level.executor.shutdown(wait=False, cancel_futures=True)
        if latency_log is not None:
            latency_log.close()
    return 0
