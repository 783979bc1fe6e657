"""The mount's rotation: its sign conventions, and the virtual level camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.mount import Mount, level_m, rotation_robot_from_camera


def test_default_mount_is_the_papers_camera() -> None:
    mount = Mount()
    assert mount.is_paper and mount.is_level
    assert np.allclose(rotation_robot_from_camera(mount), np.eye(3))
    m = np.array([[1.0, 0.1, -0.2], [1.0, -0.3, 0.05]])
    assert np.array_equal(level_m(m, mount), m)


def test_signs_yaw_left_pitch_down_roll_left_side_up() -> None:
    optical_axis = np.array([1.0, 0.0, 0.0])
    assert rotation_robot_from_camera(Mount(yaw=0.1)) @ optical_axis == pytest.approx(
        [math.cos(0.1), math.sin(0.1), 0.0]
    )  # turned left
    assert (rotation_robot_from_camera(Mount(pitch=0.1)) @ optical_axis)[2] < 0.0  # looks down
    camera_left = np.array([0.0, 1.0, 0.0])
    assert (rotation_robot_from_camera(Mount(roll=0.1)) @ camera_left)[2] > 0.0  # left side up


def test_level_camera_sees_a_pitched_cameras_point_where_a_level_camera_would() -> None:
    mount = Mount(pitch=math.radians(15.0), roll=math.radians(1.0), yaw=math.radians(1.0))
    point_robot = np.array([[2.0, 0.3, -0.4], [1.5, -0.2, 0.1]])
    R = rotation_robot_from_camera(mount)
    in_camera = point_robot @ R  # R^T p for each row
    m_camera = in_camera / in_camera[:, :1]
    assert level_m(m_camera, mount) == pytest.approx(point_robot / point_robot[:, :1])


def test_a_ray_behind_the_level_image_plane_is_nan() -> None:
    mount = Mount(pitch=1.2)  # looking steeply down: a ray further down points behind the level camera
    assert np.isnan(level_m(np.array([[1.0, 0.0, -3.0]]), mount)).all()


@pytest.mark.parametrize("bad", [{"pitch": math.nan}, {"roll": 2.0}, {"forward": math.inf}])
def test_bad_mount_is_a_config_error(bad: dict[str, float]) -> None:
    with pytest.raises(ConfigError):
        Mount(**bad)
