"""Dead reckoning from wheel feedback: exact arc integration of axis displacements.

Over one feedback period the base moves ds along its heading while turning by dtheta. Assuming
constant curvature over the period (the arc), the pose update is exact::

    x' = x + ds sinc(dtheta/2) cos(theta + dtheta/2)
    y' = y + ds sinc(dtheta/2) sin(theta + dtheta/2)         sinc(u) = sin(u)/u
    theta' = theta + dtheta

This is the chord form of ``integrate_unicycle_exact`` (ds = v dt, dtheta = w dt), well conditioned as
dtheta -> 0 (ros2_controllers' odometry.cpp uses the same two cases).

What a control law is given of this motion is an ``OdometryIncrement``: the distance ds along the path
and the rotation dtheta measured since the law's previous measurement, over dt, with the standard
deviations of the error model. Increments of consecutive intervals add (``increment_sum``).

The error model (``OdometryErrorModel``, after Borenstein & Feng's systematic and non-systematic
odometry errors). A differential base with configured wheel radius r and track b whose true radius is
r / (1 + e_r) and true track b / (1 + e_b) moves its wheel contact points by d_l = ds - dtheta b/2 and
d_r = ds + dtheta b/2 (the TRUE motion); each wheel slips by a zero-mean amount of variance
k^2 |d_i| (k: ``slip``, m per sqrt(m): a random walk in the distance rolled, so the error does not
depend on how finely the motion is sampled); the encoders count the slipped wheel angles and the
odometry maps them back with the configured r and b::

    ds_meas     = (1 + e_r) (d_l' + d_r') / 2
    dtheta_meas = (1 + e_r) (d_r' - d_l') / ((1 + e_b) b) + N(0, k_turn^2 |dtheta|)

(k_turn: ``slip_turn``, the tyres' scrub while turning, rad per sqrt(rad)). So a straight line is
measured as ds (1 + e_r) and a turn on the spot as dtheta (1 + e_r) / (1 + e_b). A synchro drive
measures ds on its drive wheels and dtheta on the turret's own encoder, so it has no track error::

    ds_meas     = (1 + e_r) (ds + N(0, k^2 |ds|))
    dtheta_meas = dtheta + N(0, k_turn^2 |dtheta|)

The standard deviations a measured increment carries (``increment_std``) treat e_r and e_b as
calibration residuals of one standard deviation each: they are what the robot does not know.

Between two camera frames the servo has the base driver's odometry (its integrated pose, stamped,
at the feedback rate), not the frames' own: ``OdometryTrack`` keeps the recent samples and measures
the motion between two capture stamps, the pose at each stamp moved along the arc between the two
samples around it (``arc_between``, the inverse of ``pose_after_arc``).
"""

from __future__ import annotations

import itertools
import math
from bisect import bisect_right
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from wmr_hil.kinematics.drive import DriveKind, DriveKinematics
from wmr_hil.kinematics.unicycle import Pose2D


def _sinc(u: float) -> float:
    if abs(u) < 1e-4:
        return 1.0 - u * u / 6.0  # Taylor series; the next term (u^4/120) is below 1e-18
    return math.sin(u) / u


def pose_after_arc(pose: Pose2D, ds: float, dtheta: float) -> Pose2D:
    """Pose after travelling ds (m) along an arc that turns by dtheta (rad)."""
    half = 0.5 * dtheta
    chord = ds * _sinc(half)
    heading = pose.theta + half
    return Pose2D(pose.x + chord * math.cos(heading), pose.y + chord * math.sin(heading), pose.theta + dtheta)


class OdometryIncrement(NamedTuple):
    """The base's measured motion over one interval, as the encoders saw it.

    ds: distance travelled along the path (m, signed: + forward); dtheta: rotation (rad, counter-
    clockwise); dt: the interval (s). ds_std, dtheta_std: the standard deviations of ds and dtheta from
    the odometry error model (m, rad), its errors taken as independent. The pose change is the arc
    ``pose_after_arc(Pose2D(0, 0, 0), ds, dtheta)`` in the frame of the interval's start (exact for
    constant curvature; a sum of increments is one arc to second order in the curvature's change).
    """

    ds: float
    dtheta: float
    dt: float
    ds_std: float = 0.0
    dtheta_std: float = 0.0


