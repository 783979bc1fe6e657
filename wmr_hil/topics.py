"""Every Zenoh key expression of the stack, and nowhere else: ``wmr/<robot>/<part>/...``."""

from __future__ import annotations

import re

from wmr_hil.errors import ConfigError

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def _checked(name: str, what: str) -> str:
    if not _NAME.match(name):
        raise ConfigError(f"{what} {name!r} must be letters, digits, '_' or '-' (it becomes a key expression chunk)")
    return name


def root(robot: str) -> str:
    return f"wmr/{_checked(robot, 'robot name')}"


def tracks(robot: str, camera: str = "cam0") -> str:
    """PointTracks from the camera process."""
    return f"{root(robot)}/camera/{_checked(camera, 'camera name')}/tracks"


def image(robot: str, camera: str = "cam0") -> str:
    """ImageMsg frames; published only while somebody subscribes (recording)."""
    return f"{root(robot)}/camera/{_checked(camera, 'camera name')}/image"


def preview(robot: str, camera: str = "cam0") -> str:
    """ImageMsg frames at most [grabber] preview_rate a second, while somebody subscribes (a live view):
    every frame is the recorder's (``image``), a few a second are a watcher's."""
    return f"{root(robot)}/camera/{_checked(camera, 'camera name')}/preview"


def cmd_vel(robot: str) -> str:
    """VelocityCommand from the servo to the motor driver."""
    return f"{root(robot)}/servo/cmd_vel"


def servo_state(robot: str) -> str:
    return f"{root(robot)}/servo/state"


def odometry(robot: str) -> str:
    """Odometry from the motor driver's feedback frames."""
    return f"{root(robot)}/base/odom"


def base_status(robot: str) -> str:
    """Health of the motor driver, including the wheel command it last sent."""
    return f"{root(robot)}/base/status"


def true_pose(robot: str) -> str:
    """TruePose of the simulated base, for the simulated camera."""
    return f"{root(robot)}/sim/true_pose"


def health(robot: str, process: str) -> str:
    return f"{root(robot)}/health/{_checked(process, 'process name')}"


def health_all(robot: str) -> str:
    return f"{root(robot)}/health/*"


def alive(robot: str, process: str) -> str:
    """Liveliness token of a process."""
    return f"{root(robot)}/alive/{_checked(process, 'process name')}"


def alive_all(robot: str) -> str:
    return f"{root(robot)}/alive/*"


def can_bus(robot: str, channel: str) -> str:
    """CAN frames carried over Zenoh by the ``zenoh`` python-can interface."""
    return f"{root(robot)}/can/{_checked(channel, 'CAN channel')}"


def can_all(robot: str) -> str:
    """Every CAN channel carried over Zenoh (``wmr-hil record --topics can``)."""
    return f"{root(robot)}/can/*"


def control(robot: str, request: str) -> str:
    """A station's request to the robot ("stop", "mode"): the access control lets only commanders put here."""
    return f"{root(robot)}/control/{_checked(request, 'control request')}"


def control_all(robot: str) -> str:
    return f"{root(robot)}/control/**"


def everything(robot: str) -> str:
    return f"{root(robot)}/**"
