"""`wmr-hil teach`'s baseline measures the camera's pitch left over by [mount] (issue 20 item 3's
teach-time part, docs/mount.md): printed with its std, stored in the teach file's level_tilt, read
back by the servo, and a teach file without it reads as before."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest

from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.mount import MountSettings
from wmr_hil.geometry.mount_estimate import LevelTilt
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.nodes.teach import StopView, pitch_from_stops
from wmr_hil.teach import TeachFile, teach_from_json

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
BELIEVED = MountSettings(forward=0.25, up=0.5, yaw=1.0, pitch=15.0, roll=1.0).mount
#: the camera looks 1 deg further down than [mount] says
TRUE = MountSettings(forward=0.25, up=0.5, yaw=1.0, pitch=16.0, roll=1.0).mount
#: the built-in wall (robot frame at the goal), and a 3 x 3 grid on it for a second target
WALL = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]])
STOPS = (Pose2D(-0.15, 0.004, 0.01), Pose2D(-0.30, -0.006, -0.012))


def _view(pose: Pose2D, rng: np.random.Generator, sigma: float) -> TeachFile:
    img = project_target(WALL, pose, CAMERA, mount=TRUE)
    assert img.visible.all()
    uv = img.uv + rng.normal(0.0, sigma, img.uv.shape)
    return TeachFile(tuple(range(4)), uv, CAMERA, {"kind": "dots"}, frames=300, pixel_std=0.5)


def test_the_baseline_gives_the_pitch_left_over_by_the_mount_and_teach_logs_it(caplog) -> None:
    # 300 frames at 0.5 px a view: 0.03 px. The two stops straight back determine the pitch (the roll
    # is held at [mount]'s: a straight line keeps a roll about it horizontal).
    rng = np.random.default_rng(3)
    sigma = 0.5 / math.sqrt(300)
    goal = _view(Pose2D(0.0, 0.0, 0.0), rng, sigma)
    views = [StopView(pose, _view(pose, rng, sigma)) for pose in STOPS]
    with caplog.at_level(logging.INFO, logger="wmr_hil.teach"):
        tilt = pitch_from_stops(goal, views, BELIEVED)
    assert tilt is not None and tilt.views == 2 and math.isnan(tilt.roll_std) and tilt.roll == 0.0
    # the believed yaw turns the 1 deg error: its pitch part is 1 deg cos(1 deg)
    assert abs(tilt.pitch - math.radians(1.0) * math.cos(math.radians(1.0))) < 3.0 * tilt.pitch_std + 1e-4
    assert 0.0 < tilt.pitch_std * CAMERA.fy < 2.0
    # measured: +0.9320 +- 0.0821 deg (9.76 +- 0.86 px of c_y): four dots and two stops, not resolved
    shown = f"baseline pitch {math.degrees(tilt.pitch):+.4f} +- {math.degrees(tilt.pitch_std):.4f} deg"
    assert shown in caplog.text and "px of c_y" in caplog.text and "roll held" in caplog.text


def test_noise_free_baseline_views_give_the_pitch_exactly_and_resolve_it() -> None:
    rng = np.random.default_rng(0)
    goal = _view(Pose2D(0.0, 0.0, 0.0), rng, 0.0)
    views = [StopView(pose, _view(pose, rng, 0.0)) for pose in STOPS]
    tilt = pitch_from_stops(goal, views, BELIEVED)
    assert tilt is not None
    # the held roll (0, where the truth's is 1 deg sin(1 deg) = 0.017 deg) costs the pitch 2e-5 rad here
    assert tilt.pitch == pytest.approx(math.radians(1.0) * math.cos(math.radians(1.0)), abs=5e-5)
    exact = pitch_from_stops(_view(Pose2D(0.0, 0.0, 0.0), rng, 0.0), views[:0], BELIEVED)
    assert exact is None  # no stop: no motion, nothing determined


def test_the_teach_file_stores_the_tilt_and_old_files_read_as_before(tmp_path) -> None:
    uv = np.array([[100.0, 100.0], [500.0, 120.0], [300.0, 400.0], [200.0, 300.0]])
    tilt = LevelTilt(0.0172, 0.0, 1.2e-4, math.nan, 0.0, 3e-5, 2, 3)
    teach = TeachFile((0, 1, 2, 3), uv, CAMERA, {"kind": "dots"}, frames=300, level_tilt=tilt)
    text = json.dumps(teach.to_json(), allow_nan=False)  # strict JSON: the held roll's std is null
    data = json.loads(text)
    assert data["level_tilt"]["roll_std"] is None and data["level_tilt"]["pitch"] == 0.0172
    back = teach_from_json(data)
    assert back.level_tilt is not None and math.isnan(back.level_tilt.roll_std)
    assert back.level_tilt._replace(roll_std=0.0) == tilt._replace(roll_std=0.0)
    old = dict(data)
    del old["level_tilt"]
    assert teach_from_json(old).level_tilt is None
    with pytest.raises(ConfigError, match="level_tilt"):
        teach_from_json({**data, "level_tilt": {**data["level_tilt"], "pitch": 2.0}})
    with pytest.raises(ConfigError, match="level_tilt"):
        teach_from_json({**data, "level_tilt": [1, 2]})


def test_the_servo_starts_its_correction_from_a_resolved_teach_pitch(tmp_path) -> None:
    from wmr_hil.nodes.servo import build_servo
    from wmr_hil.teach import save_teach

    rng = np.random.default_rng(0)
    goal = _view(Pose2D(0.0, 0.0, 0.0), rng, 0.0)
    resolved = LevelTilt(math.radians(1.0), 0.0, 1e-5, math.nan, 0.0, 0.0, 2, 3)
    for tilt, source in ((resolved, "teach"), (resolved._replace(pitch_std=1e-3), "none"), (None, "none")):
        path = tmp_path / "teach.json"
        save_teach(TeachFile(goal.ids, goal.uv, CAMERA, {"kind": "dots"}, frames=300, level_tilt=tilt), path)
        mount = {"forward": 0.25, "up": 0.5, "yaw": 1.0, "pitch": 15.0, "roll": 1.0}
        setup = build_servo({"servo": {"teach_file": str(path)}, "mount": mount})
        assert setup.level is not None  # auto: on for a pitched [mount]
        est = setup.level.estimate()
        assert est.source == source and not est.resolved  # the teach's pitch does not resolve the roll
        assert est.pitch == (math.radians(1.0) if source == "teach" else 0.0)
        assert not setup.servo.normal_hold_allowed
    setup = build_servo({"servo": {"teach_file": str(path), "level_estimate": "off"}, "mount": mount})
    assert setup.level is None and setup.servo.normal_hold_allowed
    with pytest.raises(ConfigError, match=r"\[servo\] level_views"):
        build_servo({"servo": {"teach_file": str(path), "level_views": 0}, "mount": mount})