#: No motion over no time: what a sum of increments starts from.
NO_MOTION = OdometryIncrement(0.0, 0.0, 0.0)


def increment_sum(total: OdometryIncrement | None, step: OdometryIncrement | None) -> OdometryIncrement | None:
    """total followed by step: ds, dtheta and dt add, variances add; None (unknown) if either is None.

    None is absorbing on purpose: one interval the encoders did not cover makes the whole sum unknown.
    """
    if total is None or step is None:
        return None
    return OdometryIncrement(
        total.ds + step.ds,
        total.dtheta + step.dtheta,
        total.dt + step.dt,
        math.hypot(total.ds_std, step.ds_std),
        math.hypot(total.dtheta_std, step.dtheta_std),
    )


@dataclass(frozen=True)
class OdometryErrorModel:
    """The wheel odometry's errors (module docstring): radius_error e_r, track_error e_b (relative, the
    configured over the true value minus 1), slip k (m per sqrt(m) of wheel travel), slip_turn k_turn
    (rad per sqrt(rad) turned). Defaults: 1 %, 1 %, 5 mm after 1 m per wheel, 0.01 rad after 1 rad."""

    radius_error: float = 0.01
    track_error: float = 0.01
    slip: float = 0.005
    slip_turn: float = 0.01

    def __post_init__(self) -> None:
        for name in ("radius_error", "track_error"):
            value = getattr(self, name)
            if not (math.isfinite(value) and abs(value) <= MAX_CALIBRATION_ERROR):
                raise ValueError(f"{name} must be within +-{MAX_CALIBRATION_ERROR}, got {value!r}")
        for name in ("slip", "slip_turn"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= MAX_SLIP):
                raise ValueError(f"{name} must be in [0, {MAX_SLIP}], got {value!r}")


#: Bounds of the error model: a calibration 20 % off, or 0.1 m after 1 m rolled, is not odometry.
MAX_CALIBRATION_ERROR = 0.2
MAX_SLIP = 0.1

#: Odometry that is exact: the error model of a perfectly calibrated base on a floor that never slips.
EXACT_ODOMETRY = OdometryErrorModel(0.0, 0.0, 0.0, 0.0)


def _wheel_travel(kinematics: DriveKinematics, ds: float, dtheta: float) -> tuple[float, float]:
    half = 0.5 * dtheta * kinematics.track_width
    return ds - half, ds + half


def measured_arc(
    model: OdometryErrorModel,
    kinematics: DriveKinematics,
    ds: float,
    dtheta: float,
    rng: np.random.Generator | None = None,
) -> tuple[float, float]:
    """(ds, dtheta) as the wheel odometry measures the TRUE arc (ds m, dtheta rad) of one interval.

    The module docstring's model for ``kinematics.kind``; rng draws the slip (None: no slip drawn, the
    systematic errors alone).
    """
    e_r, e_b = model.radius_error, model.track_error

    def slipped(d: float, k: float) -> float:  # d + N(0, k^2 |d|)
        if rng is None or k == 0.0 or d == 0.0:
            return d
        return d + k * math.sqrt(abs(d)) * float(rng.standard_normal())

    scrub = slipped(abs(dtheta), model.slip_turn) - abs(dtheta)  # N(0, k_turn^2 |dtheta|)
    if kinematics.kind is DriveKind.SYNCHRO:
        return (1.0 + e_r) * slipped(ds, model.slip), dtheta + scrub
    d_l, d_r = _wheel_travel(kinematics, ds, dtheta)
    d_l, d_r = slipped(d_l, model.slip), slipped(d_r, model.slip)
    return (1.0 + e_r) * 0.5 * (d_l + d_r), (1.0 + e_r) * (d_r - d_l) / ((1.0 + e_b) * kinematics.track_width) + scrub


