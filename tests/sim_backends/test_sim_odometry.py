"""The simulated base's encoders count the true motion through the odometry error model."""

from __future__ import annotations

import math

import pytest
from wmr_hil.sim_backends.sim_base import EXACT_ENCODERS, SimBaseSettings

from wmr_hil.kinematics.odometry import OdometryErrorModel
from wmr_hil.kinematics.unicycle import Pose2D


def drive(settings: SimBaseSettings, v: float, w: float, seconds: float = 2.0):
    motion = settings.motion(Pose2D(0.0, 0.0, 0.0))
    motion.set_twist(v, w)
    for _ in range(int(seconds * 500)):
        motion.move(1 / 500)
    return motion


@pytest.mark.parametrize("kind", ["synchro", "differential"])
def test_a_radius_error_lengthens_the_measured_line(kind: str) -> None:
    settings = SimBaseSettings(kinematics=kind, **{**EXACT_ENCODERS, "odometry_radius_error": 0.02})
    motion = drive(settings, 0.4, 0.0)
    assert motion.measured_distance == pytest.approx(1.02 * motion.distance, rel=1e-12)
    # the drive (synchro) or each wheel (differential) counts 2 % more than it turned
    true_a = motion.distance if kind == "synchro" else motion.distance / settings.wheel_radius
    counts = motion.encoder_counts(settings.encoder_counts_per_unit)[0]
    assert counts / settings.encoder_counts_per_unit == pytest.approx(1.02 * true_a, abs=2 / 5000)


def test_a_track_error_shortens_the_measured_turn() -> None:
    settings = SimBaseSettings(kinematics="differential", **{**EXACT_ENCODERS, "odometry_track_error": 0.04})
    motion = drive(settings, 0.0, 0.5)
    assert motion.measured_turned == pytest.approx(motion.turned / 1.04, rel=1e-12)


def test_exact_encoders_count_the_true_positions_bit_for_bit() -> None:
    motion = drive(SimBaseSettings(kinematics="differential", **EXACT_ENCODERS), 0.3, 0.4)
    assert (motion.measured_distance, motion.measured_turned) == (motion.distance, motion.turned)


def test_the_default_is_realistic_and_seeded() -> None:
    default = SimBaseSettings(kinematics="differential")
    assert default.odometry_error() == OdometryErrorModel()
    a, b = drive(default, 0.3, 0.4), drive(default, 0.3, 0.4)
    c = drive(SimBaseSettings(kinematics="differential", odometry_seed=1), 0.3, 0.4)
    assert a.measured_distance == b.measured_distance != c.measured_distance
    # about 1 % long, give or take the slip (5 mm per sqrt(m) per wheel over 0.6 m)
    assert a.measured_distance - a.distance == pytest.approx(0.01 * a.distance, abs=0.01)
    assert a.measured_distance != a.distance


def test_the_error_model_keys_are_bounded() -> None:
    with pytest.raises(ValueError, match="odometry_slip must be in"):
        SimBaseSettings(odometry_slip=1.0)
    with pytest.raises(ValueError, match="odometry_radius_error"):
        SimBaseSettings(odometry_radius_error=math.inf)
