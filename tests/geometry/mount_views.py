"""Rendered views of a chessboard from a mounted camera along a known planar motion (tests of
wmr_hil.geometry.mount_estimate and wmr-hil calibrate --mount / --check-level).

The board hangs on a wall facing the robot's start; the camera renders it through
``sim_backends.planar_textures.warp_texture`` from its mounted pose: a board point P (board metres) is
X_W = R_wb P + t_wb in the odometry frame, Rz(theta)^T (X_W - p) in the robot's and, with the mount
(R, c), C^T R^T (X_r - c) in the camera's OpenCV frame (docs/mount.md, eq. E9).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from wmr_hil.sim_backends.planar_textures import PlanarTexture, add_noise, chessboard_texture, warp_texture

from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.frames import C_PAPER_FROM_OPENCV
from wmr_hil.geometry.mount import Mount, rotation_robot_from_camera
from wmr_hil.vision.calibration import BoardSpec

CAMERA = Intrinsics(610.0, 610.0, 318.0, 243.0, 640, 480)
#: The realistic mount of issue 20: 0.25 m ahead, 0.5 m up, pitched down 15 deg, 1 deg yaw and roll.
MOUNT = Mount(forward=0.25, left=0.0, up=0.5, yaw=math.radians(1.0), pitch=math.radians(15.0), roll=math.radians(1.0))
#: 9 x 7 squares of 40 mm (8 x 6 inner corners).
BOARD = BoardSpec("chessboard", 9, 7, 0.04)
#: A straight segment backwards, then a turn on the spot both ways: (x, y, theta) of the odometry.
MOTION = (
    (0.0, 0.0, 0.0),
    (-0.1, 0.0, 0.0),
    (-0.2, 0.0, 0.0),
    (-0.3, 0.0, 0.0),
    (-0.3, 0.0, 0.1),
    (-0.3, 0.0, 0.2),
    (-0.3, 0.0, -0.1),
    (-0.3, 0.0, -0.2),
)


def board_texture() -> PlanarTexture:
    return chessboard_texture(BOARD.cols, BOARD.rows, square_px=40, margin_px=40, texel_m=0.001)


def board_in_world(texture: PlanarTexture, distance: float = 1.6, centre_z: float = 0.14) -> tuple[NDArray, NDArray]:
    """(R_wb, t_wb): the board on a wall ``distance`` m ahead of the start, facing it, its centre at
    height ``centre_z`` (where the pitched camera looks): board X right = -Y_W, Y down = -Z_W."""
    w, h = texture.size_m
    return C_PAPER_FROM_OPENCV.copy(), np.array([distance, w / 2, centre_z + h / 2])


def camera_pose(mount: Mount, pose: Sequence[float], board: tuple[NDArray, NDArray]) -> tuple[NDArray, NDArray]:
    """(R, t) of p_cv = R P + t for the camera on ``mount`` with the robot at pose (x, y, theta)."""
    x, y, theta = pose
    c, s = math.cos(theta), math.sin(theta)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R_m = rotation_robot_from_camera(mount)
    R_wb, t_wb = board
    A = C_PAPER_FROM_OPENCV.T @ R_m.T @ Rz.T
    return A @ R_wb, A @ (t_wb - np.array([x, y, 0.0])) - C_PAPER_FROM_OPENCV.T @ R_m.T @ mount.offset


def rendered_views(
    mount: Mount = MOUNT,
    motion: Sequence[Sequence[float]] = MOTION,
    camera: Intrinsics = CAMERA,
    seed: int = 0,
    texture: PlanarTexture | None = None,
) -> list[NDArray[np.uint8]]:
    """The camera's images (mono8, noise 1.5 grey levels, blur 0.6 px) at each pose of ``motion``, of
    ``texture`` (by default ``board_texture``, BOARD) on the wall."""
    texture = texture or board_texture()
    board = board_in_world(texture)
    rng = np.random.default_rng(seed)
    size = (camera.width, camera.height)
    return [
        add_noise(warp_texture(texture, camera.K, *camera_pose(mount, p, board), size), 1.5, rng, blur_sigma=0.6)
        for p in motion
    ]


def write_drive(folder: str) -> None:
    """The rendered views as folder/v00.png ... and folder/odometry.csv (image,x,y,theta) for
    ``wmr-hil calibrate --mount`` (docs/first-day.md)."""
    import pathlib

    import cv2

    out = pathlib.Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["image,x,y,theta"]
    for k, (image, (x, y, theta)) in enumerate(zip(rendered_views(), MOTION, strict=True)):
        cv2.imwrite(str(out / f"v{k:02d}.png"), image)
        lines.append(f"v{k:02d}.png,{x},{y},{theta}")
    (out / "odometry.csv").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    import sys

    write_drive(sys.argv[1] if len(sys.argv) > 1 else "drive")
