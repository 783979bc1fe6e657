"""Speed and acceleration limits of a twist: the one limiter of the driver, the laws and the simulator.

Modelled on ros2_controllers' ``SpeedLimiter`` (diff_drive_controller): velocity is limited first, then
acceleration against the last output, each axis (linear v, angular w) with its own bounds. The policy,
the same everywhere in the stack:

1. **Velocity: one common scale** (``saturate_twist``). (v, w) is scaled by the largest k in (0, 1] that
   puts |v| <= v_max and |w| <= w_max; on a differential base it is scaled again, by one factor, to
   bring the fastest wheel within its limit (``wmr_hil.drivers.base_driver``). A common factor keeps the
   ratio v/w, hence the curvature of the path: clipping each axis separately would turn an arc into
   another arc, and a law's Lyapunov argument (Fang et al. 2002, eq. (34): dV/dt = -e_tx v_c) survives a
   scale k > 0 but not a clip.
2. **Acceleration: each axis toward its target at its own rate** (``ramp_twist``): v moves by at most
   a_max dt, w by at most alpha_max dt. This is what motor drives do (each wheel's or each axis's ramp)
   and what a law must expect; during a ramp the path bends away from the commanded arc, which is why
   ``polar_fov`` applies this same ramp to itself and predicts with its output.

``inf`` as a bound means "no limit". Pure functions of floats: no clock, no state.
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Twist2D(NamedTuple):
    """A planar twist: v forward (m/s), w counter-clockwise (rad/s)."""

    v: float
    w: float


def saturate_twist(v: float, w: float, v_max: float, w_max: float) -> Twist2D:
    """Scale (v, w) by one factor k = min(1, v_max/|v|, w_max/|w|) so |v| <= v_max and |w| <= w_max.

    A common factor keeps v/w (the path's curvature) and the sign of v. ValueError if not finite.
    """
    if not (math.isfinite(v) and math.isfinite(w)):
        raise ValueError(f"cannot saturate a non-finite twist ({v}, {w})")
    k = 1.0
    if abs(v) > v_max:
        k = v_max / abs(v)
    if abs(w) * k > w_max:
        k = w_max / abs(w)
    return Twist2D(v * k, w * k)


def step_toward(current: float, target: float, max_step: float) -> float:
    """``current`` moved toward ``target`` by at most ``max_step`` (>= 0; inf reaches it at once)."""
    delta = target - current
    if delta > max_step:
        return current + max_step
    if delta < -max_step:
        return current - max_step
    return target


def ramp_twist(
    current: tuple[float, float], target: tuple[float, float], dt: float, a_max: float, alpha_max: float
) -> Twist2D:
    """The twist ``dt`` seconds into the ramp from ``current`` toward ``target``: v by at most
    a_max dt, w by at most alpha_max dt (policy 2 of the module docstring)."""
    return Twist2D(step_toward(current[0], target[0], a_max * dt), step_toward(current[1], target[1], alpha_max * dt))


def ramp_axis_with_mean(current: float, target: float, rate: float, dt: float) -> tuple[float, float]:
    """One axis's ramp over ``dt``: (the value at the end, its mean over the interval).

    The ramp is linear at ``rate`` until it reaches the target at tau_r = |target - current| / rate,
    then flat, so the mean is exact: u = r0 + (r1 - r0) (1 - tau_r / (2 dt)). ``rate`` inf: a step.
    """
    end = step_toward(current, target, rate * dt)
    if dt <= 0.0:
        return end, end
    tau_r = min(abs(target - current) / rate, dt) if math.isfinite(rate) else 0.0
    return end, current + (end - current) * (1.0 - 0.5 * tau_r / dt)
