"""The stop criterion latches once the measurable errors stay inside their bounds for the hold time."""

from __future__ import annotations

from wmr_hil.control.convergence import ConvergenceCriterion, ConvergenceState, update_convergence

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
