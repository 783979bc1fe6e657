"""The camera as mounted on the robot: where its optical centre sits and how it is turned.

Fang et al. 2002 put the optical centre on the wheel-axis midpoint with the optical axis along the
heading and parallel to the floor. A real camera sits ahead of the axle, higher up, pitched down a few
degrees and a degree off in yaw and roll. This module holds that mount and the one rotation that undoes
its orientation: a *virtual level camera* at the same optical centre whose axes are the robot's (X
forward, Y left, Z up, the paper's frame). Normalized points rotated into it obey the planar-motion
homography of eqs. (12)-(17) again (third row [0 0 1]); what remains of the mount is the optical
centre's offset from the rotation centre, which the pose and the laws account for (docs/mount.md).

Robot frame: origin at the wheel-axis midpoint (the unicycle's rotation centre), X forward, Y left, Z up,
at the height of the unmounted camera of the paper (so ``up`` = 0 is today's camera height).

Angles, each by the right-hand rule about the robot's axes, applied as R = Rz(yaw) Ry(pitch) Rx(roll):
- yaw about Z (up): positive turns the optical axis to the left;
- pitch about Y (left): positive turns the optical axis *down* (towards the floor);
- roll about X (forward): positive lifts the image's left side.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError


@dataclass(frozen=True)
class Mount:
    """The camera's optical centre in the robot frame (m) and its orientation (rad); zero is the paper's.

    forward, left, up: the optical centre relative to the wheel-axis midpoint (see the module docstring);
    yaw, pitch, roll: the camera's orientation, R_robot_from_camera = Rz(yaw) Ry(pitch) Rx(roll).
    """

    forward: float = 0.0
    left: float = 0.0
    up: float = 0.0
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0

    def __post_init__(self) -> None:
        values = (self.forward, self.left, self.up, self.yaw, self.pitch, self.roll)
        if not all(math.isfinite(v) for v in values):
            raise ConfigError(f"[mount] values must be finite, got {self}")
        for name in ("yaw", "pitch", "roll"):
            if abs(getattr(self, name)) >= math.pi / 2:
                raise ConfigError(f"[mount] {name} must be within +-pi/2 rad, got {getattr(self, name)}")

    @property
    def is_level(self) -> bool:
        """True when the camera looks along the heading, parallel to the floor (no rotation to undo)."""
        return self.yaw == 0.0 and self.pitch == 0.0 and self.roll == 0.0

    @property
    def is_paper(self) -> bool:
        """True for the paper's camera: level and on the wheel-axis midpoint."""
        return self.is_level and self.forward == 0.0 and self.left == 0.0 and self.up == 0.0

    @property
    def offset(self) -> NDArray[np.float64]:
        """The optical centre in the robot frame, [forward, left, up] (m)."""
        return np.array([self.forward, self.left, self.up])


#: The paper's camera: on the wheel-axis midpoint, looking along the heading, level.
PAPER_MOUNT = Mount()


@dataclass(frozen=True)
class MountSettings:
    """[mount]: the camera's mount as the config file gives it, the fields are the table's keys.

    forward, left, up: m, the optical centre from the wheel-axis midpoint (robot frame, module
    docstring); yaw, pitch, roll: deg, signs as in the module docstring (pitch > 0 looks down). The
    defaults are the paper's camera: today's behaviour.
    """

    forward: float = 0.0
    left: float = 0.0
    up: float = 0.0
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0

    def __post_init__(self) -> None:
        for name in ("forward", "left", "up"):
            if not abs(getattr(self, name)) <= 5.0:
                raise ConfigError(f"[mount] {name} must be within +-5 m of the axle, got {getattr(self, name)}")
        for name in ("yaw", "pitch", "roll"):
            if not abs(getattr(self, name)) < 90.0:
                raise ConfigError(f"[mount] {name} must be within +-90 deg, got {getattr(self, name)}")

    @property
    def mount(self) -> Mount:
        """The mount with its angles in radians."""
        return Mount(
            self.forward, self.left, self.up,
            math.radians(self.yaw), math.radians(self.pitch), math.radians(self.roll),
        )  # fmt: skip

    @classmethod
    def of(cls, mount: Mount) -> MountSettings:
        """The [mount] table's values (degrees) of ``mount``."""
        return cls(
            mount.forward, mount.left, mount.up,
            math.degrees(mount.yaw), math.degrees(mount.pitch), math.degrees(mount.roll),
        )  # fmt: skip


def rotation_robot_from_camera(mount: Mount) -> NDArray[np.float64]:
    """R_robot_from_camera = Rz(yaw) Ry(pitch) Rx(roll), both frames in the paper's axes (X fwd, Y left, Z up).

    A direction d_c in the camera's paper frame is R @ d_c in the robot frame.
    """
    cy, sy = math.cos(mount.yaw), math.sin(mount.yaw)
    cp, sp = math.cos(mount.pitch), math.sin(mount.pitch)
    cr, sr = math.cos(mount.roll), math.sin(mount.roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def level_m(m: ArrayLike, mount: Mount) -> NDArray[np.float64]:
    """Normalized points m = [1, y/x, z/x] (N, 3) of the mounted camera, seen by the virtual level camera.

    The virtual camera shares the optical centre and has the robot's axes, so its ray is R m and its
    normalized point is R m / (R m)_x. A ray at or behind the level camera's image plane ((R m)_x <= 0)
    comes back as a NaN row for the caller to drop: it has no level-camera image point.
    """
    m = np.asarray(m, dtype=float).reshape(-1, 3)
    if mount.is_level:
        return m.copy()
    rays = m @ rotation_robot_from_camera(mount).T
    x = rays[:, :1]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(x > 1e-9, rays / x, np.nan)
    return out


class LevelView(NamedTuple):
    """The points of one image as the virtual level camera sees them: ids and m (N, 3)."""

    ids: list[int]
    m: NDArray[np.float64]


def level_view(ids: Sequence[int], m: ArrayLike, mount: Mount) -> LevelView:
    """``level_m`` of one image's points, dropping those with no level-camera image point (not seen).

    This is the one conversion every consumer of normalized points makes (the servo, the composed
    robot, replay, the simulator, for the measured and the taught image alike); for a level mount it
    returns ``ids`` and ``m`` themselves, so the paper's camera is bit for bit as before.
    """
    if mount.is_level:
        return LevelView(list(ids), np.asarray(m, dtype=float).reshape(-1, 3))
    level = level_m(m, mount)
    seen = np.isfinite(level).all(axis=1)
    if seen.all():
        return LevelView(list(ids), level)
    return LevelView([int(i) for i, s in zip(ids, seen, strict=True) if s], level[seen])


def camera_points_from_robot(points_robot: ArrayLike, mount: Mount) -> NDArray[np.float64]:
    """Points (N, 3) in the robot frame, in the mounted camera's paper frame: R^T (p - offset).

    What the simulator and the renderers use to see the scene from the mounted pose; the inverse of
    ``level_m`` for the rotation (tested).
    """
    p = np.asarray(points_robot, dtype=float).reshape(-1, 3)
    if mount.is_paper:
        return p.copy()
    return (p - mount.offset) @ rotation_robot_from_camera(mount)


def mount_table(mount: Mount) -> dict[str, float]:
    """The [mount] table of ``mount`` (its keys, angles in degrees): what a process config holds."""
    settings = MountSettings.of(mount)
    return {name: getattr(settings, name) for name in ("forward", "left", "up", "yaw", "pitch", "roll")}
