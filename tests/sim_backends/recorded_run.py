"""A short simulated run recorded to MCAP in-process, as ``wmr-hil record`` would have written it.

The simulated camera renders at the true pose, the camera process's pipeline finds the points, the
servo core answers, the unicycle moves by the command; images, tracks and commands go to an MCAP file
with the config and teach file attached. Stamps are synthetic (30 fps), so the run is deterministic.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from wmr_hil.drivers.camera import backend_settings, camera_from_config, grabber_settings
from wmr_hil.sim_backends.board_renderer import marker_wall_points

from tests.sim_backends.scenes import POINTS, SMALL, VGA
from wmr_hil import topics
from wmr_hil.config import dump_toml
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact
from wmr_hil.messages import ImageMsg, VelocityCommand
from wmr_hil.nodes.camera import GOAL, build_pipeline, nominal_image, scene_from_config, taught_image, tracks_message
from wmr_hil.nodes.replay import servo_step
from wmr_hil.nodes.servo import build_servo
from wmr_hil.recording.mcap_writer import McapRecorder
from wmr_hil.teach import TeachFile, save_teach

ROBOT = "rec1"
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 33_333_333
MARKERS, MARKER_IDS = marker_wall_points([[0, 1], [2, 3]], side=0.24, gap=0.12, distance=2.0)


def run_config(tmp_path: Path, target: str = "dots", detect_every: int = 1) -> dict[str, Any]:
    cam = SMALL if target == "dots" else VGA
    sim: dict[str, Any] = {"noise": 1.0, "seed": 3}
    grabber: dict[str, Any] = {"backend": "sim", "fps": 0.0, "detect_every": detect_every, "sim": sim}
    points = POINTS
    if target != "dots":
        grabber |= {"target": target, "marker_ids": list(MARKER_IDS)}
        sim |= {"board_margin": 0.06}
        points = MARKERS
    return {
        "robot": {"name": ROBOT},
        "camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height},
        "target": {"points": points.tolist()},
        "start": {"x": -0.5, "y": 0.08, "theta": 0.08},
        "grabber": grabber,
        "servo": {"teach_file": str(tmp_path / "teach.json")},
        "controller": {"law": "polar_fov", "k_u": 2.5},
    }


def record_run(tmp_path: Path, data: dict[str, Any], frames: int = 40, out: str = "run.mcap") -> Path:
    """Run ``frames`` frames of the closed loop of ``data`` and record it; returns the MCAP path."""
    settings = grabber_settings(data)
    scene = scene_from_config(data)
    ids, uv = nominal_image(scene, GOAL, settings.target_point_ids(scene.points_star.shape[0]))
    teach_path = Path(data["servo"]["teach_file"])
    target = settings.target_description(scene.points_star, backend_settings(settings, data).dot_radius)
    save_teach(TeachFile(ids, uv, scene.intrinsics, target), teach_path)
    config_path = tmp_path / "config.toml"
    config_path.write_text(dump_toml(data))
    pipeline = build_pipeline(settings, *taught_image(settings, scene))
    setup = build_servo(data)
    camera = camera_from_config(settings, data, scene)
    pose: Pose2D = scene.start
    path = tmp_path / out
    with McapRecorder(path) as recorder, camera:
        recorder.attach("config.toml", config_path.read_bytes())
        recorder.attach("teach.json", teach_path.read_bytes())
        for k in range(frames):
            camera.set_pose(pose)
            frame = camera.grab()
            stamp = T0_NS + k * PERIOD_NS
            image = ImageMsg(stamp, frame.seq, 0, frame.image.shape[1], frame.image.shape[0], frame.image.tobytes())
            tracks = tracks_message(pipeline.update(frame.image, frame.seq).points, stamp, frame.seq, 0)
            out_ = servo_step(setup.servo, setup.intrinsics, tracks)
            command = VelocityCommand(stamp + 1000, k + 1, out_.v_c, out_.w_c, stamp, frame.seq)
            recorder.write(topics.tracks(ROBOT), tracks.encode(), stamp + 10)
            recorder.write(topics.image(ROBOT), image.encode(), stamp + 20)
            recorder.write(topics.cmd_vel(ROBOT), command.encode(), stamp + 30)
            pose = integrate_unicycle_exact(pose, out_.v_c, out_.w_c, PERIOD_NS * 1e-9)
    return path
