"""Odometry: the arc update against the closed-form unicycle, wrapping encoders, both drives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from wmr_hil.kinematics.drive import DriveKind, DriveKinematics
from wmr_hil.kinematics.odometry import (
    EXACT_ODOMETRY,
    NO_MOTION,
    OdometryErrorModel,
    OdometryIncrement,
    OdometrySample,
    OdometryState,
    OdometryTrack,
    arc_between,
    increment_std,
    increment_sum,
    measured_arc,
    measured_increment,
    odometry_update,
    pose_after_arc,
    wrapped_delta,
)
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact


@given(
    st.floats(-2, 2),
    st.floats(-2, 2),
    st.floats(-math.pi, math.pi),
    st.floats(-1, 1),
    st.floats(-3, 3),
    st.floats(0.001, 0.5),
)
def test_arc_matches_the_exact_unicycle(x: float, y: float, th: float, v: float, w: float, dt: float) -> None:
    pose = Pose2D(x, y, th)
    got = pose_after_arc(pose, v * dt, w * dt)
    ref = integrate_unicycle_exact(pose, v, w, dt)
    assert (got.x, got.y, got.theta) == pytest.approx((ref.x, ref.y, ref.theta), abs=1e-12)


def test_quarter_circle_by_hand() -> None:
    # radius 1 m, a quarter turn from the origin heading +x ends at (1, 1) heading +y.
    end = pose_after_arc(Pose2D(0, 0, 0), math.pi / 2, math.pi / 2)
    assert (end.x, end.y, end.theta) == pytest.approx((1.0, 1.0, math.pi / 2))


def test_tiny_turn_is_a_straight_line() -> None:
    end = pose_after_arc(Pose2D(0, 0, 0), 1.0, 1e-12)
    assert end.x == pytest.approx(1.0) and abs(end.y) < 1e-11


def test_wrapped_delta_across_the_int32_edge() -> None:
    assert wrapped_delta(-(2**31) + 5, 2**31 - 5) == 10
    assert wrapped_delta(2**31 - 5, -(2**31) + 5) == -10
    assert wrapped_delta(7, 3) == 4


def test_first_update_only_latches() -> None:
    kin = DriveKinematics(DriveKind.SYNCHRO)
    s = odometry_update(OdometryState(Pose2D(1, 2, 3)), kin, 1000, 2000, 1e-4, 1e-4)
    assert s.pose == Pose2D(1, 2, 3) and (s.last_a, s.last_b) == (1000, 2000)


@pytest.mark.parametrize("kind", list(DriveKind))
def test_circle_from_wheel_counts(kind: DriveKind) -> None:
    """Drive a full circle of radius 0.5 m in 1000 encoder steps: odometry comes back to the start."""
    kin = DriveKinematics(kind, 0.1, 0.5)
    v, w, T = 0.5, 1.0, 2 * math.pi
    a_rate, b_rate = kin.axes_from_twist(v, w)
    scale = 1e-4
    state = OdometryState(Pose2D(0, 0, 0))
    start = 2**31 - 1000  # wrap the counters on the way
    for t in np.linspace(0, T, 1001):
        raw_a = (start + round(a_rate * t / scale) + 2**31) % 2**32 - 2**31
        raw_b = (start + round(b_rate * t / scale) + 2**31) % 2**32 - 2**31
        state = odometry_update(state, kin, raw_a, raw_b, scale, scale)
    assert state.pose.x == pytest.approx(0.0, abs=2e-3)
    assert state.pose.y == pytest.approx(0.0, abs=2e-3)
    assert state.pose.theta == pytest.approx(2 * math.pi, abs=2e-3)


DIFF = DriveKinematics(DriveKind.DIFFERENTIAL, 0.1, 0.5)
SYNC = DriveKinematics(DriveKind.SYNCHRO)


@pytest.mark.parametrize("kin", [DIFF, SYNC])
def test_a_straight_line_with_a_radius_error_is_long_by_it(kin: DriveKinematics) -> None:
    ds, dtheta = measured_arc(OdometryErrorModel(0.02, 0.03, 0.0, 0.0), kin, 1.5, 0.0)
    assert (ds, dtheta) == pytest.approx((1.5 * 1.02, 0.0), abs=1e-15)


def test_a_turn_with_a_track_error_is_short_by_it() -> None:
    # Turning on the spot the wheels roll -+ dtheta b/2; mapped back with the track b (1 + e_b).
    ds, dtheta = measured_arc(OdometryErrorModel(0.0, 0.04, 0.0, 0.0), DIFF, 0.0, 2.0)
    assert (ds, dtheta) == pytest.approx((0.0, 2.0 / 1.04), abs=1e-15)
    # Both at once on an arc: dtheta (1 + e_r) / (1 + e_b), ds (1 + e_r).
    ds, dtheta = measured_arc(OdometryErrorModel(0.01, 0.01, 0.0, 0.0), DIFF, 0.7, 0.3)
    assert (ds, dtheta) == pytest.approx((0.7 * 1.01, 0.3), abs=1e-15)


def test_a_synchro_turret_has_no_track_error() -> None:
    assert measured_arc(OdometryErrorModel(0.0, 0.05, 0.0, 0.0), SYNC, 0.0, 2.0) == (0.0, 2.0)


def test_exact_odometry_measures_the_truth() -> None:
    rng = np.random.default_rng(0)
    for kin in (DIFF, SYNC):
        assert measured_arc(EXACT_ODOMETRY, kin, 0.4, -0.2, rng) == pytest.approx((0.4, -0.2), abs=1e-15)


def test_the_error_model_is_bounded() -> None:
    with pytest.raises(ValueError, match="radius_error"):
        OdometryErrorModel(radius_error=0.5)
    with pytest.raises(ValueError, match="slip"):
        OdometryErrorModel(slip=-0.01)
    with pytest.raises(ValueError, match="track_error"):
        OdometryErrorModel(track_error=math.nan)


def test_slip_is_seeded() -> None:
    model = OdometryErrorModel()
    a = measured_arc(model, DIFF, 0.3, 0.1, np.random.default_rng(7))
    b = measured_arc(model, DIFF, 0.3, 0.1, np.random.default_rng(7))
    c = measured_arc(model, DIFF, 0.3, 0.1, np.random.default_rng(8))
    assert a == b and a != c


@pytest.mark.parametrize(
    ("kin", "ds", "dtheta"), [(DIFF, 1.0, 0.0), (DIFF, 0.0, 1.0), (DIFF, 0.6, 0.8), (SYNC, 0.6, 0.8)]
)
def test_slip_is_a_random_walk_whose_spread_increment_std_gives(kin: DriveKinematics, ds: float, dtheta: float) -> None:
    """One arc, and the same arc in 50 pieces: the same spread, the one increment_std computes (no
    calibration error, so the spread is the slip's alone)."""
    model = OdometryErrorModel(0.0, 0.0, 0.01, 0.02)
    rng = np.random.default_rng(1)
    whole = np.array([measured_arc(model, kin, ds, dtheta, rng) for _ in range(4000)])
    pieces = np.array(
        [np.sum([measured_arc(model, kin, ds / 50, dtheta / 50, rng) for _ in range(50)], axis=0) for _ in range(1000)]
    )
    want = increment_std(model, kin, ds, dtheta)
    for sample, rel in ((whole, 0.05), (pieces, 0.1)):
        assert sample.mean(axis=0) == pytest.approx((ds, dtheta), abs=4 * max(want) / math.sqrt(len(sample)) + 1e-12)
        assert sample.std(axis=0) == pytest.approx(want, rel=rel, abs=1e-12)


def test_increment_std_by_hand() -> None:
    # Straight 1 m, k = 0.01: each wheel rolls 1 m, var(ds) = (k^2 + k^2) / 4, var(dtheta) = 2 k^2 / b^2;
    # plus e_r = 1 % of 1 m on ds.
    model = OdometryErrorModel(0.01, 0.01, 0.01, 0.0)
    ds_std, dtheta_std = increment_std(model, DIFF, 1.0, 0.0)
    assert ds_std == pytest.approx(math.sqrt(1e-4 + 0.5e-4))
    assert dtheta_std == pytest.approx(math.sqrt(2e-4) / 0.5)


def test_measured_increment_carries_the_model_std() -> None:
    inc = measured_increment(OdometryErrorModel(), DIFF, 0.01, 0.002, 1 / 30, np.random.default_rng(0))
    assert inc.dt == 1 / 30
    assert (inc.ds_std, inc.dtheta_std) == increment_std(OdometryErrorModel(), DIFF, inc.ds, inc.dtheta)


def test_increments_add_and_none_is_unknown() -> None:
    a = OdometryIncrement(0.1, 0.02, 0.5, 0.003, 0.004)
    b = OdometryIncrement(-0.05, 0.01, 0.25, 0.004, 0.003)
    total = increment_sum(a, b)
    assert total == pytest.approx((0.05, 0.03, 0.75, 0.005, 0.005))
    assert increment_sum(NO_MOTION, a) == a
    assert increment_sum(None, a) is None and increment_sum(a, None) is None


@given(st.floats(-2, 2), st.floats(-2, 2), st.floats(-3, 3), st.floats(-1, 1), st.floats(-3, 3))
def test_arc_between_inverts_pose_after_arc(x: float, y: float, th: float, ds: float, dtheta: float) -> None:
    start = Pose2D(x, y, th)
    got = arc_between(start, pose_after_arc(start, ds, dtheta))
    assert got == pytest.approx((ds, dtheta), abs=1e-9)


MS = 1_000_000


def recorded_track(v: float, w: float, period_ms: int = 10, n: int = 100, t0_ms: int = 1000) -> OdometryTrack:
    """What a driver publishes for a base driving at (v, w): its integrated pose every period_ms."""
    track = OdometryTrack(kinematics=DIFF)
    pose = Pose2D(0.5, -0.2, 0.3)
    for k in range(n):
        track.add(OdometrySample((t0_ms + k * period_ms) * MS, pose, v, w))
        pose = pose_after_arc(pose, v * period_ms / 1000, w * period_ms / 1000)
    return track


@pytest.mark.parametrize(("v", "w"), [(0.3, 0.5), (-0.2, 0.0), (0.0, -1.0)])
def test_the_motion_between_two_capture_stamps_of_a_constant_arc(v: float, w: float) -> None:
    # Frames at 30 Hz, off the samples' 10 ms grid: the arc is exact, whatever the stamps.
    track = recorded_track(v, w)
    t0, t1 = 1003 * MS + 333_333, 1036 * MS + 666_667
    inc = track.increment(t0, t1)
    assert inc is not None
    dt = (t1 - t0) * 1e-9
    assert (inc.ds, inc.dtheta, inc.dt) == pytest.approx((v * dt, w * dt, dt), abs=1e-12)
    assert (inc.ds_std, inc.dtheta_std) == increment_std(track.model, DIFF, inc.ds, inc.dtheta)


def test_a_changing_twist_is_summed_sample_by_sample() -> None:
    track = OdometryTrack()
    pose, arcs = Pose2D(0.0, 0.0, 0.0), [(0.01, 0.0), (0.012, 0.02), (-0.004, 0.05), (0.0, -0.03)]
    track.add(OdometrySample(0, pose, 0.0, 0.0))
    for k, (ds, dtheta) in enumerate(arcs, start=1):
        pose = pose_after_arc(pose, ds, dtheta)
        track.add(OdometrySample(k * 10 * MS, pose, 0.0, 0.0))
    inc = track.increment(0, 40 * MS)
    assert inc is not None
    assert (inc.ds, inc.dtheta) == pytest.approx((sum(a[0] for a in arcs), sum(a[1] for a in arcs)), abs=1e-12)
    half = track.increment(5 * MS, 25 * MS)  # half of the first arc, the second, half of the third
    assert half is not None and half.ds == pytest.approx(0.005 + 0.012 - 0.002, abs=1e-12)


def test_stale_missing_or_gapped_odometry_is_none() -> None:
    track = recorded_track(0.3, 0.2, n=10)  # samples at 1000..1090 ms
    assert track.increment(990 * MS, 1020 * MS) is None  # before the first sample
    assert track.increment(1050 * MS, 1050 * MS) is None  # no interval
    lead = track.increment(1080 * MS, 1130 * MS)  # 40 ms past the newest: along its twist
    assert lead is not None and lead.ds == pytest.approx(0.3 * 0.05, abs=1e-12)
    assert track.increment(1080 * MS, 1141 * MS) is None  # 51 ms past it: stale
    track.add(OdometrySample(1300 * MS, Pose2D(0.0, 0.0, 0.0), 0.0, 0.0))  # 210 ms without a sample
    assert track.increment(1080 * MS, 1295 * MS) is None
    assert track.increment(1070 * MS, 1300 * MS) is None
    assert track.increment(1010 * MS, 1040 * MS) is not None
    assert OdometryTrack().increment(0, MS) is None


def test_old_samples_are_ignored_and_forgotten() -> None:
    track = recorded_track(0.3, 0.0, n=300)  # 3 s of samples: the first second is forgotten
    assert track.increment(1000 * MS, 1100 * MS) is None
    assert track.increment(3500 * MS, 3600 * MS) is not None
    newest = track.newest_ns
    track.add(OdometrySample(newest - MS, Pose2D(9.0, 9.0, 0.0), 0.0, 0.0))
    assert track.ignored == 1 and track.newest_ns == newest
    track.clear()
    assert track.increment(3500 * MS, 3600 * MS) is None
