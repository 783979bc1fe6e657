"""When to stop: the measurable errors stay inside their bounds for a hold time, and so does the mean of
the views over it, by more than its standard error (issue 16, item 5: a noisy estimate whose mean is
inside by chance is not a goal reached); or a law's own fused estimate of the goal (every view of the
approach, related by the odometry: polar_fov's filters) is inside by ``confidence`` of its standard
deviation, inflated by FUSED_STD_INFLATION (measured: docs/regulator.md, R4), for the hold time while
the law stands (``GoalEstimate``, ``update_fused_convergence``)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

from wmr_hil.errors import ConfigError


@dataclass(frozen=True)
class ConvergenceCriterion:
    """Stop when |e_t|/x_i* < translation and |theta| < angle have held for ``hold_time`` seconds, and
    the mean of the views over that time is inside by ``confidence`` standard errors of the mean.

    Both are measurable (eq. 27's brackets and eq. 26), so no depth is needed: at x_i* = 2 m the default
    0.004 is 8 mm. look_time: s a law's own stop is looked at (the robot standing) before the servo ends
    as "not converged" when the views' mean cannot be told inside the tolerance (``ErrorStats.verdict``).
    """

    translation: float = 0.004
    angle: float = 0.006
    hold_time: float = 0.2
    confidence: float = 2.0
    look_time: float = 3.0

    def __post_init__(self) -> None:
        for name in ("translation", "angle"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"convergence {name} must be a positive finite bound, got {value}")
        if not (math.isfinite(self.hold_time) and self.hold_time >= 0):
            raise ConfigError(f"convergence hold_time must be >= 0 s, got {self.hold_time}")
        if not (math.isfinite(self.confidence) and 0 <= self.confidence <= 10):
            raise ConfigError(f"convergence confidence must be within [0, 10] standard errors, got {self.confidence}")
        if not (math.isfinite(self.look_time) and 0 <= self.look_time <= 600):
            raise ConfigError(f"convergence look_time must be within [0, 600] s, got {self.look_time}")

    def inside(self, e_tx_scaled: float, e_ty_scaled: float, theta: float) -> bool:
        return math.hypot(e_tx_scaled, e_ty_scaled) < self.translation and abs(theta) < self.angle


def verdict_of_bounds(
    criterion: ConvergenceCriterion,
    e_x: float,
    e_y: float,
    theta: float,
    e_x_std: float,
    e_y_std: float,
    theta_std: float,
    sigmas: float,
) -> str:
    """Whether |(e_x, e_y)| and |theta| are "inside" the tolerance by ``sigmas`` of their standard
    deviations (each axis moved outwards by as much), "outside" it by as much, or "unknown" (neither,
    or NaN anywhere)."""
    hi_t = math.hypot(abs(e_x) + sigmas * e_x_std, abs(e_y) + sigmas * e_y_std)
    hi_th = abs(theta) + sigmas * theta_std
    if hi_t < criterion.translation and hi_th < criterion.angle:
        return "inside"
    lo_t = math.hypot(max(abs(e_x) - sigmas * e_x_std, 0.0), max(abs(e_y) - sigmas * e_y_std, 0.0))
    lo_th = max(abs(theta) - sigmas * theta_std, 0.0)
    if lo_t >= criterion.translation or lo_th >= criterion.angle:
        return "outside"
    return "unknown"


class ErrorEstimate(NamedTuple):
    """Mean of the views' errors and the standard error of each mean (0 for a single view)."""

    n: int
    e_tx: float
    e_ty: float
    theta: float
    e_tx_sem: float
    e_ty_sem: float
    theta_sem: float

    def describe(self) -> str:
        return (
            f"e_t/x* ({self.e_tx:.4f}, {self.e_ty:.4f}) +- ({self.e_tx_sem:.4f}, {self.e_ty_sem:.4f}), "
            f"theta {self.theta:.4f} +- {self.theta_sem:.4f} rad over {self.n} views"
        )


class ErrorStats(NamedTuple):
    """Running sums of views' (e_tx, e_ty, theta) (scaled by x_i*, rad) and their squares."""

    n: int = 0
    s_x: float = 0.0
    s_y: float = 0.0
    s_th: float = 0.0
    ss_x: float = 0.0
    ss_y: float = 0.0
    ss_th: float = 0.0

    def add(self, e_tx: float, e_ty: float, theta: float) -> ErrorStats:
        return ErrorStats(
            self.n + 1, self.s_x + e_tx, self.s_y + e_ty, self.s_th + theta,
            self.ss_x + e_tx * e_tx, self.ss_y + e_ty * e_ty, self.ss_th + theta * theta,
        )  # fmt: skip

    def estimate(self) -> ErrorEstimate:
        """The means and their standard errors s/sqrt(n), s the sample standard deviation."""
        n = self.n
        if n == 0:
            return ErrorEstimate(0, math.nan, math.nan, math.nan, math.inf, math.inf, math.inf)
        means = (self.s_x / n, self.s_y / n, self.s_th / n)
        if n == 1:
            return ErrorEstimate(1, *means, 0.0, 0.0, 0.0)
        sems = tuple(
            math.sqrt(max(ss - n * m * m, 0.0) / (n - 1) / n)
            for ss, m in zip((self.ss_x, self.ss_y, self.ss_th), means, strict=True)
        )
        return ErrorEstimate(n, *means, *sems)

    def verdict(self, criterion: ConvergenceCriterion) -> str:
        """The verdict: "inside", the means are inside the tolerance by ``confidence`` standard errors; "outside":
        outside by as much; "unknown": the standard errors cannot tell."""
        e = self.estimate()
        if e.n == 0:
            return "unknown"
        return verdict_of_bounds(
            criterion, e.e_tx, e.e_ty, e.theta, e.e_tx_sem, e.e_ty_sem, e.theta_sem, criterion.confidence
        )


#: Factor on a law's reported standard deviation of its fused goal estimate before the servo trusts it.
#: Measured on the tune seeds (noisy and actuator, 79 runs that reached polar_fov's ALIGN, the
#: simulator's truth, one z = error/std per run at its last ALIGN view): rms z of eps 1.41-1.53
#: (1.8-2.0 on the yawed and pitched walls), max 4.5; of theta 1.24-1.49 (2.0), max 4.1; of s 0.9-1.0.
#: 2 brings every target's rms to 1 or below (docs/regulator.md, R4).
FUSED_STD_INFLATION = 2.0


class GoalEstimate(NamedTuple):
    """A law's own estimate of the goal error, all of its views fused, in the criterion's units.

    e_along, e_across: the camera's offset from the goal along and across the line of sight to the
    law's point at the goal (e_t/x_i*: |(e_along, e_across)| is |e_t|/x_i*); theta: rad; each with the
    standard deviation the law reports (not yet inflated).
    """

    e_along: float
    e_across: float
    theta: float
    e_along_std: float
    e_across_std: float
    theta_std: float

    def verdict(self, criterion: ConvergenceCriterion, inflation: float = FUSED_STD_INFLATION) -> str:
        """``verdict_of_bounds`` at ``criterion.confidence`` of the standard deviations times ``inflation``."""
        return verdict_of_bounds(
            criterion, self.e_along, self.e_across, self.theta, self.e_along_std, self.e_across_std,
            self.theta_std, criterion.confidence * inflation,
        )  # fmt: skip

    def describe(self) -> str:
        return (
            f"law's estimate e_t/x* ({self.e_along:.4f}, {self.e_across:.4f}) +- "
            f"({self.e_along_std:.4f}, {self.e_across_std:.4f}), theta {self.theta:.4f} +- {self.theta_std:.4f} rad"
        )


def goal_estimate_from_log_polar(
    s: float, eps: float, delta: float, delta_star: float, std: float, range_over_depth: float
) -> GoalEstimate:
    """polar_fov's fused (s, eps) about its point O_j as a ``GoalEstimate`` (docs/regulator.md, R4).

    s = ln(r/r*), eps = theta + delta - delta* (rad): near the goal the camera is r* s along the line of
    sight to O_j and r* eps across it, so e_t/x_i* = (s, eps) r*/x_i* (``range_over_depth``, r* the
    goal's horizontal range to O_j, x_i* the depth of the servo's point: ``range_over_depth_bound``);
    theta = eps - (delta - delta*), the image bearing delta being 40 times more precise than theta
    (``polar_state_filter``). std: the law's |(sigma_eps, sigma_s)|, taken for each of the three (it
    reports no others): for theta it stands for sigma_eps and the one view's bearing noise.
    """
    return GoalEstimate(
        s * range_over_depth,
        eps * range_over_depth,
        eps - (delta - delta_star),
        std * range_over_depth,
        std * range_over_depth,
        std,
    )


def range_over_depth_bound(m_star: Sequence[Sequence[float]], n_star: tuple[float, float, float], point: int) -> float:
    """The largest r_k*/x_i* over the taught points k: r_k* = x_k* sqrt(1 + m_ky*^2) the horizontal
    range to point k at the goal, x_k* = d*/(n*^T m_k*) its depth (eq. 8), so
    r_k*/x_i* = sqrt(1 + m_ky*^2) n*^T m_i* / n*^T m_k* (no depth needed).

    m_star: (N, 3) normalized taught points (rows); n_star: the plane's unit normal; point: row of O_i.
    The largest, because the servo does not know which point a law's estimate is about: an upper bound
    keeps the test on the safe side (over the law's point's own factor by up to 19 % on the sweep's
    yawed and pitched walls, 1-5 % on its others). inf when some point is not in front of the plane n*.
    Plain floats: the servo calls it on every view the law stands (numpy's small-array calls cost 30 us).
    """
    n_x, n_y, n_z = n_star
    proj = [n_x * m[0] + n_y * m[1] + n_z * m[2] for m in m_star]
    if not all(math.isfinite(p) and p > 0 for p in proj):
        return math.inf
    return max(math.sqrt(1.0 + m[1] * m[1]) * proj[point] / p for m, p in zip(m_star, proj, strict=True))


@dataclass(frozen=True)
class ConvergenceState:
    """Since when the errors have been inside (None: they are not), whether the task is done, and the
    views since then (``ErrorStats``); fused_since: since when a law's fused estimate has been inside
    (``update_fused_convergence``), None when it is not or there is none."""

    inside_since: float | None = None
    converged: bool = False
    stats: ErrorStats = field(default_factory=ErrorStats)
    fused_since: float | None = None


def update_convergence(
    state: ConvergenceState,
    criterion: ConvergenceCriterion,
    inside: bool,
    t: float,
    errors: tuple[float, float, float] | None = None,
) -> ConvergenceState:
    """Advance the convergence state by one measurement taken at time t (s). Converged latches.

    errors: the view's (e_tx/x_i*, e_ty/x_i*, theta); given, the mean of the hold window's views must
    also be inside by ``criterion.confidence`` standard errors (``ErrorStats.verdict``), so a noisy
    estimate that is inside now and then does not stop the task. None: the hold alone decides.
    """
    if state.converged:
        return state
    if not inside:
        return state if state.inside_since is None else ConvergenceState(fused_since=state.fused_since)
    since = t if state.inside_since is None else state.inside_since
    stats = state.stats.add(*errors) if errors is not None else state.stats
    held = (t - since) >= criterion.hold_time
    precise = errors is None or stats.verdict(criterion) == "inside"
    return ConvergenceState(inside_since=since, converged=held and precise, stats=stats, fused_since=state.fused_since)


def update_fused_convergence(
    state: ConvergenceState, criterion: ConvergenceCriterion, fused: GoalEstimate | None, t: float
) -> ConvergenceState:
    """Advance the fused-estimate test by one step at time t (s): converged once ``fused`` has been
    inside the tolerance (``GoalEstimate.verdict``, its standard deviations inflated) at every step
    for ``criterion.hold_time``. fused None (no estimate, or the law not standing: the servo's call):
    the window starts afresh. The views' test (``update_convergence``) is left as it is."""
    if state.converged:
        return state
    if fused is None or fused.verdict(criterion) != "inside":
        return state if state.fused_since is None else dataclasses.replace(state, fused_since=None)
    since = t if state.fused_since is None else state.fused_since
    return dataclasses.replace(state, fused_since=since, converged=t - since >= criterion.hold_time)
