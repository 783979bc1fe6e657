"""The log-polar field-of-view law: coordinates, the Lyapunov decrease, convergence and visibility."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from wmr_hil.closed_loop.compare import COMPARE_STARTS, REALISTIC_ACTUATOR, realistic, with_law
from wmr_hil.closed_loop.scenario import default_scenario_dict, load_scenario, scenario_from_dict
from wmr_hil.closed_loop.simulate import run_closed_loop, summary
from wmr_hil.control.laws import make_law
from wmr_hil.control.polar_fov import (
    LogPolarState,
    PolarFovGains,
    PolarFovLaw,
    PolarFovMode,
    central_point,
    log_polar_state,
)
from wmr_hil.control.polar_state_filter import TwistFilter, TwistFilterSettings
from wmr_hil.kinematics.unicycle import Pose2D

M_STAR_Y = np.array([0.15, -0.15, 0.025, -0.1])  # the default target seen from the goal (y/x at x = 2 m)

#: The law measuring eps from theta only: the tests that feed a noisy theta with noise-free points (a
#: view's planar fit would see the exact points, ``planar_view``).
THETA_ONLY = PolarFovGains(fit_steps=0)


def test_goal_is_the_origin_of_the_log_polar_coordinates() -> None:
    st = log_polar_state(0.0, 1.0, M_STAR_Y, M_STAR_Y, 0, PolarFovGains())
    assert (st.s, st.eps, st.delta - st.delta_star) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_coordinates_match_the_geometry() -> None:
    # Robot at (-1, 0.5, 0.2), O_0 at (2, 0.3): range r = hypot(3, -0.2), azimuth of the line of sight
    # atan2(-0.2, 3); at the goal r* = hypot(2, 0.3) and the line of sight is atan2(0.3, 2).
    x, y, th = -1.0, 0.5, 0.2
    c, s = math.cos(th), math.sin(th)
    px, py = 2.0 - x, 0.3 - y
    xi, yi = c * px + s * py, -s * px + c * py
    st = log_polar_state(th, xi / 2.0, np.array([yi / xi]), np.array([0.15]), 0, PolarFovGains())
    assert st.s == pytest.approx(math.log(math.hypot(px, py) / math.hypot(2.0, 0.3)))
    assert st.eps == pytest.approx(math.atan2(py, px) - math.atan2(0.3, 2.0))


def test_lyapunov_function_never_increases_outside_reposition() -> None:
    # dV/dt = u (-s cos(delta) + eps sin(delta)) with u = v_c / r = v_c / (rho x_i*), for any x_i* > 0.
    rng = np.random.default_rng(0)
    law = PolarFovLaw()
    checked = 0
    for _ in range(2000):
        s, eps, delta = rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4)
        st = LogPolarState(s, eps, delta, 0.15, math.exp(s), -0.3, 0.4)
        law.reset()
        law.mode = PolarFovMode(rng.choice(["approach", "align"]))
        law._line = rng.uniform(-0.3, 0.3)
        v, _ = law.command(st)
        if law.mode == "reposition":
            continue
        v_dot = v / st.rho * (-s * math.cos(delta) + eps * math.sin(delta))
        assert v_dot <= 1e-12
        checked += 1
    assert checked > 300


def _law_alone(sc):
    """The law on its own bench: the servo's envelope off (EnvelopeSettings.enabled, "a bench test of a
    law alone": its 0.15 d* distance check stops REPOSITION's backing out from the side starts, which
    these tests pin) and the goal taught from 300 frames (30 noisy ones leave the goal itself 1-4 cm off
    on the 4-dot wall, servo commit f1345c7). The sweep measures the law through the whole servo."""
    servo = dataclasses.replace(sc.servo, envelope=dataclasses.replace(sc.servo.envelope, enabled=False))
    return dataclasses.replace(sc, servo=servo, sim=dataclasses.replace(sc.sim, teach_frames=300))


def _scenario(start: Pose2D, noise: float = 0.0, intrinsics: float = 0.0, duration: float = 15.0, **sim):
    data = default_scenario_dict()
    data["controller"] = {"law": "polar_fov"}
    data["sim"] = {
        "control_period": 1.0 / 30.0,
        "duration": duration,
        "pixel_noise": noise,
        "intrinsics_error": intrinsics,
        **sim,
    }
    return _law_alone(dataclasses.replace(scenario_from_dict(data), start=start))


@pytest.mark.parametrize(
    "start",
    [
        Pose2D(-0.5, 0.0, 0.0),  # straight behind
        Pose2D(-1.5, 0.5, 0.0),  # behind-left
        Pose2D(-1.2, -0.6, 0.2),  # behind-right
        Pose2D(-1.4, -0.5, 0.45),  # large heading
        Pose2D(-0.4, 0.3, 0.0),  # beside the goal, lateral error large for the distance
        Pose2D(0.4, -0.4, 0.2),  # in front of the goal, beside the target's axis
        Pose2D(-0.8, 0.8, -0.3),  # far to the side, heading away from the target
        Pose2D(-1.0, -0.8, 0.3),  # far to the other side
    ],
)
def test_converges_with_the_target_in_view(start: Pose2D) -> None:
    s = summary(run_closed_loop(_scenario(start)))
    assert s["target_visible"]
    assert s["e_t_norm"] < 0.01 and abs(s["e_o"]) < math.radians(0.5)


def test_target_stays_in_view_under_noise_and_miscalibration() -> None:
    sc = _scenario(Pose2D(-0.8, 0.8, -0.3), noise=0.5, intrinsics=0.05, duration=12.0)
    s = summary(run_closed_loop(sc))
    assert s["target_visible"]


def test_default_target_reaches_tolerance_within_15_s_under_noise() -> None:
    # The robustness case on the small 4-dot wall: 30 Hz, 0.5 px, 5 % focal error, v and w
    # saturated. One view's eps spreads 0.035 rad (7 cm at 2 m): the law stands short of the goal
    # turned to delta* until the mean of its views is good to 0.002 (or survey_max), then drives the
    # last leg. Seed 0's taught image itself puts the goal 6-13 mm to one side (the same start with
    # seeds 1-3 ends 1-5 mm off, noise-free 0.2 mm): the law ends where its views say the goal is, and
    # from the far-side start (-0.8, 0.8, -0.3) that is 13 mm off. So: every start within 2 cm and in
    # view, and all but one within the tolerance (REPOSITION's zig-zag, issue 16, changed the paths).
    reached = 0
    for start in COMPARE_STARTS:
        sc = _law_alone(dataclasses.replace(realistic(load_scenario(None), duration=15.0, actuator=False), start=start))
        s = summary(run_closed_loop(with_law(sc, "polar_fov")))
        assert s["target_visible"]
        assert s["final_distance"] < 0.02
        reached += s["time_to_tolerance"] is not None  # 1 cm / 0.5 deg reached and held to the end
    assert reached >= len(COMPARE_STARTS) - 1


def test_scenario_fills_the_image_bounds_from_the_camera() -> None:
    sc = _scenario(Pose2D(-1.0, 0.0, 0.0))
    params = sc.servo.law_params
    # 640 px wide, cx = 320, fx = 600, 20 px margin: m_y in [(320 - 619.5)/600, (320 + 0.5 - 20)/600].
    assert params["fov_y_min"] == pytest.approx((320 - 619.5) / 600)
    assert params["fov_y_max"] == pytest.approx((320.5 - 20) / 600)
    assert make_law("polar_fov", params).name == "polar_fov"


@pytest.mark.parametrize("start", [Pose2D(-1.2, -0.6, 0.2), Pose2D(-1.0, -0.8, 0.3)])
def test_a_large_target_reaches_tolerance_under_noise(start: Pose2D) -> None:
    # 16 dots over 0.8 m x 0.6 m: one view's theta spreads 0.013 rad instead of 0.032 (docs/regulator.md).
    sc = _law_alone(dataclasses.replace(realistic(load_scenario(None), duration=15.0, actuator=False), start=start))
    s = summary(run_closed_loop(with_law(sc, "polar_fov", "grid16")))
    assert s["target_visible"]
    assert s["time_to_tolerance"] is not None  # 1 cm / 0.5 deg reached and held to the end of the 15 s


def test_theta_filter_averages_at_rest_and_follows_turns() -> None:
    # theta_k+1 = theta_k + w dt exactly; measured with 0.035 rad of noise. Turning then standing, the
    # estimate follows the turn and then averages: its error ends well below one view's.
    rng = np.random.default_rng(0)
    f = TwistFilter(TwistFilterSettings(scale_std=0.0))
    theta, dt = 0.1, 1.0 / 30.0
    errors = []
    for k in range(300):
        theta_hat, _, _ = f.step(k * dt, theta + rng.normal(0.0, 0.035), 0.0, 0.0, 1.0)
        errors.append(theta_hat - theta)
        w = 0.5 if k < 60 else 0.0
        f.commanded(0.0, w)
        theta += w * dt
    assert abs(np.mean(errors[-30:])) < 0.01
    assert f.theta_std < 0.035 / 5


def test_eps_filter_keeps_its_views_through_a_turn_on_the_spot() -> None:
    # A turn on the spot moves theta by +w dt and the bearing delta by -w dt: eps = theta + delta -
    # delta* stays. The eps filter predicts with the translation only, so after standing, turning by
    # 0.5 rad with a 10 % turn error, and standing again its spread keeps shrinking, while theta's
    # grows by the turn's uncertainty.
    rng = np.random.default_rng(2)
    f = TwistFilter(TwistFilterSettings(scale_std=0.0, turn_error=0.1))
    theta, delta, dt, eps = 0.02, 0.0, 1.0 / 30.0, 0.02
    stds = []
    for k in range(240):
        f.step(k * dt, theta + rng.normal(0.0, 0.035), 0.0, delta, 1.0)
        stds.append((f.eps_std, f.theta_std))
        w = 0.5 if 90 <= k < 120 else 0.0
        f.commanded(0.0, w)
        theta += w * dt
        delta -= w * dt
    assert stds[125][0] < stds[85][0]  # the turn did not cost eps anything
    assert stds[125][1] > stds[85][1]  # but theta lost precision
    assert abs(f.eps.y - eps) < 3 * f.eps_std
    assert f.eps_std < 0.035 / math.sqrt(200)


def test_survey_restarts_eps_and_s_from_the_views_taken_standing() -> None:
    # A filter whose eps is off by 0.05 (views biased by a wrong lambda_hat while moving) and confident
    # about it; standing 60 views at the true position, the survey's mean replaces it.
    rng = np.random.default_rng(3)
    f = TwistFilter()
    f.step(0.0, 0.05, 0.01, 0.0, 1.0)
    f.eps.p00 = 1e-6
    f.begin_survey()
    for k in range(1, 61):
        f.step(k / 30.0, rng.normal(0.0, 0.035), 0.02 + rng.normal(0.0, 0.007), 0.0, 1.0)
        f.commanded(0.0, 0.0)
    se_eps, _ = f.survey_errors()
    assert se_eps == pytest.approx(0.035 / math.sqrt(60), rel=0.3)
    f.end_survey()
    assert abs(f.eps.y) < 3 * 0.035 / math.sqrt(60)
    assert f.s.y == pytest.approx(0.02, abs=3 * 0.007 / math.sqrt(60))
    assert f.eps_std == pytest.approx(se_eps)


def test_align_looks_at_the_goal_before_it_resumes() -> None:
    # Standing at the goal, turned to delta*, with eps_hat drifted to 0.015 (3 cm, past z_resume) by the
    # last leg's prediction errors: the views (true eps = 0, 0.035 rad of noise) replace it, the law
    # stays in ALIGN and reports converged instead of manoeuvring out of the goal and back.
    from wmr_hil.control.law import ServoMeasurement

    rng = np.random.default_rng(4)
    m_star = np.column_stack([np.ones(4), M_STAR_Y, np.array([0.1, 0.12, -0.15, -0.1])])
    law = PolarFovLaw(THETA_ONLY)
    modes = set()
    for k in range(300):
        meas = ServoMeasurement(
            rng.normal(0.0, 0.035), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 0.0, 0.0, m_star, m_star, 0, k / 30.0
        )
        if k == 0:
            law.mode = PolarFovMode.ALIGN
        law(meas)
        if k == 1:
            law.filter.eps.y, law.filter.eps.p00 = 0.015, 0.001**2
        modes.add(law.mode)
    assert modes == {PolarFovMode.ALIGN}
    assert law.converged
    assert abs(law.filter.eps.y) < 3 * 0.035 / math.sqrt(30)


def test_reposition_brakes_for_where_the_line_will_fit() -> None:
    # eps = 0.1, s = 0.38: the line to the goal, atan(-eps/s) = -0.26 rad, misses the box [-0.3, 0.4]
    # less the 0.04 cushion. Backing out along s it fits (0.02 inside, as _next_mode asks) at
    # s = -0.1/tan(-0.26 + 0.02) + 0.01; the way there is (s_fit - s) r with r = rho/kappa_hat.
    law = PolarFovLaw(PolarFovGains(a_limit=1.0))
    st = LogPolarState(0.38, 0.1, 0.36, 0.15, math.exp(0.38), -0.3, 0.4)  # facing REPOSITION's edge
    lo, hi = -0.3 + 0.04, 0.4 - 0.04
    way = law._reposition_way(st, lo, hi)
    assert way == pytest.approx((-0.1 / math.tan(lo + 0.02) + 0.01 - 0.38) * math.exp(0.38) / law.filter.kappa)
    v, _ = law.command(st)
    assert law.mode is PolarFovMode.REPOSITION
    assert v == pytest.approx(-math.sqrt(1.0 * way))  # 0.24 m/s instead of the law's rho k_u z = 1.4
    # Once there, it stops: nothing left to back out.
    assert law._reposition_way(LogPolarState(0.5, 0.1, -0.26, 0.15, math.exp(0.5), -0.3, 0.4), lo, hi) == 0.0


def test_s_filter_learns_the_depth_from_the_commanded_speed() -> None:
    # ds/dt = -kappa v cos(delta)/rho with kappa = 1/x_i* = 0.5 1/m; the prior says 1 1/m.
    rng = np.random.default_rng(1)
    f = TwistFilter()
    s, dt, kappa = 0.5, 1.0 / 30.0, 0.5
    for k in range(90):
        rho = math.exp(s)
        f.step(k * dt, 0.0, s + rng.normal(0.0, 0.007 * rho), 0.0, rho)
        f.commanded(0.5, 0.0)
        s -= kappa * 0.5 * dt / rho
    assert f.kappa == pytest.approx(kappa, rel=0.1)


def test_filter_parameters_are_law_parameters() -> None:
    law = make_law("polar_fov", {"theta_noise": 0.01, "k_u": 2.0})
    assert isinstance(law, PolarFovLaw)
    assert law.filter.settings.theta_noise == 0.01 and law.gains.k_u == 2.0


def _actuated(start: Pose2D, noise: float = 0.0, intrinsics: float = 0.0, duration: float = 15.0, target="scenario"):
    # The robot's actuator (compare.REALISTIC_ACTUATOR): 1 m/s^2 and 4 rad/s^2 ramps, 0.05 s motor lag,
    # one frame of latency; the scenario tells the law (a_limit, alpha_limit, actuator_lag = 1/30 + 0.05 s).
    sc = _scenario(start, noise, intrinsics, duration, **REALISTIC_ACTUATOR)
    if target == "scenario":
        return sc
    sc = dataclasses.replace(sc, servo=dataclasses.replace(sc.servo, law="fang2002", law_params={}))
    normal = dataclasses.replace(sc.servo.normal, min_translation=math.inf)  # n* held, as compare.realistic
    return with_law(dataclasses.replace(sc, servo=dataclasses.replace(sc.servo, normal=normal)), "polar_fov", target)


def _sign_changes(v: np.ndarray) -> int:
    moving = v[np.abs(v) > 0.02]
    return int(np.count_nonzero(np.diff(np.sign(moving))))


@pytest.mark.parametrize(
    "start",
    [
        Pose2D(-0.5, 0.0, 0.0),
        Pose2D(-1.0, 0.2, 0.1),
        Pose2D(-1.5, 0.5, 0.0),
        Pose2D(-1.2, -0.6, 0.2),
        Pose2D(-1.2, -0.3, 0.2),
        Pose2D(-0.6, 0.3, -0.1),
        Pose2D(-0.8, 0.8, -0.3),
        Pose2D(0.4, -0.4, 0.2),
    ],
)
def test_converges_through_ramps_lag_and_latency(start: Pose2D) -> None:
    # Before the law rate-limited itself and predicted with a delayed twist it backed away 5-20 m here.
    res = run_closed_loop(_actuated(start, duration=20.0))
    s, tr = summary(res), res.trace
    assert s["target_visible"]
    assert s["time_to_tolerance"] is not None  # 1 cm / 0.5 deg reached and held
    # REPOSITION zig-zags within its band: never farther from the goal than the start plus its reach
    # (it backed off to 2.7 m from the side starts before issue 16)
    reach = PolarFovGains().reposition_reach
    assert float(np.max(np.hypot(tr.x, tr.y))) <= math.hypot(start.x, start.y) + reach
    # forward, a cusp or two (each one reversal; 4 from in front of the goal) and in again: no chattering
    assert _sign_changes(tr.v) <= 4


def test_rate_limit_bounds_the_twist_changes() -> None:
    res = run_closed_loop(_actuated(Pose2D(-1.4, -0.5, 0.45), duration=6.0))
    dt = 1.0 / 30.0
    assert np.abs(np.diff(res.trace.v[:-1])).max() <= 1.0 * dt + 1e-9
    assert np.abs(np.diff(res.trace.w[:-1])).max() <= 4.0 * dt + 1e-9


@pytest.mark.parametrize("start", [Pose2D(-1.5, 0.5, 0.0), Pose2D(-1.0, -0.8, 0.3)])
def test_large_target_under_noise_and_actuator_keeps_view_and_settles(start: Pose2D) -> None:
    # grid16, 0.5 px, 5 % focal error and the actuator (docs/regulator.md): bounded, no chattering.
    res = run_closed_loop(_actuated(start, noise=0.5, intrinsics=0.05, duration=20.0, target="grid16"))
    s = summary(res)
    assert s["target_visible"]
    assert s["e_t_norm"] < 0.03
    assert _sign_changes(res.trace.v) <= 12


def test_law_reports_convergence_and_the_servo_stops_on_it() -> None:
    res = run_closed_loop(_actuated(Pose2D(-1.0, 0.2, 0.1)))
    assert res.converged and res.final_mode == "converged"
    law = make_law("polar_fov")
    assert isinstance(law, PolarFovLaw) and not law.converged


def test_reposition_turns_the_line_into_a_box_that_excludes_zero() -> None:
    # fx 900 with O_i at the target's edge: the box less cushion and entry margin is [0.037, 0.262], so
    # the line atan(-eps/s) must become positive. Shrinking |eps| (the lower edge, eps < 0) made -eps/s
    # tend to tan(0.017): it never fitted and the law backed away for 60 s. The upper edge turns it in.
    law = PolarFovLaw()
    st = LogPolarState(0.5, -0.0165, 0.0, 0.15, math.exp(0.5), -0.023, 0.322)
    lo, hi = -0.023 + 0.04, 0.322 - 0.04
    assert law._reposition_side(st, lo, hi, entering=True) == 1
    # Past the box's far side the lower edge turns it back; with 0 inside the box, the edge shrinking |eps|.
    st_far = LogPolarState(0.2, -0.2, 0.0, 0.15, math.exp(0.2), -0.023, 0.322)
    assert law._reposition_side(st_far, lo, hi, entering=True) == -1
    assert law._reposition_side(LogPolarState(0.5, 0.1, 0.0, 0.15, 1.6, -0.3, 0.4), -0.26, 0.36, True) == 1


def test_reposition_backs_out_at_most_its_reach() -> None:
    # REPOSITION from s = 0.5 with kappa_hat = 0.5 (r* = 2 m): the band's outer edge is the start's range
    # plus reposition_reach; past it the leg turns in (forward, along the edge that shrinks |eps|).
    law = PolarFovLaw(PolarFovGains(a_limit=math.inf))
    law.filter.s.g = 0.5
    box = (-0.3, 0.4)
    st = LogPolarState(0.5, 0.125, 0.2, 0.0, math.exp(0.5), *box)
    law.command(st)  # the line atan(-0.25) just misses the box less the cushion; backing out it fits soon
    assert law.mode is PolarFovMode.REPOSITION and law._leg == -1
    s_lo, s_hi = law._reposition_band(st)
    assert s_hi == pytest.approx(math.log(math.exp(0.5) + law.gains.reposition_reach / 2.0))
    assert s_lo == pytest.approx(math.log(1.0 - law.gains.reposition_depth))
    s_far = 1.001 * s_hi
    v, _ = law.command(LogPolarState(s_far, 0.3, -0.26, 0.0, math.exp(s_far), *box))
    assert law.mode is PolarFovMode.REPOSITION and law._leg == 1 and law._side == -1
    assert v > 0.0  # driving in along the lower edge: d eps / d(-s) = tan(delta) < 0 shrinks eps = 0.3
    # and at the inner edge (closer than (1 - reposition_depth) r*) it turns out again
    s_near = 1.001 * s_lo
    v, _ = law.command(LogPolarState(s_near, 0.3, 0.36, 0.0, math.exp(s_near), *box))
    assert law.mode is PolarFovMode.REPOSITION and law._leg == -1 and v < 0.0


def test_reposition_drives_in_when_backing_out_would_leave_the_band() -> None:
    # A narrow camera's box (+-0.15 less the cushion) and eps = 0.25 at s = 0.3: backing out, the line
    # fits only at s = 0.25/tan(0.09) (2.8 r*), far past the start plus the reach; driving in along
    # the lower edge eps shrinks by tan(0.11) per unit of s and the line (backing out to the goal) fits
    # closer than r*. The law's range then stays within [(1 - depth) r*, r_start + reach].
    law = PolarFovLaw(PolarFovGains(a_limit=math.inf))
    law.filter.s.g = 0.5
    st = LogPolarState(0.3, 0.25, -0.11, 0.0, math.exp(0.3), -0.15, 0.15)
    v, _ = law.command(st)
    assert law.mode is PolarFovMode.REPOSITION and law._leg == 1 and law._side == -1 and v > 0.0
    assert law._drive_in_way(st, -0.11, 0.11, -0.11) == math.inf  # it does not fit before the inner edge


def test_the_pole_is_the_point_whose_box_holds_zero_with_most_room() -> None:
    # The default wall seen from the goal: m_y* = 0.15, -0.15, 0.025, -0.1; the third is the most central.
    assert central_point(M_STAR_Y, PolarFovGains(fov_y_min=-0.333, fov_y_max=0.333)) == 2


def _standing_at_goal(law: PolarFovLaw, noise: float, views: int, seed: int = 4) -> None:
    from wmr_hil.control.law import ServoMeasurement

    rng = np.random.default_rng(seed)
    m_star = np.column_stack([np.ones(4), M_STAR_Y, np.array([0.1, 0.12, -0.15, -0.1])])
    law.filter.s.g = 0.5  # kappa_hat = 1/x_i* = 0.5 1/m (r* about 2 m)
    for k in range(views):
        meas = ServoMeasurement(
            rng.normal(0.0, noise), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 0.0, 0.0, m_star, m_star, 2, k / 30.0
        )
        if k == 0:
            law.mode = PolarFovMode.ALIGN
        law(meas)


def test_the_law_stops_only_when_its_standard_error_allows() -> None:
    # 0.035 rad per view at r* = 2 m: (z + 2 SE) r* <= 8 mm needs SE below 0.002, some 300-600 views.
    # After 60 views (SE 0.0045) the law keeps looking; noise-free it stops after survey_views and done_hold.
    law = PolarFovLaw(THETA_ONLY)
    _standing_at_goal(law, 0.035, 60)
    assert law.mode is PolarFovMode.ALIGN and not law.converged
    law = PolarFovLaw(THETA_ONLY)
    _standing_at_goal(law, 0.035, 900)
    assert law.converged
    law = PolarFovLaw(THETA_ONLY)
    _standing_at_goal(law, 0.0, 60)
    assert law.converged


def test_odometry_is_the_prediction_when_given() -> None:
    # ds/dt = -kappa v cos(delta)/rho: with the measured 0.1 m (std 1 mm) the s filter moves by
    # -kappa 0.1/rho whatever twist the law sent (none here), and its variance grows by (kappa 0.001/rho)^2.
    from wmr_hil.kinematics.odometry import OdometryIncrement

    f = TwistFilter()
    f.step(0.0, 0.0, 0.5, 0.0, math.exp(0.5))
    p_before = f.s.p00
    f.s.p11 = 0.0  # kappa known: only the odometry's own error
    f.s.update(0.5, 1e6)  # no information, to leave the prediction visible
    f.theta_m.update(0.0, 1e6)
    f._predict(1 / 30, 0.0, math.exp(0.5), OdometryIncrement(0.1, 0.0, 1 / 30, 0.001, 0.0))
    assert f.s.y == pytest.approx(0.5 - 1.0 * 0.1 / math.exp(0.5))
    assert f.s.p00 - p_before == pytest.approx((0.001 / math.exp(0.5)) ** 2 + 2e-4**2 / 30, rel=1e-6)
    assert f.odometry_views == 1


def test_eps_step_takes_the_bearing_lambda_hat_corrects() -> None:
    # d eps = kappa sin(delta) ds / rho about the true bearing; under a focal error k the image gives
    # atan(tan(delta)/k), and lambda_hat = k maps it back (predicted with the raw one, a last leg's eps
    # step was k - 1 off: the leg's landing error, docs/regulator.md R5).
    from wmr_hil.kinematics.odometry import OdometryIncrement

    k, raw, rho = 0.95, 0.2, math.exp(0.1)
    f = TwistFilter()
    f.step(0.0, 0.0, 0.1, raw, rho)
    f.theta_m.g, f.s.g = k, 1.0
    eps0 = f.eps.y
    f._predict(1 / 30, raw, rho, OdometryIncrement(0.1, 0.0, 1 / 30, 0.001, 0.0))
    assert f.eps.y - eps0 == pytest.approx(math.sin(math.atan(k * math.tan(raw))) * 0.1 / rho, rel=1e-9)
    assert f.eps.y - eps0 != pytest.approx(math.sin(raw) * 0.1 / rho, rel=1e-3)


def test_lambda_stays_within_three_prior_deviations() -> None:
    f = TwistFilter(TwistFilterSettings(scale_std=0.1))
    f.theta_m.g = 1.0
    f.theta_m.p01, f.theta_m.p11, f.theta_m.p00, f.theta_m.y = 0.5, 1.0, 1.0, 0.0
    f.theta_m.update(3.0)  # a wild innovation that would pull lambda far off (within the gate)
    assert 0.7 <= f.scale <= 1.3


def test_a_survey_sets_the_views_noise_from_their_spread() -> None:
    # 1 px on a target where one view's eps spreads 0.07 rad, twice the configured 0.035: after the
    # survey the filters weigh the following views by what the survey's views showed.
    rng = np.random.default_rng(5)
    f = TwistFilter()
    f.step(0.0, 0.0, 0.0, 0.0, 1.0)
    f.begin_survey()
    for k in range(1, 121):
        f.step(k / 30.0, rng.normal(0.0, 0.07), rng.normal(0.0, 0.014), 0.0, 1.0)
        f.commanded(0.0, 0.0)
    f.end_survey()
    assert f.eps.noise == pytest.approx(0.07, rel=0.2) and f.theta_m.noise == f.eps.noise
    assert f.s.noise == pytest.approx(0.014, rel=0.2)
    f.reset()
    assert f.eps.noise == 0.035


def test_the_law_reports_its_estimate_std_to_the_servo() -> None:
    # ControlLaw.estimate_std, read by the envelope (visual_servo.law_estimate_std): none before the
    # first view, then |(sigma_eps, sigma_s)| of the filters, which shrinks as the views at the goal add up.
    from wmr_hil.control.visual_servo import law_estimate_std

    law = PolarFovLaw(THETA_ONLY)
    assert law.estimate_std is None and math.isnan(law_estimate_std(law))
    _standing_at_goal(law, 0.035, 5)
    early = law_estimate_std(law)
    assert early == pytest.approx(math.hypot(law.filter.eps_std, law.filter.s.y_std))
    later = PolarFovLaw(THETA_ONLY)
    _standing_at_goal(later, 0.035, 300)
    assert law_estimate_std(later) < early


@pytest.mark.parametrize(
    "case_id",
    ["tune/polar_fov/wall/fx900/ideal/0", "tune/polar_fov/three/fx900/ideal/2", "tune/polar_fov/yawed35/fx900/ideal/1"],
)
def test_narrow_camera_starts_the_envelope_stopped_now_converge_without_backing_away(case_id: str) -> None:
    # Through the whole servo (taught n*, envelope): REPOSITION backed out 0.2-0.3 m past the start on
    # fx 900 and the envelope's 0.15 d* distance check stopped these runs; its band keeps the robot
    # within the start's distance plus reposition_reach, and the line fits after a cusp in and out.
    from wmr_hil.closed_loop.sweep import case_by_id

    case = case_by_id(case_id)
    res = run_closed_loop(scenario_from_dict(case.scenario))
    s = summary(res)
    assert s["end_reason"] == "converged" and not s["false_convergence"] and s["target_visible"]
    reach = PolarFovGains().reposition_reach
    assert float(np.max(np.hypot(res.trace.x, res.trace.y))) <= s["start_distance"] + reach


def _view_of(points: np.ndarray, pose: Pose2D, fx: float = 600.0, believed: float = 1.0) -> np.ndarray:
    from wmr_hil.closed_loop.simulate import project_target
    from wmr_hil.geometry.camera import Intrinsics, m_from_pixels

    camera = Intrinsics(fx, fx, 320.0, 240.0, 640, 480)
    return m_from_pixels(project_target(points, pose, camera).uv, camera.scaled(believed))


def test_planar_view_fits_the_pose_from_one_view() -> None:
    # Noise-free, n* exact: the fit returns the pose (x, y in units of d*) from a theta 0.05 rad off.
    # With the believed focal length 5 % long (the servo's n* then as that camera sees it), lambda_hat
    # = 1.05 maps the points back: the same heading and direction of the position (eps is an angle).
    from wmr_hil.control.polar_fov import planar_view

    along = np.array([math.sin(0.6), math.cos(0.6), 0.0])  # a plane turned 0.6 rad, through (2, 0, 0)
    normal = np.array([math.cos(0.6), -math.sin(0.6), 0.0])
    points = np.array([[2.0, 0.0, z] + b * along for b, z in ((-0.3, 0.2), (0.3, 0.25), (0.05, -0.3), (-0.2, -0.2))])
    d_star = float(normal @ points[0])
    pose = Pose2D(-0.6, 0.2, 0.15)
    fit = planar_view(_view_of(points, pose), _view_of(points, Pose2D(0.0, 0.0, 0.0)), tuple(normal), 0.2)
    assert fit is not None
    assert (fit.x * d_star, fit.y * d_star, fit.theta) == pytest.approx((pose.x, pose.y, pose.theta), abs=1e-6)
    assert fit.rss < 1e-9 and fit.dof == 5  # (the residuals before the last step)
    seen = normal * np.array([1.0, 1.05, 1.05])
    m, m_star = _view_of(points, pose, believed=1.05), _view_of(points, Pose2D(0.0, 0.0, 0.0), believed=1.05)
    scaled = planar_view(m, m_star, tuple(seen / np.linalg.norm(seen)), 0.2, scale=1.05)
    assert scaled is not None
    assert scaled.theta == pytest.approx(pose.theta, abs=1e-6)
    assert math.atan2(scaled.y, scaled.x) == pytest.approx(math.atan2(pose.y, pose.x), abs=1e-6)


def test_the_fitted_eps_scatters_less_than_thetas_on_a_tilted_target() -> None:
    # The wall turned 35 deg (the sweep's yawed35), 0.5 px, 10 cm behind the goal: eps from the view's
    # planar fit scatters some 3 times less than eps from the decomposition's theta (docs/regulator.md R4),
    # and the standard deviation the law gives it is within a factor 1.5 of its scatter.
    from wmr_hil.closed_loop.sweep import TARGETS
    from wmr_hil.control.law import ServoMeasurement
    from wmr_hil.geometry.estimate import NormalPolicy, belief_from_taught, estimate_planar_pose

    points = np.array(TARGETS["yawed35"])
    normal = (math.cos(math.radians(35)), -math.sin(math.radians(35)), 0.0)
    m_star = _view_of(points, Pose2D(0.0, 0.0, 0.0))
    exact = _view_of(points, Pose2D(-0.1, 0.02, 0.0))
    rng = np.random.default_rng(2)
    policy = NormalPolicy()
    belief = belief_from_taught(normal, 0.5, policy)
    law = PolarFovLaw()
    from_theta, fitted, stds = [], [], []
    for _ in range(300):
        m = exact.copy()
        m[:, 1:] += rng.normal(0.0, 0.5 / 600.0, (len(m), 2))
        theta = estimate_planar_pose(m, m_star, belief, policy).decomposition.theta
        from_theta.append(theta + math.atan(m[2, 1]) - math.atan(m_star[2, 1]))
        meas = ServoMeasurement(theta, (0.0, 0.0, 0.0), normal, 1.0, 0.0, 0.0, m, m_star, 2, 0.0)
        view = law._fitted_eps(meas, 2)
        fitted.append(view.eps)
        stds.append(view.std)
    assert np.std(fitted) < np.std(from_theta) / 2.5
    assert np.std(fitted) / 1.5 < np.median(stds) < 1.5 * np.std(fitted)


def test_without_a_fit_eps_is_measured_from_theta() -> None:
    law = PolarFovLaw(THETA_ONLY)
    from wmr_hil.control.law import ServoMeasurement

    m_star = np.column_stack([np.ones(4), M_STAR_Y, np.array([0.1, 0.12, -0.15, -0.1])])
    meas = ServoMeasurement(0.01, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 0.0, 0.0, m_star, m_star, 2, 0.0)
    assert law._fitted_eps(meas, 2) is None
    law(meas)
    assert law.filter.fitted_views == 0
    assert law.filter.eps.y == pytest.approx(0.01)


def test_fitted_views_aim_the_last_leg_sooner_on_a_tilted_wall() -> None:
    # The wall turned 35 deg, 0.5 px, 5 % focal error, through the whole servo: with eps from each view's
    # planar fit the survey short of the goal reaches survey_std and ends (about 1.8 s with its turn)
    # instead of standing survey_max, and the run is within 1 cm / 0.5 deg seconds sooner than with
    # eps from theta (fit_steps 0: 10.5 s).
    from wmr_hil.closed_loop.sweep import case_by_id

    times, surveys = {}, {}
    for steps in (3, 0):
        case = case_by_id("tune/polar_fov/yawed35/fx600/noisy/2")
        case.scenario["controller"]["fit_steps"] = steps
        s = summary(run_closed_loop(scenario_from_dict(case.scenario)))
        assert s["time_to_tolerance"] is not None and not s["false_convergence"] and s["target_visible"]
        times[steps], surveys[steps] = s["time_to_tolerance"], s["law_frames"]["survey"]
    survey_max_frames = PolarFovGains().survey_max * 30
    assert surveys[3] < 0.75 * survey_max_frames < surveys[0]
    assert times[3] < times[0] - 2.0


@pytest.mark.parametrize("key, value", [("fit_steps", 21), ("fit_steps", -1), ("fit_noise_floor", 0.0)])
def test_a_fit_setting_out_of_its_bounds_is_refused_naming_it(key: str, value: float) -> None:
    from wmr_hil.errors import ConfigError

    data = default_scenario_dict()
    data["controller"] = {"law": "polar_fov", key: value}
    with pytest.raises(ConfigError, match=rf"\[controller\] {key} must"):
        scenario_from_dict(data)


def test_the_pole_is_found_again_when_the_taught_points_move_a_little() -> None:
    """The servo's online tilt correction levels the taught points once more mid-task: the law's pole is
    the same taught point at its new place (found in review: exact equality lost it, and the law fell
    back to the servo's point with its filters still about the old pole)."""
    from wmr_hil.control.law import ServoMeasurement

    law = PolarFovLaw()
    m_star = np.column_stack([np.ones(4), M_STAR_Y, np.array([0.1, 0.12, -0.15, -0.1])])
    meas = ServoMeasurement(0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 0.0, 0.0, m_star, m_star, 0, 0.0)
    row, _ = law._pole(meas)
    moved = m_star.copy()
    moved[:, 2] += 0.004  # a 0.2 deg pitch correction
    again = ServoMeasurement(0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 0.0, 0.0, moved, moved, 0, 0.0)
    assert law._pole(again)[0] == row
    gone = np.delete(moved, row, axis=0)  # the pole left the view: another point is not taken for it
    away = ServoMeasurement(0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 1.0, 0.0, 0.0, gone, gone, 0, 0.0)
    assert law._pole(away)[0] == 0  # the servo's point
