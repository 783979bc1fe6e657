"""The closed loop in one process: unicycle robot, camera, the full measurement chain and a law.

At each control period: the target's points are projected through the camera model to pixels (with
optional Gaussian noise and quantization); a point is seen only when it is in the image, in front of
the camera, and the camera is on the side of the target's plane its dots face (the goal's side: a
camera that has driven past a wall sees nothing of it). They are
turned back into normalized points with the (possibly mis-calibrated) estimator intrinsics and given
to ``VisualServo``; the twist it returns is held for one period while the unicycle is integrated
exactly (a circular arc) or by RK4.

With an actuator model in [sim] (``SimSettings``: command delay, acceleration ramp, motor lag) the
twist goes through ``Actuator`` instead, as on the robot: it reaches the ramp ``command_delay`` after
its image, the ramp moves each axis toward it at a_max, alpha_max (the one limiter of the stack,
``wmr_hil.kinematics.limits``, which ``wmr_hil.drivers.base_driver`` uses too) and the
motors follow the ramp with a first-order lag motor_tau (``wmr_hil.sim_backends.sim_base``). The period is
then cut into sub-steps of at most ``ACTUATOR_SUBSTEP``, in each of which the lag is integrated
exactly for the ramp's mean over the sub-step and the unicycle moves along an arc at the mean
realised twist (an error of order of the sub-step squared).

Odometry ([sim] ``odometry``, on by default): the robot's TRUE motion between two control updates
(the arc length and the turn of the unicycle, through the actuator when there is one) is measured as
a differential base's encoders would (``ODOMETRY_BASE``, ``kinematics.odometry.measured_increment``
with [sim]'s error model, its slip drawn from a stream of its own so that the image noise is the same
with and without it) and handed to the servo with the next image. Without it the servo gets None.

Every run ends for a reason (``summary``'s ``end_reason``, first that applies): ``converged`` (the servo
said so and ``stop_at_convergence`` stopped the run; ``false_convergence`` says whether the true error
was then over the tolerance), ``behind target`` (the camera went past the target's plane at some
point), ``runaway`` (it ended more than RUNAWAY_MARGIN farther from the goal than it started),
``stopped`` (the servo's safety envelope stopped it: ``final_reason`` says why), ``sensor limit`` and
``not converged`` (the law stopped and the views' mean could not be told inside the tolerance, or
was outside it: ``final_reason`` gives the estimate and its standard error), ``target lost``,
``degenerate`` or ``inconsistent`` (the servo was in that mode at every update of the last STALL_TIME:
the robot stood for want of a measurement), else ``timeout`` (still running when ``duration`` was up;
a run whose frames are degenerate now and then ends so, its degenerate updates are counted in
``frames``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.closed_loop.scenario import Scenario, SimSettings
from wmr_hil.control.mounted_law import offset_law
from wmr_hil.control.online_level import LevelEstimate, OnlineLevel, corrected
from wmr_hil.control.visual_servo import ServoMode, ServoOutput, VisualServo
from wmr_hil.errors import GeometryError
from wmr_hil.geometry.baseline_normal import BaselineView, TaughtNormal, normal_from_motion
from wmr_hil.geometry.camera import Intrinsics, inside_image, m_from_pixels, pixels_from_m
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount, camera_points_from_robot, level_view
from wmr_hil.geometry.mount_estimate import LevelTilt, level_correction, pitch_from_baseline, pitch_resolved
from wmr_hil.geometry.planar import plane_from_points, points_in_current_frame, q_from_pose, wrap_angle
from wmr_hil.kinematics.drive import DriveKind, DriveKinematics
from wmr_hil.kinematics.limits import ramp_axis_with_mean
from wmr_hil.kinematics.odometry import OdometryIncrement, measured_increment
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact, integrate_unicycle_rk4

#: s, the longest integration step of the actuator model (the delay is resolved to one sub-step).
ACTUATOR_SUBSTEP = 0.001

#: m, how much farther from the goal than its start a run may end before it counts as a runaway
#: (issue 16: "no run may end farther from the goal than it started by more than 0.5 m").
RUNAWAY_MARGIN = 0.5

#: s, how long the servo must have stayed lost, degenerate or inconsistent for a run to have ended so.
STALL_TIME = 1.0

#: The values of ``summary``'s ``end_reason`` (module docstring), in the order they are tested.
END_REASONS = (
    "converged", "behind target", "runaway", "stopped", "sensor limit", "not converged",
    "target lost", "degenerate", "inconsistent", "timeout",
)  # fmt: skip

#: The base whose encoders measure the simulated robot's motion: a differential drive, track 0.5 m.
ODOMETRY_BASE = DriveKinematics(DriveKind.DIFFERENTIAL, wheel_radius=0.1, track_width=0.5)

#: The odometry slip's random stream: numpy.random.default_rng([seed, ODOMETRY_STREAM]).
ODOMETRY_STREAM = 0x0D0


class Actuator:
    """What the robot does with the twists it is sent: delay, ramp, lag (module docstring)."""

    def __init__(self, sim: SimSettings) -> None:
        self.sim = sim
        self._pending: deque[tuple[float, float, float]] = deque()
        self._target = (0.0, 0.0)
        self._ramp = (0.0, 0.0)
        self.realised = (0.0, 0.0)
        self.travelled = 0.0  # arc length driven (m, signed) and angle turned (rad): the true motion
        self.turned = 0.0

    def command(self, t: float, v: float, w: float) -> None:
        """The twist computed from the image taken at t (s)."""
        self._pending.append((t + self.sim.command_delay, v, w))

    def advance(self, pose: Pose2D, t: float, dt: float) -> Pose2D:
        """The pose dt seconds after t."""
        sim = self.sim
        n = max(1, math.ceil(dt / ACTUATOR_SUBSTEP - 1e-9))
        h = dt / n
        decay = math.exp(-h / sim.motor_tau) if sim.motor_tau > 0 else 0.0
        for k in range(n):
            t_k = t + k * h
            while self._pending and self._pending[0][0] <= t_k + 1e-9:
                _, v_c, w_c = self._pending.popleft()
                self._target = (v_c, w_c)
            ramp, mean_twist, realised = [], [], []
            for y0, r0, target, rate in zip(
                self.realised, self._ramp, self._target, (sim.a_max, sim.alpha_max), strict=True
            ):
                # The ramp's end and its exact mean u over the sub-step; the lag is driven by that mean.
                r1, u = ramp_axis_with_mean(r0, target, rate, h)
                ramp.append(r1)
                if sim.motor_tau > 0:
                    realised.append(u + (y0 - u) * decay)
                    mean_twist.append(u + (y0 - u) * sim.motor_tau * (1.0 - decay) / h)
                else:
                    realised.append(r1)
                    mean_twist.append(u)
            self._ramp = (ramp[0], ramp[1])
            self.realised = (realised[0], realised[1])
            pose = integrate_unicycle_exact(pose, mean_twist[0], mean_twist[1], h)
            self.travelled += mean_twist[0] * h
            self.turned += mean_twist[1] * h
        return pose


@dataclass(frozen=True)
class ImagePoints:
    """Where the target's points land in one image: pixels (N, 2) and which of them are seen."""

    uv: NDArray[np.float64]
    visible: NDArray[np.bool_]


