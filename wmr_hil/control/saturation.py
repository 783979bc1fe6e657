"""Saturating a twist (v, w) without changing its direction in the (v, w) plane."""

from __future__ import annotations

import math


def saturate_twist(v: float, w: float, v_max: float, w_max: float) -> tuple[float, float]:
    """Scale (v, w) by one factor k = min(1, v_max/|v|, w_max/|w|) so |v| <= v_max and |w| <= w_max.

    A common factor keeps the ratio v/w, hence the path's curvature: clipping each separately would
    turn an arc into a different arc. Scaling by k in (0, 1] also keeps the sign of v, so the
    Lyapunov decrease dV/dt = -e_tx v_c of eq. (34) survives saturation.
    """
    if not (math.isfinite(v) and math.isfinite(w)):
        raise ValueError(f"cannot saturate a non-finite twist ({v}, {w})")
    k = 1.0
    if abs(v) > v_max:
        k = v_max / abs(v)
    if abs(w) * k > w_max:
        k = w_max / abs(w)
    return v * k, w * k
