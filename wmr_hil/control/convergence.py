"""When to stop: the measurable errors stay inside their bounds for a hold time."""

from __future__ import annotations

import math
from dataclasses import dataclass

from wmr_hil.errors import ConfigError


@dataclass(frozen=True)
class ConvergenceCriterion:
    """Stop when |e_t|/x_i* < translation and |theta| < angle have held for ``hold_time`` seconds.

    Both are measurable (eq. 27's brackets and eq. 26), so no depth is needed: at x_i* = 2 m the default
    0.004 is 8 mm.
    """

    translation: float = 0.004
    angle: float = 0.006
    hold_time: float = 0.2

    def __post_init__(self) -> None:
        for name in ("translation", "angle"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"convergence {name} must be a positive finite bound, got {value}")
        if not (math.isfinite(self.hold_time) and self.hold_time >= 0):
            raise ConfigError(f"convergence hold_time must be >= 0 s, got {self.hold_time}")

    def inside(self, e_tx_scaled: float, e_ty_scaled: float, theta: float) -> bool:
        return math.hypot(e_tx_scaled, e_ty_scaled) < self.translation and abs(theta) < self.angle


@dataclass(frozen=True)
class ConvergenceState:
    """Since when the errors have been inside (None: they are not), and whether the task is done."""

    inside_since: float | None = None
    converged: bool = False


def update_convergence(
    state: ConvergenceState, criterion: ConvergenceCriterion, inside: bool, t: float
) -> ConvergenceState:
    """Advance the convergence state by one measurement taken at time t (s). Converged latches."""
    if state.converged:
        return state
    if not inside:
        return state if state.inside_since is None else ConvergenceState()
    since = t if state.inside_since is None else state.inside_since
    return ConvergenceState(inside_since=since, converged=(t - since) >= criterion.hold_time)