def increment_std(
    model: OdometryErrorModel, kinematics: DriveKinematics, ds: float, dtheta: float
) -> tuple[float, float]:
    """(ds_std, dtheta_std) of a measured arc (ds, dtheta): the slip's variance plus the calibration
    residuals e_r, e_b taken as one standard deviation each (module docstring), to first order."""
    k2, turn2 = model.slip**2, model.slip_turn**2 * abs(dtheta)
    if kinematics.kind is DriveKind.SYNCHRO:
        return math.sqrt((model.radius_error * ds) ** 2 + k2 * abs(ds)), math.sqrt(turn2)
    d_l, d_r = _wheel_travel(kinematics, ds, dtheta)
    rolled = abs(d_l) + abs(d_r)
    b = kinematics.track_width
    ds_var = (model.radius_error * ds) ** 2 + 0.25 * k2 * rolled
    dtheta_var = (model.radius_error**2 + model.track_error**2) * dtheta**2 + k2 * rolled / b**2 + turn2
    return math.sqrt(ds_var), math.sqrt(dtheta_var)


def measured_increment(
    model: OdometryErrorModel,
    kinematics: DriveKinematics,
    ds: float,
    dtheta: float,
    dt: float,
    rng: np.random.Generator | None = None,
) -> OdometryIncrement:
    """The ``OdometryIncrement`` the encoders give for the TRUE arc (ds, dtheta) over dt: ``measured_arc``
    with the standard deviations ``increment_std`` computes from the measured arc (what a robot knows)."""
    ds_m, dtheta_m = measured_arc(model, kinematics, ds, dtheta, rng)
    return OdometryIncrement(ds_m, dtheta_m, dt, *increment_std(model, kinematics, ds_m, dtheta_m))


def arc_between(start: Pose2D, end: Pose2D) -> tuple[float, float]:
    """(ds, dtheta) of the arc from ``start`` to ``end``: the inverse of ``pose_after_arc``.

    dtheta is the wrapped heading change; ds the chord's length along the mid heading theta + dtheta/2
    divided by sinc(dtheta/2), signed (negative backwards). A displacement across the mid heading, which
    no arc has, is left out (the base cannot move sideways).
    """
    dtheta = (end.theta - start.theta + math.pi) % (2.0 * math.pi) - math.pi
    heading = start.theta + 0.5 * dtheta
    along = (end.x - start.x) * math.cos(heading) + (end.y - start.y) * math.sin(heading)
    return along / _sinc(0.5 * dtheta), dtheta


class OdometrySample(NamedTuple):
    """One odometry message: its stamp (ns), the base's integrated pose and its measured twist."""

    stamp_ns: int
    pose: Pose2D
    v: float
    w: float


#: ns: two samples farther apart than this leave the motion between them unknown (a lost message
#: stream, a restarted driver); a frame stamped later than the newest sample by more than
#: MAX_ODOMETRY_LEAD_NS is not measured (the odometry is stale); KEEP_ODOMETRY_NS of samples are kept.
MAX_ODOMETRY_GAP_NS = 200_000_000
MAX_ODOMETRY_LEAD_NS = 50_000_000
KEEP_ODOMETRY_NS = 2_000_000_000


