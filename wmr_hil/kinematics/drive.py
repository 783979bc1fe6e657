"""Drive kinematics: the unicycle twist (v, w) of Fang et al. 2002, eq. (22), to a base's two axes and back.

Synchro drive (Cybermotion K2A): every wheel is driven at one speed and steered at one rate, and the
turret turns with the steering, so the base realises the unicycle directly::

    drive_speed = v            (m/s)
    steer_rate  = w            (rad/s)

Differential drive, wheel radius r, track width b (distance between the wheel contact points)::

    phi_dot_r = (v + w b / 2) / r        v = r (phi_dot_r + phi_dot_l) / 2
    phi_dot_l = (v - w b / 2) / r        w = r (phi_dot_r - phi_dot_l) / b

Both maps are linear, so they take displacements (m, rad) as well as rates. A drive's two axes are
called ``a`` and ``b``: (drive, steer) or (left, right).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum


class DriveKind(StrEnum):
    SYNCHRO = "synchro"
    DIFFERENTIAL = "differential"


@dataclass(frozen=True)
class Twist:
    """Planar body twist: forward speed v (m/s), turn rate w (rad/s, counter-clockwise)."""

    v: float
    w: float


@dataclass(frozen=True)
class WheelSpeeds:
    """Differential drive wheel angular speeds (rad/s); positive drives the robot forward."""

    left: float
    right: float


def wheel_speeds_from_twist(v: float, w: float, wheel_radius: float, track_width: float) -> WheelSpeeds:
    """Differential drive: phi_dot_{r,l} = (v +- w b/2) / r."""
    half = 0.5 * w * track_width
    return WheelSpeeds((v - half) / wheel_radius, (v + half) / wheel_radius)


def twist_from_wheel_speeds(left: float, right: float, wheel_radius: float, track_width: float) -> Twist:
    """Differential drive: v = r (phi_dot_r + phi_dot_l)/2, w = r (phi_dot_r - phi_dot_l)/b."""
    return Twist(0.5 * wheel_radius * (right + left), wheel_radius * (right - left) / track_width)


@dataclass(frozen=True)
class SynchroSpeeds:
    """Synchro drive axis rates: drive speed (m/s) and steer rate (rad/s)."""

    drive_speed: float
    steer_rate: float


def synchro_speeds_from_twist(v: float, w: float) -> SynchroSpeeds:
    """Synchro drive realises the unicycle directly: drive_speed = v, steer_rate = w."""
    return SynchroSpeeds(v, w)


def twist_from_synchro_speeds(drive_speed: float, steer_rate: float) -> Twist:
    """Synchro drive: v = drive_speed, w = steer_rate."""
    return Twist(drive_speed, steer_rate)


@dataclass(frozen=True)
class DriveKinematics:
    """The configured drive: kind, and for a differential drive the wheel radius and track width (m)."""

    kind: DriveKind = DriveKind.SYNCHRO
    wheel_radius: float = 0.1
    track_width: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", DriveKind(self.kind))
        for name in ("wheel_radius", "track_width"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite length, got {value!r}")

    def axes_from_twist(self, v: float, w: float) -> tuple[float, float]:
        """(a, b): (drive m/s, steer rad/s) or (left, right) wheel rad/s."""
        if self.kind is DriveKind.SYNCHRO:
            s = synchro_speeds_from_twist(v, w)
            return s.drive_speed, s.steer_rate
        d = wheel_speeds_from_twist(v, w, self.wheel_radius, self.track_width)
        return d.left, d.right

    def twist_from_axes(self, a: float, b: float) -> Twist:
        """Inverse of ``axes_from_twist``; also maps axis displacements to (ds, dtheta)."""
        if self.kind is DriveKind.SYNCHRO:
            return twist_from_synchro_speeds(a, b)
        return twist_from_wheel_speeds(a, b, self.wheel_radius, self.track_width)
