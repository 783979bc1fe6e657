"""The log-polar field-of-view regulator ``polar_fov``: its coordinates, modes and settings.

Beyond Fang et al. 2002: the same measurable signals (theta, the depth ratio x_i/x_i* of eq. 28, the
image points), a different law. It works in log-polar coordinates about the target point O_i
(``log_polar_state``: s = ln(r/r*), eps, the bearing delta = atan(m_iy)), keeps every point inside a
bearing box (the field of view), and switches between APPROACH, REPOSITION, SURVEY and ALIGN
(``PolarFovLaw``), limiting its own twist as the motor driver does (``wmr_hil.kinematics.limits``) so
that its filters (``polar_state_filter``) predict with what the robot does.

docs/regulator.md states the law, its modes, the Lyapunov argument and what the actuator does to it,
every setting with its bound, and the measured results; read it first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import NamedTuple

import numpy as np

from wmr_hil.control.law import ServoMeasurement
from wmr_hil.control.polar_state_filter import FittedEps, TwistFilter, TwistFilterSettings
from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.depth_ratio import depth_ratio_from_homography
from wmr_hil.kinematics.limits import ramp_twist, saturate_twist
from wmr_hil.kinematics.odometry import OdometryIncrement


class PolarFovMode(StrEnum):
    APPROACH = "approach"
    REPOSITION = "reposition"
    SURVEY = "survey"
    ALIGN = "align"


@dataclass(frozen=True)
class PolarFovGains:
    """Gains and bounds of the log-polar field-of-view law.

    k_u: m/s per unit of log-polar error (rate 2 k_u/x_i* on V); k_delta: 1/s, bearing loop;
    fov_y_min, fov_y_max: the normalized m_y range every image point must keep (image bounds less the
    margin; see ``normalized_y_bounds``); fov_cushion: rad kept between delta_ref and that range for the
    tracking error; z_align, z_resume: log-polar error at which ALIGN starts and is abandoned;
    z_min: the least REPOSITION speed's error scale; align_gate: rad of bearing error at which v_c is zero;
    z_latch: below this |(s, eps)| APPROACH holds its spiral's bearing instead of recomputing it from
    the noisy, ill-conditioned -eps/s; v_limit, w_limit: m/s and rad/s, the law saturates its own twist
    (``saturate_twist``) so that the twist its filter predicts with is the one the robot gets: keep them
    at or below the servo's controller.v_max and w_max.
    survey_z: APPROACH stops below this |(s, eps)| to survey (unless the estimate is already within
    survey_std); survey_std: standard error of the survey's mean eps and s at which it ends, after at
    least survey_views views and at most survey_max s; leg_gain: k_u's factor on the last leg after a
    survey.
    reposition_reach: m, REPOSITION backs out at most this far past the larger of r* and the range at
    the task's first view (``_reposition_band``); reposition_depth: the fraction of r* by which it may
    drive in closer than r*. Between the two it zig-zags (``_reposition_leg``), each leg along the box
    edge that shrinks |eps|, until the line to the goal fits: the range stays in
    [(1 - reposition_depth) r*, max(r_start, r*) + reposition_reach], so the law never drives away
    past its start by more than the reach (the servo's envelope allows 0.15 d*, the sweep's runaway
    line is 0.5 m).
    done_position: m, the law stops (``converged``) only while its estimate plus done_sigmas standard
    errors puts the robot within this of the goal (``_surely_at_goal``); done_sigmas: that margin.
    fit_steps: Gauss-Newton steps of each view's planar fit (``planar_view``), whose eps the filters
    measure in place of theta's; 0: eps from theta only. fit_noise_floor: the least normalized point
    noise the fit's standard deviation assumes (its residuals say the rest; noise-free they say 0).
    """

    k_u: float = 2.5
    k_delta: float = 5.0
    fov_y_min: float = -0.5
    fov_y_max: float = 0.5
    fov_cushion: float = 0.04
    z_align: float = 0.0015  # 3 mm at r* 2 m: at 0.0025 ALIGN stopped the last leg 3-5 mm short
    z_resume: float = 0.005
    z_min: float = 0.2
    align_gate: float = 0.15
    z_latch: float = 0.05
    v_limit: float = 1.0
    w_limit: float = 2.0
    a_limit: float = 1.0
    alpha_limit: float = 4.0
    done_angle: float = 0.005
    done_hold: float = 0.5
    settle_time: float = 0.3
    still_w: float = 0.05
    side_hysteresis: float = 0.01
    survey_z: float = 0.04  # 8 cm at r* 2 m: a shorter last leg after the survey (0.05: 90/88, 0.03: 91/83 of 100)
    survey_std: float = 0.002
    survey_max: float = 3.5
    survey_views: int = 30
    leg_gain: float = 2.0
    reposition_reach: float = 0.1
    reposition_depth: float = 0.2
    done_position: float = 0.008
    done_sigmas: float = 2.0
    fit_steps: int = 3
    fit_noise_floor: float = 1e-4

    def __post_init__(self) -> None:
        for name in (
            "k_u", "k_delta", "z_align", "z_resume", "z_min", "align_gate", "z_latch", "v_limit", "w_limit",
            "done_angle", "still_w", "side_hysteresis", "survey_z", "survey_std", "leg_gain", "reposition_reach",
            "done_position", "done_sigmas",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value}")
        for name in ("a_limit", "alpha_limit"):  # inf: no ramp (an ideal actuator)
            value = getattr(self, name)
            if not value > 0:
                raise ConfigError(f"{name} must be > 0 (inf for none), got {value}")
        if not 0 <= self.fit_steps <= 20:
            raise ConfigError(f"fit_steps must be within [0, 20], got {self.fit_steps}")
        if not (math.isfinite(self.fit_noise_floor) and self.fit_noise_floor > 0):
            raise ConfigError(f"fit_noise_floor must be a positive finite number, got {self.fit_noise_floor}")
        if self.survey_views < 3:
            raise ConfigError(f"survey_views must be at least 3, got {self.survey_views}")
        for name in ("done_hold", "settle_time", "survey_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be >= 0, got {value}")
        if not (math.isfinite(self.fov_cushion) and self.fov_cushion >= 0):
            raise ConfigError(f"fov_cushion must be >= 0, got {self.fov_cushion}")
        if not (math.isfinite(self.fov_y_min + self.fov_y_max) and self.fov_y_min < 0 < self.fov_y_max):
            raise ConfigError(f"need fov_y_min < 0 < fov_y_max, got {self.fov_y_min}, {self.fov_y_max}")
        if not (math.isfinite(self.reposition_depth) and 0.0 < self.reposition_depth <= 0.5):
            raise ConfigError(f"reposition_depth must be within (0, 0.5], got {self.reposition_depth}")
        if self.z_resume <= self.z_align:
            raise ConfigError("z_resume must exceed z_align (hysteresis)")


@dataclass(frozen=True)
class FieldOfViewMargin:
    """fov_margin: pixels kept between the target and the left and right image borders, from which
    the scenario or the servo computes fov_y_min, fov_y_max (``normalized_y_bounds``) when they are
    not given."""

    fov_margin: float = 20.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fov_margin) and self.fov_margin >= 0):
            raise ConfigError(f"fov_margin must be >= 0 pixels, got {self.fov_margin}")


def normalized_y_bounds(camera: Intrinsics, margin: float) -> tuple[float, float]:
    """(m_y min, m_y max) of a point ``margin`` pixels inside the image's left and right borders.

    Paper m_y = -x_cv (``frames``), and u = fx x_cv + cx for a point on the horizon row (skew and
    distortion ignored), so m_y = (cx - u)/fx with u in [-0.5 + margin, width - 0.5 - margin].
    """
    u_lo, u_hi = -0.5 + margin, camera.width - 0.5 - margin
    if u_hi <= camera.cx or u_lo >= camera.cx:
        raise ConfigError(f"fov_margin {margin} px leaves no image around the principal point")
    return (camera.cx - u_hi) / camera.fx, (camera.cx - u_lo) / camera.fx


@dataclass(frozen=True)
class LogPolarState:
    """The law's coordinates for one image: s, eps, delta, delta* (rad) and the bearing box (rad)."""

    s: float
    eps: float
    delta: float
    delta_star: float
    rho: float
    delta_lo: float
    delta_hi: float

    @property
    def z(self) -> float:
        """|(s, eps)|, the log-polar position error (about |p|/r* near the goal)."""
        return math.hypot(self.s, self.eps)

    @property
    def lyapunov(self) -> float:
        """V = (s^2 + eps^2)/2."""
        return 0.5 * (self.s * self.s + self.eps * self.eps)


