"""wmr-hil calibrate --mount and --check-level on rendered views of a chessboard from a mounted camera."""

from __future__ import annotations

import math
import tomllib

import cv2
import numpy as np
import pytest

from tests.geometry.mount_views import BOARD, CAMERA, MOTION, MOUNT, rendered_views
from tests.geometry.test_mount_estimate import TILTED, TRUE_CAMERA, WALL
from wmr_hil.geometry.camera import Intrinsics, pixels_from_m
from wmr_hil.geometry.mount import rotation_robot_from_camera
from wmr_hil.geometry.planar import points_in_current_frame
from wmr_hil.messages import PointTracks
from wmr_hil.nodes.calibrate import _common_points, main
from wmr_hil.recording.mcap_writer import McapRecorder
from wmr_hil.teach import TeachFile, save_teach
from wmr_hil.topics import tracks
from wmr_hil.vision.calibration import View

BOARD_ARGS = ["--cols", str(BOARD.cols), "--rows", str(BOARD.rows), "--square", str(BOARD.square)]
CONFIG = f"""# robot
[camera]
fx = {CAMERA.fx}
fy = {CAMERA.fy}
cx = {CAMERA.cx}
cy = {CAMERA.cy}
width = {CAMERA.width}
height = {CAMERA.height}

[mount]
up = 0.5   # measured with a tape
"""


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    folder = tmp_path_factory.mktemp("drive")
    lines = ["image,x,y,theta"]
    for k, (image, (x, y, theta)) in enumerate(zip(rendered_views(), MOTION, strict=True)):
        cv2.imwrite(str(folder / f"v{k:02d}.png"), image)
        lines.append(f"v{k:02d}.png,{x},{y},{theta}")
    (folder / "odometry.csv").write_text("\n".join(lines) + "\n")
    return folder


def test_calibrate_mount_writes_the_mount_into_the_config(drive, tmp_path, capsys):
    config = tmp_path / "robot.toml"
    config.write_text(CONFIG)
    assert main(["--mount", "--odometry", str(drive / "odometry.csv"), *BOARD_ARGS, "--config", str(config)]) == 0
    out = capsys.readouterr().out
    assert "mount from 8 views" in out and "updated [mount]" in out
    text = config.read_text()
    assert "up = 0.5   # measured with a tape" in text  # the line, its comment kept
    mount = tomllib.loads(text)["mount"]
    assert mount["pitch"] == pytest.approx(math.degrees(MOUNT.pitch), abs=0.05)
    assert mount["roll"] == pytest.approx(math.degrees(MOUNT.roll), abs=0.05)
    assert mount["yaw"] == pytest.approx(math.degrees(MOUNT.yaw), abs=0.05)
    assert mount["forward"] == pytest.approx(MOUNT.forward, abs=0.005)
    assert mount["left"] == pytest.approx(MOUNT.left, abs=0.01)
    assert tomllib.loads(text)["camera"]["fx"] == CAMERA.fx


def test_calibrate_check_level_reports_the_pitch_and_roll(drive, tmp_path, capsys):
    config = tmp_path / "robot.toml"
    config.write_text(CONFIG)
    assert main(["--check-level", "--images", str(drive), *BOARD_ARGS, "--config", str(config)]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("effective pitch"))
    pitch, pitch_std = float(line.split()[2]), float(line.split()[4])
    roll, roll_std = float(line.split()[7]), float(line.split()[9])
    assert abs(pitch - math.degrees(MOUNT.pitch)) < max(3 * pitch_std, 0.01)
    assert abs(roll - math.degrees(MOUNT.roll)) < max(3 * roll_std, 0.01)
    assert "as a cy error of" in out


def test_bad_input_is_a_clear_error(drive, tmp_path, capsys):
    config = tmp_path / "robot.toml"
    config.write_text(CONFIG)
    assert main(["--mount", *BOARD_ARGS, "--config", str(config)]) == 2
    assert "--mount needs --odometry" in capsys.readouterr().err
    bad = tmp_path / "odometry.csv"
    bad.write_text("image,x,y\nv00.png,0,0\n")
    assert main(["--mount", "--odometry", str(bad), *BOARD_ARGS, "--config", str(config)]) == 2
    assert "expected columns image,x,y,theta" in capsys.readouterr().err
    assert main(["--check-level", "--images", str(drive), *BOARD_ARGS]) == 2
    assert "--config" in capsys.readouterr().err
    assert main(BOARD_ARGS) == 2
    assert "give --images or --video" in capsys.readouterr().err
    # Only the straight segment: the turn is missing (a GeometryError, exit 1, saying what to drive).
    rows = (drive / "odometry.csv").read_text().splitlines()[:5]
    straight = drive / "straight.csv"
    straight.write_text("\n".join(rows) + "\n")
    assert main(["--mount", "--odometry", str(straight), *BOARD_ARGS, "--config", str(config)]) == 1
    assert "turn on the spot" in capsys.readouterr().err


