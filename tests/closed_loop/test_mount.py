"""The method with a mount, in the closed loop: a camera pitched, rolled, yawed and off the axle reaches
the taught pose when the servo knows its mount; the default mount changes nothing; the servo and the
replay make the simulator's conversion; scenario and config input errors name the table and key."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmr_hil.closed_loop.scenario import default_scenario_dict, scenario_from_dict
from wmr_hil.closed_loop.simulate import project_target, run_closed_loop, summary
from wmr_hil.control.mounted_law import AxleCameraLaw
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import m_from_pixels
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount, level_view
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import PointTracks
from wmr_hil.nodes.servo import build_servo, level_points
from wmr_hil.teach import TeachFile, save_teach

#: issue 20's robot: 0.25 m ahead of the axle, 0.5 m up, pitched down 15 deg, 1 deg off in yaw and roll
REALISTIC = {"forward": 0.25, "up": 0.5, "pitch": 15.0, "yaw": 1.0, "roll": 1.0}


def _scenario(law: str, start: tuple[float, float, float], mount: dict | None = None, sim: dict | None = None):
    data = default_scenario_dict()
    data["start"] = dict(zip(("x", "y", "theta"), start, strict=True))
    data["controller"] = {"law": law}
    data["sim"] = {"duration": 40.0, "control_period": 1.0 / 30.0, **(sim or {})}
    if mount is not None:
        data["mount"] = mount
    return scenario_from_dict(data)


@pytest.mark.parametrize(
    ("law", "start", "mount"),
    [
        ("polar_fov", (-0.8, -0.4, -0.2), REALISTIC),
        ("polar_fov", (-1.0, 0.3, 0.3), {"forward": 0.3, "left": -0.05, "pitch": 8.0, "roll": -2.0, "yaw": -1.5}),
        ("fang2002", (-1.2, 0.0, 0.0), REALISTIC),
    ],
)
def test_a_mounted_camera_reaches_the_taught_pose_when_the_mount_is_known(law, start, mount) -> None:
    scenario = _scenario(law, start, mount)
    result = run_closed_loop(scenario)
    s = summary(result)
    assert s["converged"] and s["end_reason"] == "converged"
    assert s["e_t_norm"] <= scenario.sim.tol_position and abs(s["e_o"]) <= scenario.sim.tol_angle


def test_a_camera_off_the_axle_gives_its_law_the_axle_camera() -> None:
    from wmr_hil.closed_loop import simulate

    built = []
    original = simulate.VisualServo

    def spy(*args, **kwargs):
        servo = original(*args, **kwargs)
        built.append(servo)
        return servo

    scenario = _scenario("polar_fov", (-0.8, -0.4, -0.2), REALISTIC, {"duration": 0.1})
    simulate.VisualServo = spy
    try:
        run_closed_loop(scenario)
    finally:
        simulate.VisualServo = original
    law = built[0].law
    assert isinstance(law, AxleCameraLaw)
    # o/d*: d* of the level camera is 2 - 0.25 m, measured by the teach baseline's odometry (1 % radius error)
    assert law.offset_over_d_star[0] == pytest.approx(0.25 / 1.75, rel=0.02) and law.offset_over_d_star[1] == 0.0


def test_the_default_mount_changes_nothing() -> None:
    plain = run_closed_loop(_scenario("polar_fov", (-1.0, 0.3, 0.3), sim={"pixel_noise": 0.5, "duration": 8.0}))
    zero = {"forward": 0.0, "left": 0.0, "up": 0.0, "yaw": 0.0, "pitch": 0.0, "roll": 0.0}
    explicit = run_closed_loop(
        _scenario("polar_fov", (-1.0, 0.3, 0.3), zero, {"pixel_noise": 0.5, "duration": 8.0, "true_mount": zero})
    )
    for name in ("t", "x", "y", "theta", "v", "w"):
        assert np.array_equal(getattr(plain.trace, name), getattr(explicit.trace, name)), name
    assert plain.trace.modes == explicit.trace.modes


def test_the_servos_conversion_point_is_the_simulators() -> None:
    mount = Mount(forward=0.25, up=0.5, pitch=math.radians(15.0), yaw=math.radians(1.0), roll=math.radians(1.0))
    scenario = _scenario("polar_fov", (-0.8, -0.4, -0.2), REALISTIC)
    img = project_target(scenario.target_points, Pose2D(-0.5, 0.1, 0.1), scenario.camera, mount=mount)
    msg = PointTracks(0, 0, 0, (0, 1, 2, 3), img.uv)
    ids, m = level_points(msg, scenario.camera, mount)
    assert list(ids) == [0, 1, 2, 3]
    assert np.array_equal(m, level_view(ids, m_from_pixels(img.uv, scenario.camera), mount).m)
    plain_ids, plain_m = level_points(msg, scenario.camera, PAPER_MOUNT)
    assert plain_ids is msg.ids and np.array_equal(plain_m, m_from_pixels(img.uv, scenario.camera))


def test_the_paper_camera_gets_the_servos_own_law() -> None:
    from wmr_hil.control.mounted_law import mounted_servo, offset_law

    scenario = _scenario("fang2002", (-1.2, 0.0, 0.0))
    assert offset_law(scenario.servo, PAPER_MOUNT, 1.75) is None
    assert offset_law(scenario.servo, Mount(pitch=0.2, up=0.5), 1.75) is None  # no horizontal offset: no wrapper
    assert offset_law(scenario.servo, Mount(forward=0.2), None) is None  # no d*: the camera as the unicycle
    servo = mounted_servo(
        [0, 1, 2, 3],
        [[1.0, 0.1, 0.1], [1.0, -0.1, 0.1], [1.0, 0.1, -0.1], [1.0, -0.1, -0.1]],
        scenario.servo,
        PAPER_MOUNT,
    )
    assert not isinstance(servo.law, AxleCameraLaw)


def test_servo_config_reads_mount_and_levels_the_taught_points(tmp_path) -> None:
    mount = Mount(up=0.5, pitch=math.radians(15.0))
    scenario = _scenario("fang2002", (-1.2, 0.0, 0.0), {"up": 0.5, "pitch": 15.0})
    img = project_target(scenario.target_points, Pose2D(0.0, 0.0, 0.0), scenario.camera, mount=mount)
    path = tmp_path / "teach.json"
    save_teach(TeachFile((0, 1, 2, 3), img.uv, scenario.camera, {"kind": "dots"}), path)
    setup = build_servo({"servo": {"teach_file": str(path)}, "mount": {"up": 0.5, "pitch": 15.0}})
    assert setup.mount == Mount(up=0.5, pitch=math.radians(15.0))
    # the taught points are the level camera's: the goal robot's points less the camera's height
    rel = scenario.target_points - np.array([0.0, 0.0, 0.5])
    probe = setup.servo.update([0, 1, 2, 3], rel / rel[:, :1], 0.0)
    assert probe.theta == pytest.approx(0.0, abs=1e-9) and probe.e_tx == pytest.approx(0.0, abs=1e-9)


def test_servo_process_exits_2_naming_the_mount_key(tmp_path, caplog) -> None:
    from wmr_hil.nodes.servo import main

    config = tmp_path / "robot.toml"
    config.write_text('[mount]\npitch = "down"\n')
    with pytest.raises(SystemExit) as exit_info:
        main(["--config", str(config)])
    assert exit_info.value.code == 2
    assert "[mount] pitch" in caplog.text


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"mount": {"pitch": 100.0}}, r"\[mount\] pitch"),
        ({"mount": {"tilt": 1.0}}, r"\[mount\] has unknown keys \['tilt'\]"),
        ({"sim": {"true_mount": {"roll": "x"}}}, r"\[sim.true_mount\] roll"),
        ({"sim": {"true_mount": 3}}, r"\[sim\] true_mount must be a table"),
        ({"sim": {"cy_error": 90.0}}, r"\[sim\] cx_error and cy_error"),
    ],
)
def test_scenario_mount_errors_name_the_table_and_key(table, message) -> None:
    data = {**default_scenario_dict(), **table}
    with pytest.raises(ConfigError, match=message):
        scenario_from_dict(data)


def test_true_mount_defaults_to_the_believed_one_key_by_key_and_cy_error_moves_the_believed_camera() -> None:
    data = {**default_scenario_dict(), "mount": REALISTIC, "sim": {"true_mount": {"pitch": 16.0}, "cy_error": 1.0}}
    scenario = scenario_from_dict(data)
    assert scenario.true_mount.pitch == pytest.approx(math.radians(16.0))
    assert scenario.true_mount.forward == scenario.mount.forward == 0.25
    assert scenario.believed_camera.cy == scenario.camera.cy + 1.0
    assert scenario.believed_camera.fx == scenario.camera.fx


def test_the_demo_tells_the_servo_the_believed_mount_and_the_sim_camera_the_true_one(tmp_path) -> None:
    from wmr_hil.nodes.demo import process_config

    data = {**default_scenario_dict(), "mount": REALISTIC, "sim": {"true_mount": {"pitch": 16.0}}}
    doc = process_config(data, scenario_from_dict(data), tmp_path, "wmr1", "tcp/127.0.0.1:7447")
    assert doc["mount"] == pytest.approx({"left": 0.0, **REALISTIC})
    assert doc["grabber"]["sim"]["mount"] == pytest.approx([0.25, 0.0, 0.5, 1.0, 16.0, 1.0])
    assert doc["grabber"]["teach_file"] == str(tmp_path / "teach.json")
    plain = default_scenario_dict()
    doc = process_config(plain, scenario_from_dict(plain), tmp_path, "wmr1", "tcp/127.0.0.1:7447")
    assert "mount" not in doc and "sim" not in doc["grabber"] and "teach_file" not in doc["grabber"]
