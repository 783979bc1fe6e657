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
