"""Theorem 1 in the noise-free closed loop: V = |e_t|^2/2 never increases, and the errors shrink."""

from __future__ import annotations

import dataclasses
import math
import typing

import numpy as np
import pytest

from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.closed_loop.simulate import project_target, run_closed_loop, summary, time_to_tolerance
from wmr_hil.kinematics.unicycle import Pose2D

POINTS = [[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]]


def scenario(start, control_period, duration):
    # Field of view off: the theorem says nothing about the target leaving the image. The paper's
    # k_w2 = 300 swings the heading a lot, so starts are picked that keep the target in front.
    return scenario_from_dict(
        {
            "target": {"points": POINTS},
            "start": dict(zip(("x", "y", "theta"), start, strict=True)),
            "sim": {"field_of_view": False, "control_period": control_period, "duration": duration},
        }
    )


@pytest.mark.parametrize(
    "start, dt", [((-0.8, -0.4, -0.2), 0.005), ((-0.5, -0.2, 0.3), 0.01)], ids=["paper-like", "coarse"]
)
def test_theorem_1_lyapunov_never_increases(start, dt):
    sc = scenario(start, dt, 12.0)
    result = run_closed_loop(sc)
    tr = result.trace
    assert set(tr.modes) == {"running"}  # every step measured and controlled
    assert (tr.n_visible == 4).all()
    V = 0.5 * tr.e_t**2
    dV = np.diff(V)
    # Zero-order hold: over one period (v, w) is constant while e_tx(s) = e0 + a s drifts, so
    # dV = -(k_v e0 / x*) (e0 dt + a dt^2 / 2), whose largest positive value (at e0 = -a dt / 4) is
    # k_v a^2 dt^3 / (16 x*), a = de_tx/dt = -v + w e_ty bounded by |v| + |w| |e_t| (eq. 24).
    # Saturation scales v by k <= 1 and only shrinks this. Measured: 1.2e-10 (dt = 5 ms), <= 3e-11
    # (dt = 10 ms), well inside the bound (~1e-8) and inside 1e-9.
    a_max = float(np.max(np.abs(tr.v) + np.abs(tr.w) * tr.e_t))
    k_v, x_star = 1.0, POINTS[0][0]
    zoh_bound = k_v * a_max**2 * dt**3 / (16.0 * x_star)
    assert dV.max() <= zoh_bound + 1e-15
    assert dV.max() <= 1e-9
    # The errors shrink: V falls by > 95 %, e_tx -> 0 (Barbalat), and e_o stays bounded (Remark 2).
    assert V[-1] < 0.05 * V[0]
    assert abs(tr.e_t[-1]) < abs(tr.e_t[0])
    assert np.abs(tr.e_o).max() < 1.2  # measured 1.09 rad: k_w2 = 300 swings the heading
    last_second = tr.t > tr.t[-1] - 1.0
    assert np.abs(tr.e_t[last_second]).max() < 0.25 * tr.e_t[0]


def test_stops_when_converged():
    # From a start close to the goal the servo converges and the run stops early.
    sc = scenario((-0.05, 0.0, 0.0), 0.01, 30.0)
    result = run_closed_loop(sc)
    s = summary(result)
    assert result.converged and s["final_mode"] == "converged"
    assert s["steps"] < 3000 and s["duration"] < 30.0
    assert s["e_t_norm"] < 0.02 and abs(s["e_o"]) < 0.01


def test_project_target_sees_only_points_in_front():
    sc = scenario((-0.8, -0.4, -0.2), 0.01, 1.0)
    img = project_target(sc.target_points, Pose2D(0.0, 0.0, 0.0), sc.camera)
    assert img.visible.all() and np.isfinite(img.uv).all()
    behind = project_target(sc.target_points, Pose2D(3.0, 0.0, 0.0), sc.camera, field_of_view=False)
    assert not behind.visible.any() and np.isnan(behind.uv).all()
    # Turned 90 degrees: in front of nothing within the image, but the unbounded sensor still sees some.
    turned = Pose2D(0.0, 0.0, 1.2)
    assert not project_target(sc.target_points, turned, sc.camera).visible.any()


def test_time_to_tolerance():
    sc = scenario((-0.8, -0.4, -0.2), 0.01, 1.0)
    tr = run_closed_loop(sc).trace
    assert time_to_tolerance(tr, 10.0, 10.0) == 0.0
    assert time_to_tolerance(tr, 1e-6, 1e-6) is None
    trace = dataclasses.replace(tr, e_t=np.where(tr.t < 0.5, 1.0, 0.0), e_o=np.zeros_like(tr.t))
    assert time_to_tolerance(trace, 0.1, 0.1) == pytest.approx(0.5, abs=0.011)


