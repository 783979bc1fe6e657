"""Dead reckoning from wheel feedback: exact arc integration of axis displacements.

Over one feedback period the base moves ds along its heading while turning by dtheta. Assuming
constant curvature over the period (the arc), the pose update is exact::

    x' = x + ds sinc(dtheta/2) cos(theta + dtheta/2)
    y' = y + ds sinc(dtheta/2) sin(theta + dtheta/2)         sinc(u) = sin(u)/u
    theta' = theta + dtheta

This is the chord form of ``integrate_unicycle_exact`` (ds = v dt, dtheta = w dt), well conditioned as
dtheta -> 0 (ros2_controllers' odometry.cpp uses the same two cases).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from wmr_hil.kinematics.drive import DriveKinematics
from wmr_hil.kinematics.unicycle import Pose2D


def _sinc(u: float) -> float:
    if abs(u) < 1e-4:
        return 1.0 - u * u / 6.0  # Taylor series; the next term (u^4/120) is below 1e-18
    return math.sin(u) / u


def pose_after_arc(pose: Pose2D, ds: float, dtheta: float) -> Pose2D:
    """Pose after travelling ds (m) along an arc that turns by dtheta (rad)."""
    half = 0.5 * dtheta
    chord = ds * _sinc(half)
    heading = pose.theta + half
    return Pose2D(pose.x + chord * math.cos(heading), pose.y + chord * math.sin(heading), pose.theta + dtheta)


def wrapped_delta(new: int, old: int, bits: int = 32) -> int:
    """Signed difference new - old of two wrapping ``bits``-bit counters (|true delta| < 2^(bits-1))."""
    modulo = 1 << bits
    half = modulo >> 1
    return (new - old + half) % modulo - half


@dataclass(frozen=True)
class OdometryState:
    """Integrated pose and the raw axis positions it was last updated from (None before the first)."""

    pose: Pose2D
    last_a: int | None = None
    last_b: int | None = None


def odometry_update(
    state: OdometryState,
    kinematics: DriveKinematics,
    position_a: int,
    position_b: int,
    scale_a: float,
    scale_b: float,
    bits: int = 32,
) -> OdometryState:
    """Advance the pose by the axes' displacement since the last update (raw wrapping counts x scale).

    The first update only latches the positions. ds, dtheta come from the drive's linear map.
    """
    if state.last_a is None or state.last_b is None:
        return OdometryState(state.pose, position_a, position_b)
    da = wrapped_delta(position_a, state.last_a, bits) * scale_a
    db = wrapped_delta(position_b, state.last_b, bits) * scale_b
    step = kinematics.twist_from_axes(da, db)
    return OdometryState(pose_after_arc(state.pose, step.v, step.w), position_a, position_b)
