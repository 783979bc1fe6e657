"""Saturation scales (v, w) by one factor: the direction (curvature) and the sign of v are kept."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wmr_hil.control.saturation import saturate_twist

speed = st.floats(-100.0, 100.0, allow_nan=False)


def test_hand_derived():
    # (2, 1) with v_max = 1, w_max = 2: k = 1/2 -> (1, 0.5). (0.5, 8) with w_max = 2: k = 1/4.
    assert saturate_twist(2.0, 1.0, 1.0, 2.0) == (1.0, 0.5)
    assert saturate_twist(0.5, 8.0, 1.0, 2.0) == (0.125, 2.0)
    assert saturate_twist(0.5, -1.0, 1.0, 2.0) == (0.5, -1.0)  # inside: unchanged
    # Both over: the tighter bound wins. (4, 4): v needs 1/4, w needs 1/2 -> k = 1/4.
    assert saturate_twist(4.0, 4.0, 1.0, 2.0) == (1.0, 1.0)


@settings(derandomize=True, deadline=None, max_examples=500)
@given(speed, speed, st.floats(0.01, 5.0), st.floats(0.01, 5.0))
def test_limits_direction_and_sign(v, w, v_max, w_max):
    vs, ws = saturate_twist(v, w, v_max, w_max)
    assert abs(vs) <= v_max * (1 + 1e-12) and abs(ws) <= w_max * (1 + 1e-12)
    # Same direction: the cross product vanishes and the dot product is positive (or both are zero).
    assert abs(v * ws - w * vs) <= 1e-9 * (1.0 + abs(v * ws) + abs(w * vs))
    assert v * vs + w * ws >= 0.0
    assert math.copysign(1.0, vs) == math.copysign(1.0, v) or vs == 0.0
    if abs(v) <= v_max and abs(w) <= w_max:
        assert (vs, ws) == (v, w)


@pytest.mark.parametrize("v, w", [(math.nan, 0.0), (0.0, math.inf)])
def test_non_finite_twist_raises(v, w):
    with pytest.raises(ValueError, match="non-finite"):
        saturate_twist(v, w, 1.0, 1.0)
