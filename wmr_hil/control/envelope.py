"""The safety envelope: stops a servo task whatever the law does (issue 16, item 4).

A law is trusted to drive the robot to the goal; the envelope is what holds when it does not. It reads
only what every servo step measures (the decomposition's q/d* and theta, whether the chosen decomposition
puts the target in front of the camera) and, where a law exposes them, its mode and its own estimate's
standard deviation. It trips, and the servo then sends zero until the next task, when

1. the estimated distance to the goal |q|/d* grows past the start's by more than ``distance_margin``:
   units of d*, the measurement's own (no depth is measured: at d* = 2 m the default 0.15 is 0.3 m,
   at d* = 1.5 m 0.225 m; it is tested on where the robot will have stopped, ``stop_time``; the
   sweep's runaway line is 0.5 m). The start's distance is the median of
   the first ``start_views`` measured views, so one noisy view does not set it; and the check asks
   for two standard errors of its own estimate beyond the limit (``_surely_stopping_at``: the views'
   noise from their second differences), so a noisy estimate standing still does not trip it;
2. one law mode lasts longer than ``mode_time`` (a law with modes: ``polar_fov``'s REPOSITION that backed
   away for 60 s), or, for a law without modes, the error |e_t|/x_i* + |theta| has not fallen below
   (1 - ``progress_fraction``) of its best within ``progress_time``;
3. the pose estimate's uncertainty explodes: the frame-to-frame spread of theta or |q|/d* over the last
   ``spread_window`` seconds (at most SPREAD_VIEWS views; ``successive_spread``: a smooth motion adds
   only its per-frame step to it, a decomposition flipping on most views its whole jump) exceeds
   ``max_theta_spread`` / ``max_distance_spread``, or the law's own reported standard deviation
   exceeds the latter;
4. the target is seen from behind its plane: the chosen decomposition fails the sign checks
   n*^T m_i* > 0, (R n*)^T m_i > 0 (``geometry.estimate.in_front_of_target``) on every view of the
   last ``behind_time`` seconds (one noisy view near H = I trips them now and then: persistence, not
   one view, is what says the plane is behind).

Pure: the state is a value, time comes with each view.
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

from wmr_hil.errors import ConfigError

#: (low, high) of each setting, the [controller] ``envelope_*`` key's bounds (refused outside at start).
BOUNDS: dict[str, tuple[float, float]] = {
    "distance_margin": (0.01, 5.0),
    "mode_time": (0.5, 600.0),
    "progress_time": (0.5, 600.0),
    "progress_fraction": (0.0, 0.99),
    "spread_window": (0.05, 10.0),
    "max_theta_spread": (0.001, math.pi),
    "max_distance_spread": (0.001, 10.0),
    "behind_time": (0.0, 10.0),
    "start_views": (1, 1000),
    "stop_time": (0.0, 10.0),
}

#: s over which the rate of |q|/d* is measured for the stopping distance (at most SPREAD_VIEWS views).
RATE_WINDOW = 0.3

#: Views whose median is the newest (and the oldest) distance of the rate window: 5, not 3, since a
#: decomposition flipping on some views (a pitched wall 1.8 m out, 0.5 px) put 2 of 3 on the far one.
RATE_VIEWS = 5


@dataclass(frozen=True)
class EnvelopeSettings:
    """The envelope's bounds (module docstring); [controller] keys ``envelope_<field>``.

    enabled: False turns every check off (a bench test of a law alone). stop_time: s the robot takes to
    stop from the speed it has (the base driver's v_max / a_max: 1 s at 1 m/s and 1 m/s^2): check 1
    trips on the distance it will have stopped at, |q|/d* + rate stop_time / 2 (rate: the growth of
    |q|/d* over the last RATE_WINDOW), so that the robot stops within the margin, not starts stopping
    there.
    """

    enabled: bool = True
    distance_margin: float = 0.15
    mode_time: float = 12.0
    progress_time: float = 10.0
    progress_fraction: float = 0.1
    spread_window: float = 1.0
    max_theta_spread: float = 0.25
    max_distance_spread: float = 0.25
    behind_time: float = 1.0
    start_views: int = 5
    stop_time: float = 1.0

    def __post_init__(self) -> None:
        for name, (lo, hi) in BOUNDS.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not (lo <= value <= hi):
                raise ConfigError(f"envelope_{name} must be within [{lo}, {hi}], got {value!r}")
        if isinstance(self.start_views, float) and self.start_views != int(self.start_views):
            raise ConfigError(f"envelope_start_views must be an integer, got {self.start_views!r}")


class EnvelopeView(NamedTuple):
    """What the envelope reads of one measured view.

    t: s since the task started; distance: |q|/d* (units of d*); theta: rad; error: |e_t|/x_i* +
    |theta| (the progress measure); in_front: the chosen decomposition puts the target in front of
    both cameras; law_mode: the law's mode, "" for a law without modes; law_std: the law's own
    standard deviation of its estimate (same units as theta and |e_t|/x_i*), NaN if it reports none.
    """

    t: float
    distance: float
    theta: float
    error: float
    in_front: bool = True
    law_mode: str = ""
    law_std: float = math.nan


@dataclass
class EnvelopeState:
    """What the envelope remembers of a task (``envelope_step`` updates it in place, one per servo)."""

    start_distances: list[float] = field(default_factory=list)
    start_distance: float | None = None
    mode: str = ""
    mode_since: float | None = None
    best_error: float = math.inf
    best_since: float | None = None
    behind_since: float | None = None
    #: the spread window's views: (t, |change of theta|, |change of |q|/d*|) from the view before
    recent: deque[tuple[float, float, float]] = field(default_factory=lambda: deque(maxlen=SPREAD_VIEWS))
    last: tuple[float, float] | None = None  # the last view's (theta, |q|/d*)
    #: (t, |q|/d*) of the last RATE_WINDOW s, for the rate of |q|/d*
    distances: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=SPREAD_VIEWS))
    tripped: str = ""


#: median |x_k+1 - x_k| of white Gaussian noise of std s is s sqrt(2) 0.6745 (0.6745: the median of |N(0, 1)|)
MAD_SCALE = math.sqrt(2.0) * 0.6745

#: The most views the spread window holds (its median is taken every view: at 1 kHz a 1 s window
#: would hold a thousand).
SPREAD_VIEWS = 60


def successive_spread(values: list[float]) -> float:
    """The noise std of a smooth series from its successive differences: median |x_k+1 - x_k| /
    (sqrt(2) 0.6745), a robust form of von Neumann's (1941) mean square successive difference (a few
    wild views, say a flipped decomposition, do not move it; half of them do). 0 for fewer than 2."""
    if len(values) < 2:
        return 0.0
    return statistics.median(abs(b - a) for a, b in itertools.pairwise(values)) / MAD_SCALE


#: The median |N(0, 1)| times sqrt(6): median |x_k+1 - 2 x_k + x_k-1| of white noise of std 1.
SECOND_DIFFERENCE_SCALE = 0.6745 * math.sqrt(6.0)

#: Standard errors of the distance check's own estimate that the distance must exceed the limit by.
DISTANCE_CONFIDENCE = 2.0

#: The most the noise allowance adds to distance_margin, as a fraction of it: however noisy the views,
#: check 1 trips once the newest median is 1.5 margins past the start (0.225 d*: 0.45 m at d* = 2 m).
MAX_ALLOWANCE = 0.5


def second_difference_spread(values: list[float]) -> float:
    """The noise std of a series whose trend is smooth: median |x_k+1 - 2 x_k + x_k-1| / (0.6745 sqrt(6)).
    A motion at constant speed adds nothing to it (the successive spread adds its per-frame step), one
    wild view moves a median of many little. 0 for fewer than 3 values."""
    if len(values) < 3:
        return 0.0
    triples = zip(values, values[1:], values[2:], strict=False)  # the shorter slices end it
    return statistics.median(abs(c - 2.0 * b + a) for a, b, c in triples) / SECOND_DIFFERENCE_SCALE


def _surely_stopping_at(
    state: EnvelopeState, settings: EnvelopeSettings, newest: float, rate: float, k: int, span: float
) -> float:
    """Check 1's stopping distance less DISTANCE_CONFIDENCE standard errors of its own estimate, from
    the noise of the rate window's views (``second_difference_spread``): the newest median of k views
    and the start's median of start_views (together at most MAX_ALLOWANCE distance_margin), and the
    rate over ``span`` s (inf: none measured), which counts only past its own standard errors.
    Noise-free it is newest + rate stop_time / 2. Under 0.5 px, 2 m out, with a held normal a few
    degrees off, |q|/d* scatters 0.05 d* from view to view, and the medians of 3 views 0.2 s apart made
    a rate of 0.4 d*/s of it: the envelope stopped robots that stood at their start."""
    sigma = second_difference_spread([d for _, d in state.distances])
    se_median = 1.2533 * sigma  # the standard error of a median is sqrt(pi/2) that of a mean
    se_newest = se_median / math.sqrt(k)
    se_start = se_median / math.sqrt(settings.start_views)
    allowance = min(DISTANCE_CONFIDENCE * (se_newest + se_start), MAX_ALLOWANCE * settings.distance_margin)
    se_rate = math.sqrt(2.0) * se_newest / span
    surely_rate = max(rate - DISTANCE_CONFIDENCE * se_rate, 0.0)
    return newest - allowance + surely_rate * settings.stop_time / 2.0


def envelope_step(state: EnvelopeState, settings: EnvelopeSettings, view: EnvelopeView) -> str:
    """Fold one view into ``state``; the reason the envelope trips ("" while it holds). Latches: once
    tripped, every later call returns the same reason."""
    if state.tripped or not settings.enabled:
        return state.tripped
    t = view.t
    if math.isfinite(view.distance):  # else a view that measured nothing but its sign checks
        reason = _measured_checks(state, settings, view)
        if reason:
            state.tripped = reason
            return reason
    # 4. seen from behind
    if view.in_front:
        state.behind_since = None
    else:
        state.behind_since = t if state.behind_since is None else state.behind_since
        if t - state.behind_since >= settings.behind_time:
            state.tripped = f"envelope: target seen from behind its plane for {t - state.behind_since:.2f} s"
    return state.tripped


def _measured_checks(state: EnvelopeState, settings: EnvelopeSettings, view: EnvelopeView) -> str:
    """Checks 1-3 of the module docstring for a view that measured the pose; the reason, or ""."""
    t = view.t
    # 1. farther than the start by the margin
    if state.start_distance is None:
        state.start_distances.append(view.distance)
        if len(state.start_distances) >= settings.start_views:
            state.start_distance = statistics.median(state.start_distances)
    distances = state.distances
    distances.append((t, view.distance))
    while distances[0][0] < t - RATE_WINDOW:
        distances.popleft()
    # Robust to a wild view (a flipped decomposition): the medians of the newest and oldest few views.
    k = min(RATE_VIEWS, len(distances))
    newest = statistics.median(d for _, d in itertools.islice(reversed(distances), k))
    rate, span = 0.0, math.inf
    if len(distances) >= 2 * k:
        oldest = statistics.median(d for _, d in itertools.islice(distances, k))
        span = distances[-1 - k // 2][0] - distances[k // 2][0]  # between the two groups' middle views
        rate = (newest - oldest) / span if span >= 0.5 * RATE_WINDOW else 0.0
    stopped_at = newest + max(rate, 0.0) * settings.stop_time / 2.0
    limit = (state.start_distance if state.start_distance is not None else math.inf) + settings.distance_margin
    if _surely_stopping_at(state, settings, newest, rate, k, span) > limit:
        return (
            f"envelope: |q|/d* {view.distance:.3f} (stopping at {stopped_at:.3f}) past the start's "
            f"{state.start_distance:.3f} + {settings.distance_margin} (units of d*)"
        )
    # 2. a mode that lasts, or no progress
    if view.law_mode:
        if view.law_mode != state.mode or state.mode_since is None:
            state.mode, state.mode_since = view.law_mode, t
        elif t - state.mode_since > settings.mode_time:
            lasted = t - state.mode_since
            return f"envelope: law mode {view.law_mode} for {lasted:.1f} s > {settings.mode_time} s"
    else:
        if state.best_since is None or view.error < (1.0 - settings.progress_fraction) * state.best_error:
            state.best_error, state.best_since = view.error, t
        elif t - state.best_since > settings.progress_time:
            return (
                f"envelope: no progress for {t - state.best_since:.1f} s "
                f"(error {view.error:.4f}, best {state.best_error:.4f})"
            )
    # 3. the estimate's uncertainty: the robust successive spread of the window's views
    recent = state.recent
    if state.last is not None:
        recent.append((t, abs(view.theta - state.last[0]), abs(view.distance - state.last[1])))
    state.last = (view.theta, view.distance)
    while recent and recent[0][0] < t - settings.spread_window:
        recent.popleft()
    theta_spread = distance_spread = 0.0
    if len(recent) >= 5:
        theta_spread = statistics.median(r[1] for r in recent) / MAD_SCALE
        distance_spread = statistics.median(r[2] for r in recent) / MAD_SCALE
    law_std = view.law_std if math.isfinite(view.law_std) else 0.0
    if theta_spread > settings.max_theta_spread or max(distance_spread, law_std) > settings.max_distance_spread:
        return (
            f"envelope: estimate uncertain (theta spread {theta_spread:.3f} rad, |q|/d* spread "
            f"{distance_spread:.3f}, law std {law_std:.3f})"
        )
    return ""
