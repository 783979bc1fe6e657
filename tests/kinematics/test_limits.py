"""The one limiter: common-scale saturation and per-axis ramps (wmr_hil/kinematics/limits.py)."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from wmr_hil.kinematics.limits import ramp_axis_with_mean, ramp_twist, saturate_twist, step_toward

finite = st.floats(-50, 50, allow_nan=False)


def test_saturation_keeps_the_curvature():
    assert saturate_twist(2.0, 1.0, 1.0, 2.0) == (1.0, 0.5)  # v bound: k = 0.5
    assert saturate_twist(0.5, 8.0, 1.0, 2.0) == (0.125, 2.0)  # w bound: k = 0.25
    assert saturate_twist(0.5, -1.0, 1.0, 2.0) == (0.5, -1.0)  # inside: unchanged


@given(finite, finite)
def test_saturation_bounds_and_ratio(v, w):
    vs, ws = saturate_twist(v, w, 1.0, 2.0)
    assert abs(vs) <= 1.0 + 1e-12 and abs(ws) <= 2.0 + 1e-12
    assert math.copysign(1, vs) == math.copysign(1, v) or vs == 0
    assert vs * w == pytest.approx(ws * v, abs=1e-9)


def test_saturation_refuses_non_finite():
    with pytest.raises(ValueError):
        saturate_twist(math.nan, 0.0, 1.0, 1.0)


def test_step_toward_and_ramp():
    assert step_toward(0.0, 1.0, 0.25) == 0.25
    assert step_toward(0.0, -1.0, 0.25) == -0.25
    assert step_toward(0.9, 1.0, 0.25) == 1.0
    assert step_toward(0.0, 5.0, math.inf) == 5.0
    assert ramp_twist((0.0, 0.0), (1.0, -1.0), 0.1, 1.0, 4.0) == pytest.approx((0.1, -0.4))


def test_ramp_mean_is_the_integral():
    # Linear at rate 2 from 0 for 0.25 s to reach 0.5, then flat for 0.75 s: area 0.0625 + 0.375.
    end, mean = ramp_axis_with_mean(0.0, 0.5, 2.0, 1.0)
    assert end == 0.5 and mean == pytest.approx(0.4375)
    assert ramp_axis_with_mean(0.0, 0.5, math.inf, 1.0) == (0.5, 0.5)
    end, mean = ramp_axis_with_mean(0.0, 10.0, 2.0, 1.0)  # not reached: the mean of a straight line
    assert end == 2.0 and mean == pytest.approx(1.0)


def test_twists_read_by_field_name():
    assert saturate_twist(2.0, 1.0, 1.0, 2.0).w == 0.5
    assert ramp_twist((0.0, 0.0), (1.0, -1.0), 0.1, 1.0, 4.0).w == pytest.approx(-0.4)
