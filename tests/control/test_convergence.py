"""The stop criterion latches once the measurable errors stay inside their bounds for the hold time, and
their mean is inside by its standard error."""

from __future__ import annotations

import math

import pytest

from wmr_hil.control.convergence import ConvergenceCriterion, ConvergenceState, update_convergence
from wmr_hil.errors import ConfigError

CRIT = ConvergenceCriterion(translation=0.004, angle=0.006, hold_time=0.2)


def run(samples):
    state = ConvergenceState()
    history = []
    for t, inside in samples:
        state = update_convergence(state, CRIT, inside, t)
        history.append(state.converged)
    return state, history


def test_inside_uses_both_errors():
    assert CRIT.inside(0.003, 0.002, 0.005)  # |e_t|/x* = 0.0036 < 0.004
    assert not CRIT.inside(0.003, 0.003, 0.0)  # 0.0042
    assert not CRIT.inside(0.0, 0.0, -0.007)


def test_latches_after_hold_time():
    state, history = run([(0.0, True), (0.1, True), (0.19, True), (0.2, True), (0.3, False), (0.4, False)])
    assert history == [False, False, False, True, True, True]
    assert state.converged and state.inside_since == 0.0


def test_leaving_before_hold_restarts_the_clock():
    state, history = run([(0.0, True), (0.15, True), (0.16, False), (0.2, True), (0.35, True), (0.4, True)])
    assert history == [False, False, False, False, False, True]
    assert state.inside_since == 0.2


def test_zero_hold_converges_at_once():
    state = update_convergence(ConvergenceState(), ConvergenceCriterion(hold_time=0.0), True, 5.0)
    assert state.converged


def test_few_noisy_views_inside_do_not_converge_until_their_mean_is_known():
    # Each view is inside (|e_t|/x* = 0.00396 < 0.004), but two views of +-0.0028 give a mean whose
    # standard error (0.0028 per axis) puts it anywhere within 0.0079: not converged; the same views
    # over 12 frames pin the mean to 0 +- 0.0008 per axis, inside by 2 standard errors.
    crit = ConvergenceCriterion(hold_time=0.05)
    state = ConvergenceState()
    history = []
    for k in range(12):
        e = 0.0028 * (-1) ** k
        state = update_convergence(state, crit, crit.inside(e, e, 0.0), k / 30.0, (e, e, 0.0))
        history.append(state.converged)
    assert history[:2] == [False, False]  # 0.033 s: held, but two views cannot tell
    assert history[-1]
    # the hold alone (no errors given, as before) would have converged at the second view
    held = update_convergence(update_convergence(ConvergenceState(), crit, True, 0.0), crit, True, 0.06)
    assert held.converged


def test_error_stats_verdict_inside_outside_unknown():
    from wmr_hil.control.convergence import ErrorStats

    def stats(values):
        s = ErrorStats()
        for v in values:
            s = s.add(*v)
        return s

    assert stats([(0.001, 0.0, 0.001)] * 5).verdict(CRIT) == "inside"  # no spread: the mean decides
    assert stats([(0.01, 0.0, 0.0)] * 5).verdict(CRIT) == "outside"
    # mean 0.003 +- 0.003: neither inside nor outside by 2 standard errors
    noisy = stats([(0.003 + 0.0067 * (-1) ** k, 0.0, 0.0) for k in range(5)])
    e = noisy.estimate()
    assert e.n == 5 and e.e_tx_sem == pytest.approx(0.0067 * math.sqrt(5 / 4) / math.sqrt(5), rel=0.05)
    assert noisy.verdict(CRIT) == "unknown"
    assert ErrorStats().verdict(CRIT) == "unknown"


@pytest.mark.parametrize(("name", "value"), [("confidence", -1.0), ("confidence", math.nan), ("look_time", -0.1)])
def test_criterion_bounds(name, value):
    with pytest.raises(ConfigError, match=name):
        ConvergenceCriterion(**{name: value})


# --- a law's fused estimate (issue 16, item 5: converged only when the estimate's uncertainty is inside) ---

from wmr_hil.control.convergence import (  # noqa: E402
    FUSED_STD_INFLATION,
    GoalEstimate,
    goal_estimate_from_log_polar,
    range_over_depth_bound,
    update_fused_convergence,
)

CRIT2 = ConvergenceCriterion(translation=0.004, angle=0.006, hold_time=0.2, confidence=2.0)


def fused(e: float, std: float, theta: float = 0.0) -> GoalEstimate:
    return GoalEstimate(e, 0.0, theta, std, std, std)


