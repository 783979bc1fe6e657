"""Drive kinematics: hand-derived values, round trips (hypothesis) and validation."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from wmr_hil.kinematics.drive import (
    DriveKind,
    DriveKinematics,
    Twist,
    synchro_speeds_from_twist,
    twist_from_synchro_speeds,
    twist_from_wheel_speeds,
    wheel_speeds_from_twist,
)

speeds = st.floats(-5.0, 5.0, allow_nan=False)


def test_differential_hand_values() -> None:
    # r = 0.1 m, b = 0.5 m, v = 1 m/s, w = 2 rad/s: w b/2 = 0.5 m/s, so the right rim runs at 1.5 m/s
    # and the left at 0.5 m/s: 15 rad/s and 5 rad/s.
    wheels = wheel_speeds_from_twist(1.0, 2.0, 0.1, 0.5)
    assert wheels.left == pytest.approx(5.0)
    assert wheels.right == pytest.approx(15.0)


def test_differential_turn_on_the_spot() -> None:
    wheels = wheel_speeds_from_twist(0.0, 1.0, 0.1, 0.4)
    assert wheels.left == pytest.approx(-wheels.right)
    assert wheels.right == pytest.approx(2.0)  # 1 rad/s * 0.2 m / 0.1 m


def test_synchro_is_the_unicycle() -> None:
    s = synchro_speeds_from_twist(0.7, -0.3)
    assert (s.drive_speed, s.steer_rate) == (0.7, -0.3)
    assert twist_from_synchro_speeds(0.7, -0.3) == Twist(0.7, -0.3)


@given(speeds, speeds, st.floats(0.02, 0.5), st.floats(0.1, 2.0))
def test_differential_round_trip(v: float, w: float, r: float, b: float) -> None:
    wheels = wheel_speeds_from_twist(v, w, r, b)
    back = twist_from_wheel_speeds(wheels.left, wheels.right, r, b)
    assert back.v == pytest.approx(v, abs=1e-9)
    assert back.w == pytest.approx(w, abs=1e-9)


@pytest.mark.parametrize("kind", list(DriveKind))
@given(v=speeds, w=speeds)
def test_configured_drive_round_trip(kind: DriveKind, v: float, w: float) -> None:
    kin = DriveKinematics(kind, 0.15, 0.6)
    back = kin.twist_from_axes(*kin.axes_from_twist(v, w))
    assert back.v == pytest.approx(v, abs=1e-9)
    assert back.w == pytest.approx(w, abs=1e-9)


@pytest.mark.parametrize("bad", [0.0, -0.1, math.nan, math.inf])
def test_geometry_must_be_positive_and_finite(bad: float) -> None:
    with pytest.raises(ValueError, match="wheel_radius"):
        DriveKinematics(DriveKind.DIFFERENTIAL, bad, 0.5)
    with pytest.raises(ValueError, match="track_width"):
        DriveKinematics(DriveKind.DIFFERENTIAL, 0.1, bad)


def test_kind_from_config_string() -> None:
    assert DriveKinematics("differential").kind is DriveKind.DIFFERENTIAL  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        DriveKinematics("tricycle")  # type: ignore[arg-type]
