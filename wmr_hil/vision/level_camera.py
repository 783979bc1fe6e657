"""The mounted camera's pixels as the [mount]'s virtual level camera sees them, and back.

Dot identification, tracking and outlier rejection fit the planar-motion homography of Fang et al.
2002 (eqs. (10)-(17): H's third row [0, 0, 1]). That holds for the virtual level camera of the mount
(docs/mount.md, eq. (M3): same optical centre, the robot's axes) and not for a pitched or rolled
camera itself, whose homography is the planar one conjugated by the mount's rotation (M2). So they
fit in the level camera's normalized points and measure in the real image's pixels: a tolerance in
pixels (``tol_px``, ``threshold_px``) is still one in the image the dots are found in.

    m_l = R m / (R m)_x                     level_m_from_pixels   (M3, R = R_robot_from_camera)
    m   = R^T m_l / (R^T m_l)_x             camera_m_from_level   (M11, M3 inverted)

A level mount (yaw, pitch and roll zero, whatever its offset) is its own level camera: every function
here then returns what ``m_from_pixels`` / ``pixels_from_m`` return, the same floats as before the
mount existed. A camera only offset from the axle still moves in planar motion (it turns about a
vertical axis and translates in a horizontal plane), so the model holds for it unchanged.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.geometry.camera import Intrinsics, m_from_pixels, pixels_from_m
from wmr_hil.geometry.mount import Mount, level_m, rotation_robot_from_camera


def level_m_from_pixels(uv: ArrayLike, intrinsics: Intrinsics, mount: Mount) -> NDArray[np.float64]:
    """Pixels (N, 2) of the mounted camera -> the level camera's normalized points m_l (N, 3), eq. (4)
    then (M3). A ray with no level image point ((R m)_x <= 0) is a NaN row (``geometry.mount.level_m``)."""
    m = m_from_pixels(uv, intrinsics)
    return m if mount.is_level else level_m(m, mount)


def camera_m_from_level(m_level: ArrayLike, mount: Mount) -> NDArray[np.float64]:
    """The level camera's normalized points m_l (N, 3) -> the mounted camera's m = [1, y/x, z/x]:
    R^T m_l / (R^T m_l)_x, eq. (M11), the inverse of (M3). A NaN row where the ray is at or behind
    the mounted camera's image plane ((R^T m_l)_x <= 0: it cannot be in the image); a level mount
    returns m_l."""
    m_level = np.asarray(m_level, dtype=float).reshape(-1, 3)
    if mount.is_level:
        return m_level
    rays = m_level @ rotation_robot_from_camera(mount)  # rows R^T m_l
    x = rays[:, :1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(x > 1e-9, rays / x, np.nan)


def pixels_from_level_m(m_level: ArrayLike, intrinsics: Intrinsics, mount: Mount) -> NDArray[np.float64]:
    """Pixels (N, 2) in the mounted camera of level-camera points m_l (N, 3): the inverse of
    ``level_m_from_pixels`` (NaN where the ray cannot be in the mounted camera's image)."""
    if mount.is_level:
        return pixels_from_m(m_level, intrinsics)
    m = camera_m_from_level(m_level, mount)
    uv = np.full((m.shape[0], 2), np.nan)
    seen = np.isfinite(m).all(axis=1)
    if seen.any():
        uv[seen] = pixels_from_m(m[seen], intrinsics)
    return uv


def undistorted_pixels_from_level_m(m_level: ArrayLike, K: NDArray[np.float64], mount: Mount) -> NDArray[np.float64]:
    """Pixels (N, 2) of an ideal (distortion-free) mounted camera K for level-camera points m_l (N, 3):
    where outlier rejection measures its transfer errors (OpenCV's normalized x = -m_y, y = -m_z,
    ``geometry.frames``); NaN where the ray cannot be in the image."""
    m = camera_m_from_level(m_level, mount)
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.stack([-m[:, 1] / m[:, 0], -m[:, 2] / m[:, 0]], axis=1)
    return xy @ K[:2, :2].T + K[:2, 2]
