"""The simulated camera renders from the mounted pose: the board's dots land where ``project_target``
(the in-process simulator's pinhole projection through ``camera_points_from_robot``) puts them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from wmr_hil.sim_backends.board_renderer import BoardLook, DotBoardRenderer
from wmr_hil.sim_backends.sim_camera import SimSettings

from tests.sim_backends.scenes import POINTS, RADIUS, VGA
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.mount import Mount
from wmr_hil.kinematics.unicycle import Pose2D

FLAT = BoardLook(dot=20.0, board=220.0, background=220.0)
MOUNT = Mount(forward=0.25, left=0.02, up=0.3, yaw=math.radians(1.0), pitch=math.radians(8.0), roll=math.radians(1.0))


def _centroid(img: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    u0, v0 = np.round(uv).astype(int) - half
    win = 220.0 - img[v0 : v0 + 2 * half + 1, u0 : u0 + 2 * half + 1].astype(float)
    vv, uu = np.mgrid[v0 : v0 + 2 * half + 1, u0 : u0 + 2 * half + 1]
    return np.array([(uu * win).sum(), (vv * win).sum()]) / win.sum()


@pytest.mark.parametrize("pose", [Pose2D(0.0, 0.0, 0.0), Pose2D(-0.6, 0.1, 0.1), Pose2D(-1.0, -0.2, -0.15)])
def test_texel_homography_on_a_mount_puts_the_dots_on_their_projections(pose: Pose2D) -> None:
    renderer = DotBoardRenderer(VGA, POINTS, RADIUS, look=FLAT)
    renderer.set_mount(MOUNT)
    G = renderer.homography_texture_to_image(pose)
    texels = np.column_stack([renderer.point_texels, np.ones(len(POINTS))])
    p = texels @ G.T
    expected = project_target(POINTS, pose, VGA, field_of_view=False, mount=MOUNT).uv
    assert p[:, :2] / p[:, 2:] == pytest.approx(expected, abs=1e-9)


def test_rendered_dots_of_a_mounted_camera_sit_on_the_projection() -> None:
    renderer = DotBoardRenderer(VGA, POINTS, RADIUS, look=FLAT, supersample=4)
    renderer.set_mount(MOUNT)
    pose = Pose2D(-0.5, 0.05, 0.05)
    img = renderer.render(pose)
    true = project_target(POINTS, pose, VGA, mount=MOUNT)
    assert true.visible.all()
    for uv in true.uv:  # within the projective bias of a small tilted disc
        assert np.linalg.norm(_centroid(img, uv, 12) - uv) < 0.2


def test_sim_settings_mount_is_the_true_mount_in_degrees() -> None:
    assert SimSettings().true_mount == Mount()
    got = SimSettings(mount=(0.25, 0.0, 0.5, 1.0, 15.0, -1.0)).true_mount
    assert got.pitch == pytest.approx(math.radians(15.0)) and got.roll == pytest.approx(math.radians(-1.0))
    with pytest.raises(ConfigError, match=r"\[grabber.sim\] mount"):
        SimSettings(mount=(0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match=r"\[grabber.sim\] mount"):
        SimSettings(mount=(0.0, 0.0, 0.0, 0.0, 120.0, 0.0))