class _RecordingServo:
    """Wraps simulate's VisualServo to keep the odometry each update is given."""

    seen: typing.ClassVar[list] = []

    @classmethod
    def install(cls, monkeypatch):
        import wmr_hil.closed_loop.simulate as simulate

        real = simulate.VisualServo
        cls.seen = []

        class Recording(real):
            def update(self, ids, m, t_now, odometry=None):
                cls.seen.append(odometry)
                return super().update(ids, m, t_now, odometry)

        monkeypatch.setattr(simulate, "VisualServo", Recording)
        return cls.seen


EXACT = {"odometry_radius_error": 0.0, "odometry_track_error": 0.0, "odometry_slip": 0.0, "odometry_slip_turn": 0.0}
REALISTIC = {"a_max": 1.0, "alpha_max": 4.0, "motor_tau": 0.05, "latency_periods": 1}


def odometry_scenario(law="polar_fov", **sim):
    return scenario_from_dict(
        {
            "target": {"points": POINTS},
            "start": {"x": -1.0, "y": 0.2, "theta": 0.1},
            "controller": {"law": law},
            "sim": {"control_period": 1 / 30, "duration": 4.0, **sim},
        }
    )


@pytest.mark.parametrize("actuator", [{}, REALISTIC], ids=["ideal", "actuator"])
def test_exact_odometry_is_the_true_motion_between_updates(monkeypatch, actuator):
    """With an error-free model the increments, chained as arcs from the start, are the true poses."""
    from wmr_hil.kinematics.odometry import pose_after_arc

    seen = _RecordingServo.install(monkeypatch)
    result = run_closed_loop(odometry_scenario(**EXACT, **actuator))
    tr = result.trace
    assert seen[0] is None and all(inc is not None for inc in seen[1:])
    worst = 0.0
    for k, inc in enumerate(seen[1:], start=1):
        assert inc.dt == pytest.approx(1 / 30)
        pose = pose_after_arc(Pose2D(tr.x[k - 1], tr.y[k - 1], tr.theta[k - 1]), inc.ds, inc.dtheta)
        assert pose.theta == pytest.approx(tr.theta[k], abs=1e-12)
        worst = max(worst, math.hypot(pose.x - tr.x[k], pose.y - tr.y[k]))
    # One period of the actuator is many sub-arcs summed into one: second order in the change of
    # curvature over 33 ms (measured: 2.3e-6 m at most); without the actuator the arc is exact.
    assert worst <= (1e-5 if actuator else 1e-12)
    assert summary(result)["odometry"] is True


def test_radius_error_lengthens_the_measured_path(monkeypatch):
    seen = _RecordingServo.install(monkeypatch)
    sim = {**EXACT, "odometry_radius_error": 0.02}
    result = run_closed_loop(odometry_scenario(**sim))
    tr = result.trace
    true_path = float(np.sum(tr.v[:-1]) / 30)  # the held twist over each period, no actuator
    assert sum(inc.ds for inc in seen[1:]) == pytest.approx(1.02 * (true_path - tr.v[-2] / 30), rel=1e-9)


def test_without_odometry_the_servo_gets_none_and_the_figures_are_the_same(monkeypatch):
    """fang2002 does not read odometry: with or without it the run is the same (the slip has its own
    random stream, so the image noise is unchanged)."""
    seen = _RecordingServo.install(monkeypatch)
    noisy = {"pixel_noise": 0.5, "seed": 3, **REALISTIC}
    without = summary(run_closed_loop(odometry_scenario("fang2002", odometry=False, **noisy)))
    assert set(seen) == {None} and without["odometry"] is False
    with_odometry = summary(run_closed_loop(odometry_scenario("fang2002", **noisy)))
    assert with_odometry["odometry"] is True
    assert {k: v for k, v in with_odometry.items() if k != "odometry"} == {
        k: v for k, v in without.items() if k != "odometry"
    }


def test_the_sweeps_noodom_condition_is_actuator_without_odometry():
    from wmr_hil.closed_loop import sweep

    draw = sweep.draw_case("tune", "wall", "fx600", 0)
    actuator = sweep.case_scenario("polar_fov", "wall", "fx600", "actuator", draw)
    noodom = sweep.case_scenario("polar_fov", "wall", "fx600", "noodom", draw)
    assert noodom["sim"] == {**actuator["sim"], "odometry": False}
    assert scenario_from_dict(actuator).sim.odometry is True
