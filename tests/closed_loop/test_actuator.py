"""The sim's actuator model: command delay, acceleration ramp and motor lag, against closed forms."""

from __future__ import annotations

import dataclasses
import math

import pytest

from wmr_hil.closed_loop.scenario import SimSettings, default_scenario_dict, scenario_from_dict
from wmr_hil.closed_loop.simulate import Actuator
from wmr_hil.errors import ConfigError
from wmr_hil.kinematics.unicycle import Pose2D


def _drive(sim: SimSettings, v: float, w: float, duration: float) -> tuple[Pose2D, Actuator]:
    act = Actuator(sim)
    pose = Pose2D(0.0, 0.0, 0.0)
    act.command(0.0, v, w)
    steps = round(duration / sim.control_period)
    for k in range(steps):
        pose = act.advance(pose, k * sim.control_period, sim.control_period)
    return pose, act


def test_ramp_reaches_the_speed_at_a_max_and_travels_the_trapezoid() -> None:
    # From rest toward 1 m/s at 1 m/s^2: v(t) = t for 1 s, then 1; x(2 s) = 0.5 + 1 = 1.5 m.
    sim = SimSettings(control_period=0.02, a_max=1.0)
    pose, act = _drive(sim, 1.0, 0.0, 2.0)
    assert pose.x == pytest.approx(1.5, abs=1e-9)
    assert act.realised == pytest.approx((1.0, 0.0))


def test_motor_lag_integrates_the_first_order_response() -> None:
    # Step to 0.5 m/s through a lag tau: x(T) = 0.5 (T - tau (1 - exp(-T/tau))).
    tau, T = 0.05, 0.3
    pose, act = _drive(SimSettings(control_period=0.01, motor_tau=tau), 0.5, 0.0, T)
    assert pose.x == pytest.approx(0.5 * (T - tau * (1.0 - math.exp(-T / tau))), rel=1e-9)
    assert act.realised[0] == pytest.approx(0.5 * (1.0 - math.exp(-T / tau)))


def test_latency_delays_the_command() -> None:
    # 2 periods of 10 ms plus 5 ms: the robot stands for 25 ms, then turns at 1 rad/s.
    sim = SimSettings(control_period=0.01, latency_periods=2, latency=0.005)
    assert sim.command_delay == pytest.approx(0.025)
    pose, _ = _drive(sim, 0.0, 1.0, 0.1)
    assert pose.theta == pytest.approx(0.075, abs=1e-9)


def test_defaults_are_the_ideal_actuator() -> None:
    assert not SimSettings().actuated
    assert SimSettings(alpha_max=4.0).actuated


def test_scenario_reads_the_actuator_keys() -> None:
    data = default_scenario_dict()
    data["sim"] = {"a_max": 1, "alpha_max": 4.0, "motor_tau": 0.05, "latency_periods": 1}
    sim = scenario_from_dict(data).sim
    assert (sim.a_max, sim.alpha_max, sim.motor_tau, sim.latency_periods) == (1.0, 4.0, 0.05, 1)
    for bad in ({"a_max": 0.0}, {"motor_tau": -0.1}, {"latency_periods": -1}):
        with pytest.raises(ConfigError):
            scenario_from_dict({**data, "sim": bad})


def test_closed_loop_with_the_actuator_records_the_realised_twist() -> None:
    from wmr_hil.closed_loop.simulate import run_closed_loop

    data = default_scenario_dict()
    data["sim"] = {"control_period": 1.0 / 30.0, "duration": 0.5, "a_max": 1.0, "motor_tau": 0.05}
    sc = dataclasses.replace(scenario_from_dict(data), start=Pose2D(-0.5, 0.0, 0.0))
    tr = run_closed_loop(sc).trace
    assert tr.v_real is not None
    assert abs(tr.v_real[1]) <= 1.0 / 30.0 + 1e-12  # one period of ramp from rest


def _reference_advance(act_state: dict, sim: SimSettings, pose: Pose2D, t: float, dt: float) -> Pose2D:
    """The actuator's arithmetic before it used ``kinematics.limits`` (its own step and ramp mean)."""
    from wmr_hil.kinematics.unicycle import integrate_unicycle_exact

    n = max(1, math.ceil(dt / 0.001 - 1e-9))
    h = dt / n
    decay = math.exp(-h / sim.motor_tau) if sim.motor_tau > 0 else 0.0
    for k in range(n):
        t_k = t + k * h
        while act_state["pending"] and act_state["pending"][0][0] <= t_k + 1e-9:
            _, v_c, w_c = act_state["pending"].pop(0)
            act_state["target"] = (v_c, w_c)
        ramp, mean, realised = [], [], []
        for y0, r0, target, rate in zip(
            act_state["realised"], act_state["ramp"], act_state["target"], (sim.a_max, sim.alpha_max), strict=True
        ):
            r1 = r0 + min(max(target - r0, -rate * h), rate * h)
            tau_r = min(abs(target - r0) / rate, h) if math.isfinite(rate) else 0.0
            u = r0 + (r1 - r0) * (1.0 - 0.5 * tau_r / h)
            ramp.append(r1)
            if sim.motor_tau > 0:
                realised.append(u + (y0 - u) * decay)
                mean.append(u + (y0 - u) * sim.motor_tau * (1.0 - decay) / h)
            else:
                realised.append(r1)
                mean.append(u)
        act_state["ramp"], act_state["realised"] = tuple(ramp), tuple(realised)
        pose = integrate_unicycle_exact(pose, mean[0], mean[1], h)
    return pose


@pytest.mark.parametrize(
    "sim",
    [
        SimSettings(control_period=1 / 30, a_max=1.0, alpha_max=4.0, motor_tau=0.05, latency_periods=1),
        SimSettings(control_period=0.02, a_max=0.5, latency=0.013),
        SimSettings(control_period=1 / 30, alpha_max=2.0, motor_tau=0.02),
    ],
    ids=["robot", "ramp-latency", "alpha-lag"],
)
def test_the_shared_limiter_moves_the_robot_as_the_old_arithmetic(sim: SimSettings) -> None:
    # Random twists, some reached within a sub-step and some not: the shared ramp_axis_with_mean gives
    # the same poses and realised twists as the actuator's former own step and mean, to 1e-12.
    import numpy as np

    rng = np.random.default_rng(7)
    act, ref = Actuator(sim), {"pending": [], "target": (0.0, 0.0), "ramp": (0.0, 0.0), "realised": (0.0, 0.0)}
    pose = ref_pose = Pose2D(-1.0, 0.2, 0.1)
    for k in range(150):
        t = k * sim.control_period
        v, w = (float(rng.uniform(-1, 1)), float(rng.uniform(-2, 2))) if k % 7 else (0.0, 0.0)
        act.command(t, v, w)
        ref["pending"].append((t + sim.command_delay, v, w))
        pose = act.advance(pose, t, sim.control_period)
        ref_pose = _reference_advance(ref, sim, ref_pose, t, sim.control_period)
        assert (pose.x, pose.y, pose.theta) == pytest.approx((ref_pose.x, ref_pose.y, ref_pose.theta), abs=1e-12)
        assert act.realised == pytest.approx(ref["realised"], abs=1e-12)