def test_fused_verdict_inflates_the_laws_std():
    # confidence 2 times an inflation of 2: the mean must clear the bound by 4 of the law's std per axis.
    # |(0.0005 + 4 0.0005, 4 0.0005)| = 0.0032 < 0.004 and theta 4 0.0005 < 0.006: inside
    assert fused(0.0005, 0.0005).verdict(CRIT2, inflation=2.0) == "inside"
    # the same mean, std 0.0008: |(0.0037, 0.0032)| = 0.0049 > 0.004, and 0 inside it: cannot tell
    assert fused(0.0005, 0.0008).verdict(CRIT2, inflation=2.0) == "unknown"
    # taken at its word (no inflation) the law's std would have sufficed: |(0.0021, 0.0016)| = 0.0026
    assert fused(0.0005, 0.0008).verdict(CRIT2, inflation=1.0) == "inside"
    assert fused(0.02, 0.001).verdict(CRIT2, inflation=2.0) == "outside"
    assert fused(0.0, 0.0005, theta=0.005).verdict(CRIT2, inflation=2.0) == "unknown"  # 0.005 + 0.002 > 0.006
    assert fused(math.nan, 0.0005).verdict(CRIT2) == "unknown"
    # the default is the measured FUSED_STD_INFLATION
    e = fused(0.0005, 0.0006)
    assert e.verdict(CRIT2) == e.verdict(CRIT2, inflation=FUSED_STD_INFLATION)
    assert "law's estimate e_t/x* (0.0005, 0.0000) +- (0.0006, 0.0006)" in e.describe()


def inside_estimate() -> GoalEstimate:
    """Inside by confidence times the inflation (whatever it is): std 0.0005 / inflation."""
    return fused(0.0005, 0.0005 * 2.0 / FUSED_STD_INFLATION)


def test_fused_convergence_needs_the_hold_and_restarts_when_the_estimate_leaves():
    inside, vague = inside_estimate(), fused(0.0005, 0.01)
    state, history = ConvergenceState(), []
    for t, est in [(0.0, inside), (0.1, inside), (0.15, vague), (0.2, inside), (0.3, None), (0.4, inside),
                   (0.5, inside), (0.59, inside), (0.61, inside), (0.7, vague)]:  # fmt: skip
        state = update_fused_convergence(state, CRIT2, est, t)
        history.append(state.converged)
    # the vague estimate at 0.15 and the missing one at 0.3 (the law not standing) restart the clock
    assert history == [False] * 8 + [True, True]
    assert state.fused_since == 0.4 and state.inside_since is None  # the views' window untouched


def test_the_views_test_keeps_the_fused_window():
    state = update_fused_convergence(ConvergenceState(), CRIT2, inside_estimate(), 0.0)
    state = update_convergence(state, CRIT2, True, 0.05, (0.001, 0.0, 0.0))
    assert state.fused_since == 0.0 and state.inside_since == 0.05
    state = update_convergence(state, CRIT2, False, 0.1, (0.01, 0.0, 0.0))
    assert state.fused_since == 0.0 and state.inside_since is None
    state = update_fused_convergence(state, CRIT2, inside_estimate(), 0.2)
    assert state.converged


def test_goal_estimate_from_log_polar_in_the_criterions_units():
    # s = 0.002, eps = 0.003 about a point whose goal range is 1.1 x_i*: the camera is 0.0022 x_i* along
    # and 0.0033 x_i* across; theta = eps - (delta - delta*) = 0.003 - 0.001
    est = goal_estimate_from_log_polar(0.002, 0.003, 0.101, 0.1, 0.0005, 1.1)
    assert est == pytest.approx(GoalEstimate(0.0022, 0.0033, 0.002, 0.00055, 0.00055, 0.0005))


def test_range_over_depth_bound_from_the_taught_points_and_the_normal():
    m = [[1.0, 0.15, 0.1], [1.0, -0.15, 0.1], [1.0, 0.0, -0.1]]
    # a wall faced head-on: every point at x_i*, the farthest sideways has range sqrt(1 + 0.15^2) x_i*
    assert range_over_depth_bound(m, (1.0, 0.0, 0.0), 0) == pytest.approx(math.sqrt(1 + 0.15**2))
    # yawed: depths d*/(n^T m_k); point 1 is the deepest, r_1*/x_0* = sqrt(1 + m_1y^2) n^T m_0 / n^T m_1
    n = (math.cos(0.5), math.sin(0.5), 0.0)
    proj = [n[0] + n[1] * 0.15, n[0] - n[1] * 0.15, n[0]]
    assert range_over_depth_bound(m, n, 0) == pytest.approx(math.sqrt(1 + 0.15**2) * proj[0] / proj[1])
    assert range_over_depth_bound(m, (-1.0, 0.0, 0.0), 0) == math.inf  # no plane in front: no bound
