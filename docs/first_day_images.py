"""The images of docs/first-day.md, made with OpenCV as a user's camera would give them.

    .venv/bin/python docs/first_day_images.py OUT_DIR [--board target.board.toml]

Without ``--board``: 14 views of a 9 x 7 chessboard (25 mm squares) for ``wmr-hil calibrate``
(OUT_DIR/calib/view_NN.png). With ``--board`` (the board file ``wmr-hil target`` wrote): the printed
target on a wall 1.3 m ahead of the goal, 6 cm left of and 20 cm above the optical axis; a second
at the goal (OUT_DIR/goal/f_000.png ... f_029.png, and OUT_DIR/goal.png = f_000) and an approach
from 0.9 m behind and 0.15 m to the side of the goal to it (OUT_DIR/approach.avi, MJPG, 15 fps).
The camera is a 640 x 480 pinhole (f = 610 px, principal point (318, 243)) that nobody told the
scripts about: calibration finds it. Sensor noise 1.5 grey levels, blur 0.6 px. Nothing here is
read back by wmr-hil: the images are all it gets.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np
from wmr_hil.sim_backends.board_renderer import DotBoardRenderer, MarkerBoardRenderer
from wmr_hil.sim_backends.planar_textures import add_noise, chessboard_texture, look_at, warp_texture

from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.vision.board import board_facing, load_board

CAMERA = Intrinsics(610.0, 610.0, 318.0, 243.0, 640, 480)
RNG = np.random.default_rng(7)


def calibration_views(out: Path) -> None:
    tex = chessboard_texture(9, 7, square_px=25, margin_px=25, texel_m=0.001)
    w, h = tex.size_m
    centre = np.array([w / 2, h / 2, 0.0])
    (out / "calib").mkdir(parents=True, exist_ok=True)
    for k in range(14):
        a = 2 * math.pi * k / 14
        # around the board, tilted up to ~35 deg, 0.35-0.55 m away, the board in every part of the image
        eye = centre + np.array([0.25 * math.cos(a), 0.2 * math.sin(a), -0.35 - 0.1 * (k % 3)])
        aim = centre + np.array([0.06 * math.sin(3 * a), 0.05 * math.cos(2 * a), 0.0])
        R, t = look_at(eye, aim, down=(0.2 * math.sin(a), 1, 0))
        image = warp_texture(tex, CAMERA.K, R, t, (CAMERA.width, CAMERA.height), background=70)
        cv2.imwrite(str(out / "calib" / f"view_{k:02d}.png"), add_noise(image, 1.5, RNG, blur_sigma=0.6))


def target_views(out: Path, board_file: Path) -> None:
    board = load_board(board_file)
    star = board_facing(board, 1.3, centre=(0.06, 0.2))  # the wall: 1.3 m ahead of the goal, in F*
    if board.kind == "dots":
        renderer = DotBoardRenderer(CAMERA, star, board.dot_radius, board.margin)
    else:
        renderer = MarkerBoardRenderer(CAMERA, star, board.marker_dictionary, board.marker_ids, board.margin)
    goal = renderer.render(Pose2D(0, 0, 0))
    (out / "goal").mkdir(exist_ok=True)
    for k in range(30):  # a second of the camera standing at the goal; goal.png is one of them
        cv2.imwrite(str(out / "goal" / f"f_{k:03d}.png"), add_noise(goal, 1.5, RNG, blur_sigma=0.6))
    cv2.imwrite(str(out / "goal.png"), cv2.imread(str(out / "goal" / "f_000.png"), cv2.IMREAD_GRAYSCALE))
    video = cv2.VideoWriter(str(out / "approach.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 15.0, (640, 480))
    n = 150
    for k in range(n):
        s = k / (n - 1)
        ease = 1 - (1 - s) ** 2
        x, y = -0.9 * (1 - ease), 0.15 * (1 - ease) ** 1.5
        theta = -0.25 * (1 - ease) * math.sin(math.pi * min(1.0, 1.2 * s) / 2 + 0.3)
        frame = add_noise(renderer.render(Pose2D(x, y, theta)), 1.5, RNG, blur_sigma=0.6)
        video.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    for _ in range(15):  # a second standing at the goal
        video.write(
            cv2.cvtColor(add_noise(renderer.render(Pose2D(0, 0, 0)), 1.5, RNG, blur_sigma=0.6), cv2.COLOR_GRAY2BGR)
        )
    video.release()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--board", type=Path, help="the board file wmr-hil target wrote")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.board:
        target_views(args.out, args.board)
    else:
        calibration_views(args.out)


if __name__ == "__main__":
    main()