def log_polar_state(
    theta: float,
    depth_ratio: float,
    m_y: np.ndarray,
    m_y_star: np.ndarray,
    point: int,
    gains: PolarFovGains,
) -> LogPolarState:
    """s, eps, delta and the bearing box for O_i = row ``point`` (docs/regulator.md's formulas).

    theta: rad (decomposition); depth_ratio: x_i/x_i* (eq. 28); m_y, m_y_star: (N,) current and desired
    normalized y of the visible points. The box is the range of delta that keeps every point's bearing
    atan(m_jy) inside [atan(fov_y_min), atan(fov_y_max)], given the offsets between the points now and
    at the goal.
    """
    if not (math.isfinite(depth_ratio) and depth_ratio > 0):
        raise ValueError(f"depth ratio must be positive, got {depth_ratio}")
    bearings = np.arctan(np.asarray(m_y, dtype=float))
    bearings_star = np.arctan(np.asarray(m_y_star, dtype=float))
    delta = float(bearings[point])
    delta_star = float(bearings_star[point])
    rho = depth_ratio * math.sqrt(1.0 + float(m_y[point]) ** 2)
    s = math.log(rho / math.sqrt(1.0 + float(m_y_star[point]) ** 2))
    eps = (theta + delta - delta_star + math.pi) % (2.0 * math.pi) - math.pi
    # Offsets between the points' bearings grow as the robot closes in, so the box is the one seen now
    # intersected with the one at the goal (from m*): an APPROACH spiral then fits all the way in.
    offsets = np.concatenate([bearings - delta, bearings_star - delta_star])
    delta_lo = math.atan(gains.fov_y_min) - float(offsets.min())
    delta_hi = math.atan(gains.fov_y_max) - float(offsets.max())
    return LogPolarState(s, eps, delta, delta_star, rho, delta_lo, delta_hi)