class OdometryTrack:
    """The base's recent odometry samples, and the motion they measured between two stamps.

    ``add`` takes samples in stamp order (an older or equal stamp is ignored and counted in
    ``ignored``); ``pose_at`` interpolates along the arc between the samples around a stamp, and
    extrapolates along the newest sample's twist up to ``max_lead_ns`` past it; ``increment`` sums the
    arcs between two stamps through every sample between them, with ``increment_std`` of ``model``
    and ``kinematics`` (what this robot's odometry is believed to do). Unknown motion is None.
    """

    def __init__(
        self,
        model: OdometryErrorModel | None = None,
        kinematics: DriveKinematics | None = None,
        max_gap_ns: int = MAX_ODOMETRY_GAP_NS,
        max_lead_ns: int = MAX_ODOMETRY_LEAD_NS,
        keep_ns: int = KEEP_ODOMETRY_NS,
    ) -> None:
        self.model = model if model is not None else OdometryErrorModel()
        self.kinematics = kinematics if kinematics is not None else DriveKinematics()
        self.max_gap_ns = max_gap_ns
        self.max_lead_ns = max_lead_ns
        self.keep_ns = keep_ns
        self.ignored = 0
        self._samples: deque[OdometrySample] = deque()
        self._stamps: deque[int] = deque()

    @property
    def newest_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def add(self, sample: OdometrySample) -> None:
        if self._stamps and sample.stamp_ns <= self._stamps[-1]:
            self.ignored += 1
            return
        self._samples.append(sample)
        self._stamps.append(sample.stamp_ns)
        while self._stamps[0] < sample.stamp_ns - self.keep_ns:
            self._samples.popleft()
            self._stamps.popleft()

    def clear(self) -> None:
        """Forget every sample (the driver restarted: its pose starts anew)."""
        self._samples.clear()
        self._stamps.clear()

    def _index(self, stamp_ns: int) -> int | None:
        """k with stamp(k) <= stamp_ns < stamp(k + 1) (or k the newest within max_lead_ns), else None."""
        if not self._stamps or stamp_ns < self._stamps[0]:
            return None
        k = bisect_right(self._stamps, stamp_ns) - 1
        if k == len(self._stamps) - 1:
            return k if stamp_ns - self._stamps[k] <= self.max_lead_ns else None
        return k if self._stamps[k + 1] - self._stamps[k] <= self.max_gap_ns else None

    def _pose_from(self, k: int, stamp_ns: int) -> Pose2D:
        a = self._samples[k]
        if stamp_ns == a.stamp_ns:
            return a.pose
        if k == len(self._samples) - 1:  # past the newest: along its twist
            dt = (stamp_ns - a.stamp_ns) * 1e-9
            return pose_after_arc(a.pose, a.v * dt, a.w * dt)
        b = self._samples[k + 1]
        f = (stamp_ns - a.stamp_ns) / (b.stamp_ns - a.stamp_ns)
        ds, dtheta = arc_between(a.pose, b.pose)
        return pose_after_arc(a.pose, f * ds, f * dtheta)

    def pose_at(self, stamp_ns: int) -> Pose2D | None:
        """The odometry's pose at ``stamp_ns`` (class docstring), None where it is not known."""
        k = self._index(stamp_ns)
        return None if k is None else self._pose_from(k, stamp_ns)

    def increment(self, t0_ns: int, t1_ns: int) -> OdometryIncrement | None:
        """The motion from t0_ns to t1_ns (t1 > t0): the arcs between the poses at the two stamps and
        every sample between them, summed; None if any part of the interval is not covered."""
        k0, k1 = self._index(t0_ns), self._index(t1_ns)
        if k0 is None or k1 is None or t1_ns <= t0_ns:
            return None
        if any(self._stamps[k + 1] - self._stamps[k] > self.max_gap_ns for k in range(k0, k1)):
            return None
        poses = [self._pose_from(k0, t0_ns)]
        poses += [self._samples[k].pose for k in range(k0 + 1, k1 + 1)]
        poses.append(self._pose_from(k1, t1_ns))
        ds = dtheta = 0.0
        for a, b in itertools.pairwise(poses):
            step = arc_between(a, b)
            ds, dtheta = ds + step[0], dtheta + step[1]
        std = increment_std(self.model, self.kinematics, ds, dtheta)
        return OdometryIncrement(ds, dtheta, (t1_ns - t0_ns) * 1e-9, *std)


def wrapped_delta(new: int, old: int, bits: int = 32) -> int:
    """Signed difference new - old of two wrapping ``bits``-bit counters (|true delta| < 2^(bits-1))."""
    modulo = 1 << bits
    half = modulo >> 1
    return (new - old + half) % modulo - half


@dataclass(frozen=True)
class OdometryState:
    """Integrated pose and the raw axis positions it was last updated from (None before the first)."""

    pose: Pose2D
    last_a: int | None = None
    last_b: int | None = None


def odometry_update(
    state: OdometryState,
    kinematics: DriveKinematics,
    position_a: int,
    position_b: int,
    scale_a: float,
    scale_b: float,
    bits: int = 32,
) -> OdometryState:
    """Advance the pose by the axes' displacement since the last update (raw wrapping counts x scale).

    The first update only latches the positions. ds, dtheta come from the drive's linear map.
    """
    if state.last_a is None or state.last_b is None:
        return OdometryState(state.pose, position_a, position_b)
    da = wrapped_delta(position_a, state.last_a, bits) * scale_a
    db = wrapped_delta(position_b, state.last_b, bits) * scale_b
    step = kinematics.twist_from_axes(da, db)
    return OdometryState(pose_after_arc(state.pose, step.v, step.w), position_a, position_b)
