"""Theorem 1 in the noise-free closed loop: V = |e_t|^2/2 never increases, and the errors shrink."""

from __future__ import annotations

import dataclasses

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