class TargetPlane(NamedTuple):
    """The target's plane in F*: unit normal n_star (towards the plane from the goal) and d_star > 0."""

    n_star: NDArray[np.float64]
    d_star: float


def target_plane(points_star: NDArray[np.float64]) -> TargetPlane:
    """The plane of the target's points (eq. 8: d* = n*^T m_bar_i*), its normal facing the goal camera."""
    n_star, d_star = plane_from_points(points_star)
    return TargetPlane(n_star, d_star)


def distance_to_plane(plane: TargetPlane, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
    """Signed distance (m) from the camera at (x, y) in F* to the target's plane: d* - n*^T [x, y, 0].

    Positive on the side the dots face (the goal's side, where it is d*); zero or negative: the camera
    is on the plane or past it and sees the target's back.
    """
    n = plane.n_star
    return plane.d_star - (n[0] * np.asarray(x, dtype=float) + n[1] * np.asarray(y, dtype=float))


def project_target(
    points_star: NDArray[np.float64],
    pose: Pose2D,
    camera: Intrinsics,
    field_of_view: bool = True,
    plane: TargetPlane | None = None,
    mount: Mount = PAPER_MOUNT,
) -> ImagePoints:
    """Exact pixels of the target points (given in F*) seen from ``pose``; NaN for points behind.

    The camera sits on ``mount`` (``geometry.mount``: F* and ``pose`` are then the robot's, the
    wheel-axis midpoint's); the default mount is the paper's camera, at ``pose`` itself.

    A point is visible when it is in front of the camera, the camera is on the side of the target's
    plane (``plane``, by default fitted to ``points_star``) that the dots face, and (``field_of_view``)
    its pixel is inside the image; with ``field_of_view`` False the sensor is unbounded. From behind
    the plane the pixels are still given (they are where the points project), but none is visible.
    """
    m_bar = points_in_current_frame(points_star, pose.x, pose.y, pose.theta)
    camera_at = (pose.x, pose.y)
    if not mount.is_paper:
        m_bar = camera_points_from_robot(m_bar, mount)
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        camera_at = (pose.x + c * mount.forward - s * mount.left, pose.y + s * mount.forward + c * mount.left)
    in_front = m_bar[:, 0] > 1e-6
    uv = np.full((m_bar.shape[0], 2), np.nan)
    if in_front.any():
        uv[in_front] = pixels_from_m(m_bar[in_front] / m_bar[in_front, :1], camera)
    plane = plane if plane is not None else target_plane(points_star)
    if float(distance_to_plane(plane, *camera_at)) <= 0.0:
        return ImagePoints(uv, np.zeros(m_bar.shape[0], dtype=bool))
    if not field_of_view:
        return ImagePoints(uv, in_front)
    return ImagePoints(uv, in_front & inside_image(uv, camera))


@dataclass(frozen=True)
class SimTrace:
    """Time series of one run, one row per control update plus the final state."""

    t: NDArray[np.float64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    theta: NDArray[np.float64]
    v: NDArray[np.float64]
    w: NDArray[np.float64]
    e_t: NDArray[np.float64]
    e_o: NDArray[np.float64]
    n_visible: NDArray[np.int64]
    modes: tuple[str, ...]
    v_real: NDArray[np.float64] | None = None
    w_real: NDArray[np.float64] | None = None
    law_modes: tuple[str, ...] | None = None


@dataclass(frozen=True)
class SimResult:
    """One run: its trace, the servo's last mode and reason, whether it converged, the steps run."""

    scenario: Scenario
    trace: SimTrace
    final_mode: str
    converged: bool
    steps: int
    final_reason: str = ""
    final_estimate: ServoOutput | None = None
    taught_normal: TaughtNormal | None = None  # n* as the teach measured it (teach_in_sim)
    level: LevelEstimate | None = None  # the servo's online tilt estimate at the end; None: off
    taught_tilt: LevelTilt | None = None  # the teach baseline's pitch (simulated_teach)


def _measure(
    points: NDArray[np.float64],
    pose: Pose2D,
    scenario: Scenario,
    estimator_camera: Intrinsics,
    rng: np.random.Generator,
    plane: TargetPlane,
) -> tuple[NDArray[np.int64], NDArray[np.float64], int]:
    sim = scenario.sim
    img = project_target(points, pose, scenario.camera, sim.field_of_view, plane, scenario.true_mount)
    uv = img.uv.copy()
    if sim.pixel_noise > 0:
        uv += rng.normal(0.0, sim.pixel_noise, uv.shape)
    if sim.quantize:
        uv = np.round(uv)
    visible = img.visible & (inside_image(uv, scenario.camera) if sim.field_of_view else np.isfinite(uv).all(axis=1))
    ids = np.flatnonzero(visible)
    m = m_from_pixels(uv[visible], estimator_camera) if ids.size else np.empty((0, 3))
    if not scenario.mount.is_level and ids.size:
        ids, m = _level(ids, m, scenario)
    return ids, m, int(img.visible.sum())


def _level(
    ids: NDArray[np.int64], m: NDArray[np.float64], scenario: Scenario
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The servo's conversion point: the points through the believed mount's level camera, the points
    with no level image point left out (``geometry.mount.level_view``; the default mount: as they are)."""
    seen, level = level_view(ids.tolist(), m, scenario.mount)
    return np.asarray(seen, dtype=np.int64), level


def taught_image(scenario: Scenario) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The desired image m*: the target seen from the goal (F* itself), noise-free as if averaged."""
    goal = Pose2D(0.0, 0.0, 0.0)
    img = project_target(scenario.target_points, goal, scenario.camera, mount=scenario.true_mount)
    uv = np.round(img.uv) if scenario.sim.quantize else img.uv
    estimator_camera = scenario.believed_camera
    ids = np.flatnonzero(img.visible)
    return _level(ids, m_from_pixels(uv[img.visible], estimator_camera), scenario)


def _averaged_view(
    scenario: Scenario, pose: Pose2D, rng: np.random.Generator
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Ids and estimator-normalized points of [sim] teach_frames noisy (quantized) frames from ``pose``,
    averaged (as ``wmr-hil teach`` does: its taught image keeps the noise over sqrt(frames), and with it
    the goal a view of it fixes)."""
    sim = scenario.sim
    img = project_target(scenario.target_points, pose, scenario.camera, mount=scenario.true_mount)
    frames = img.uv[None] + rng.normal(0.0, sim.pixel_noise, (sim.teach_frames, *img.uv.shape))
    uv = (np.round(frames) if sim.quantize else frames).mean(axis=0)
    ids = np.flatnonzero(img.visible)
    return _level(ids, m_from_pixels(uv[img.visible], scenario.believed_camera), scenario)


class SimTeach(NamedTuple):
    """What the simulated teach measured: the taught ids and m* (the believed level camera's), n* from the
    baseline and the pitch its views give (``pitch_from_baseline``, the roll held at [mount]'s), or None."""

    ids: NDArray[np.int64]
    m_star: NDArray[np.float64]
    taught_normal: TaughtNormal | None
    tilt: LevelTilt | None


def teach_in_sim(scenario: Scenario) -> tuple[NDArray[np.int64], NDArray[np.float64], TaughtNormal | None]:
    """``simulated_teach``'s ids, m* and n* (the teach's tilt left out)."""
    teach = simulated_teach(scenario)
    return teach.ids, teach.m_star, teach.taught_normal


def simulated_teach(scenario: Scenario) -> SimTeach:
    """The teach step as the robot does it: the desired image averaged at the goal, then n* from views
    taken teach_baseline/2 and teach_baseline straight back, at the poses the odometry measured (its
    wheel-radius error scales the distance) (``geometry.baseline_normal.normal_from_motion``, the
    function the teach verb uses). Noise from a stream of its own (the run's image noise is
    unchanged). [sim] odometry = false takes the odometry from the run only, not from teach (so a law
    that reads none runs the same). n* is None when [sim] teach_baseline is 0 or no plane in front of
    the camera fits the views; teach_baseline = 0 also keeps the noise-free desired image of
    ``taught_image``."""
    sim = scenario.sim
    if sim.teach_baseline <= 0.0:
        ids, m_star = taught_image(scenario)
        return SimTeach(ids, m_star, None, None)
    rng = np.random.default_rng([sim.seed, 16])
    ids, m_star = _averaged_view(scenario, Pose2D(0.0, 0.0, 0.0), rng)
    views = []
    for b in (0.5 * sim.teach_baseline, sim.teach_baseline):
        seen, m = _averaged_view(scenario, Pose2D(-b, 0.0, 0.0), rng)
        if np.array_equal(seen, ids):
            views.append(BaselineView(m, -b * (1.0 + sim.odometry_radius_error), 0.0, 0.0))
    # The views are averaged over as many frames as the goal's: the reference weighs as one of them.
    # A resolved pitch levels the views n* is fitted to (a pitch error tilts it: 72 deg on the sweep's
    # small target with c_y 2 px off), as ``wmr-hil teach`` does; m* stays [mount]'s (the servo's
    # OnlineLevel corrects it itself).
    tilt = pitch_from_baseline([v.m for v in views], m_star) if len(views) >= 2 else None
    fit_star, fit_views = m_star, views
    if tilt is not None and pitch_resolved(tilt, scenario.believed_camera.fy):
        C = level_correction(tilt.pitch, 0.0)
        fit_star, fit_views = corrected(m_star, C), [v._replace(m=corrected(v.m, C)) for v in views]
    try:
        point_std = sim.pixel_noise / np.sqrt(sim.teach_frames) / scenario.camera.fx
        return SimTeach(ids, m_star, normal_from_motion(fit_star, fit_views, point_std), tilt)
    except GeometryError:
        return SimTeach(ids, m_star, None, tilt)


def run_closed_loop(scenario: Scenario) -> SimResult:
    """Simulate the servo from ``scenario.start`` for ``sim.duration`` seconds (or until converged)."""
    sim = scenario.sim
    rng = np.random.default_rng(sim.seed)
    estimator_camera = scenario.believed_camera
    ids_star, m_star, taught_normal, taught_tilt = simulated_teach(scenario)
    plane = target_plane(scenario.target_points)
    # A camera off the axle: the law sees the virtual level camera at the axle (control.mounted_law)
    law = offset_law(scenario.servo, scenario.mount, taught_normal.d_star if taught_normal is not None else None)
    servo = VisualServo(ids_star.tolist(), m_star, scenario.servo, law=law, taught_normal=taught_normal)
    servo.start(0.0)
    level = None
    if scenario.level.enabled(scenario.mount):  # the servo process's estimate, inline (control.online_level)
        level = OnlineLevel(
            ids_star.tolist(), m_star, estimator_camera.fy, reference_frames=sim.teach_frames,
            period=scenario.level.level_period, max_views=scenario.level.level_views, initial=taught_tilt,
        )  # fmt: skip
        servo.set_taught_points(level.ids_star, level.taught_points())
        servo.normal_hold_allowed = level.resolved
    actuator = Actuator(sim) if sim.actuated else None
    odometry_model = sim.odometry_model
    odometry_rng = np.random.default_rng([sim.seed, ODOMETRY_STREAM])
    odometry: OdometryIncrement | None = None  # measured motion since the previous update
    n_steps = round(sim.duration / sim.control_period)
    rows: list[tuple[float, ...]] = []
    modes: list[str] = []
    law_modes: list[str] = []
    pose = scenario.start
    t = 0.0
    mode = ServoMode.IDLE
    reason = ""
    estimate: ServoOutput | None = None  # the last update that measured the pose
    step = 0
    for step in range(n_steps):
        t = step * sim.control_period
        ids, m, n_true_visible = _measure(scenario.target_points, pose, scenario, estimator_camera, rng, plane)
        if level is not None:
            m = level.step(servo, ids.tolist(), m, t)
        out = servo.update(ids.tolist(), m, t, odometry)
        mode, reason = out.mode, out.reason
        if math.isfinite(out.e_tx):
            estimate = out
        # A law's own modes (polar_fov's approach, reposition, survey, align), recorded to say where a
        # run got stuck; a law without modes records "".
        law_modes.append(str(getattr(servo.law, "mode", "")))
        q = q_from_pose(pose.x, pose.y, pose.theta)
        rows.append(
            (
                t,
                pose.x,
                pose.y,
                pose.theta,
                out.v_c,
                out.w_c,
                math.hypot(q[0], q[1]),
                wrap_angle(pose.theta),
                n_true_visible,
                *(actuator.realised if actuator is not None else (out.v_c, out.w_c)),
            )
        )
        modes.append(mode.value)
        ds, dtheta = out.v_c * sim.control_period, out.w_c * sim.control_period
        if actuator is not None:
            actuator.command(t, out.v_c, out.w_c)
            before = (actuator.travelled, actuator.turned)
            pose = actuator.advance(pose, t, sim.control_period)
            ds, dtheta = actuator.travelled - before[0], actuator.turned - before[1]
        elif sim.integrator == "rk4":
            pose = integrate_unicycle_rk4(pose, out.v_c, out.w_c, sim.control_period)
        else:
            pose = integrate_unicycle_exact(pose, out.v_c, out.w_c, sim.control_period)
        if sim.odometry:
            odometry = measured_increment(odometry_model, ODOMETRY_BASE, ds, dtheta, sim.control_period, odometry_rng)
        if mode is ServoMode.CONVERGED and sim.stop_at_convergence:
            break
    t_end = (step + 1) * sim.control_period
    q = q_from_pose(pose.x, pose.y, pose.theta)
    n_final = int(
        project_target(
            scenario.target_points, pose, scenario.camera, sim.field_of_view, plane, scenario.true_mount
        ).visible.sum()
    )
    real_end = actuator.realised if actuator is not None else (0.0, 0.0)
    e_end = math.hypot(q[0], q[1])
    rows.append((t_end, pose.x, pose.y, pose.theta, 0.0, 0.0, e_end, wrap_angle(pose.theta), n_final, *real_end))
    modes.append(mode.value)
    law_modes.append(law_modes[-1] if law_modes else "")
    a = np.array(rows)
    trace = SimTrace(
        t=a[:, 0],
        x=a[:, 1],
        y=a[:, 2],
        theta=a[:, 3],
        v=a[:, 4],
        w=a[:, 5],
        e_t=a[:, 6],
        e_o=a[:, 7],
        n_visible=a[:, 8].astype(np.int64),
        modes=tuple(modes),
        v_real=a[:, 9],
        w_real=a[:, 10],
        law_modes=tuple(law_modes),
    )
    return SimResult(
        scenario, trace, mode.value, servo.converged, step + 1, reason, estimate, taught_normal,
        level.estimate() if level is not None else None, taught_tilt,
    )  # fmt: skip


def time_to_tolerance(trace: SimTrace, tol_position: float, tol_angle: float) -> float | None:
    """First time after which |e_t| <= tol_position and |e_o| <= tol_angle hold to the end, else None."""
    inside = (trace.e_t <= tol_position) & (np.abs(trace.e_o) <= tol_angle)
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return float(trace.t[outside[-1] + 1]) if outside.size else 0.0


def end_reason(result: SimResult) -> str:
    """Why the run ended: one of END_REASONS (module docstring), from its trace and the servo's last mode."""
    tr, sc = result.trace, result.scenario
    if result.converged:
        return "converged"
    if (distance_to_plane(target_plane(sc.target_points), tr.x, tr.y) <= 0.0).any():
        return "behind target"
    if math.hypot(tr.x[-1], tr.y[-1]) > math.hypot(sc.start.x, sc.start.y) + RUNAWAY_MARGIN:
        return "runaway"
    if result.final_mode == ServoMode.STOPPED.value:
        return "stopped"
    if result.final_mode == ServoMode.NOT_CONVERGED.value:
        return "sensor limit" if "sensor limit" in result.final_reason else "not converged"
    stalled = {ServoMode.LOST.value: "target lost", ServoMode.DEGENERATE.value: "degenerate"}
    stalled[ServoMode.INCONSISTENT.value] = "inconsistent"
    last = tr.modes[:-1][-max(1, math.ceil(STALL_TIME / sc.sim.control_period - 1e-9)) :]
    if result.final_mode in stalled and all(m == result.final_mode for m in last):
        return stalled[result.final_mode]
    return "timeout"


def _counts(labels: tuple[str, ...]) -> dict[str, int]:
    values, counts = np.unique(np.array(labels, dtype=str), return_counts=True)
    return {str(v): int(c) for v, c in zip(values, counts, strict=True)}


def _level_summary(result: SimResult) -> dict[str, Any] | None:
    """``summary``'s ``level`` object (see there)."""
    level, sc = result.level, result.scenario
    if level is None:
        return None
    fy = sc.believed_camera.fy
    effective = sc.true_mount.pitch - sc.mount.pitch + sc.sim.cy_error / fy
    tilt = result.taught_tilt

    def px(std: float) -> float | None:  # NaN (not estimated: the teach's held roll) is JSON's null
        return std * fy if math.isfinite(std) else None

    return {
        "pitch_deg": math.degrees(level.pitch),
        "roll_deg": math.degrees(level.roll),
        "pitch_std_px": px(level.pitch_std),
        "roll_std_px": px(level.roll_std),
        "resolved": level.resolved,
        "source": level.source,
        "views": level.views,
        "fits": level.fits,
        "last_fit_std_px": [v if math.isfinite(v) else None for v in (level.last_pitch_std_px, level.last_roll_std_px)],
        "pitch_error_deg": math.degrees(level.pitch - effective),
        "teach_pitch_deg": math.degrees(tilt.pitch) if tilt is not None else None,
        "teach_pitch_std_px": px(tilt.pitch_std) if tilt is not None else None,
    }


def summary(result: SimResult) -> dict[str, Any]:
    """The ``wmr-hil sim --json`` object (keys documented in README).

    Beside the final errors: ``true_error`` (the pose's own error at the end, from the simulator's
    truth: position |e_t| in m, heading |e_o| in rad, and whether both are within the tolerances),
    ``end_reason`` (``END_REASONS``), ``false_convergence`` (the servo said converged while the true
    error was over the tolerance), ``final_reason`` (the servo's last reason text), ``start_distance``
    and ``final_distance`` (m from the goal), ``behind_target`` (the camera was ever past the target's
    plane), ``frames`` (control updates per servo mode; the final row is not an update), ``estimate``
    (the servo's last measurement: theta, e_tx and e_ty (e_t/x_i*), n*, and n*'s angle from the target's
    true normal in degrees; null if it measured nothing) and, for a law with modes, ``law_frames``
    (updates per law mode) and ``law_mode`` (the last one). ``odometry``: whether the servo was given
    the wheel odometry ([sim] odometry). ``taught_normal``: n* as the teach measured it (``n_star``,
    its reported ``std_deg``, ``error_deg`` from the true normal, and ``held``: precise enough for the
    servo to hold it from the start, ``NormalPolicy.hold_std_deg``); null when none was measured.
    ``level``: the servo's online estimate of the camera's residual tilt ([servo] level_estimate,
    ``control.online_level``) at the end: the correction in use (``pitch_deg``, ``roll_deg``, their
    ``pitch_std_px``, ``roll_std_px`` at f_y), ``resolved``, ``source`` ("none", "teach", "views"),
    ``views`` kept, ``fits`` made, ``last_fit_std_px`` (the last fit's pitch and roll stds at f_y,
    resolved or not), ``pitch_error_deg`` (the correction's pitch minus the effective
    residual pitch the simulator knows: true minus believed mount pitch plus cy_error / f_y, E4), and
    ``teach_pitch_deg`` / ``teach_pitch_std_px`` (the teach baseline's); null when the estimate is off.
    """
    tr, sc = result.trace, result.scenario
    n_points = len(sc.target_points)
    e_t, e_o = float(tr.e_t[-1]), float(tr.e_o[-1])
    within = e_t <= sc.sim.tol_position and abs(e_o) <= sc.sim.tol_angle
    behind = bool((distance_to_plane(target_plane(sc.target_points), tr.x, tr.y) <= 0.0).any())
    law_modes = tr.law_modes[:-1] if tr.law_modes else ()
    est = result.final_estimate
    estimate = None
    if est is not None:
        n_true = target_plane(sc.target_points).n_star
        cos_n = float(np.clip(np.dot(est.n_star, n_true) / max(np.linalg.norm(est.n_star), 1e-300), -1.0, 1.0))
        estimate = {
            "theta": est.theta,
            "e_tx": est.e_tx,
            "e_ty": est.e_ty,
            "n_star": list(est.n_star),
            "n_star_error_deg": math.degrees(math.acos(cos_n)),
        }
    taught = result.taught_normal
    taught_out = None
    if taught is not None:
        n_true = target_plane(sc.target_points).n_star
        cos_t = float(np.clip(np.dot(taught.n_star, n_true) / np.linalg.norm(taught.n_star), -1.0, 1.0))
        taught_out = {
            "n_star": list(taught.n_star),
            "std_deg": taught.std_deg,
            "error_deg": math.degrees(math.acos(cos_t)),
            "held": taught.std_deg <= sc.servo.normal.hold_std_deg and math.isfinite(sc.servo.normal.min_translation),
        }
    out = {
        "law": sc.servo.law,
        "start": {"x": sc.start.x, "y": sc.start.y, "theta": sc.start.theta},
        "final_pose": {"x": float(tr.x[-1]), "y": float(tr.y[-1]), "theta": float(tr.theta[-1])},
        "e_t_norm": e_t,
        "e_o": e_o,
        "true_error": {"position": e_t, "angle": abs(e_o), "within_tolerance": within},
        "time_to_tolerance": time_to_tolerance(tr, sc.sim.tol_position, sc.sim.tol_angle),
        "tol_position": sc.sim.tol_position,
        "tol_angle": sc.sim.tol_angle,
        "target_visible": bool((tr.n_visible == n_points).all()),
        "min_points_visible": int(tr.n_visible.min()),
        "converged": result.converged,
        "false_convergence": result.converged and not within,
        "end_reason": end_reason(result),
        "final_mode": result.final_mode,
        "final_reason": result.final_reason,
        "start_distance": math.hypot(sc.start.x, sc.start.y),
        "final_distance": math.hypot(float(tr.x[-1]), float(tr.y[-1])),
        "behind_target": behind,
        "odometry": sc.sim.odometry,
        "frames": _counts(tr.modes[:-1]),
        "estimate": estimate,
        "taught_normal": taught_out,
        "level": _level_summary(result),
        "peak_v": float(np.abs(tr.v).max()),
        "peak_w": float(np.abs(tr.w).max()),
        "steps": result.steps,
        "duration": float(tr.t[-1]),
    }
    if any(law_modes):
        out["law_frames"] = _counts(law_modes)
        out["law_mode"] = law_modes[-1]
    return out
