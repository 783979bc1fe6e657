"""When to stop: the measurable errors stay inside their bounds for a hold time, and so does the mean of
the views over it, by more than its standard error (issue 16, item 5: a noisy estimate whose mean is
inside by chance is not a goal reached)."""

from __future__ import annotations

import math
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
        c = criterion.confidence
        if e.n == 0:
            return "unknown"
        hi_t = math.hypot(abs(e.e_tx) + c * e.e_tx_sem, abs(e.e_ty) + c * e.e_ty_sem)
        hi_th = abs(e.theta) + c * e.theta_sem
        if hi_t < criterion.translation and hi_th < criterion.angle:
            return "inside"
        lo_t = math.hypot(max(abs(e.e_tx) - c * e.e_tx_sem, 0.0), max(abs(e.e_ty) - c * e.e_ty_sem, 0.0))
        lo_th = max(abs(e.theta) - c * e.theta_sem, 0.0)
        if lo_t >= criterion.translation or lo_th >= criterion.angle:
            return "outside"
        return "unknown"


@dataclass(frozen=True)
class ConvergenceState:
    """Since when the errors have been inside (None: they are not), whether the task is done, and the
    views since then (``ErrorStats``)."""

    inside_since: float | None = None
    converged: bool = False
    stats: ErrorStats = field(default_factory=ErrorStats)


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
        return state if state.inside_since is None else ConvergenceState()
    since = t if state.inside_since is None else state.inside_since
    stats = state.stats.add(*errors) if errors is not None else state.stats
    held = (t - since) >= criterion.hold_time
    precise = errors is None or stats.verdict(criterion) == "inside"
    return ConvergenceState(inside_since=since, converged=held and precise, stats=stats)
