"""`wmr-hil teach`'s baseline with a [mount]: n* and d* are the level camera's (docs/mount.md), as the
simulator's teach and the servo use them, not the pitched camera's own."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.mount import MountSettings
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.nodes.teach import StopView, normal_from_stops
from wmr_hil.teach import TeachFile

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
REALISTIC = MountSettings(forward=0.25, up=0.5, yaw=1.0, pitch=15.0, roll=1.0).mount
#: the built-in wall (robot frame at the goal): the plane x = 2 m, 1.75 m ahead of the optical centre
WALL = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]])
#: where the odometry put the axle at the two stops: straight back, with the slip's heading and offset
STOPS = (Pose2D(-0.15, 0.004, 0.01), Pose2D(-0.30, -0.006, -0.012))


def _view(pose: Pose2D) -> TeachFile:
    img = project_target(WALL, pose, CAMERA, mount=REALISTIC)
    assert img.visible.all()
    return TeachFile(tuple(range(4)), img.uv, CAMERA, {"kind": "dots"}, frames=300, pixel_std=0.0)


def test_the_baseline_is_levelled_and_taken_at_the_camera_poses() -> None:
    goal = _view(Pose2D(0.0, 0.0, 0.0))
    views = [StopView(pose, _view(pose)) for pose in STOPS]
    taught = normal_from_stops(goal, views, REALISTIC)
    assert taught is not None and taught.views == 2
    # the level camera's axes are the robot's: the wall's normal is X, 1.75 m from the optical centre
    assert np.allclose(taught.n_star, [1.0, 0.0, 0.0], atol=1e-6)
    assert taught.d_star == pytest.approx(2.0 - REALISTIC.forward, rel=1e-6)
    # (the odometry's axle poses taken for the camera's would leave n* 0.02 deg off: 3.8e-4 in n_y)
    # the pitched camera's own views (no [mount]) fit no plane in front of it (measured), or a tilted one
    own = normal_from_stops(goal, views)
    assert own is None or math.degrees(math.acos(min(1.0, abs(own.n_star[0])))) > 10.0


@pytest.mark.slow
def test_teach_drives_the_baseline_with_the_realistic_mount(tmp_path) -> None:
    """``wmr-hil teach`` on the demo's processes (router, sim-base, base; the sim camera rendering from
    the mount at the simulated base's true pose): n* and d* are the level camera's at the goal."""
    import subprocess
    import time

    from tests.nodes.test_teach_baseline import _spawn, _stop_all
    from wmr_hil.closed_loop.scenario import scenario_from_dict
    from wmr_hil.config import load_toml
    from wmr_hil.geometry.planar import plane_from_points, points_in_current_frame
    from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict
    from wmr_hil.nodes.teach import main as teach
    from wmr_hil.teach import load_teach

    data = demo_scenario_dict()
    data["start"] = {"x": -0.4, "y": 0.1, "theta": 0.1}  # the robot stands at the goal to be taught
    data["mount"] = {"forward": 0.25, "up": 0.5, "yaw": 1.0, "pitch": 15.0, "roll": 1.0}
    config = Demo(scenario_from_dict(data), data, tmp_path, DemoSettings()).prepare()
    assert load_toml(config)["grabber"]["sim"]["mount"] == pytest.approx([0.25, 0.0, 0.5, 1.0, 15.0, 1.0])

    def spawn(verb: str) -> subprocess.Popen:
        return _spawn(verb, config, tmp_path / f"{verb}.log")

    procs = [spawn("router")]
    time.sleep(0.3)
    procs += [spawn(verb) for verb in ("sim-base", "base")]
    try:
        out = tmp_path / "taught.json"
        status = teach(["--config", str(config), "--pose", "start", "--frames", "30", "--out", str(out)])
        assert status == 0, [p.read_text()[-2000:] for p in tmp_path.glob("*.log")]
    finally:
        _stop_all(procs)
    taught = load_teach(out)
    assert taught.n_star is not None and taught.n_star.views == 2
    # the wall as the level camera at the goal sees it: robot axes, from the optical centre
    start = data["start"]
    points = np.array(data["target"]["points"])
    seen_from = points_in_current_frame(points, start["x"], start["y"], start["theta"]) - REALISTIC.offset
    n_true, d_true = plane_from_points(seen_from)
    angle = math.degrees(math.acos(min(1.0, abs(float(np.dot(taught.n_star.n_star, n_true))))))
    n_star = taught.n_star
    print(f"\nn* {angle:.3f} deg off (std {n_star.std_deg:.3f}), d* {n_star.d_star:.4f} m, true {d_true:.4f}")
    assert angle <= max(3.0 * taught.n_star.std_deg, 1.0)
    assert taught.n_star.d_star == pytest.approx(d_true, rel=0.05)
    # and the baseline's pitch left over by [mount], stored beside n*: the sim camera renders from the
    # believed mount itself, so it is zero within its std (the roll held, not estimated)
    tilt = taught.level_tilt
    assert tilt is not None and math.isnan(tilt.roll_std)
    print(f"baseline pitch {math.degrees(tilt.pitch):+.4f} +- {math.degrees(tilt.pitch_std):.4f} deg")
    assert abs(tilt.pitch) <= 4.0 * tilt.pitch_std + 1e-4