def central_point(m_y_star: np.ndarray, gains: PolarFovGains) -> int:
    """Row of the taught point whose bearing box at the goal (``log_polar_state`` at m = m*) holds
    bearing 0 with the most room, min(-delta_lo, delta_hi): the pole about which the line to the goal
    can fit from most starts."""
    bearings = np.arctan(np.asarray(m_y_star, dtype=float))
    lo = math.atan(gains.fov_y_min) - (bearings.min() - bearings)
    hi = math.atan(gains.fov_y_max) - (bearings.max() - bearings)
    return int(np.argmax(np.minimum(-lo, hi)))


class PlanarView(NamedTuple):
    """One view's planar pose in F* fitted to its points (``planar_view``): x, y in units of d*, theta
    (rad); cov: their 3 x 3 covariance per unit variance of a normalized point coordinate; rss: the
    residuals' sum of squares; dof: 2 N - 3."""

    x: float
    y: float
    theta: float
    cov: np.ndarray
    rss: float
    dof: int


def planar_view(
    m: np.ndarray,
    m_star: np.ndarray,
    n_star: tuple[float, float, float],
    theta0: float,
    scale: float = 1.0,
    steps: int = 3,
) -> PlanarView | None:
    """The robot's pose (x, y, theta) in F* from one view: the least-squares fit of the points of ``m``
    to the taught points placed on the plane n*, P_j = m*_j / (n*^T m*_j) (units of d*), moved by the
    planar motion only (3 unknowns; eq. B1-B2 of ``geometry.pose_bound``: m_j = [1, b_j/a_j, z_j/a_j]).

    The homography estimates 6 or more parameters from the same points and decomposes them; on a
    tilted target its theta scattered 3 times the Cramer-Rao bound that this fit attains (docs/
    regulator.md R4). scale: lambda_hat, the focal-length error the law learns: the points' m_y, m_z
    (now and at the goal) are taken times it and n* mapped to match. Starts at theta0 with the
    translation that fits it best (linear in x, y), then ``steps`` Gauss-Newton steps (3 reach 1e-9 rad
    from the decomposition's theta). None where the fit is degenerate (fewer than 3 points, a point
    behind either camera). Plain floats: numpy's small-array calls cost ten times as much at 4 points.
    """
    n = len(m)
    if n < 3:
        return None
    nx, ny, nz = n_star[0], n_star[1] / scale, n_star[2] / scale
    X, Y, Z, my, mz = [], [], [], [], []
    for j in range(n):
        ry, rz = scale * float(m_star[j][1]), scale * float(m_star[j][2])
        depth = nx + ny * ry + nz * rz
        if not depth > 0.0:
            return None
        X.append(1.0 / depth)
        Y.append(ry / depth)
        Z.append(rz / depth)
        my.append(scale * float(m[j][1]))
        mz.append(scale * float(m[j][2]))
    th = theta0
    c, s = math.cos(th), math.sin(th)
    # m_y a = b is linear in (x, y) for a given theta: x (-m_y c - s) + y (c - m_y s) = -(m_y (c X + s Y) + s X - c Y).
    a11 = a12 = a22 = r1 = r2 = 0.0
    for j in range(n):
        p, q = -my[j] * c - s, c - my[j] * s
        rhs = -(my[j] * (c * X[j] + s * Y[j]) + s * X[j] - c * Y[j])
        a11, a12, a22, r1, r2 = a11 + p * p, a12 + p * q, a22 + q * q, r1 + p * rhs, r2 + q * rhs
    det = a11 * a22 - a12 * a12
    if not abs(det) > 1e-300:
        return None
    x, y = (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det
    cov = (math.nan,) * 7
    rss = math.nan
    for _ in range(max(steps, 1)):
        c, s = math.cos(th), math.sin(th)
        # J^T J and J^T r of the residuals m_y - b/a, m_z - z/a (d/dp of b/a, z/a as in pose_bound, B2)
        j00 = j01 = j02 = j11 = j12 = j22 = e0 = e1 = e2 = rss = 0.0
        for k in range(n):
            dx, dy = X[k] - x, Y[k] - y
            a = c * dx + s * dy
            if not a > 0.0:
                return None
            u, w = (-s * dx + c * dy) / a, Z[k] / a
            g0, g1, g2 = (s + u * c) / a, (u * s - c) / a, -1.0 - u * u
            h0, h1, h2 = w * c / a, w * s / a, -w * u
            ru, rw = my[k] - u, mz[k] - w
            j00 += g0 * g0 + h0 * h0
            j01 += g0 * g1 + h0 * h1
            j02 += g0 * g2 + h0 * h2
            j11 += g1 * g1 + h1 * h1
            j12 += g1 * g2 + h1 * h2
            j22 += g2 * g2 + h2 * h2
            e0 += g0 * ru + h0 * rw
            e1 += g1 * ru + h1 * rw
            e2 += g2 * ru + h2 * rw
            rss += ru * ru + rw * rw
        # the inverse by cofactors (symmetric 3 x 3)
        c00, c01, c02 = j11 * j22 - j12 * j12, j02 * j12 - j01 * j22, j01 * j12 - j02 * j11
        det = j00 * c00 + j01 * c01 + j02 * c02
        if not abs(det) > 1e-300:
            return None
        c11, c12, c22 = j00 * j22 - j02 * j02, j01 * j02 - j00 * j12, j00 * j11 - j01 * j01
        cov = (c00, c01, c02, c11, c12, c22, det)
        x += (c00 * e0 + c01 * e1 + c02 * e2) / det
        y += (c01 * e0 + c11 * e1 + c12 * e2) / det
        th += (c02 * e0 + c12 * e1 + c22 * e2) / det
    c00, c01, c02, c11, c12, c22, det = cov
    return PlanarView(x, y, th, np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]) / det, rss, 2 * n - 3)