def _recorded_approach(tmp_path, cy_error: float, sigma: float = 0.05):
    """A recording of a pitched camera's tracks along an approach, and the teach file of its goal
    (300 frames), read through intrinsics whose cy is ``cy_error`` px off."""
    rng = np.random.default_rng(11)
    R = rotation_robot_from_camera(TILTED)

    def uv_at(x: float, y: float, theta: float, noise: float) -> np.ndarray:
        P = (points_in_current_frame(WALL, x, y, theta) - TILTED.offset) @ R
        uv = pixels_from_m(P / P[:, :1], TRUE_CAMERA)
        return uv + rng.normal(0.0, noise, uv.shape)

    ids = tuple(range(20, 36))
    believed = Intrinsics(610.0, 610.0, 318.0, 243.0 + cy_error, 640, 480)
    teach_path = tmp_path / "teach.json"
    save_teach(TeachFile(ids, uv_at(0, 0, 0, sigma / math.sqrt(300)), believed, frames=300), teach_path)
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as recorder:
        for seq, s in enumerate(np.linspace(1.0, 0.0, 90)):  # from 0.8 m behind, 0.25 m aside, 0.2 rad
            frame = PointTracks(
                1_700_000_000_000_000_000 + seq, seq, 0, ids[::-1], uv_at(-0.8 * s, 0.25 * s, 0.2 * s, sigma)[::-1]
            )
            recorder.write(tracks("wmr1"), frame.encode(), frame.stamp_ns)
        partial = PointTracks(1_800_000_000_000_000_000, 90, 0, ids[:3], np.zeros((3, 2)))
        recorder.write(tracks("wmr1"), partial.encode(), partial.stamp_ns)
    return path, teach_path


def test_check_level_over_a_recorded_run_measures_the_cy_error(tmp_path, capsys):
    path, teach = _recorded_approach(tmp_path, cy_error=1.0)
    assert main(["--check-level", "--recording", str(path), "--teach", str(teach)]) == 0
    out = capsys.readouterr().out
    assert "level check: 90 recorded frames with every taught point" in out
    line = next(x for x in out.splitlines() if x.startswith("effective pitch"))
    pitch, pitch_std = float(line.split()[2]), float(line.split()[4])
    expected = math.degrees(math.radians(3.0) + 1.0 / 610.0)  # the mount's 3 deg and the cy error's 1 px (E4)
    assert abs(pitch - expected) < max(3 * pitch_std, 0.002)
    assert pitch_std < 0.05  # measured 0.038 deg (0.4 px of cy) from 45 distinct views of the 90 frames
    assert main(["--check-level", "--recording", str(path)]) == 2  # no teach file stored, none given
    assert "stores no teach file" in capsys.readouterr().err
    assert main(["--recording", str(path), "--teach", str(teach)]) == 2
    assert "--recording is a source of --check-level only" in capsys.readouterr().err


def test_check_level_on_a_charuco_board_uses_the_corners_every_view_saw(tmp_path, capsys):
    from wmr_hil.sim_backends.planar_textures import charuco_board_texture

    texture = charuco_board_texture(7, 5, square_px=80, marker_px=60, margin_px=40, texel_m=0.001)
    for k, image in enumerate(rendered_views(texture=texture)):
        cv2.imwrite(str(tmp_path / f"v{k:02d}.png"), image)
    config = tmp_path / "robot.toml"
    config.write_text(CONFIG)
    board = ["--board", "charuco", "--cols", "7", "--rows", "5", "--square", "0.08", "--marker", "0.06"]
    assert main(["--check-level", "--images", str(tmp_path), *board, "--config", str(config)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("effective pitch"))
    pitch, pitch_std = float(line.split()[2]), float(line.split()[4])
    assert abs(pitch - math.degrees(MOUNT.pitch)) < max(3 * pitch_std, 0.01)
    # A partial view: the views are cut to the corners all of them saw, in one order.
    views = [View(BOARD.object_points(), np.arange(96.0).reshape(48, 2)) for _ in range(2)]
    partial = View(views[1].object_points[::-2], views[1].image_points[::-2])
    common = _common_points([views[0], partial])
    assert [len(v.object_points) for v in common] == [24, 24]
    np.testing.assert_array_equal(common[0].object_points, common[1].object_points)
    np.testing.assert_array_equal(common[0].image_points, common[1].image_points)


def test_views_that_are_not_planar_motion_are_refused(drive, tmp_path, capsys):
    from wmr_hil.sim_backends.planar_textures import chessboard_texture

    from tests.vision.test_calibration import _rendered

    # Hand-held calibration views: the board seen from anywhere, not from a robot on a floor.
    texture = chessboard_texture(9, 7, square_px=25, margin_px=25, texel_m=0.001)
    for k, image in enumerate(_rendered(texture, 8)):
        cv2.imwrite(str(tmp_path / f"view{k:02d}.png"), image)
    config = tmp_path / "robot.toml"
    config.write_text("[camera]\nfx = 610.0\nfy = 604.0\ncx = 331.0\ncy = 236.0\n")
    args = ["--check-level", "--images", str(tmp_path), "--cols", "9", "--rows", "7", "--square", "0.025"]
    assert main([*args, "--config", str(config)]) == 1
    assert "planar motion" in capsys.readouterr().err  # the residual, or the iteration leaving the model
    # The odometry's rows swapped against their images: the views and the odometry disagree.
    rows = (drive / "odometry.csv").read_text().splitlines()
    names = [r.split(",")[0] for r in rows[1:]]
    swapped = [rows[0]] + [",".join([names[-1 - k], *r.split(",")[1:]]) for k, r in enumerate(rows[1:])]
    (drive / "swapped.csv").write_text("\n".join(swapped) + "\n")
    mount_config = tmp_path / "mount.toml"
    mount_config.write_text(CONFIG)
    argv = ["--mount", "--odometry", str(drive / "swapped.csv"), *BOARD_ARGS, "--config", str(mount_config)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "odometry" in err and ("disagree" in err or "fit no mount" in err)  # the RMS, or no mount at all
    assert "forward" not in tomllib.loads(mount_config.read_text())["mount"]  # nothing written
