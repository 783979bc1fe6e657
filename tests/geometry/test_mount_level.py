"""The virtual level camera restores planar motion: for a mounted camera the homography between the
taught and a current image has third row [0 0 1] after ``level_view`` and not before; the settings'
degrees, and the renderer's inverse of the level camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmr_hil.config import dump_toml, mount_from_config
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.homography import homography_from_points_dlt
from wmr_hil.geometry.mount import (
    PAPER_MOUNT,
    Mount,
    MountSettings,
    camera_points_from_robot,
    level_m,
    level_view,
)
from wmr_hil.geometry.planar import points_in_current_frame

REALISTIC = Mount(
    forward=0.25, left=0.0, up=0.5, yaw=math.radians(1.0), pitch=math.radians(15.0), roll=math.radians(1.0)
)

#: a wall 2 m ahead of the goal robot, its dots below the camera 0.5 m up (robot frame at the goal)
WALL = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2], [2.0, 0.1, 0.0]])


def _camera_m(points_star: np.ndarray, x: float, y: float, theta: float, mount: Mount) -> np.ndarray:
    """The mounted camera's normalized points of points in the goal robot frame, the robot at (x, y, theta)."""
    p = camera_points_from_robot(points_in_current_frame(points_star, x, y, theta), mount)
    return p / p[:, :1]


@pytest.mark.parametrize("mount", [REALISTIC, Mount(pitch=0.1), Mount(roll=0.05), Mount(yaw=0.05, forward=0.3)])
def test_level_camera_homography_has_third_row_001_and_the_mounted_one_does_not(mount: Mount) -> None:
    m_star = _camera_m(WALL, 0.0, 0.0, 0.0, mount)
    m = _camera_m(WALL, -0.8, 0.25, 0.2, mount)
    raw = homography_from_points_dlt(m, m_star)
    level = homography_from_points_dlt(level_view(range(5), m, mount).m, level_view(range(5), m_star, mount).m)
    assert level[2] == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
    if mount.pitch or mount.roll:  # a yaw alone turns about the vertical: still planar motion
        assert np.abs(raw[2, :2]).max() > 1e-3  # the mount's own view is not planar motion


def test_paper_camera_needs_no_correction() -> None:
    m_star = _camera_m(WALL, 0.0, 0.0, 0.0, PAPER_MOUNT)
    m = _camera_m(WALL, -0.8, 0.25, 0.2, PAPER_MOUNT)
    assert homography_from_points_dlt(m, m_star)[2] == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
    view = level_view([0, 1, 2, 3, 4], m, PAPER_MOUNT)
    assert view.ids == [0, 1, 2, 3, 4] and np.array_equal(view.m, m)


def test_camera_points_from_robot_is_the_inverse_of_the_level_rotation() -> None:
    rng = np.random.default_rng(0)
    p_robot = rng.uniform([1.0, -1.0, -1.0], [3.0, 1.0, 1.0], (6, 3))
    p_cam = camera_points_from_robot(p_robot, REALISTIC)
    # the level camera sits at the optical centre: it sees p_robot - offset
    rel = p_robot - REALISTIC.offset
    assert level_m(p_cam / p_cam[:, :1], REALISTIC) == pytest.approx(rel / rel[:, :1])


def test_a_point_with_no_level_image_point_is_not_seen() -> None:
    mount = Mount(pitch=1.2)
    m = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, -3.0], [1.0, 0.1, 0.1]])
    view = level_view([4, 7, 9], m, mount)
    assert view.ids == [4, 9] and np.isfinite(view.m).all() and view.m.shape == (2, 3)


def test_mount_table_in_degrees_round_trips_through_toml() -> None:
    import tomllib

    table = MountSettings.of(REALISTIC)
    assert table.pitch == pytest.approx(15.0) and table.forward == 0.25
    text = dump_toml({"mount": {k: getattr(table, k) for k in ("forward", "left", "up", "yaw", "pitch", "roll")}})
    back = mount_from_config(tomllib.loads(text))
    fields = ("forward", "left", "up", "yaw", "pitch", "roll")
    assert [getattr(back, k) for k in fields] == pytest.approx([getattr(REALISTIC, k) for k in fields], abs=1e-15)
    assert mount_from_config({}) == PAPER_MOUNT


@pytest.mark.parametrize(
    ("table", "names"),
    [
        ({"pich": 1.0}, "unknown keys ['pich']"),
        ({"pitch": "down"}, "[mount] pitch"),
        ({"pitch": 95.0}, "[mount] pitch"),
        ({"forward": 9.0}, "[mount] forward"),
        ({"roll": True}, "[mount] roll"),
    ],
)
def test_bad_mount_table_names_table_and_key(table: dict, names: str) -> None:
    with pytest.raises(ConfigError, match=names.replace("[", r"\[").replace("]", r"\]")):
        mount_from_config({"mount": table})