def _pole_azimuth(
    fit: PlanarView, m_star_row: np.ndarray, n_star: tuple[float, float, float], scale: float
) -> tuple[float, np.ndarray]:
    """(eps, d eps / d(x, y, theta)): the fitted position's azimuth about the pole O_i (taught at
    ``m_star_row``, placed on the plane n*), less the goal's: atan2(Y_i - y, X_i - x) - atan2(Y_i, X_i)."""
    ry, rz = scale * float(m_star_row[1]), scale * float(m_star_row[2])
    depth = n_star[0] + n_star[1] / scale * ry + n_star[2] / scale * rz
    px, py = 1.0 / depth, ry / depth
    dx, dy = px - fit.x, py - fit.y
    r2 = dx * dx + dy * dy
    eps = math.atan2(dy, dx) - math.atan2(py, px)
    return (eps + math.pi) % (2.0 * math.pi) - math.pi, np.array([dy / r2, -dx / r2, 0.0])


def _braked(gain: float, error: float, decel: float) -> float:
    """gain * error, capped at sqrt(decel |error|): a speed from which braking at decel/2 covers the error.

    The linear law alone asks for a deceleration gain * |speed|, which the ramp may not give; above
    |error| = decel / gain^2 the square-root profile takes over (the two meet there).
    """
    linear = gain * abs(error)
    return math.copysign(linear if math.isinf(decel) else min(linear, math.sqrt(decel * abs(error))), error)


#: rad: APPROACH re-aims its line below z_latch while the line's standard deviation is below this.
LATCH_LINE_STD = 0.03

#: m/s^2, REPOSITION's braking profile sqrt(decel way) when the law has no ramp of its own (a_limit inf).
REPOSITION_DECEL = 1.0

#: Grid points of ``PolarFovLaw._drive_in_way``'s search for where a leg driving in lets the line fit.
DRIVE_IN_STEPS = 40

#: s, the longest gap between two images over which the law lets its twist change at its rates.
MAX_RATE_DT = 0.1

#: Normalized image units (0.05: ~3 deg) a taught point may move and still be found as the law's pole
#: (the online tilt correction levels the taught points once more: control/online_level.py); at most
#: half the nearest two taught points' spacing, so a point that left the view is never mistaken.
POLE_MOVE_MAX = 0.05


def _line_bearing(st: LogPolarState) -> float:
    """Bearing whose straight log-polar line passes through the origin: tan(delta) = -eps/s."""
    if st.s == 0.0:
        return math.copysign(0.5 * math.pi, -st.eps)
    return math.atan(-st.eps / st.s)


