"""wmr-hil calibrate --mount and --check-level on rendered views of a chessboard from a mounted camera."""

from __future__ import annotations

import math
import tomllib

import cv2
import pytest

from tests.geometry.mount_views import BOARD, CAMERA, MOTION, MOUNT, rendered_views
from wmr_hil.nodes.calibrate import main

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
