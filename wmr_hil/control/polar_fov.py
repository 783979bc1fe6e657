"""A fast, visibility-keeping regulator: log-polar coordinates about the target, heading as FOV-bounded input.

Beyond Fang et al. 2002: the same measurable signals (theta, the depth ratio x_i/x_i* of eq. 28 and the
image points m_i, m_i*), a different law. Polar-coordinate regulation of the unicycle follows Aicardi,
Casalino, Bicchi & Balestrino, "Closed loop steering of unicycle-like vehicles via Lyapunov techniques"
(IEEE RAM 1995) and Siegwart & Nourbakhsh (2004, Sec. 3.6.2), but the pole is the target point O_i,
not the goal, so the heading coordinate is the image bearing of O_i and the field of view becomes a
box on it. Moving along straight lines in log-polar coordinates (logarithmic spirals at a constant
bearing), cusps where the bearing budget runs out, and a final turn on the spot is the structure of
the shortest paths under a field-of-view constraint (Bhattacharya, Murrieta-Cid & Hutchinson, IEEE
T-RO 2007) used by Lopez-Nicolas, Gans, Bhattacharya, Sagues, Guerrero & Hutchinson, "Homography-based
control scheme for mobile robots with nonholonomic and field-of-view constraints" (IEEE T-SMC-B 2010);
here the legs come from feedback, not a plan.

Coordinates (all measurable, no depth; r is the range to O_i, r* its value at the goal):

    delta = atan(m_iy)                          bearing of O_i in the image (rad)
    s     = ln(r / r*) = ln(x_i/x_i* sqrt(1 + m_iy^2) / sqrt(1 + m_iy*^2))
    eps   = wrap(theta + atan(m_iy) - atan(m_iy*))   azimuth of the robot about O_i, minus the goal's

With u = v / r (the unknown constant 1/x_i* times the v we send, see below) the unicycle (22) reads

    ds/dt = -u cos(delta),   deps/dt = u sin(delta),   ddelta/dt = u sin(delta) - w_c.

(s, eps) is the position only, so the goal is s = eps = 0 plus delta = delta* (theta = 0), and the
field of view is delta_lo <= delta <= delta_hi (every point's bearing inside the image bounds less a
margin). The law:

    v_c = rho k_u a (s cos(delta) - eps sin(delta)),   rho = x_i/x_i* sqrt(1 + m_iy^2) = r/x_i*
    w_c = k_delta (delta - delta_ref)

in four modes: APPROACH (the straight line to the origin, delta_ref = atan(-eps/s), fits the
bearing box: the robot rides a logarithmic spiral into the goal), REPOSITION (it does not: back away
from the target at the box edge that shrinks |eps|, v_c = -rho k_u a max(|(s, eps)|, z_min)), SURVEY
(|(s, eps)| < survey_z for the first time: stop, turn on the spot to delta*, and stand until the mean
of the views pins (s, eps) down to survey_std; then plan the last leg from it, at leg_gain k_u) and
ALIGN (|(s, eps)| < z_align: turn on the spot to delta_ref = delta*, look as in SURVEY, and leave only
if the look puts |(s, eps)| past z_resume). a in [0, 1] holds v_c back until the bearing is within
``align_gate`` of delta_ref; hysteresis separates the modes. The law is fed s and eps from Kalman
filters predicted with the twist the law sent, with bearings corrected for the focal-length error
the filter learns (``polar_state_filter``).

Why SURVEY: one view of a small flat target fixes eps poorly (0.035 rad, 7 cm at 2 m, on the default
4-dot wall under 0.5 px), and views taken turned away from delta* are biased by what is left of the
focal-length error (eps's error is about (k/lambda_hat - 1)(theta - (delta - delta*)), and lambda_hat
has been seen 15 % off). Standing turned to delta*, every view measures the same eps with that bias
gone, so their mean converges as 1/sqrt(n); short of the goal (survey_z) the last leg, a straight
line, can still correct what the mean shows, which a nonholonomic robot standing at the goal could
only do with a manoeuvre. The survey's length follows the views' actual spread: a precise camera
stands for a second, a noisy one up to survey_max.

Stability: V = (s^2 + eps^2)/2 gives dV/dt = -(k_u a / x_i*) (s cos(delta) - eps sin(delta))^2 <= 0
in APPROACH and ALIGN for any x_i* > 0 and whatever w_c does, since v_c is built from the measured
delta (the unknown depth only scales the rate). In APPROACH with delta = delta_ref the bracket is
|(s, eps)|, so V decays exponentially at rate 2 k_u / x_i*, and the line, hence delta_ref, stays
constant. REPOSITION moves away from the goal at a speed bounded below, so |s| grows and |eps| shrinks
until the line fits the box: it ends in finite time. ALIGN and SURVEY leave (s, eps) where it is
(v_c = 0: V does not grow) and w_c makes delta -> delta* exponentially; SURVEY ends within
survey_max and happens once per approach. Visibility: delta_ref always lies in the box shrunk
by ``fov_cushion``; w_c tracks it with an error below |u sin(delta)|/k_delta, which the cushion
covers. The vertical extent of the target is not controllable by w_c; it stays in view when the path
keeps r >= r* roughly (REPOSITION only backs away).

The actuator (acceleration ramps, motor lag, latency). The law sends not (v_c, w_c) but that twist
moved from the last one sent by at most a_limit dt and alpha_limit dt (the motor driver's ramps,
``wmr_hil.drivers.base_driver``), and its filters predict with exactly that twist, delayed by
``actuator_lag`` (latency plus the motors' time constant): a filter fed the raw command, which the
ramps do not realise, drifted by up to 0.13 rad in theta and the loop backed away for metres. To be
stoppable by those ramps w_c is capped at sqrt(alpha_limit |delta - delta_ref|) and v_c in APPROACH at
sqrt(a_limit r*_hat z) (braking at half the limit covers the way left). ALIGN is left only after the
robot has stood still for ``settle_time`` (theta_hat is off by w times the lag error while it turns),
ALIGN is entered from REPOSITION only then too, and REPOSITION keeps the box edge it chose until
eps is beyond ``side_hysteresis`` on the other side. What this does to the argument above, honestly:
the bounds on v_c only scale it by a factor in [0, 1], so dV/dt <= 0 still holds for the twist the
law asks for; the rate-limited twist the robot does lags it, and while it catches up (at most
2 v_limit / a_limit s after a mode switch) V may grow; so the decrease, hence convergence, is shown
for the law's requested twist only and, with the actuator, measured (tests, docs/regulator.md), not
proved. The same holds for the visibility cushion, which assumes w_c is realised within the bearing
loop's time constant. REPOSITION brakes for the point where the line will fit (``_reposition_way``)
so that the ramp does not carry it past. The law stops itself (``converged``: ALIGN, looked at the
goal, turned within ``done_angle``, standing, for ``done_hold`` s); that is a statement about its
estimate, whose standard error under 0.5 px on the small default target is about 6 mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from wmr_hil.control.polar_state_filter import TwistFilter, TwistFilterSettings
from wmr_hil.control.saturation import saturate_twist
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics

if TYPE_CHECKING:
    from wmr_hil.control.laws import ServoMeasurement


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
    """

    k_u: float = 2.5
    k_delta: float = 5.0
    fov_y_min: float = -0.5
    fov_y_max: float = 0.5
    fov_cushion: float = 0.04
    z_align: float = 0.0025
    z_resume: float = 0.01
    z_min: float = 0.05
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
    survey_z: float = 0.05
    survey_std: float = 0.002
    survey_max: float = 4.5
    survey_views: int = 30
    leg_gain: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "k_u", "k_delta", "z_align", "z_resume", "z_min", "align_gate", "z_latch", "v_limit", "w_limit",
            "done_angle", "still_w", "side_hysteresis", "survey_z", "survey_std", "leg_gain",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value}")
        for name in ("a_limit", "alpha_limit"):  # inf: no ramp (an ideal actuator)
            value = getattr(self, name)
            if not value > 0:
                raise ConfigError(f"{name} must be > 0 (inf for none), got {value}")
        if self.survey_views < 3:
            raise ConfigError(f"survey_views must be at least 3, got {self.survey_views}")
        for name in ("done_hold", "settle_time", "survey_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be >= 0, got {value}")
        if not (math.isfinite(self.fov_cushion) and self.fov_cushion >= 0):
            raise ConfigError(f"fov_cushion must be >= 0, got {self.fov_cushion}")
        if not self.fov_y_min < 0 < self.fov_y_max:
            raise ConfigError(f"need fov_y_min < 0 < fov_y_max, got {self.fov_y_min}, {self.fov_y_max}")
        if self.z_resume <= self.z_align:
            raise ConfigError("z_resume must exceed z_align (hysteresis)")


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
    """s, eps, delta and the bearing box for O_i = row ``point`` (module docstring's formulas).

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


def _braked(gain: float, error: float, decel: float) -> float:
    """gain * error, capped at sqrt(decel |error|): a speed from which braking at decel/2 covers the error.

    The linear law alone asks for a deceleration gain * |speed|, which the ramp may not give; above
    |error| = decel / gain^2 the square-root profile takes over (the two meet there).
    """
    linear = gain * abs(error)
    return math.copysign(linear if math.isinf(decel) else min(linear, math.sqrt(decel * abs(error))), error)


def _step_toward(value: float, target: float, rate: float, dt: float) -> float:
    """``value`` moved toward ``target`` by at most rate dt (rate inf: all the way)."""
    if math.isinf(rate):
        return target
    return value + min(max(target - value, -rate * dt), rate * dt)


#: s, the longest gap between two images over which the law lets its twist change at its rates.
MAX_RATE_DT = 0.1


def _line_bearing(st: LogPolarState) -> float:
    """Bearing whose straight log-polar line passes through the origin: tan(delta) = -eps/s."""
    if st.s == 0.0:
        return math.copysign(0.5 * math.pi, -st.eps)
    return math.atan(-st.eps / st.s)


class PolarFovLaw:
    """The log-polar field-of-view regulator (module docstring); keeps its mode and filter between calls."""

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
        self._twist = (0.0, 0.0)  # the last twist sent (the robot starts at rest)
        self._t: float | None = None
        self._done_since: float | None = None
        self._still_since: float | None = None
        self._settled = False
        self._survey_since: float | None = None
        self._surveyed = False
        self._goal_checked = False  # ALIGN has looked at the goal since it last stood there
        self.converged = False
        self.filter.reset()

    def filtered(self, st: LogPolarState, theta: float, t: float) -> LogPolarState:
        """``st`` with s from the filter, every bearing b mapped to atan(lambda_hat tan(b)) (the focal
        error the filter learns) and eps = theta_hat + delta - delta* (``polar_state_filter``); delta, the
        precise image bearing, and rho are otherwise used raw."""
        _, s_hat, eps_hat = self.filter.step(t, theta, st.s, st.delta, st.rho, st.delta_star)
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
            if not self._goal_checked:
                self._goal_checked = self._stand_and_look(t)
                return PolarFovMode.ALIGN
            if st.z <= g.z_resume:
                return PolarFovMode.ALIGN
            self._surveyed = self._goal_checked = False
            mode = PolarFovMode.REPOSITION
        elif st.z < g.z_align and (mode is PolarFovMode.APPROACH or self._settled):
            # Not on the way out of REPOSITION's turns: eps is least trustworthy there (see above).
            return PolarFovMode.ALIGN
        if mode is PolarFovMode.APPROACH:
            if st.z > g.z_latch:  # far out the line is well conditioned: follow it as it moves
                line = _line_bearing(st)
                if lo - 0.1 <= line <= hi + 0.1:
                    self._line = line
                    return mode
                return PolarFovMode.REPOSITION
            if abs(gradient) >= 0.5 * st.z:
                return mode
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
        previous = self.mode
        self.mode = self._next_mode(st, gradient, lo, hi, t)
        if self.mode is PolarFovMode.REPOSITION and (
            previous is not PolarFovMode.REPOSITION or self._side == 0 or st.eps * self._side < -g.side_hysteresis
        ):
            # The edge that shrinks |eps|, chosen on entering REPOSITION and changed only when eps is
            # clearly on the other side: a small |eps| flips sign with noise and with theta_hat's error.
            self._side = 1 if st.eps > 0 else -1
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
                delta_ref, u = (hi if self._side > 0 else lo), -g.k_u * max(st.z, g.z_min)
            v = st.rho * u * max(0.0, 1.0 - abs(st.delta - delta_ref) / g.align_gate)
            if self.mode is PolarFovMode.APPROACH:
                # Brake in time for the goal: r* z is about the way left (r* = rho e^-s / kappa_hat).
                way = st.z * st.rho * math.exp(-st.s) / self.filter.kappa
                if math.isfinite(g.a_limit):
                    v = math.copysign(min(abs(v), math.sqrt(g.a_limit * way)), v)
            elif math.isfinite(g.a_limit):
                # Brake in time for where the line will fit, not after it: backing out at full speed,
                # the ramp carried the robot 0.1-0.2 m past it and the reversal cost 2-3 s.
                way = self._reposition_way(st, lo, hi)
                v = math.copysign(min(abs(v), math.sqrt(g.a_limit * way)), v)
        self.last_state = st
        return v, _braked(g.k_delta, st.delta - delta_ref, g.alpha_limit)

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
        v0, w0 = self._twist
        self._twist = (_step_toward(v0, v, g.a_limit, dt), _step_toward(w0, w, g.alpha_limit, dt))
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

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
        st = log_polar_state(meas.theta, meas.depth_ratio, meas.m[:, 1], meas.m_star[:, 1], meas.point, self.gains)
        since = self._still_since
        self._settled = since is not None and meas.t - since >= self.gains.settle_time
        v, w = self.command(self.filtered(st, meas.theta, meas.t), meas.t)
        v, w = saturate_twist(v, w, self.gains.v_limit, self.gains.w_limit)
        v, w = self.rate_limited(v, w, meas.t)
        self.filter.commanded(v, w)
        self._update_converged(meas.t, v)
        return v, w
