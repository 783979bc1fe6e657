"""The unicycle (kinematic wheel) of Fang et al. 2002, eq. (22): forward speed v_c, turn rate w_c.

In F*: dx/dt = v cos(theta), dy/dt = v sin(theta), dtheta/dt = w.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Pose2D:
    """Planar pose: position (m) and heading theta (rad, counter-clockwise about Z)."""

    x: float
    y: float
    theta: float


def integrate_unicycle_exact(pose: Pose2D, v: float, w: float, dt: float) -> Pose2D:
    """Exact pose after dt seconds at constant (v, w): a circular arc (a straight line when w = 0).

    The arc's chord has length v dt sinc(w dt / 2) and the direction of the mid-arc heading
    theta + w dt / 2. Written this way it is exact for every w, with no r = v/w that would lose digits
    as w -> 0 (r (sin(theta_1) - sin(theta)) cancels to ~eps v/w).
    """
    half = 0.5 * w * dt
    # sin(x)/x, by its series where the quotient would lose digits (error < x^4/120 < 1e-18 there).
    sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    chord = v * dt * sinc
    mid = pose.theta + half
    return Pose2D(pose.x + chord * math.cos(mid), pose.y + chord * math.sin(mid), pose.theta + w * dt)


def integrate_unicycle_rk4(pose: Pose2D, v: float, w: float, dt: float, substeps: int = 1) -> Pose2D:
    """Classical 4th-order Runge-Kutta over dt at constant (v, w), in ``substeps`` equal steps."""
    h = dt / substeps
    x, y, th = pose.x, pose.y, pose.theta
    for _ in range(substeps):
        k1 = (v * math.cos(th), v * math.sin(th))
        t2 = th + 0.5 * h * w
        k2 = (v * math.cos(t2), v * math.sin(t2))
        k4t = th + h * w
        k4 = (v * math.cos(k4t), v * math.sin(k4t))
        # k3 equals k2: the heading rate does not depend on the state.
        x += h / 6.0 * (k1[0] + 4.0 * k2[0] + k4[0])
        y += h / 6.0 * (k1[1] + 4.0 * k2[1] + k4[1])
        th = k4t
    return Pose2D(x, y, th)
