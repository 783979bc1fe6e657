"""The servo hands the law the measured motion since the law's previous measurement."""

from __future__ import annotations

import numpy as np
import pytest

from tests.geometry.scenes import Scene
from wmr_hil.control.law import ServoMeasurement
from wmr_hil.control.visual_servo import ServoConfig, ServoMode, VisualServo
from wmr_hil.kinematics.odometry import OdometryIncrement

POINTS = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]])
WALL = np.array([1.0, 0.0, 0.0])


class RecordingLaw:
    """A law that drives nowhere and keeps every measurement it was given."""

    name = "recording"
    converged = False

    def __init__(self) -> None:
        self.seen: list[ServoMeasurement] = []

    def reset(self) -> None:
        self.seen = []

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
        self.seen.append(meas)
        return 0.0, 0.0


def servo_and_law() -> tuple[VisualServo, RecordingLaw, np.ndarray]:
    law = RecordingLaw()
    star = Scene(WALL, 2.0, POINTS, 0.0, 0.0, 0.0)
    servo = VisualServo([0, 1, 2, 3], star.m_star, ServoConfig(), law=law)
    return servo, law, Scene(WALL, 2.0, POINTS, -0.6, 0.1, 0.05).m


def test_default_is_none_for_every_existing_caller() -> None:
    servo, law, m = servo_and_law()
    servo.update([0, 1, 2, 3], m, 0.0)
    servo.update([0, 1, 2, 3], m, 0.1)
    assert [s.odometry for s in law.seen] == [None, None]


def test_the_law_gets_each_interval_and_the_first_has_none() -> None:
    servo, law, m = servo_and_law()
    step = OdometryIncrement(0.01, -0.002, 0.033, 0.0002, 0.0001)
    servo.update([0, 1, 2, 3], m, 0.0, step)  # the first: no previous measurement to move from
    servo.update([0, 1, 2, 3], m, 0.033, step)
    assert law.seen[0].odometry is None
    assert law.seen[1].odometry == step


def test_steps_the_law_does_not_see_add_up() -> None:
    servo, law, m = servo_and_law()
    a = OdometryIncrement(0.01, 0.002, 0.03, 0.0003, 0.0004)
    servo.update([0, 1, 2, 3], m, 0.0, a)
    lost = servo.update([0, 1], m[:2], 0.03, a)  # 2 points: LOST, the law is not called
    assert lost.mode is ServoMode.LOST
    servo.update([0, 1, 2, 3], m, 0.06, a)
    got = law.seen[-1].odometry
    assert got is not None
    assert (got.ds, got.dtheta, got.dt) == pytest.approx((0.02, 0.004, 0.06))
    assert (got.ds_std, got.dtheta_std) == pytest.approx((0.0003 * 2**0.5, 0.0004 * 2**0.5))


def test_one_missing_interval_makes_the_next_measurement_unknown() -> None:
    servo, law, m = servo_and_law()
    a = OdometryIncrement(0.01, 0.0, 0.03)
    servo.update([0, 1, 2, 3], m, 0.0, a)
    servo.update([0, 1], m[:2], 0.03, None)  # not seen by the law, and not measured
    servo.update([0, 1, 2, 3], m, 0.06, a)
    servo.update([0, 1, 2, 3], m, 0.09, a)
    assert [s.odometry for s in law.seen] == [None, None, a]


def test_start_forgets_the_motion_of_the_previous_task() -> None:
    servo, law, m = servo_and_law()
    a = OdometryIncrement(0.01, 0.0, 0.03)
    servo.update([0, 1, 2, 3], m, 0.0, a)
    servo.update([0, 1, 2, 3], m, 0.03, a)
    servo.start(1.0)
    servo.update([0, 1, 2, 3], m, 1.0, a)
    assert law.seen[-1].odometry is None
