"""The kinematic control law of Fang et al. 2002, eqs. (25)-(28), in its measurable form (27).

    v_c = k_v (x_i/x_i* - cos(theta) - m_iy* sin(theta))                                   (27)
    w_c = -k_w1 e_o + k_w2 (x_i/x_i* m_iy + sin(theta) - m_iy* cos(theta))^2 sin(t)

with e_o = theta (eq. 19), x_i/x_i* from eq. (28), and t the time since the servo task started. The
brackets are e_tx/x_i* and e_ty/x_i* (eq. 18 divided by x_i*), so (27) equals (25) without any depth.

Stability (Theorem 1): V = |e_t|^2/2 has dV/dt = -k_v e_tx^2/x_i* <= 0 (eq. 34); Barbalat's lemma
and its extension then give e_t, e_o -> 0. The sin(t) excitation is quadratic in e_ty, so the
lateral error decays slowly near the goal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from wmr_hil.errors import ConfigError


@dataclass(frozen=True)
class Fang2002Gains:
    """Positive constant gains k_v, k_w1, k_w2 of eq. (25)."""

    k_v: float = 1.0
    k_w1: float = 2.0
    k_w2: float = 300.0

    def __post_init__(self) -> None:
        for name in ("k_v", "k_w1", "k_w2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite gain, got {value}")


def scaled_translation_error(theta: float, depth_ratio: float, m_iy: float, m_iy_star: float) -> tuple[float, float]:
    """(e_tx/x_i*, e_ty/x_i*) from measurable signals: eq. (18) divided by x_i*, as in eq. (27).

    e_tx/x_i* = x_i/x_i* - cos(theta) - m_iy* sin(theta)
    e_ty/x_i* = x_i/x_i* m_iy + sin(theta) - m_iy* cos(theta)
    """
    c, s = math.cos(theta), math.sin(theta)
    return depth_ratio - c - m_iy_star * s, depth_ratio * m_iy + s - m_iy_star * c


def fang2002_velocity(
    theta: float,
    depth_ratio: float,
    m_iy: float,
    m_iy_star: float,
    t: float,
    gains: Fang2002Gains,
) -> tuple[float, float]:
    """(v_c, w_c) of eq. (27): v_c in units of x_i* per second (m/s for the robot), w_c in rad/s.

    theta: rad (eq. 6, e_o = theta by eq. 19); depth_ratio: x_i/x_i* by eq. (28); m_iy, m_iy_star:
    the chosen point's current and desired normalized y; t: seconds since the servo task started.
    """
    e_tx, e_ty = scaled_translation_error(theta, depth_ratio, m_iy, m_iy_star)
    return fang2002_velocity_from_errors(theta, e_tx, e_ty, t, gains)


def fang2002_velocity_from_errors(
    theta: float, e_tx: float, e_ty: float, t: float, gains: Fang2002Gains
) -> tuple[float, float]:
    """(v_c, w_c) of eq. (27) from its brackets e_tx/x_i*, e_ty/x_i* (``scaled_translation_error``),
    for a caller that has them already: v_c = k_v e_tx, w_c = -k_w1 theta + k_w2 e_ty^2 sin(t)."""
    return gains.k_v * e_tx, -gains.k_w1 * theta + gains.k_w2 * e_ty * e_ty * math.sin(t)