class PolarFovLaw:
    """The log-polar field-of-view regulator (docs/regulator.md); keeps its mode and filter between calls."""

    name = "polar_fov"

    def __init__(
        self, gains: PolarFovGains = PolarFovGains(), filter_settings: TwistFilterSettings | None = None
    ) -> None:
        self.gains = gains
        self.filter = TwistFilter(filter_settings or TwistFilterSettings())
        self.reset()

    def reset(self) -> None:
        self.mode = PolarFovMode.REPOSITION
        self.last_state: LogPolarState | None = None
        self._line = 0.0
        self._side = 0  # REPOSITION's box edge: +1 the upper, -1 the lower, 0 not chosen yet
        self._leg = 0  # REPOSITION's direction: +1 in (forward), -1 out (backing), 0 not chosen yet
        self._s_start: float | None = None  # s at the task's first view: the band's outer edge
        self._pole_star: np.ndarray | None = None  # m* of the law's pole O_i (``_pole``)
        self._pole_moves = 0.0  # how far its m* may move and still be the pole (``_pole``)
        self._twist = (0.0, 0.0)  # the last twist sent (the robot starts at rest)
        self._t: float | None = None
        self._done_since: float | None = None
        self._still_since: float | None = None
        self._settled = False
        self._survey_since: float | None = None
        self._surveyed = False
        self._goal_checked = False  # ALIGN has looked at the goal since it last stood there
        self.converged = False
        self._eps_view: FittedEps | None = None  # this view's fitted eps (``_fitted_eps``)
        self._fit_rss, self._fit_dof = 0.0, 0
        self.filter.reset()

    @property
    def estimate_std(self) -> float | None:
        """The standard deviation of the law's goal estimate, |(sigma_eps, sigma_s)| of its filters
        (units of r*, about d*: the envelope's ``ControlLaw.estimate_std``); None before its first view."""
        if self.last_state is None:
            return None
        return math.hypot(self.filter.eps_std, self.filter.s.y_std)

    def filtered(
        self, st: LogPolarState, theta: float, t: float, odometry: OdometryIncrement | None = None
    ) -> LogPolarState:
        """``st`` with s from the filter, every bearing b mapped to atan(lambda_hat tan(b)) (the focal
        error the filter learns) and eps = theta_hat + delta - delta* (``polar_state_filter``); delta, the
        precise image bearing, and rho are otherwise used raw."""
        _, s_hat, eps_hat = self.filter.step(t, theta, st.s, st.delta, st.rho, st.delta_star, odometry, self._eps_view)
        k = self.filter.scale
        delta, delta_star, lo, hi = (
            math.atan(k * math.tan(b)) for b in (st.delta, st.delta_star, st.delta_lo, st.delta_hi)
        )
        return replace(st, s=s_hat, eps=eps_hat, delta=delta, delta_star=delta_star, delta_lo=lo, delta_hi=hi)

    def _stand_and_look(self, t: float) -> bool:
        """One step of a survey (the robot stands turned to delta*): True once it has ended and its
        means have replaced the filters' eps and s (``TwistFilter.end_survey``)."""
        g = self.gains
        if self._survey_since is None:
            self._survey_since = t
            self.filter.begin_survey()
            return False
        precise = max(self.filter.survey_errors()) <= g.survey_std and self.filter.survey_views >= g.survey_views
        if not precise and t - self._survey_since < g.survey_max:
            return False
        self.filter.end_survey()
        self._survey_since = None
        return True

    def _look_at_goal(self, t: float) -> bool:
        """One step of ALIGN's look at the goal (standing, turned to delta*): True when its estimate is
        surely off by more than z_resume (plan again), else it keeps looking and sets ``_goal_checked``
        while the goal is surely within done_position (``_surely_at_goal``).

        The look is a sequential test, not a fixed number of views: the views standing at the goal are
        combined with what the filters carried there from the survey and the last leg
        (``TwistFilter.survey_estimate``), so the survey's views still count, and it ends only when one
        of the two is sure by done_sigmas standard errors. The law's stop is therefore a statement about
        its estimate's standard error, not its running mean."""
        g = self.gains
        if self._survey_since is None:
            self._survey_since = t
            self.filter.begin_survey(prior=True)
        views, est = self.filter.survey_estimate(with_prior=False), self.filter.survey_estimate()
        if views is None or est is None or self.filter.survey_views < g.survey_views:
            self._goal_checked = False
            return False
        # Leaving costs a manoeuvre: only the views at the goal may decide it, not what the last leg
        # carried there (its prediction errors are what the look is for).
        if math.hypot(views.eps, views.s) - g.done_sigmas * max(views.eps_se, views.s_se) > g.z_resume:
            self.filter.end_survey(with_prior=False)
            self._survey_since = None
            return True
        self._goal_checked = self._surely_at_goal(math.hypot(est.eps, est.s), max(est.eps_se, est.s_se))
        return False

    def _surely_at_goal(self, z: float, se: float) -> bool:
        """(z + done_sigmas se) r*_hat <= done_position, r*_hat = 1/(kappa_hat cos delta*) the range
        to O_i at the goal (z is about |p|/r*)."""
        st, g = self.last_state, self.gains
        cos_star = math.cos(st.delta_star) if st is not None else 1.0
        return (z + g.done_sigmas * se) / (self.filter.kappa * cos_star) <= g.done_position

    def _line_std(self, st: LogPolarState) -> float:
        """rad, the standard deviation of the line's bearing atan(-eps/s) from the filters' eps and s:
        |(s sigma_eps, eps sigma_s)| / z^2."""
        z2 = st.s * st.s + st.eps * st.eps
        if z2 == 0.0:
            return math.inf
        return math.hypot(st.s * self.filter.eps_std, st.eps * self.filter.s.y_std) / z2

    def _precise(self) -> bool:
        return max(self.filter.eps_std, self.filter.s.y_std) <= self.gains.survey_std

    def _next_mode(self, st: LogPolarState, gradient: float, lo: float, hi: float, t: float) -> PolarFovMode:
        g, mode = self.gains, self.mode
        turned = abs(st.delta - st.delta_star) <= 0.1 * g.align_gate
        if mode is PolarFovMode.SURVEY:
            # Standing short of the goal, where a view is about as good as at the goal, until the
            # estimate of (s, eps) is precise enough to aim the last leg (or survey_max has passed).
            if self._survey_since is None and not (self._settled and turned):
                return mode
            if not self._stand_and_look(t):
                return mode
            self._surveyed = True
            mode = PolarFovMode.REPOSITION  # plan the last leg from the surveyed estimate
        elif (
            mode is PolarFovMode.APPROACH
            and not self._surveyed
            and g.z_align <= st.z < g.survey_z
            and not self._precise()
        ):
            self._survey_since = None
            return PolarFovMode.SURVEY
        if mode is PolarFovMode.ALIGN:
            # Decide only once turned: eps is best measured at delta = delta* (any focal error left
            # biases it in proportion to delta - delta*, see ``polar_state_filter``), and once the robot has
            # stood still for settle_time: while it turns, theta_hat runs ahead or behind by w times
            # the error of the filter's actuator lag, which would show as a change of eps. Then look
            # as in SURVEY: the last leg's prediction errors are in the estimate until the views at
            # the goal replace it.
            if not (turned and self._settled):
                self._survey_since = None
                self.filter.cancel_survey()
                return PolarFovMode.ALIGN
            if not self._look_at_goal(t):
                return PolarFovMode.ALIGN
            self._surveyed = self._goal_checked = False
            mode = PolarFovMode.REPOSITION
        elif st.z < g.z_align and (mode is PolarFovMode.APPROACH or self._settled):
            # Not on the way out of REPOSITION's turns: eps is least trustworthy there (see above).
            return PolarFovMode.ALIGN
        if mode is PolarFovMode.APPROACH:
            if st.z > g.z_latch or self._line_std(st) < LATCH_LINE_STD:
                # Far out, or the estimate precise enough, the line is well conditioned: follow it as
                # it moves. Latched on a precise estimate (noise-free, 2 cm off) the ramps carried the
                # robot off the line it had when it entered, and it cycled about the goal 1 cm off.
                line = _line_bearing(st)
                if lo - 0.1 <= line <= hi + 0.1:
                    self._line = line
                    return mode
                return PolarFovMode.REPOSITION
            if abs(gradient) >= 0.5 * st.z:
                return mode
            if st.z <= g.z_resume:
                # Beside the goal by less than ALIGN's look would leave for: look instead of a manoeuvre
                # (it stood in APPROACH 5 mm off, turning to and fro, 5 deg off in heading, for 6 s).
                return PolarFovMode.ALIGN
            # The latched spiral no longer leads in (it passes beside the goal): plan again.
            mode = PolarFovMode.REPOSITION
        line = _line_bearing(st)
        enter = min(0.02, 0.5 * (hi - lo))  # rad: enter well inside the box
        if lo + enter <= line <= hi - enter:
            self._line = line
            return PolarFovMode.APPROACH
        return PolarFovMode.REPOSITION

    def command(self, st: LogPolarState, t: float = 0.0) -> tuple[float, float]:
        """(v_c, w_c) for the coordinates ``st``, advancing the mode."""
        g = self.gains
        lo, hi = st.delta_lo + g.fov_cushion, st.delta_hi - g.fov_cushion
        if lo > hi:  # target wider than the box: aim at its middle
            lo = hi = 0.5 * (lo + hi)
        gradient = st.s * math.cos(st.delta) - st.eps * math.sin(st.delta)
        if self._s_start is None:
            self._s_start = st.s
        previous = self.mode
        self.mode = self._next_mode(st, gradient, lo, hi, t)
        if self.mode is PolarFovMode.REPOSITION:
            entering = previous is not PolarFovMode.REPOSITION or self._leg == 0
            leg = self._reposition_leg(st, lo, hi, entering)
            if leg < 0:
                self._side = self._reposition_side(st, lo, hi, entering or self._leg > 0)
            else:  # driving in, the edge along which |eps| shrinks is the other one: d eps / d(-s) = tan delta
                self._side = -1 if st.eps > 0 else 1
            self._leg = leg
        v = 0.0
        if self.mode is PolarFovMode.ALIGN:
            delta_ref = st.delta_star
        elif self.mode is PolarFovMode.SURVEY:
            # Stand facing as at the goal: there a view's eps does not depend on the focal error.
            delta_ref = st.delta_star
        else:
            if self.mode is PolarFovMode.APPROACH:
                # After a survey the line is aimed from a precise estimate: the last leg may go faster.
                k_u = g.k_u * (g.leg_gain if self._surveyed else 1.0)
                delta_ref, u = min(max(self._line, lo), hi), k_u * gradient
            else:
                delta_ref, u = (hi if self._side > 0 else lo), self._leg * g.k_u * max(st.z, g.z_min)
            v = st.rho * u * max(0.0, 1.0 - abs(st.delta - delta_ref) / g.align_gate)
            if self.mode is PolarFovMode.APPROACH:
                # Brake in time for the goal: r* z is about the way left (r* = rho e^-s / kappa_hat).
                way = st.z * st.rho * math.exp(-st.s) / self.filter.kappa
                if math.isfinite(g.a_limit):
                    v = math.copysign(min(abs(v), math.sqrt(g.a_limit * way)), v)
            else:
                # Brake in time for where the line will fit, not after it: backing out at full speed,
                # the ramp carried the robot 0.1-0.2 m past it and the reversal cost 2-3 s; and for the
                # band's edge, where the leg turns. Without a ramp as well (a_limit inf: at
                # REPOSITION_DECEL): the servo's envelope projects where the robot would stop at the
                # base's deceleration, and a leg at full speed up to the band's edge tripped it.
                s_lo, s_hi = self._reposition_band(st)
                r = st.rho / self.filter.kappa
                if self._leg < 0:
                    way = min(self._reposition_way(st, lo, hi), max(s_hi - st.s, 0.0) * r)
                else:
                    way = min(self._drive_in_way(st, lo, hi, delta_ref), max(st.s - s_lo, 0.0) * r)
                decel = g.a_limit if math.isfinite(g.a_limit) else REPOSITION_DECEL
                v = math.copysign(min(abs(v), math.sqrt(decel * way)), v)
        self.last_state = st
        return v, _braked(g.k_delta, st.delta - delta_ref, g.alpha_limit)

    def _reposition_side(self, st: LogPolarState, lo: float, hi: float, entering: bool) -> int:
        """REPOSITION's box edge, +1 the upper, -1 the lower: the one along which backing out turns the
        line to the goal, atan(-eps/s), into the box ``_next_mode`` enters from.

        Backing out at bearing delta moves (-eps, s) along (tan delta, 1), so -eps/s tends to tan(delta):
        with 0 inside the entry range the edge that shrinks |eps| makes the line fit (chosen on entering
        and changed only when eps is clearly on the other side: a small |eps| flips sign with noise); a
        box that excludes 0 (a narrow camera, O_i at the target's edge) needs the line on the box's side,
        so the edge is the one the line must turn toward. Shrinking |eps| there backed away forever.
        """
        enter = min(0.02, 0.5 * (hi - lo))
        if lo + enter > 0.0 or hi - enter < 0.0:
            line = _line_bearing(st)
            if line > hi - enter:
                return -1
            if line < lo + enter:
                return 1
            return self._side or (1 if lo + enter > 0.0 else -1)
        if entering or self._side == 0 or st.eps * self._side < -self.gains.side_hysteresis:
            return 1 if st.eps > 0 else -1
        return self._side

    def _reposition_band(self, st: LogPolarState) -> tuple[float, float]:
        """(s_lo, s_hi): REPOSITION keeps the range r = e^s r* within [(1 - reposition_depth) r*,
        max(r_start, r*) + reposition_reach], r* = 1/(kappa_hat cos delta*), r_start the range at the
        task's first view. The outer edge bounds how far past its start the robot ever backs out."""
        g = self.gains
        r_star = 1.0 / (self.filter.kappa * math.cos(st.delta_star))
        s_start = st.s if self._s_start is None else self._s_start
        s_hi = math.log(max(math.exp(s_start), 1.0) + g.reposition_reach / r_star)
        return math.log(1.0 - g.reposition_depth), s_hi

    def _reposition_leg(self, st: LogPolarState, lo: float, hi: float, entering: bool) -> int:
        """REPOSITION's direction: -1 backing out, +1 driving in (closer than r* if need be).

        Entering, it backs out when the line to the goal fits before the band's outer edge
        (``_reposition_way``), else it drives in; a leg turns at the band's edge. Each leg runs along
        the box edge that shrinks |eps| (d eps/ds = -tan delta both ways), so |eps| falls by at least
        tan(box edge) times the band's width per leg, and after finitely many cusps the line fits:
        the shortest paths under a field-of-view constraint have this structure (Bhattacharya,
        Murrieta-Cid & Hutchinson 2007). Backing out alone needed up to 1-3 m past the start (fx 900)."""
        s_lo, s_hi = self._reposition_band(st)
        if st.s >= s_hi:
            return 1
        if st.s <= s_lo:
            return -1
        if entering or self._leg == 0:
            r = st.rho / self.filter.kappa
            return -1 if st.s + self._reposition_way(st, lo, hi) / r <= s_hi else 1
        return self._leg

    def _drive_in_way(self, st: LogPolarState, lo: float, hi: float, bearing: float) -> float:
        """Metres left driving in at ``bearing`` until the line to the goal fits inside the box as
        ``_next_mode`` asks; inf where it does not fit before the band's inner edge. eps moves by
        tan(bearing) per unit of s driven in; the way is found on a grid of DRIVE_IN_STEPS in s."""
        enter = min(0.02, 0.5 * (hi - lo))
        s_lo, _ = self._reposition_band(st)
        if st.s <= s_lo:
            return 0.0
        step = (st.s - s_lo) / DRIVE_IN_STEPS
        slope = math.tan(bearing)
        for k in range(DRIVE_IN_STEPS + 1):
            s = st.s - k * step
            eps = st.eps + slope * (st.s - s)
            line = math.copysign(0.5 * math.pi, -eps) if s == 0.0 else math.atan(-eps / s)
            if lo + enter <= line <= hi - enter:
                return k * step * st.rho / self.filter.kappa
        return math.inf

    def _reposition_way(self, st: LogPolarState, lo: float, hi: float) -> float:
        """Metres left to back out until the line to the goal, atan(-eps/s), fits inside the box as
        ``_next_mode`` asks (plus 0.01 in s); inf where backing out along s alone cannot make it fit.

        s grows as ln(r/r*) while backing away: dr = r ds with r = rho / kappa_hat."""
        enter = min(0.02, 0.5 * (hi - lo))
        bound = hi - enter if st.eps < 0 else lo + enter  # the line's sign is -eps's
        if bound * -st.eps <= 0 or st.eps == 0.0:
            return math.inf
        s_fit = -st.eps / math.tan(bound) + 0.01
        return max(s_fit - st.s, 0.0) * st.rho / self.filter.kappa

    def rate_limited(self, v: float, w: float, t: float) -> tuple[float, float]:
        """(v, w) moved from the last twist sent by at most a_limit dt and alpha_limit dt (dt since the
        last image, at most ``MAX_RATE_DT``): the ramp the motor driver would apply, done here so the
        filters predict with what the robot does."""
        g = self.gains
        dt = 0.0 if self._t is None else min(max(t - self._t, 0.0), MAX_RATE_DT)
        self._t = t
        self._twist = ramp_twist(self._twist, (v, w), dt, g.a_limit, g.alpha_limit)
        if self._twist[0] == 0.0 and abs(self._twist[1]) < g.still_w:
            self._still_since = t if self._still_since is None else self._still_since
        else:
            self._still_since = None
        return self._twist

    def _update_converged(self, t: float, v: float) -> None:
        """Done once ALIGN has looked at the goal (a survey's precision, not the filters' running
        variance, says how well the goal is known) and then held the bearing within done_angle of
        delta*, standing, for done_hold seconds."""
        st = self.last_state
        g = self.gains
        holding = (
            st is not None
            and self.mode is PolarFovMode.ALIGN
            and self._goal_checked
            and abs(st.delta - st.delta_star) < g.done_angle
            and v == 0.0
        )
        if not holding:
            self._done_since = None
            return
        if self._done_since is None:
            self._done_since = t
        self.converged = self.converged or t - self._done_since >= g.done_hold

    def _pole(self, meas: ServoMeasurement) -> tuple[int, float]:
        """(row of the law's pole O_i in meas.m, its depth ratio x_i/x_i*): the taught point whose bearing
        box at the goal holds bearing 0 with the most room (``central_point``), chosen at the task's
        first view and found again by its taught m* (rows change when points leave the view).

        With the servo's point at the target's edge a narrow camera's box excluded 0 (fx 900: the
        line to the goal never fitted, docs/regulator.md). Its depth ratio is eq. (28) for that point
        from the same decomposition the servo used; where that fails, the servo's point is the pole."""
        if self._pole_star is None:
            self._pole_star = meas.m_star[central_point(meas.m_star[:, 1], self.gains)].copy()
            spacing = np.linalg.norm(meas.m_star[:, None, 1:] - meas.m_star[None, :, 1:], axis=2)
            spacing = spacing[spacing > 0]
            # half the nearest two taught points' spacing: a taught point that moved less is the same one
            self._pole_moves = min(0.5 * float(spacing.min()), POLE_MOVE_MAX) if spacing.size else 0.0
        rows = np.flatnonzero((meas.m_star == self._pole_star).all(axis=1))
        if rows.size == 0 and self._pole_moves > 0:
            # The taught points moved (the servo's online tilt correction levels them once more,
            # control/online_level.py): the pole is the taught point nearest its old place, if near.
            d = np.linalg.norm(meas.m_star[:, 1:] - self._pole_star[1:], axis=1)
            k = int(np.argmin(d))
            if d[k] < self._pole_moves:
                self._pole_star = meas.m_star[k].copy()
                rows = np.array([k])
        if rows.size == 0 or rows[0] == meas.point:
            return meas.point, meas.depth_ratio
        j = int(rows[0])
        try:
            ratio = depth_ratio_from_homography(
                meas.m[j].tolist(), meas.m_star[j].tolist(), meas.theta, meas.n_star, meas.q_over_d_star
            )
        except GeometryError:
            return meas.point, meas.depth_ratio
        return j, ratio

    def _fitted_eps(self, meas: ServoMeasurement, row: int) -> FittedEps | None:
        """The pole's eps from the view's planar fit (``planar_view``): the azimuth of the fitted position
        about O_i, atan2(Y_i - y, X_i - x) - atan2(Y_i, X_i), with the fit's covariance times the normalized
        point noise its residuals show (pooled over the task's views, at least fit_noise_floor). None
        without a fit (fit_steps 0, or a degenerate view)."""
        g = self.gains
        if g.fit_steps == 0:
            return None
        k = self.filter.scale
        fit = planar_view(meas.m, meas.m_star, meas.n_star, meas.theta, k, g.fit_steps)
        if fit is None:
            return None
        self._fit_rss += fit.rss
        self._fit_dof += fit.dof
        eps, grad = _pole_azimuth(fit, meas.m_star[row], meas.n_star, k)
        sigma = max(math.sqrt(self._fit_rss / self._fit_dof), g.fit_noise_floor)
        return FittedEps(eps, sigma * math.sqrt(max(float(grad @ fit.cov @ grad), 0.0)))

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
        row, ratio = self._pole(meas)
        self._eps_view = self._fitted_eps(meas, row)
        st = log_polar_state(meas.theta, ratio, meas.m[:, 1], meas.m_star[:, 1], row, self.gains)
        since = self._still_since
        self._settled = since is not None and meas.t - since >= self.gains.settle_time
        v, w = self.command(self.filtered(st, meas.theta, meas.t, meas.odometry), meas.t)
        v, w = saturate_twist(v, w, self.gains.v_limit, self.gains.w_limit)
        v, w = self.rate_limited(v, w, meas.t)
        self.filter.commanded(v, w)
        self._update_converged(meas.t, v)
        return v, w
