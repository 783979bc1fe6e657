"""``wmr-hil teach``: record the desired image (the taught points) at the goal pose into a teach file.

    wmr-hil teach --config robot.toml --board target.board.toml --source goal.png --out teach.json
    wmr-hil teach --config robot.toml --board target.board.toml --source /dev/video0 --out teach.json
    wmr-hil teach --from-scenario examples/default.toml --out teach.json
    wmr-hil teach --config robot.toml --target aruco --marker-ids 0,1,2,3 --out teach.json

With a board (``--board FILE``, written by ``wmr-hil target``; ``wmr_hil.vision.board``) teaching
needs only the board, [camera] and the goal image(s): no [target] points. The source is any
[grabber.opencv] source (``--source``: a device, a video, one image, an image sequence
``f_%03d.png`` or a folder of images; ``--backend opencv`` is implied) or the simulated camera. Each
frame's points are named from the board alone (``find_board_points``: dots by their layout, markers
by their ids) and averaged as below. The board's pose in the goal camera (planar PnP of the averaged points) gives the
[target] points in F*, which the teach file records (``target.points``, for the simulated camera and
scenarios), and the checks of the goal (``goal_warnings``): views that disagree, a target so small or
so far that the Cramer-Rao bound of the pose (``wmr_hil.geometry.pose_bound``, at ``--pixel-noise``)
misses ``--precision``, points at the image edge, points at camera height (eq. 15 is 0/0 there), a
board seen too obliquely, and a goal that is not where a config's [target] points say it is. An image
source gives as many frames as it has images (``--frames`` at most; no warm-up); a video that ends
early gives what it had, with a warning.

Every [grabber] target kind (dots, aruco, apriltag) is taught the same way, and the teach file's
"target" records the kind, the [target] points and the dictionary and marker ids, or the dots' radius
where it is known ([grabber.sim] dot_radius: from a scenario or the simulated camera).

From a camera (``--config``, [grabber] backend ``sim``, ``opencv`` or ``replay``): ``--frames`` frames
are grabbed (after ``--warmup`` discarded ones), their points found by the camera process's pipeline
(``wmr_hil.nodes.camera.build_pipeline``) and identified with the [target] points as
the camera should see them from ``--pose`` (the goal F* by default; ``start`` for [start]; a real
camera is assumed to stand at the goal), and averaged per point (``wmr_hil.teach.average_detections``).
A frame missing a point that should be in view, or a point moving more than ``--max-std`` pixels,
refuses the teach. The sim backend renders at ``--pose`` itself.

From a scenario (``--from-scenario FILE``): no camera; the points are projected exactly at the goal
through [camera] (rounded when [sim] quantize), and the teach file records the intrinsics the robot
believes ([camera] with [sim] intrinsics_error applied), as the in-process simulator does.

The baseline (from a camera with [target] points, not ``--no-baseline``): after the goal's frames the
robot drives itself straight back in [teach] ``views`` steps to [teach] ``baseline`` m, over Zenoh
as the servo would ([robot], [zenoh]; ``BaselineDrive``: the base driver's odometry in, velocity
commands out at COMMAND_HZ holding the servo role, so the driver's limits, ramp, command gate and
watchdog apply), grabs and averages ``--frames`` frames standing at each stop, and drives back to the
goal. n* and d* are fitted to the goal's and the stops' views at the poses the odometry measured
(``geometry.baseline_normal.normal_from_motion``) and stored in the teach file's ``n_star``, where
the servo holds it from the start. The robot is stopped and the teach fails (exit 1, nothing written)
when the odometry stops or never comes ("start wmr-hil base, or --no-baseline"), when it strays
more than BASELINE_SLACK from the line, when the baseline outlasts [teach] time_limit, or when it
moved while a view was grabbed. A simulated camera renders at the simulated base's true pose
(``topics.true_pose``) throughout, as the camera process does. With a board, n* comes from the
board's PnP instead (no baseline); an image source cannot drive one. With a [mount] the views are
identified through its level camera, and n* and d* fitted to the level camera's views at the
camera's own poses (docs/mount.md), as the simulator's teach and the servo see them.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from wmr_hil import topics
from wmr_hil.closed_loop.scenario import load_scenario
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.command_gate import ServoRole
from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.control.online_level import corrected
from wmr_hil.drivers.camera import (
    Camera,
    CameraScene,
    Frame,
    GrabberSettings,
    backend_settings,
    camera_backend,
    grabber_settings,
)
from wmr_hil.errors import ConfigError, DeviceError, EndOfStreamError, GeometryError, WmrError
from wmr_hil.geometry.baseline_normal import MIN_STD_DEG, BaselineView, TaughtNormal, normal_from_motion
from wmr_hil.geometry.camera import Intrinsics, inside_image, m_from_pixels
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount, level_view
from wmr_hil.geometry.mount_estimate import LevelTilt, level_correction, pitch_from_baseline, pitch_resolved
from wmr_hil.geometry.planar import plane_from_points
from wmr_hil.geometry.pose_bound import pose_bound
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import Odometry, TruePose, VelocityCommand
from wmr_hil.nodes.camera import (
    GOAL,
    GRABBER_KEYS,
    add_grabber_arguments,
    build_pipeline,
    grabber_overrides,
    nominal_image,
    scene_from_config,
)
from wmr_hil.nodes.process import DefaultsFormatter
from wmr_hil.sim_backends.sim_camera import SimSettings
from wmr_hil.teach import BaselineSettings, TeachFile, average_detections, baseline_step, relative_pose, save_teach
from wmr_hil.transport import ZenohSettings, open_session
from wmr_hil.vision.board import Board, BoardPose, board_pose, find_board_points, load_board
from wmr_hil.vision.points import ImagePoints

log = logging.getLogger("wmr_hil.teach")


def teach_from_scenario(path: str, dot_radius: float | None = None) -> TeachFile:
    """The teach file of a scenario: its points projected exactly at F* (no camera involved).

    The ids are those of the scenario's [grabber] target (row indices for dots, 4 * marker id +
    corner for markers) and its description goes into the teach file's "target".
    """
    scenario = load_scenario(path)
    settings = grabber_settings(scenario.extra)
    # a scenario is the simulated world: its dots are [grabber.sim]'s
    tables = scenario.extra.get("grabber", {})
    given = {"dot_radius": dot_radius or None}
    sim = section(SimSettings, {"grabber.sim": tables.get("sim", {})}, "grabber.sim", given)
    point_ids = settings.target_point_ids(len(scenario.target_points))
    img = project_target(scenario.target_points, GOAL, scenario.camera, mount=scenario.true_mount)
    uv = np.round(img.uv) if scenario.sim.quantize else img.uv
    ids = tuple(point_ids[i] for i in np.flatnonzero(img.visible))
    hidden = sorted(set(point_ids) - set(ids))
    if hidden:
        log.warning("target points %s are not in view from F*: not taught", hidden)
    target = {
        **settings.target_description(scenario.target_points, sim.dot_radius),
        "pose": [0.0, 0.0, 0.0],
        "source": f"scenario {path}",
    }
    believed = scenario.camera.scaled(1.0 + scenario.sim.intrinsics_error)
    return TeachFile(ids, uv[img.visible], believed, target, frames=0, pixel_std=0.0)


def _frame_budget(camera: Camera, frames: int, warmup: int) -> tuple[int, int]:
    """(frames, warmup) to grab: an image source has as many frames as images and needs no warm-up."""
    count = getattr(camera, "image_count", None)
    if count is None:
        return frames, warmup
    if count < frames:
        log.info("%s: %d image(s), teaching from them all", camera.describe(), count)
    return min(frames, count), 0


def _grab_all(camera: Camera, frames: int, warmup: int) -> list[Frame]:
    """``warmup + frames`` frames of an active camera, the first ``warmup`` of them to be discarded
    (they still warm the pipeline up); a source ending early gives what it had (a warning), one with
    no frame past the warm-up is a ConfigError."""
    grabbed: list[Frame] = []
    for _ in range(warmup + frames):
        try:
            grabbed.append(camera.grab())
        except EndOfStreamError as err:
            if len(grabbed) <= warmup:
                raise ConfigError(f"teach: {err} before any frame to teach from (--warmup {warmup})") from err
            kept = len(grabbed) - warmup
            log.warning("teach: the source ended after %d of %d frames: teaching from those", kept, frames)
            break
    return grabbed


def teach_from_camera(
    settings: GrabberSettings,
    camera: Camera,
    scene: CameraScene,
    pose: Pose2D,
    frames: int,
    max_std: float,
    warmup: int = 0,
    dot_radius: float | None = None,
    place_camera: bool = True,
) -> TeachFile:
    """Grab, detect, identify and average ``frames`` frames of ``camera`` (unconfigured; closed after);
    ConfigError for a partial or noisy view.

    The points are found by the camera process's own pipeline ([grabber] target, KLT, outlier
    rejection), identified against the [target] points as they should look from ``pose`` (a
    simulated camera renders from there unless ``place_camera`` is False: it follows the simulated
    base). ``dot_radius`` goes into the teach file where known.
    """
    with camera:
        return grab_view(settings, camera, scene, pose, frames, max_std, warmup, dot_radius, place_camera)


def grab_view(
    settings: GrabberSettings,
    camera: Camera,
    scene: CameraScene,
    pose: Pose2D,
    frames: int,
    max_std: float,
    warmup: int = 0,
    dot_radius: float | None = None,
    place_camera: bool = True,
) -> TeachFile:
    """``teach_from_camera`` on an active camera, left active (the baseline grabs a view at each stop)."""
    if frames < 1:
        raise ConfigError("teach: --frames must be at least 1")
    ids, uv = nominal_image(scene, pose, settings.target_point_ids(scene.points_star.shape[0]))
    if len(ids) < 4:
        raise ConfigError(f"teach: only {len(ids)} [target] points should be in view from {pose}; 4 are needed")
    pipeline = build_pipeline(settings, ImagePoints(ids, uv), scene.intrinsics, mount=scene.mount)
    if camera.follows_pose and place_camera:
        camera.set_pose(pose)
    samples: list[tuple[tuple[int, ...], np.ndarray]] = []
    frames, warmup = _frame_budget(camera, frames, warmup)
    for k, frame in enumerate(_grab_all(camera, frames, warmup)):
        points = pipeline.update(frame.image, frame.seq).points
        if k >= warmup:
            samples.append((points.ids, points.uv))
    frames = len(samples)
    taught_ids, mean, std = average_detections(samples, max_std, required=ids)
    log.info("taught %d points over %d frames, worst std %.3f px", len(taught_ids), frames, std)
    target = {
        **settings.target_description(scene.points_star, dot_radius),
        "pose": [pose.x, pose.y, pose.theta],
        "source": camera.describe(),
    }
    return TeachFile(taught_ids, mean, scene.intrinsics, target, frames=frames, pixel_std=std)


@dataclass(frozen=True)
class GoalChecks:
    """What a goal image is checked for (``goal_warnings``); the ``--precision`` ... options."""

    precision: float = 0.01  # m: the goal position the user wants; the bound's 3 sigma must be within it
    pixel_noise: float = 0.1  # px: a point's noise in one frame, for the bound (at least the measured std)
    edge_px: float = 20.0  # a point closer to the image's border than this may leave it on the approach
    horizon: float = 0.02  # |m_z*| under which a point is at camera height (eq. 15's 0/0)
    max_tilt_deg: float = 60.0  # the board seen more obliquely than this
    max_disagreement_px: float = 0.25  # the views disagree: a point's std over them above this


def goal_warnings(
    points_star: np.ndarray,
    uv: np.ndarray,
    intrinsics: Intrinsics,
    pose: BoardPose,
    std_px: float,
    frames: int,
    checks: GoalChecks,
    expected_star: np.ndarray | None = None,
) -> list[str]:
    """Warnings about a goal image (empty: nothing to say). ``points_star`` (N, 3) the board's points
    in F* from its PnP ``pose``, ``uv`` their taught pixels, ``std_px`` their worst std over
    ``frames`` views; ``expected_star`` the [target] points of a config, where it has them."""
    out = []
    if frames > 1 and std_px > checks.max_disagreement_px:
        out.append(
            f"the {frames} views disagree: a point moves by {std_px:.2f} px (std) over them; was the camera or "
            "the board moving? (refused above --max-std)"
        )
    sigma = max(checks.pixel_noise, std_px)
    try:
        bound = pose_bound(points_star, GOAL, intrinsics, sigma, max(frames, 1))
        if 3.0 * bound.position > checks.precision:
            out.append(
                f"this goal image allows {3000 * bound.position:.1f} mm (3 sigma of the Cramer-Rao bound at "
                f"{sigma:g} px, {frames} view(s)) where --precision asks {1000 * checks.precision:.1f} mm: "
                f"the target is {np.ptp(uv[:, 0]):.0f}x{np.ptp(uv[:, 1]):.0f} px at {pose.distance:.2f} m; "
                "use a larger target or teach closer to it"
            )
    except GeometryError as err:
        out.append(f"the goal image does not determine the pose: {err}")
    near = ~inside_image(uv, intrinsics, margin=checks.edge_px)
    if near.any():
        out.append(
            f"{int(near.sum())} point(s) within {checks.edge_px:g} px of the image's border: the target may leave "
            "the image as the robot approaches or turns; centre it at the goal"
        )
    m_z = points_star[:, 2] / points_star[:, 0]
    level = np.abs(m_z) < checks.horizon
    if level.any():
        left = int((~level).sum())
        out.append(
            f"{int(level.sum())} point(s) at camera height (|m_z*| < {checks.horizon:g}): eq. (15) is 0/0 there and "
            f"they are left out ({left} remain{'; fewer than 3: the law cannot run' if left < 3 else ''}); "
            "raise or lower the target"
        )
    if np.degrees(pose.tilt) > checks.max_tilt_deg:
        out.append(
            f"the board is seen {np.degrees(pose.tilt):.0f} deg from face on: its points crowd together as the "
            "robot turns; face the board more squarely"
        )
    if expected_star is not None and expected_star.shape == points_star.shape:
        offset = float(np.linalg.norm(points_star.mean(axis=0) - expected_star.mean(axis=0)))
        if offset > checks.precision:
            out.append(
                f"this goal image puts the board {offset:.3f} m from where the config's [target] points say it is "
                "seen from F*: the camera did not stand at the goal the config describes"
            )
    return out


def teach_from_board(
    settings: GrabberSettings,
    camera: Camera,
    board: Board,
    intrinsics: Intrinsics,
    frames: int,
    max_std: float,
    warmup: int = 0,
    checks: GoalChecks | None = None,
    expected_star: np.ndarray | None = None,
) -> tuple[TeachFile, list[str]]:
    """Teach from the board and the goal image(s) alone: (the teach file, the goal's warnings).

    Each frame past the warm-up names the board's points (``find_board_points``: the camera
    process's own dot centroids and marker corners); those of the first are required in every one,
    and their means are the taught points. Their planar PnP gives the board's pose in the goal
    camera and the [target] points in F* the teach file records. ConfigError for a frame missing
    points or too noisy a view."""
    if frames < 1:
        raise ConfigError("teach: --frames must be at least 1")
    with camera:
        frames, warmup = _frame_budget(camera, frames, warmup)
        grabbed = _grab_all(camera, frames, warmup)
        first = grabbed[warmup]
        seen = find_board_points(board, first.image, settings.refine)
        if len(seen) < 4:
            raise ConfigError(
                f"teach: the board ({board.kind}, {len(board.point_ids)} points) is not found in the goal image "
                f"({camera.describe()}): {len(seen)} of its points named"
            )
        missing = sorted(set(board.point_ids) - set(seen.ids))
        if missing:
            log.warning("teach: board points %s are not in the goal image: not taught", missing)
        # every frame named from the board alone: the same centroids and corners as the camera
        # process's detectors give, without a taught image to identify them against
        samples = [(seen.ids, seen.uv)]
        for frame in grabbed[warmup + 1 :]:
            points = find_board_points(board, frame.image, settings.refine)
            samples.append((points.ids, points.uv))
    taught_ids, mean, std = average_detections(samples, max_std, required=seen.ids)
    try:
        pose = board_pose(board, taught_ids, mean, intrinsics)
    except GeometryError as err:
        raise ConfigError(f"teach: the board's pose in the goal image: {err}") from err
    index = {i: k for k, i in enumerate(board.point_ids)}
    all_star = pose.points_star(board)
    star = all_star[[index[i] for i in taught_ids]]
    warnings = goal_warnings(star, mean, intrinsics, pose, std, len(samples), checks or GoalChecks(), expected_star)
    log.info(
        "taught %d points over %d frames, worst std %.3f px; board %.3f m away, tilted %.1f deg, PnP rms %.3f px",
        len(taught_ids),
        len(samples),
        std,
        pose.distance,
        np.degrees(pose.tilt),
        pose.rms_px,
    )
    target = {
        **board.describe(),
        "points": all_star.tolist(),  # F*, paper frame: every board point, ``point_ids`` order
        "point_ids": list(board.point_ids),
        "board_pose": {"R": pose.R.tolist(), "t": pose.t.tolist(), "rms_px": pose.rms_px},
        "pose": [0.0, 0.0, 0.0],
        "source": camera.describe(),
    }
    if board.kind != "dots":
        target["marker_ids"] = list(board.marker_ids)
    # the mean's noise; one image says nothing of it: a detector's 0.1 px then
    n_star = board_normal(board, taught_ids, mean, intrinsics, all_star, max(std / np.sqrt(len(samples)), 0.1))
    teach = TeachFile(taught_ids, mean, intrinsics, target, frames=len(samples), pixel_std=std, n_star=n_star)
    return teach, warnings


#: Noise draws of the board's PnP for the standard error of its normal.
BOARD_NORMAL_DRAWS = 16


def board_normal(
    board: Board,
    ids: tuple[int, ...],
    uv: np.ndarray,
    intrinsics: Intrinsics,
    points_star: np.ndarray,
    pixel_std: float,
) -> TaughtNormal | None:
    """n* from the taught image alone where the board's metric layout is known: the normal of the plane
    of the PnP pose's points in F* (eq. 8, facing the goal camera), its standard error the RMS angle of
    BOARD_NORMAL_DRAWS solutions from pixels perturbed by ``pixel_std`` (the averaged frames' noise;
    seeded), at least ``MIN_STD_DEG``. None when a draw's PnP fails."""
    n_star, d_star = plane_from_points(points_star)
    rng = np.random.default_rng(0)
    index = {i: k for k, i in enumerate(board.point_ids)}
    angles = []
    for _ in range(BOARD_NORMAL_DRAWS):
        try:
            pose = board_pose(board, ids, uv + rng.normal(0.0, pixel_std, np.shape(uv)), intrinsics)
        except GeometryError:
            return None
        n, _ = plane_from_points(pose.points_star(board)[[index[i] for i in board.point_ids]])
        angles.append(np.degrees(np.arccos(np.clip(abs(float(n @ n_star)), -1.0, 1.0))))
    std = max(float(np.sqrt(np.mean(np.square(angles)))), MIN_STD_DEG)
    return TaughtNormal((float(n_star[0]), float(n_star[1]), float(n_star[2])), std, float(d_star), 1, math.nan)


#: Hz of the baseline's velocity commands (the driver's watchdog, [base] cmd_timeout 0.1 s, cuts a
#: slower stream).
COMMAND_HZ = 50.0

#: m the robot may stray from the baseline's line (sideways, or past its ends) before it is stopped.
BASELINE_SLACK = 0.1

#: s the first odometry message may take to come.
ODOMETRY_WAIT = 10.0


class BaselineDrive:
    """The baseline's link to the base over Zenoh: the driver's odometry in, velocity commands out.

    A thread puts the current twist (``set``) at COMMAND_HZ on ``topics.cmd_vel`` with the servo
    role's token and source info (``command_gate``): the driver obeys it as it would the servo,
    through its limits, ramp and watchdog. ``close`` puts zero and gives the role back. A simulated
    camera given as ``camera`` is kept at the simulated base's true pose (``topics.true_pose``).
    """

    def __init__(self, session: Any, robot: str, camera: Camera | None = None) -> None:
        self._lock = threading.Lock()
        self._odometry: tuple[Odometry, float] | None = None  # the newest and when it came (monotonic)
        self._twist = (0.0, 0.0)
        self._seq = 0
        self._stop = threading.Event()
        self._pub = session.declare_publisher(topics.cmd_vel(robot), express=True)
        self._role = ServoRole(session, robot, self._pub)
        self._subs = [session.declare_subscriber(topics.odometry(robot), self._on_odometry)]
        self._camera = camera
        if camera is not None and camera.follows_pose:
            self._subs.append(session.declare_subscriber(topics.true_pose(robot), self._on_true_pose))
        self._thread = threading.Thread(target=self._run, name="teach-baseline", daemon=True)
        self._thread.start()

    def _on_odometry(self, sample: Any) -> None:
        try:
            msg = Odometry.decode(sample.payload.to_bytes())
        except Exception:  # a malformed message is not odometry: the timeout judges its absence
            log.debug("odometry message refused", exc_info=True)
            return
        with self._lock:
            self._odometry = (msg, time.monotonic())

    def _on_true_pose(self, sample: Any) -> None:
        try:
            msg = TruePose.decode(sample.payload.to_bytes())
        except Exception:
            return
        assert self._camera is not None
        self._camera.set_pose(Pose2D(msg.x, msg.y, msg.theta))

    def _put(self, v: float, w: float) -> None:
        self._seq += 1
        now = time.time_ns()
        cmd = VelocityCommand(now, self._seq, v, w, now, self._seq)
        self._pub.put(cmd.encode(), source_info=self._role.source_info(self._seq))

    def _run(self) -> None:
        while not self._stop.wait(1.0 / COMMAND_HZ):
            with self._lock:
                v, w = self._twist
            self._put(v, w)

    def set(self, v: float, w: float) -> None:
        with self._lock:
            self._twist = (v, w)

    def odometry(self) -> tuple[Odometry, float] | None:
        """The newest odometry message and its age (s), None before the first."""
        with self._lock:
            if self._odometry is None:
                return None
            msg, at = self._odometry
        return msg, time.monotonic() - at

    def close(self) -> None:
        self.set(0.0, 0.0)
        self._stop.set()
        self._thread.join(5.0)
        for _ in range(3):  # the zero, whatever the thread last put
            self._put(0.0, 0.0)
        self._role.close()
        for sub in self._subs:
            sub.undeclare()
        self._pub.undeclare()


class StopView(NamedTuple):
    """One baseline stop: the goal-frame pose the odometry measured while its frames were grabbed and
    the averaged view (ids, pixels, worst per-point std in px, frames)."""

    pose: Pose2D
    teach: TeachFile


def drive_baseline(
    drive: BaselineDrive, settings: BaselineSettings, grab: Callable[[Pose2D], TeachFile]
) -> list[StopView]:
    """Drive the baseline (module docstring) and grab a view at each stop with ``grab(pose)`` (pose: the
    stop in the goal frame, as the odometry measured it). The robot is left standing at the goal (or
    at the last stop); WmrError, the robot stopped, for anything unsafe."""
    deadline = time.monotonic() + ODOMETRY_WAIT
    while (first := drive.odometry()) is None:
        if time.monotonic() > deadline:
            raise ConfigError(
                f"teach: no odometry from the base in {ODOMETRY_WAIT:g} s: start wmr-hil base (and its router), "
                "or teach with --no-baseline"
            )
        time.sleep(0.05)
    msg, _ = first
    origin = Pose2D(msg.x, msg.y, msg.theta)
    started = time.monotonic()
    period = 1.0 / COMMAND_HZ

    def measured() -> tuple[Pose2D, Odometry]:
        got = drive.odometry()
        assert got is not None
        msg, age = got
        if age > settings.odometry_timeout:
            raise WmrError(f"teach: the base's odometry stopped ({age:.2f} s old): the robot was stopped")
        pose = relative_pose(origin, Pose2D(msg.x, msg.y, msg.theta))
        if abs(pose.y) > BASELINE_SLACK or not -settings.baseline - BASELINE_SLACK < pose.x < BASELINE_SLACK:
            raise WmrError(f"teach: the robot left the baseline (at {pose.x:.3f}, {pose.y:.3f} m): it was stopped")
        if time.monotonic() - started > settings.time_limit:
            raise WmrError(f"teach: the baseline took over [teach] time_limit {settings.time_limit:g} s: stopped")
        return pose, msg

    def drive_to(stop_x: float) -> None:
        v, last = 0.0, time.monotonic()
        while True:
            pose, msg = measured()
            now = time.monotonic()
            step = baseline_step(settings, stop_x, pose, v, now - last)
            v, last = step.v, now
            drive.set(step.v, step.w)
            if step.arrived and abs(msg.v) < settings.still_speed and abs(msg.w) < settings.still_speed:
                return
            time.sleep(period)

    try:
        return _stops(drive, settings, grab, drive_to, measured)
    except BaseException:
        drive.set(0.0, 0.0)  # stop at once (close puts zero again and gives the role back)
        raise


def _stops(
    drive: BaselineDrive,
    settings: BaselineSettings,
    grab: Callable[[Pose2D], TeachFile],
    drive_to: Callable[[float], None],
    measured: Callable[[], tuple[Pose2D, Odometry]],
) -> list[StopView]:
    """``drive_baseline``'s stops: drive to each, stand, grab; then back to the goal."""
    views = []
    for stop_x in settings.stops:
        drive_to(stop_x)
        time.sleep(settings.settle)
        before, _ = measured()
        teach = grab(before)
        after, _ = measured()
        if math.hypot(after.x - before.x, after.y - before.y) > 2.0 * settings.stop_tolerance:
            raise WmrError("teach: the robot moved while a baseline view was grabbed: stopped")
        pose = Pose2D(0.5 * (before.x + after.x), 0.5 * (before.y + after.y), 0.5 * (before.theta + after.theta))
        log.info("baseline view at %.3f m (odometry), %d frames, worst std %.3f px", pose.x, teach.frames,
                 teach.pixel_std)  # fmt: skip
        views.append(StopView(pose, teach))
    if settings.return_to_goal:
        drive_to(0.0)
    drive.set(0.0, 0.0)
    return views


def normal_from_stops(
    goal: TeachFile, views: list[StopView], mount: Mount = PAPER_MOUNT, tilt: LevelTilt | None = None
) -> TaughtNormal | None:
    """n* from the goal's teach and the stops' views (``normal_from_motion``); None, with a warning,
    when the views cannot give it (a stop missing a taught point, or no plane fits).

    With a [mount] the views are its level camera's (``geometry.mount.level_view``, eq. M3) at the
    camera's poses in the goal camera's frame (the odometry's axle poses moved by the offset), so n*
    and d* are the level camera's, as the servo uses them; the default mount: as they are. ``tilt``:
    the baseline's pitch (``pitch_from_stops``), levelling the views once more when it is resolved
    (eq. E1: a pitch error tilts n*, 72 deg on the sweep's small target with c_y 2 px off)."""
    m_star, usable = _levelled_stops(goal, views, mount)
    if tilt is not None and pitch_resolved(tilt, goal.intrinsics.fy):
        C = level_correction(tilt.pitch, 0.0)
        m_star, usable = corrected(m_star, C), [v._replace(m=corrected(v.m, C)) for v in usable]
    frames = max(goal.frames, 1)
    point_std = max(goal.pixel_std, 0.05) / math.sqrt(frames) / goal.intrinsics.fx
    try:
        return normal_from_motion(m_star, usable, point_std)
    except GeometryError as err:
        log.warning("teach: no n* from the baseline: %s; the servo will estimate it from its views", err)
        return None


def pitch_from_stops(goal: TeachFile, views: list[StopView], mount: Mount = PAPER_MOUNT) -> LevelTilt | None:
    """The camera's pitch left over by [mount] from the goal's and the stops' views, as
    ``normal_from_stops`` levels them (``geometry.mount_estimate.pitch_from_baseline``: eq. E5 with
    the roll held at [mount]'s, which a straight baseline does not determine); logged with its std
    as pixels of c_y (E4). None, logged, when the views do not determine it."""
    m_star, usable = _levelled_stops(goal, views, mount)
    stop_frames = min((v.teach.frames for v in views), default=1)
    reference_frames = max(1, round(max(goal.frames, 1) / max(stop_frames, 1)))  # the goal's weight (E5)
    tilt = pitch_from_baseline([v.m for v in usable], m_star, reference_frames=reference_frames)
    fy = goal.intrinsics.fy
    if tilt is None:
        log.warning("teach: the baseline's %d view(s) do not determine the camera's pitch", len(usable))
        return None
    verdict = "resolved: the servo starts its correction from it" if pitch_resolved(tilt, fy) else (
        "not resolved: the servo's own views must resolve it")  # fmt: skip
    log.info(
        "baseline pitch %+.4f +- %.4f deg beyond [mount]'s (%+.2f +- %.2f px of c_y at f_y %.0f), roll held; %s",
        math.degrees(tilt.pitch), math.degrees(tilt.pitch_std), tilt.pitch * fy, tilt.pitch_std * fy, fy, verdict,
    )  # fmt: skip
    return tilt


def _levelled_stops(
    goal: TeachFile, views: list[StopView], mount: Mount
) -> tuple[NDArray[np.float64], list[BaselineView]]:
    """The goal's m* and the stops' views through [mount]'s level camera, at the camera's poses in the
    goal camera's frame (``normal_from_stops``); stops missing a point, or with one out of the level
    camera, left out with a warning."""
    ids, m_star = level_view(goal.ids, goal.m_star(), mount)
    offset = Pose2D(mount.forward, mount.left, 0.0)
    usable = []
    for view in views:
        index = {i: k for k, i in enumerate(view.teach.ids)}
        if not set(ids) <= set(index):
            log.warning("baseline view at %.3f m misses taught points: left out", view.pose.x)
            continue
        uv = view.teach.uv[[index[i] for i in ids]]
        seen, m = level_view(ids, m_from_pixels(uv, goal.intrinsics), mount)
        if len(seen) < len(ids):
            log.warning("baseline view at %.3f m: points out of [mount]'s level camera: left out", view.pose.x)
            continue
        at = view.pose
        if offset.x or offset.y:  # the camera at the stop, in the goal camera's frame (same axes as the axle's)
            moved = compose(view.pose, offset)
            at = Pose2D(moved.x - offset.x, moved.y - offset.y, moved.theta)
        usable.append(BaselineView(m, at.x, at.y, at.theta))
    return m_star, usable


def compose(pose: Pose2D, relative: Pose2D) -> Pose2D:
    """The pose ``relative`` (in the frame of ``pose``) in ``pose``'s own frame: where a baseline stop
    is in the scene, for the [target] points' nominal image there."""
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    return Pose2D(pose.x + c * relative.x - s * relative.y, pose.y + s * relative.x + c * relative.y,
                  pose.theta + relative.theta)  # fmt: skip


def teach_with_baseline(
    data: dict[str, Any],
    settings: GrabberSettings,
    camera: Camera,
    scene: CameraScene,
    pose: Pose2D,
    frames: int,
    max_std: float,
    warmup: int,
    dot_radius: float | None,
) -> TeachFile:
    """The goal's teach, then the baseline driven over Zenoh and n* from it (module docstring)."""
    baseline = section(BaselineSettings, data, "teach")
    robot = section(RobotSettings, data, "robot").name
    try:
        session = open_session(section(ZenohSettings, data, "zenoh"), robot)
    except DeviceError as err:
        hint = "the baseline drives the robot over Zenoh; start its stack, or teach --no-baseline"
        raise DeviceError(f"{err}: {hint}") from err
    with session, camera:
        drive = BaselineDrive(session, robot, camera)
        try:
            if camera.follows_pose:  # rendered where the simulated base is: wait for it to say where
                deadline = time.monotonic() + ODOMETRY_WAIT
                while drive.odometry() is None and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(0.1)  # its true pose comes with its odometry
            goal = grab_view(settings, camera, scene, pose, frames, max_std, warmup, dot_radius, False)

            def grab(at: Pose2D) -> TeachFile:
                where = compose(pose, at)
                return grab_view(settings, camera, scene, where, frames, max_std, warmup, dot_radius, False)

            views = drive_baseline(drive, baseline, grab)
        finally:
            drive.close()
    tilt = pitch_from_stops(goal, views, scene.mount)
    n_star = normal_from_stops(goal, views, scene.mount, tilt)
    if n_star is not None:
        log.info(
            "n* %s +- %.2f deg, d* %.3f m, from %d baseline view(s)",
            np.round(n_star.n_star, 4).tolist(), n_star.std_deg, n_star.d_star, n_star.views,
        )  # fmt: skip
    return dataclasses.replace(goal, n_star=n_star, level_tilt=tilt)


def _pose(text: str, scene_start: Pose2D) -> Pose2D:
    if text == "goal":
        return GOAL
    if text == "start":
        return scene_start
    try:
        x, y, theta = (float(v) for v in text.split(","))
    except ValueError as err:
        raise ConfigError(f"--pose must be 'goal', 'start' or X,Y,THETA, got {text!r}") from err
    return Pose2D(x, y, theta)


#: the [grabber] keys teach takes from the command line (not the teach file it is writing)
TEACH_KEYS = tuple(k for k in GRABBER_KEYS if k != "teach_file")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil teach", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument("--out", required=True, help="teach file to write (JSON)")
    parser.add_argument("--from-scenario", metavar="FILE", help="project the scenario's points at F* (no camera)")
    parser.add_argument("--config", help="TOML config ([camera], [target], [start], [grabber], [grabber.<backend>])")
    parser.add_argument(
        "--board", help="board file of the printed target (wmr-hil target): teach from the image alone, no [target]"
    )
    add_grabber_arguments(parser)
    parser.add_argument("--pose", default="goal", help="where the camera is: goal (F*), start, or X,Y,THETA")
    parser.add_argument(
        "--frames",
        type=int,
        default=300,
        help="frames to average (an image source: its images); 300, 10 s at 30 fps: with fewer the taught image's "
        "own noise moves the goal by about a centimetre on a small target (docs/sweep.md)",
    )
    parser.add_argument("--warmup", type=int, default=3, help="frames discarded first (exposure settling; not images)")
    parser.add_argument("--max-std", type=float, default=0.5, help="refuse if a point's std exceeds this (px)")
    parser.add_argument(
        "--no-baseline",
        action="store_true",
        help="do not drive the baseline that measures n* ([teach] baseline m straight back and again, over Zenoh): "
        "the servo then estimates n* from its views",
    )
    checks = GoalChecks()
    parser.add_argument(
        "--precision", type=float, default=checks.precision, help="--board: the goal position wanted (m, 3 sigma)"
    )
    parser.add_argument(
        "--pixel-noise", type=float, default=checks.pixel_noise, help="--board: a point's noise per frame (px)"
    )
    args = parser.parse_args(argv)
    try:
        if args.from_scenario:
            teach = teach_from_scenario(args.from_scenario, args.dot_radius)
        else:
            data = load_toml(args.config) if args.config else {}
            overrides = grabber_overrides(args, TEACH_KEYS)
            settings = grabber_settings(data, overrides)
            board = load_board(args.board) if args.board else None
            if board is not None:
                settings = dataclasses.replace(
                    settings, target=board.kind, dictionary=board.dictionary, marker_ids=board.marker_ids
                )
            own = backend_settings(settings, data, overrides)  # an option the backend ignores: refused first
            # a board needs no [target]; the simulated camera does, to draw it
            scene = scene_from_config(data, need_target=board is None or settings.backend == "sim")
            pose = _pose(args.pose, scene.start)
            if settings.backend == "sim" and settings.fps == GrabberSettings.fps and args.fps is None:
                settings = dataclasses.replace(settings, fps=0.0)  # a still scene: no frame clock to wait for
            if board is not None and settings.backend == "sim" and pose != GOAL:
                raise ConfigError("teach --board: the simulated camera teaches at the goal only (--pose goal)")
            camera = camera_backend(settings.backend).from_settings(settings, own, scene)
            if camera.follows_pose:
                camera.set_pose(pose)
            if board is not None:
                checks = GoalChecks(precision=args.precision, pixel_noise=args.pixel_noise)
                expected = scene.points_star if scene.points_star.shape[0] == len(board.point_ids) else None
                teach, warnings = teach_from_board(
                    settings, camera, board, scene.intrinsics, args.frames, args.max_std, args.warmup, checks, expected
                )
                for warning in warnings:
                    log.warning("goal image: %s", warning)
            else:
                radius = own.dot_radius if isinstance(own, SimSettings) else None
                # recorded images and videos (opencv kinds) show one place: there is no baseline to drive
                image_source = getattr(camera, "kind", "") in ("image", "sequence", "folder", "file")
                if args.no_baseline or image_source:
                    if image_source and not args.no_baseline:
                        log.info("teach: %s is an image source: no baseline to drive, no n*", camera.describe())
                    teach = teach_from_camera(
                        settings, camera, scene, pose, args.frames, args.max_std, args.warmup, radius
                    )
                else:
                    teach = teach_with_baseline(
                        data, settings, camera, scene, pose, args.frames, args.max_std, args.warmup, radius
                    )
        save_teach(teach, args.out)
    except ConfigError as err:
        print(f"wmr-hil teach: {err}", file=sys.stderr)
        return 2
    except WmrError as err:
        print(f"wmr-hil teach: {err}", file=sys.stderr)
        return 1
    log.info("wrote %s: %d points", args.out, len(teach.ids))
    return 0
