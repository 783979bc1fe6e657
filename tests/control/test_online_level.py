"""The servo's online estimate of the camera's residual tilt (control.online_level, docs/mount.md
"The online estimate"): it recovers a scripted pitch error from simulated views within its std, runs the
same on an executor as inline, refuses the servo an n* of its views until resolved, and in the closed
loop turns a principal-point error that costs a case into a converged one."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from wmr_hil.closed_loop.scenario import default_scenario_dict, scenario_from_dict
from wmr_hil.closed_loop.simulate import run_closed_loop, summary
from wmr_hil.config import section
from wmr_hil.control.online_level import APPLY_AFTER, LevelSettings, OnlineLevel
from wmr_hil.control.visual_servo import ServoConfig, VisualServo
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels, pixels_from_m
from wmr_hil.geometry.estimate import NormalPolicy
from wmr_hil.geometry.mount import Mount, MountSettings, level_m, rotation_robot_from_camera
from wmr_hil.geometry.planar import points_in_current_frame

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
#: A 4 x 4 grid of points 0.5 x 0.4 m on a wall 1.5 m ahead of the goal, below the camera.
WALL = np.stack(
    [np.full(16, 1.5), *(g.ravel() for g in np.meshgrid(np.linspace(-0.25, 0.25, 4), np.linspace(-0.4, 0.0, 4)))],
    axis=1,
)
BELIEVED = MountSettings(forward=0.25, up=0.5, yaw=1.0, pitch=15.0, roll=1.0).mount
#: the camera really looks 1 deg further down than [mount] says
TRUE = MountSettings(forward=0.25, up=0.5, yaw=1.0, pitch=16.0, roll=1.0).mount


def _seen(mount: Mount, x: float, y: float, theta: float, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """The wall's points from the robot at (x, y, theta), the camera on ``mount``, ``sigma`` px of noise,
    read back through [mount] = BELIEVED's level camera (what the servo's points are)."""
    P = (points_in_current_frame(WALL, x, y, theta) - mount.offset) @ rotation_robot_from_camera(mount)
    uv = pixels_from_m(P / P[:, :1], CAMERA) + rng.normal(0.0, sigma, (len(WALL), 2))
    return level_m(m_from_pixels(uv, CAMERA), BELIEVED)


def _approach(n: int) -> list[tuple[float, float, float]]:
    """n poses of a drive weaving towards the goal from 0.85 m behind, up to 0.25 m aside and turned
    0.25 rad: the views' variety the tilt's roll needs (a straight line determines the pitch only)."""
    s = np.linspace(0.0, 1.0, n)
    return [(-0.85 + 0.8 * a, 0.25 * math.sin(3 * math.pi * a) * (1 - a), 0.25 * math.cos(3 * math.pi * a) * (1 - a))
            for a in s]  # fmt: skip


def _frames(sigma: float, seed: int = 0, n: int = 300, fps: float = 30.0, mount: Mount = TRUE):
    """The goal's m* (averaged over 300 frames) and n frames at ``fps`` along ``_approach``, the camera
    on ``mount`` (TRUE: 1 deg more pitch than believed)."""
    rng = np.random.default_rng(seed)
    m_star = _seen(mount, 0.0, 0.0, 0.0, sigma / math.sqrt(300), rng)
    frames = [(k / fps, _seen(mount, *pose, sigma, rng)) for k, pose in enumerate(_approach(n))]
    return m_star, frames


def test_a_scripted_1_deg_pitch_error_is_recovered_within_its_std() -> None:
    # 0.01 px: a dot centroid's noise at the goal's size; 20 views give stds of about 0.04 and 0.07 px
    # (0.05 px: 0.17 and 0.32 px, not resolved: the estimate waits, docs/mount.md)
    m_star, frames = _frames(sigma=0.01)
    ids = list(range(len(WALL)))
    level = OnlineLevel(ids, m_star, CAMERA.fy, reference_frames=300, period=2.0, max_views=20)
    for t, m in frames:
        level.observe(ids, m, t)
    est = level.estimate()
    assert est.resolved and est.source == "views" and est.fits >= 2
    # level_correction(pitch, roll) undoes the residual R_b R_t^T = Rz(1) Ry(-1 deg) Rz(-1): the pitch
    # comes back as 1 deg cos(1 deg), the roll as -1 deg sin(1 deg) (the believed yaw turns the error)
    pitch, roll = math.radians(1.0) * math.cos(math.radians(1.0)), -math.radians(1.0) * math.sin(math.radians(1.0))
    assert abs(est.pitch - pitch) < 3.0 * est.pitch_std
    assert abs(est.roll - roll) < 3.0 * est.roll_std
    assert est.pitch_std * CAMERA.fy <= 0.1 and est.roll_std * CAMERA.fy <= 0.1
    # the correction levels the points: the true level camera's up to a turn about Z (yaw: E1 leaves it)
    C_true = rotation_robot_from_camera(TRUE) @ rotation_robot_from_camera(BELIEVED).T  # m_true_level ~ C_true m
    left = level.correction @ np.linalg.inv(C_true)  # a rotation about Z, to the estimate's std
    assert abs(left[2, 0]) < 3.0 * est.pitch_std and abs(left[2, 1]) < 3.0 * est.roll_std


def test_the_fit_on_a_worker_thread_is_applied_at_the_frames_the_inline_one_is() -> None:
    m_star, frames = _frames(sigma=0.01, seed=1)
    ids = list(range(len(WALL)))
    runs = []
    with ThreadPoolExecutor(max_workers=1) as pool:
        for executor in (None, pool):
            level = OnlineLevel(ids, m_star, CAMERA.fy, reference_frames=300, period=2.0, executor=executor)
            changed = []
            for t, m in frames:
                if level.observe(ids, m, t):
                    changed.append(t)
                if executor is not None and level._pending is not None:
                    level._pending.result(timeout=60.0)  # liveness bound: the thread is done before the frame
            runs.append((changed, level.estimate()))
    (inline, a), (threaded, b) = runs
    assert inline == threaded and inline  # the same frames, APPLY_AFTER s of frame time after each start
    assert a == b
    assert inline[0] >= 2.0 + APPLY_AFTER - 1e-9


def test_the_servo_holds_no_n_star_of_its_views_before_the_tilt_is_resolved() -> None:
    # Noise-free views of a wall while driving, the mount as believed: with hold allowed the vote holds
    # n* within the drive (a vote quicker than the default's 30 views at 3 to 1: this drive's gives
    # 147.5 to 68); with the estimate on, not one view's n* is held until the tilt is resolved.
    m_star, frames = _frames(sigma=0.0, mount=BELIEVED)
    ids = list(range(len(WALL)))
    config = ServoConfig(law="polar_fov", point=0, normal=NormalPolicy(min_votes=5.0, dominance=1.5))
    free = VisualServo(ids, m_star, config)
    gated = VisualServo(ids, m_star, config)
    level = OnlineLevel(ids, m_star, CAMERA.fy, reference_frames=300, period=1e9)  # never fits: unresolved
    held_free = held_gated = 0
    for t, m in frames:
        free.update(ids, m, t)
        gated.update(ids, level.step(gated, ids, m, t), t)
        held_free += free.belief.resolved
        held_gated += gated.belief.resolved
        assert not gated.normal_hold_allowed
    assert held_free > 0 and held_gated == 0
    # once resolved, the views may hold it again
    level = OnlineLevel(ids, m_star, CAMERA.fy, reference_frames=300, period=2.0)
    gated = VisualServo(ids, m_star, config)
    for t, m in frames:
        gated.update(ids, level.step(gated, ids, m, t), t)
        assert gated.belief.resolved <= level.resolved
    assert level.resolved and gated.normal_hold_allowed


def _scenario(mode: str) -> dict:
    """The sweep's case report/polar_fov/small/fx600/ideal/1 (``bench.mount_sweep.mount_cases``: a 10 cm
    target 1.5 m ahead, polar_fov, noise-free, 15 s at 30 Hz) with the centred camera's believed c_y
    2 px off (a pitch of 0.19 deg, E4) and [servo] level_estimate ``mode``."""
    data = default_scenario_dict()
    data["target"] = {
        "points": [[1.5, 0.05, 0.1 / 3], [1.5, -0.05, 0.125 / 3], [1.5, 0.025 / 3, -0.05], [1.5, -0.1 / 3, -0.1 / 3]]
    }
    data["start"] = {"x": -1.0692769569621814, "y": -0.5406602408637305, "theta": -0.0887076808295032}
    data["controller"] = {"law": "polar_fov"}
    data["sim"] = {"duration": 15.0, "control_period": 1.0 / 30.0, "seed": 1240236186, "cy_error": 2.0}
    data["servo"] = {"level_estimate": mode}
    return data


@pytest.mark.parametrize("mode", ["on", "off"])
def test_the_closed_loop_with_cy_2_px_off_converges_with_the_estimate_and_not_without(mode: str) -> None:
    # measured: on, converged 6.7 mm (the teach's pitch levels the baseline, the views resolve the tilt
    # exactly in the first fit); off, the taught n* 72 deg off (the baseline's views tilted) and the
    # envelope stops the robot 0.33 m from the goal
    s = summary(run_closed_loop(scenario_from_dict(_scenario(mode))))
    if mode == "on":
        assert s["level"]["resolved"] and abs(s["level"]["pitch_error_deg"]) < 0.01
        assert s["end_reason"] == "converged" and s["true_error"]["position"] < 0.01
    else:
        assert s["level"] is None
        assert s["end_reason"] != "converged" and s["true_error"]["position"] > 0.1


def test_the_setting_defaults_to_a_pitched_or_rolled_mount_and_refuses_bad_values() -> None:
    auto = LevelSettings()
    assert auto.enabled(BELIEVED) and auto.enabled(Mount(roll=0.01))
    assert not auto.enabled(Mount()) and not auto.enabled(Mount(forward=0.3, yaw=0.1))
    assert LevelSettings("on").enabled(Mount()) and not LevelSettings("off").enabled(BELIEVED)
    for table, key in (
        ({"level_estimate": "yes"}, "level_estimate"),
        ({"level_estimate": True}, "level_estimate"),
        ({"level_period": 0.1}, "level_period"),
        ({"level_views": 3}, "level_views"),
        ({"level_views": 2.5}, "level_views"),
    ):
        with pytest.raises(ConfigError, match=rf"\[servo\] {key}"):
            section(LevelSettings, {"servo": table}, "servo")
        with pytest.raises(ConfigError, match=rf"\[servo\] {key}"):
            scenario_from_dict({**default_scenario_dict(), "servo": table})


def test_the_servo_process_path_levels_the_frames_once_resolved(tmp_path) -> None:
    """``nodes.servo``'s path (``build_servo``, ``servo_points``: the servo process, the composed robot
    and replay alike), inline: the frames' pixels through [mount], then the correction once resolved."""
    from wmr_hil.messages import PointTracks
    from wmr_hil.nodes.servo import build_servo, servo_points
    from wmr_hil.teach import TeachFile, save_teach

    rng = np.random.default_rng(5)

    def pixels(x: float, y: float, theta: float, sigma: float) -> np.ndarray:
        P = (points_in_current_frame(WALL, x, y, theta) - TRUE.offset) @ rotation_robot_from_camera(TRUE)
        return pixels_from_m(P / P[:, :1], CAMERA) + rng.normal(0.0, sigma, (len(WALL), 2))

    ids = tuple(range(len(WALL)))
    path = tmp_path / "teach.json"
    save_teach(TeachFile(ids, pixels(0.0, 0.0, 0.0, 0.01 / math.sqrt(300)), CAMERA, {"kind": "dots"}, frames=300), path)
    mount = {"forward": 0.25, "up": 0.5, "yaw": 1.0, "pitch": 15.0, "roll": 1.0}  # BELIEVED
    setup = build_servo({"servo": {"teach_file": str(path), "level_period": 2.0}, "mount": mount})
    assert setup.level is not None and setup.level.executor is None  # inline until a ServoProcess takes it
    seen_unresolved = False
    for k, pose in enumerate(_approach(300)):
        msg = PointTracks(int(1e9 + k * 1e9 / 30), k, 0, ids, pixels(*pose, 0.01))
        _, m = servo_points(setup.servo, setup.level, msg, CAMERA, setup.mount)
        setup.servo.update(list(ids), m, msg.stamp_ns * 1e-9)
        seen_unresolved |= not setup.servo.normal_hold_allowed
    est = setup.level.estimate()
    assert seen_unresolved and est.resolved and setup.servo.normal_hold_allowed
    assert abs(est.pitch - math.radians(1.0) * math.cos(math.radians(1.0))) < 3.0 * est.pitch_std
