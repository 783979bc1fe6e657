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
