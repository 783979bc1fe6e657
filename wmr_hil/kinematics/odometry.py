"""Dead reckoning from wheel feedback: exact arc integration of axis displacements.

Over one feedback period the base moves ds along its heading while turning by dtheta. Assuming
constant curvature over the period (the arc), the pose update is exact::

    x' = x + ds sinc(dtheta/2) cos(theta + dtheta/2)
    y' = y + ds sinc(dtheta/2) sin(theta + dtheta/2)         sinc(u) = sin(u)/u
    theta' = theta + dtheta

This is the chord form of ``integrate_unicycle_exact`` (ds = v dt, dtheta = w dt), well conditioned as
dtheta -> 0 (ros2_controllers' odometry.cpp uses the same two cases).

What a control law is given of this motion is an ``OdometryIncrement``: the distance ds along the path
and the rotation dtheta measured since the law's previous measurement, over dt, with the standard
deviations of the error model. Increments of consecutive intervals add (``increment_sum``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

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


class OdometryIncrement(NamedTuple):
    """The base's measured motion over one interval, as the encoders saw it.

    ds: distance travelled along the path (m, signed: + forward); dtheta: rotation (rad, counter-
    clockwise); dt: the interval (s). ds_std, dtheta_std: the standard deviations of ds and dtheta from
    the odometry error model (m, rad), its errors taken as independent. The pose change is the arc
    ``pose_after_arc(Pose2D(0, 0, 0), ds, dtheta)`` in the frame of the interval's start (exact for
    constant curvature; a sum of increments is one arc to second order in the curvature's change).
    """

    ds: float
    dtheta: float
    dt: float
    ds_std: float = 0.0
    dtheta_std: float = 0.0


#: No motion over no time: what a sum of increments starts from.
NO_MOTION = OdometryIncrement(0.0, 0.0, 0.0)


def increment_sum(total: OdometryIncrement | None, step: OdometryIncrement | None) -> OdometryIncrement | None:
    """total followed by step: ds, dtheta and dt add, variances add; None (unknown) if either is None.

    None is absorbing on purpose: one interval the encoders did not cover makes the whole sum unknown.
    """
    if total is None or step is None:
        return None
    return OdometryIncrement(
        total.ds + step.ds,
        total.dtheta + step.dtheta,
        total.dt + step.dt,
        math.hypot(total.ds_std, step.ds_std),
        math.hypot(total.dtheta_std, step.dtheta_std),
    )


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
