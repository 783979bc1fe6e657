"""Kalman filters of theta and s = ln(r/r*) driven by the twist the law sent, for ``polar_fov``.

One view of a small flat target fixes theta poorly: rotating by theta and translating sideways by
about x* theta move the image almost alike (a bas-relief-like ambiguity), so 0.5 px of pixel noise
gives theta a standard deviation of about 0.03 rad on the default 4-dot wall at 2 m. The image
bearing delta = atan(m_iy) is 40 times more precise (0.5 px / f). The law therefore filters theta and
s only, and forms eps = theta_hat + delta - delta* with the bearing lambda_hat corrects (the focal
error's estimate: atan(lambda_hat tan delta)), in the prediction's steps too. Where the law fits each view's
planar pose itself (``polar_fov.planar_view``, 3 unknowns instead of the homography's), eps is measured
from that fit (``FittedEps``), which scatters 1.2-6 times less than theta on the sweep's targets.

Both filters predict with the twist (v, w) the law commanded, which is what the robot does when the
servo's saturation and the motor driver's acceleration ramp do not bite (the law saturates and
rate-limits itself to its own limits, ``polar_fov``), ``actuator_lag`` seconds later: the twist
sent after the image at t_k is taken to act over [t_k + lag, t_k+1 + lag], a pure delay standing in
for the command latency plus the motors' first-order lag.
Each is a two-state linear Kalman filter (y, g) of a measured y driven by a known input u through an
unknown constant gain g:

    y_k+1 = y_k + g u,   g_k+1 = g_k,   y measured

    theta_m:  u = w dt,                      g = lambda (measured theta per executed rad)
    s:        u = -v cos(delta) dt / rho,    g = kappa = 1/x_i*

with rho = r/x_i* measured (``log_polar_state``). kappa is the unknown depth of eq. (28); lambda is
the focal-length error: with the estimator's focal length k times the true one, the decomposition
reports theta about k times the true rotation (measured 1.047-1.050 for k = 1.05 over the test poses)
and every image bearing shrinks to atan(tan(delta)/k). Uncorrected, eps = theta + delta - delta* is
then off by about 2 (k - 1) theta, 0.028 rad (6 cm at 2 m) for a 0.28 rad bearing offset, whatever the
distance to the goal. The law divides theta by lambda_hat and maps bearings by atan(lambda_hat tan(.)),
which left about 0.001 rad over those poses; lambda is learnt from the robot's own turns (so a wrong
wheel base would be read as a focal error).

Process noise is a relative error of each prediction (``turn_error``, ``speed_error``) plus a small
random walk, so the filters follow the measurements when the robot moves fast and average more and
more of them when it moves slowly or stands: at rest the variance falls as sigma^2 / N until the
random walk balances it. An innovation beyond ``gate`` standard deviations is skipped (a
decomposition that flipped, say); a run of them re-initialises that filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from wmr_hil.errors import ConfigError
from wmr_hil.kinematics.odometry import OdometryIncrement


@dataclass(frozen=True)
class TwistFilterSettings:
    """Noise model of the filters.

    theta_noise: rad, standard deviation of one view's theta at the goal (it grows as (r/r*)^2 = e^2s),
    until a survey's spread replaces it (``TwistFilter._learn_noise``);
    s_noise: same for s (growing as e^s); turn_error,
    speed_error: relative error of the predicted theta and s steps; theta_walk, s_walk: rad/sqrt(s)
    and 1/sqrt(s) random walks; kappa0: 1/m, prior of 1/x_i* (standard deviation kappa0 as well);
    scale_std: standard deviation of the prior lambda = 1 (relative focal-length error); gate:
    innovations beyond this many standard deviations are skipped; actuator_lag: s from the image a
    twist was computed from to the robot doing it (command latency plus the motors' time constant);
    lag_std: s, its uncertainty: a step in which the twist changes by dv, dw predicts with an extra
    error of lag_std dv, lag_std dw.
    """

    theta_noise: float = 0.035
    s_noise: float = 0.007
    turn_error: float = 0.02
    speed_error: float = 0.1
    theta_walk: float = 2e-4
    s_walk: float = 2e-4
    kappa0: float = 1.0
    scale_std: float = 0.1
    gate: float = 6.0
    actuator_lag: float = 0.055
    lag_std: float = 0.02

    def __post_init__(self) -> None:
        for name in ("theta_noise", "s_noise", "kappa0", "gate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value}")
        for name in ("turn_error", "speed_error", "theta_walk", "s_walk", "scale_std", "actuator_lag", "lag_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be >= 0, got {value}")


#: lambda_hat is kept within this many scale_std of 1 (``TwistFilter.reset``).
LAMBDA_SIGMAS = 3.0

#: Consecutive gated-out measurements after which a filter starts again from the measurement.
MAX_REJECTED = 10


class GainIntegratorFilter:
    """Kalman filter of (y, g) for y_k+1 = y_k + g u with y measured (module docstring).

    noise: std of a measurement; rel_error: std of the step g u, relative; walk: random walk of y per
    sqrt(s); g0, g_std: prior of g; g_min, g_max: g is clamped to [g_min, g_max]; angle: y is an angle
    (innovations wrapped to (-pi, pi]).
    """

    def __init__(
        self,
        noise: float,
        rel_error: float,
        walk: float,
        g0: float,
        g_std: float,
        g_min: float,
        gate: float,
        angle: bool,
        g_max: float = math.inf,
    ) -> None:
        self.noise, self.rel_error, self.walk, self.gate, self.angle = noise, rel_error, walk, gate, angle
        self.g_min, self.g_max = g_min, g_max
        # The state (y, g) and its covariance [[p00, p01], [p01, p11]] in plain floats: numpy's 2 x 2
        # products cost ~20 us a step, more than the rest of the law.
        self.y, self.g = math.nan, g0
        self.p00, self.p01, self.p11 = math.inf, 0.0, g_std**2
        self._rejected = 0

    @property
    def ready(self) -> bool:
        return math.isfinite(self.y)

    @property
    def y_std(self) -> float:
        return math.sqrt(self.p00)

    @property
    def g_std(self) -> float:
        return math.sqrt(max(self.p11, 0.0))

    def initialise(self, y: float) -> None:
        """Start from the measurement y; g and its variance are kept."""
        self.y = y
        self.p00, self.p01 = self.noise**2, 0.0
        self._rejected = 0

    def predict(self, u: float, dt: float, u_timing: float = 0.0, u_std: float | None = None) -> None:
        """Step by g u over dt s; u_timing: standard deviation of u from the input's uncertain timing;
        u_std: that of a measured u (odometry), in place of rel_error |u|.

        P <- F P F^T + Q with F = [[1, u], [0, 1]], Q = diag(q, 0)."""
        g = self.g
        self.y += g * u
        spread = self.rel_error * u if u_std is None else u_std
        q = (g * spread) ** 2 + (g * u_timing) ** 2 + self.walk**2 * dt
        self.p00 += 2.0 * u * self.p01 + u * u * self.p11 + q
        self.p01 += u * self.p11

    def update(self, y: float, noise_scale: float = 1.0) -> None:
        """Fold in a measurement y whose standard deviation is noise * noise_scale."""
        nu = y - self.y
        if self.angle:
            nu = (nu + math.pi) % (2.0 * math.pi) - math.pi
        var = self.p00 + (self.noise * noise_scale) ** 2
        if nu * nu > self.gate**2 * var:
            self._rejected += 1
            if self._rejected > MAX_REJECTED:
                self.initialise(y)
            return
        self._rejected = 0
        k0, k1 = self.p00 / var, self.p01 / var  # the Kalman gain for H = [1, 0]
        self.y += k0 * nu
        self.g = min(max(self.g + k1 * nu, self.g_min), self.g_max)
        self.p11 -= k1 * self.p01
        self.p01 *= 1.0 - k0
        self.p00 *= 1.0 - k0


class _Spread:
    """Running mean and sample standard deviation (Welford): a survey at 955 frames/s has thousands."""

    def __init__(self) -> None:
        self.n, self.mean, self._m2 = 0, 0.0, 0.0

    def add(self, x: float) -> None:
        self.n += 1
        d = x - self.mean
        self.mean += d / self.n
        self._m2 += d * (x - self.mean)

    @property
    def std(self) -> float:
        return math.sqrt(self._m2 / (self.n - 1)) if self.n > 1 else math.inf


class FittedEps(NamedTuple):
    """One view's eps from its planar fit (``polar_fov.planar_view``) and its standard deviation."""

    eps: float
    std: float


class SurveyEstimate(NamedTuple):
    """eps and s from a survey's views (and its prior), with their standard errors."""

    eps: float
    eps_se: float
    s: float
    s_se: float


#: Views a survey needs before its spread replaces the configured noise (``TwistFilter._learn_noise``),
#: and the factor within which it may.
MIN_NOISE_VIEWS = 30
NOISE_RANGE = 4.0

#: A survey's prior is left out when the views' mean is farther from it than this many standard deviations.
PRIOR_GATE = 3.0


class TwistFilter:
    """theta, s, lambda and kappa = 1/x_i* from the measured theta, s and the commanded twist."""

    def __init__(self, settings: TwistFilterSettings = TwistFilterSettings()) -> None:
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        st = self.settings
        # lambda within 3 prior standard deviations of 1 (0.7-1.3 by default): a target with little
        # leverage on theta (the 10 cm one) drove it to the former 0.5 clamp, a 50 % focal error.
        spread = min(LAMBDA_SIGMAS * st.scale_std, 0.5)
        self.theta_m = GainIntegratorFilter(
            st.theta_noise, st.turn_error, st.theta_walk, 1.0, st.scale_std, 1.0 - spread, st.gate, True, 1.0 + spread
        )
        self.s = GainIntegratorFilter(st.s_noise, st.speed_error, st.s_walk, st.kappa0, st.kappa0, 1e-3, st.gate, False)
        # eps with a gain fixed at 1: its input is already kappa_hat times the way sideways.
        self.eps = GainIntegratorFilter(st.theta_noise, st.speed_error, st.s_walk, 1.0, 0.0, 0.5, st.gate, angle=True)
        self._survey: tuple[_Spread, _Spread] | None = None  # eps and s of the views while surveying
        self._prior: tuple[tuple[float, float], tuple[float, float]] | None = None  # (y, var) of eps, s
        self._last_spread: tuple[tuple[float, int], tuple[float, int]] | None = None  # (std, n) of eps, s
        self._t: float | None = None
        self._twists: list[tuple[float, float, float]] = [(-math.inf, 0.0, 0.0)]  # (from t, v, w)
        self._delta_rho = (0.0, 1.0)
        self.odometry_views = 0  # views predicted with measured odometry (the rest: with the sent twist)
        self.fitted_views = 0  # views whose eps came from their planar fit (the rest: from theta)

    @property
    def scale(self) -> float:
        """lambda: measured theta per executed radian (about the focal-length ratio estimator/true)."""
        return self.theta_m.g

    @property
    def kappa(self) -> float:
        """1/x_i* (1/m), as estimated so far."""
        return self.s.g

    @property
    def theta_std(self) -> float:
        return self.theta_m.y_std / self.scale

    @property
    def eps_std(self) -> float:
        return self.eps.y_std

    def commanded(self, v: float, w: float) -> None:
        """The twist sent after the last measurement, held until the next one; the robot does it
        ``actuator_lag`` seconds after that measurement was taken."""
        t = -math.inf if self._t is None else self._t + self.settings.actuator_lag
        self._twists.append((t, v, w))

    def _travelled(self, t0: float, t1: float) -> tuple[float, float, float, float]:
        """(integral of v, integral of w) over [t0, t1] of the delayed piecewise-constant twist, and
        how much v and w changed between t0 and t1."""
        dist = turn = 0.0
        ts = self._twists
        first = last = None
        for k, (start, v, w) in enumerate(ts):
            if start >= t1:  # sorted by start: the rest act later (at 955 frames/s ~50 are queued)
                break
            end = ts[k + 1][0] if k + 1 < len(ts) else math.inf
            lo, hi = max(start, t0), min(end, t1)
            if hi > lo:
                dist += v * (hi - lo)
                turn += w * (hi - lo)
                first = first or (v, w)
                last = (v, w)
        while len(ts) > 1 and ts[1][0] <= t1:  # what started before t1 will not be needed again
            ts.pop(0)
        if first is None or last is None:
            return dist, turn, 0.0, 0.0
        return dist, turn, last[0] - first[0], last[1] - first[1]

    def step(
        self,
        t: float,
        theta: float,
        s: float,
        delta: float,
        rho: float,
        delta_star: float = 0.0,
        odometry: OdometryIncrement | None = None,
        eps_view: FittedEps | None = None,
    ) -> tuple[float, float, float]:
        """Fold in one view (theta, s measured; delta, rho raw; delta* the goal's raw bearing) taken at
        time t (s); odometry: the robot's measured motion since the previous view (``_predict``).

        Returns (theta_hat, s_hat, eps_hat): theta_hat in executed radians (theta_m_hat / lambda_hat),
        eps_hat the azimuth about O_i with bearings corrected by lambda_hat (``polar_fov``). eps is
        filtered on its own because a turn on the spot leaves it unchanged (theta and delta move by
        opposite amounts): its prediction uses the translation only, so the views before a turn
        still count after it, where theta_hat is set back by the turn's uncertainty (turn_error).
        eps_view: eps from the view's own planar fit (``polar_fov.planar_view``, bearings already corrected
        by lambda_hat), measured in place of theta_m/lambda_hat + delta - delta*.
        """
        if self._t is not None and t > self._t and self.theta_m.ready:
            self._predict(t, delta, rho, odometry)
            # Measured on the default wall: the spread of one view's theta grows as (r/r*)^2, that of
            # s as r/r* (0.032 and 0.0067 at the goal, 0.096 and 0.0117 at r = 1.75 r*).
            r_ratio = math.exp(min(max(s, -2.0), 2.0))
            self.theta_m.update(theta, r_ratio**2)
            s_m = self._s_measured(s, delta, delta_star)
            self.s.update(s_m, self._s_noise_scale(delta, delta_star, r_ratio))
            if eps_view is None:
                eps_m = self._eps_measured(theta, delta, delta_star)
                self.eps.update(eps_m, self._eps_noise_scale(theta, delta, delta_star, r_ratio))
            else:
                eps_m = eps_view.eps
                self.fitted_views += 1
                self.eps.update(eps_m, self._fit_noise_scale(theta, delta, delta_star, eps_view.std))
            if self._survey is not None:
                self._survey[0].add(eps_m)
                self._survey[1].add(s_m)
        elif not self.theta_m.ready:
            self.theta_m.initialise(theta)
            self.s.initialise(self._s_measured(s, delta, delta_star))
            self.eps.initialise(self._eps_measured(theta, delta, delta_star) if eps_view is None else eps_view.eps)
        self._t, self._delta_rho = t, (delta, rho)
        return self.theta_m.y / self.scale, self.s.y, self.eps.y

    def _predict(self, t: float, delta: float, rho: float, odometry: OdometryIncrement | None) -> None:
        """Move theta_m, s and eps from the previous view to the one at t.

        With odometry its measured distance and rotation, with their standard deviations, are the
        inputs: the robot's motion as it happened (ramps, lag, slip and all), known to about 1 %, so the
        views of the approach add up. Without, the twist the law sent, delayed by actuator_lag, with
        the relative errors turn_error and speed_error and lag_std's timing error (``_travelled``).
        eps's gain kappa_hat is not a state of its filter: its uncertainty is part of eps's input error."""
        assert self._t is not None
        dt = t - self._t
        dist, turn, dv, dw = self._travelled(self._t, t)  # also drops the twists no longer needed
        delta_prev, rho_prev = self._delta_rho
        # The bearing as lambda_hat corrects it (``polar_fov``'s eps is about corrected bearings): the raw
        # one is atan(tan(delta)/k) under a focal error k, and eps's step, kappa sin(delta) ds / rho, was
        # then k - 1 off (5 %: 0.0025 rad over a last leg that moves eps by 0.05, the leg's landing error).
        mid_delta, mid_rho = math.atan(self.scale * math.tan(0.5 * (delta + delta_prev))), 0.5 * (rho + rho_prev)
        gain_s = math.cos(mid_delta) / mid_rho
        gain_eps = self.kappa * math.sin(mid_delta) / mid_rho
        if odometry is None:
            lag_std = self.settings.lag_std
            self.theta_m.predict(turn, dt, lag_std * dw)
            self.s.predict(-dist * gain_s, dt, lag_std * dv * gain_s)
            self.eps.predict(dist * gain_eps, dt, lag_std * dv * gain_eps)
            return
        self.odometry_views += 1
        ds, kappa_rel = odometry.ds, self.s.g_std / self.kappa
        self.theta_m.predict(odometry.dtheta, dt, u_std=odometry.dtheta_std)
        self.s.predict(-ds * gain_s, dt, u_std=odometry.ds_std * gain_s)
        self.eps.predict(ds * gain_eps, dt, u_std=abs(gain_eps) * math.hypot(odometry.ds_std, ds * kappa_rel))

    # --- a survey: the robot stands still, so every view measures the same (eps, s) ---------------

    def begin_survey(self, prior: bool = False) -> None:
        """Collect the views from now on (the robot stands still, turned to delta*); prior: their mean
        is combined with the filters' eps and s as they are now (``survey_estimate``)."""
        self._survey = _Spread(), _Spread()
        self._prior = ((self.eps.y, self.eps.p00), (self.s.y, self.s.p00)) if prior else None

    def cancel_survey(self) -> None:
        """Forget the views collected since ``begin_survey`` (the robot moved)."""
        self._survey = None

    @property
    def survey_views(self) -> int:
        return 0 if self._survey is None else self._survey[0].n

    def survey_estimate(self, with_prior: bool = True) -> SurveyEstimate | None:
        """The survey's eps and s and their standard errors (None below 3 views).

        Each is the mean of the views standing (standard error: their spread over sqrt(n)), combined
        (``with_prior``) with the prior ``begin_survey`` kept, inverse-variance weighted, so that the
        views before the last leg still count at the goal. A prior that disagrees with the views' mean by more than
        PRIOR_GATE combined standard deviations is left out: it came from views biased by lambda_hat's
        error beyond what its variance says (``end_survey``)."""
        if self._survey is None or self._survey[0].n < 3:
            return None
        out = []
        for k, views in enumerate(self._survey):
            mean, var = views.mean, max(views.std**2 / views.n, 1e-300)
            if with_prior and self._prior is not None:
                y0, p0 = self._prior[k]
                if math.isfinite(p0) and (mean - y0) ** 2 <= PRIOR_GATE**2 * (var + p0):
                    var_c = 1.0 / (1.0 / var + 1.0 / max(p0, 1e-300))
                    mean, var = var_c * (mean / var + y0 / max(p0, 1e-300)), var_c
            out.append((mean, math.sqrt(var)))
        (eps, eps_se), (s, s_se) = out
        return SurveyEstimate(eps, eps_se, s, s_se)

    def survey_errors(self) -> tuple[float, float]:
        """Standard errors of the survey's eps and s (``survey_estimate``; inf below 3 views)."""
        est = self.survey_estimate()
        return (math.inf, math.inf) if est is None else (est.eps_se, est.s_se)

    def end_survey(self, floor: float = 5e-4, with_prior: bool = True) -> None:
        """Restart eps and s from the survey's estimate (``survey_estimate``), with its standard errors
        (at least ``floor``).

        Without a prior the filters' estimates before the survey are not folded in: they come from
        views taken while moving and turned away from delta*, biased by lambda_hat's error (it has been
        seen 15 % off under 0.5 px) beyond what their variance says. The spread, not the configured noise
        (``theta_noise``, ``s_noise``: what 0.5 px gives), decides how long a survey lasts, so a
        better camera stands for less time. The configured noise stays for the views that follow:
        taken while moving, they are not as clean as the standing ones."""
        est = self.survey_estimate(with_prior)
        if self._survey is not None:
            self._last_spread = tuple((v.std, v.n) for v in self._survey)  # type: ignore[assignment]
        self._survey = None
        if est is None:
            return
        for flt, y, se in ((self.eps, est.eps, est.eps_se), (self.s, est.s, est.s_se)):
            flt.y = y
            flt.p00 = max(se, floor) ** 2
            flt.p01 = 0.0
        self._learn_noise()

    def _learn_noise(self) -> None:
        """One view's noise at the goal from the survey's spread (the views' residuals about their mean),
        in place of theta_noise and s_noise, the configured guesses for the default wall at 0.5 px: a
        larger target, a better camera or 1 px of noise then weigh the views that follow as they are.
        theta's equals eps's there (at delta = delta*, eps = theta). Kept within a factor NOISE_RANGE of
        the configured value: a survey of identical views (noise-free) must not make any view decisive."""
        if self._last_spread is None:
            return
        (eps_std, eps_n), (s_std, s_n) = self._last_spread
        st = self.settings
        learnt = [(self.eps, eps_std, eps_n, st.theta_noise), (self.s, s_std, s_n, st.s_noise)]
        if not self.fitted_views:  # a fitted eps scatters less than theta (``polar_fov.planar_view``)
            learnt.append((self.theta_m, eps_std, eps_n, st.theta_noise))
        for flt, std, n, configured in learnt:
            if n >= MIN_NOISE_VIEWS and math.isfinite(std):
                flt.noise = min(max(std, configured / NOISE_RANGE), configured * NOISE_RANGE)

    def _lambda_std(self) -> float:
        """Relative uncertainty of lambda_hat, at least the prior's: the filter's own variance of g is
        too confident (lambda is learnt from few turns, and 0.5 px of noise has pulled it 12 % off)."""
        return max(self.theta_m.g_std, self.settings.scale_std) / self.scale

    def _s_measured(self, s: float, delta: float, delta_star: float) -> float:
        """s with the bearings' sqrt(1 + m_y^2) factors (``log_polar_state``) taken at lambda_hat m_y."""
        k2 = self.scale**2
        t2, t2_star = math.tan(delta) ** 2, math.tan(delta_star) ** 2
        return s + 0.5 * (math.log1p(k2 * t2) - math.log1p(t2) - math.log1p(k2 * t2_star) + math.log1p(t2_star))

    def _s_noise_scale(self, delta: float, delta_star: float, r_ratio: float) -> float:
        """One view's s standard deviation over s_noise: its noise and what lambda's uncertainty biases
        (d s / d ln lambda = sin^2 delta - sin^2 delta*)."""
        bias = self._lambda_std() * abs(math.sin(delta) ** 2 - math.sin(delta_star) ** 2)
        return math.hypot(r_ratio, bias / self.s.noise)

    def _eps_noise_scale(self, theta: float, delta: float, delta_star: float, r_ratio: float) -> float:
        """One view's eps standard deviation over theta_noise: theta's noise, and lambda_hat's
        uncertainty times what it biases, theta_m/lambda - (delta - delta*) (each term scales by
        the relative focal error): a view taken while turned away from delta* is worth less."""
        k = self.scale
        bias = self._lambda_std() * abs(theta / k - (delta - delta_star))
        return math.hypot(r_ratio**2 / k, bias / self.eps.noise)

    def _fit_noise_scale(self, theta: float, delta: float, delta_star: float, eps_sd: float) -> float:
        """A fitted view's eps standard deviation over eps's noise: the fit's own (``eps_view``) and
        lambda_hat's bias as ``_eps_noise_scale`` counts it."""
        bias = self._lambda_std() * abs(theta / self.scale - (delta - delta_star))
        return math.hypot(eps_sd, bias) / self.eps.noise

    def _eps_measured(self, theta: float, delta: float, delta_star: float) -> float:
        """One view's eps = theta / lambda_hat + b(delta) - b(delta*), b(x) = atan(lambda_hat tan x)."""
        k = self.scale
        eps = theta / k + math.atan(k * math.tan(delta)) - math.atan(k * math.tan(delta_star))
        return (eps + math.pi) % (2.0 * math.pi) - math.pi
