"""One servo step: image points in, a saturated eq. (27) twist and a mode out."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tests.geometry.scenes import Scene
from wmr_hil.control.convergence import ConvergenceCriterion
from wmr_hil.control.envelope import EnvelopeSettings
from wmr_hil.control.fang2002 import Fang2002Gains, fang2002_velocity
from wmr_hil.control.law import ServoMeasurement
from wmr_hil.control.visual_servo import (
    ServoConfig,
    ServoMode,
    ServoOutput,
    VisualServo,
    running_output_reference,
)
from wmr_hil.errors import ConfigError

POINTS = np.array([[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]])
WALL = np.array([1.0, 0.0, 0.0])
WIDE = ServoConfig(v_max=100.0, w_max=1000.0)
#: Views of random poses jump as no robot moves: the envelope (tested in test_envelope) would stop them.
NO_ENVELOPE = EnvelopeSettings(enabled=False)


def scene(x, y, theta) -> Scene:
    return Scene(WALL, 2.0, POINTS, x, y, theta)


def servo(config=WIDE) -> VisualServo:
    s = scene(0.0, 0.0, 0.0)
    v = VisualServo([0, 1, 2, 3], s.m_star, config)
    v.start(0.0)
    return v


def test_running_step_is_eq25_of_the_true_pose():
    s = scene(-0.8, -0.4, -0.2)
    out = servo().update([0, 1, 2, 3], s.m, t_now=1.3)
    assert out.mode is ServoMode.RUNNING and out.reason == ""
    e_tx, e_ty = s.q_over_d_star[:2] * s.d_star
    x_star = POINTS[0, 0]
    g = Fang2002Gains()
    assert out.theta == pytest.approx(-0.2, abs=1e-9)
    assert (out.e_tx, out.e_ty) == pytest.approx((e_tx / x_star, e_ty / x_star), abs=1e-9)
    assert out.depth_ratio == pytest.approx(s.points[0, 0] / x_star, rel=1e-9)
    assert out.disagreement == pytest.approx(0.0, abs=1e-9)
    v = g.k_v * e_tx / x_star
    w = -g.k_w1 * s.theta + g.k_w2 * (e_ty / x_star) ** 2 * math.sin(1.3)
    assert (out.v_c, out.w_c) == pytest.approx((v, w), abs=1e-8)
    assert out.normal_source == "prior" and out.n_points == 4 and out.point == 0


def test_saturation_keeps_the_direction():
    s = scene(-0.8, -0.4, -0.2)
    out = servo(ServoConfig(v_max=0.05, w_max=0.1)).update([0, 1, 2, 3], s.m, t_now=1.3)
    assert abs(out.v_c) <= 0.05 and abs(out.w_c) <= 0.1 + 1e-12
    assert out.v_c * out.w_raw == pytest.approx(out.w_c * out.v_raw, abs=1e-12)
    assert math.copysign(1, out.v_c) == math.copysign(1, out.v_raw)


def test_ids_select_and_reorder_points():
    s = scene(-0.5, 0.2, 0.1)
    order = [3, 1, 0, 2]
    a = servo().update([0, 1, 2, 3], s.m, 0.5)
    b = servo().update(order, s.m[order], 0.5)
    assert (b.v_c, b.w_c) == pytest.approx((a.v_c, a.w_c), abs=1e-12)
    # Untaught ids are ignored.
    c = servo().update([0, 1, 2, 3, 99], np.vstack([s.m, [1.0, 0.0, 0.1]]), 0.5)
    assert (c.v_c, c.w_c) == pytest.approx((a.v_c, a.w_c), abs=1e-12)


def test_other_point_when_o_i_is_hidden():
    s = scene(-0.5, 0.2, 0.1)
    out = servo().update([1, 2, 3], s.m[1:], 0.5)
    assert out.mode is ServoMode.RUNNING and out.point == 1
    ratio = s.points[1, 0] / POINTS[1, 0]
    expected = fang2002_velocity(s.theta, ratio, s.m[1, 1], s.m_star[1, 1], 0.5, Fang2002Gains())
    assert (out.v_c, out.w_c) == pytest.approx(expected, abs=1e-8)


def test_lost_and_degenerate_give_zero_twist():
    s = scene(-0.5, 0.2, 0.1)
    lost = servo().update([0, 1], s.m[:2], 0.1)
    assert lost.mode is ServoMode.LOST and (lost.v_c, lost.w_c) == (0.0, 0.0)
    assert "2 taught points in view, 3 needed" in lost.reason
    bad = s.m.copy()
    bad[2, 1] = np.nan
    deg = servo().update([0, 1, 2, 3], bad, 0.1)
    assert deg.mode is ServoMode.DEGENERATE and (deg.v_c, deg.w_c) == (0.0, 0.0)
    assert "NaN" in deg.reason


def test_inconsistent_depth_ratios_stop_the_robot():
    # A non-planar motion (the camera rose 0.1 m): the points' heights change, eq. (15) no longer holds.
    s = scene(-0.5, 0.2, 0.1)
    P = s.points - [0.0, 0.0, 0.1]
    out = servo(ServoConfig(max_depth_ratio_disagreement=0.01)).update([0, 1, 2, 3], P / P[:, :1], 0.1)
    assert out.mode is ServoMode.INCONSISTENT and (out.v_c, out.w_c) == (0.0, 0.0)
    assert "depth ratios disagree" in out.reason


def test_converges_at_the_goal_and_latches():
    s = scene(0.0, 0.0, 0.0)
    v = servo(ServoConfig(convergence=ConvergenceCriterion(hold_time=0.2)))
    modes = [v.update([0, 1, 2, 3], s.m_star, t).mode for t in (0.0, 0.1, 0.2, 0.3)]
    assert modes == [ServoMode.RUNNING, ServoMode.RUNNING, ServoMode.CONVERGED, ServoMode.CONVERGED]
    far = scene(-0.5, 0.2, 0.1)
    out = v.update([0, 1, 2, 3], far.m, 0.4)
    assert out.mode is ServoMode.CONVERGED and (out.v_c, out.w_c) == (0.0, 0.0) and v.converged
    v.start(1.0)  # a new task clears it
    assert v.update([0, 1, 2, 3], far.m, 1.0).mode is ServoMode.RUNNING


def test_bad_configuration():
    m_star = scene(0.0, 0.0, 0.0).m_star
    with pytest.raises(ConfigError, match="unique"):
        VisualServo([0, 0, 1, 2], m_star)
    with pytest.raises(ConfigError, match=r"controller\.point 7"):
        VisualServo([0, 1, 2, 3], m_star, ServoConfig(point=7))
    with pytest.raises(ConfigError, match="v_max"):
        ServoConfig(v_max=0.0)


def test_running_output_is_a_plain_frozen_servo_output():
    # The running step builds its output without the dataclass __init__ (speed): it must be the same value.
    s = scene(-0.8, -0.4, -0.2)
    out = servo().update([0, 1, 2, 3], s.m, t_now=1.3)
    rebuilt = ServoOutput(**{f.name: getattr(out, f.name) for f in dataclasses.fields(ServoOutput)})
    assert out == rebuilt and repr(out) == repr(rebuilt) and hash(out) == hash(rebuilt)
    measured = tuple(getattr(out, f.name) for f in dataclasses.fields(ServoOutput))[4:15]
    reference = running_output_reference(out.v_c, out.w_c, measured, out.v_raw, out.w_raw)  # type: ignore[arg-type]
    assert out == reference and repr(out) == repr(reference) and hash(out) == hash(reference)
    assert all(type(x) is float for x in (out.v_c, out.w_c, out.theta, out.e_tx, out.e_ty, out.depth_ratio))
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.v_c = 0.0  # type: ignore[misc]


def test_refine_every_must_be_a_positive_integer() -> None:
    from wmr_hil.geometry.estimate import NormalPolicy

    for bad in (0, -1, 1.5, True):
        with pytest.raises(ConfigError, match="refine_every"):
            NormalPolicy(refine_every=bad)


def test_held_normal_steps_without_refinement_give_the_refined_answer() -> None:
    # Noise-free views of a tilted plane: once n* is held, fitting a view with it directly (the steps
    # refine_every skips) must give the same twist as refining n* on every view.
    from tests.geometry.scenes import moved, random_scene
    from wmr_hil.geometry.estimate import NormalPolicy

    rng = np.random.default_rng(11)
    scene = random_scene(rng, tilted=True, n_points=5)
    ids = list(range(len(scene.m_star)))
    exact = NormalPolicy(min_votes=1.0, dominance=2.0, cluster_deg=2.0, separate_deg=6.0)
    servos = [
        VisualServo(
            ids, scene.m_star, ServoConfig(normal=dataclasses.replace(exact, refine_every=k), envelope=NO_ENVELOPE)
        )
        for k in (1, 4)
    ]
    for s in servos:
        s.start(0.0)
    compared = 0
    for step in range(24):
        outs = [s.update(ids, scene.m, 0.01 * step) for s in servos]
        if all(o.normal_source == "held" for o in outs):
            compared += 1
            assert outs[0].mode == outs[1].mode
            assert outs[1].theta == pytest.approx(outs[0].theta, abs=1e-9)
            assert outs[1].v_raw == pytest.approx(outs[0].v_raw, abs=1e-9)
            assert outs[1].w_raw == pytest.approx(outs[0].w_raw, abs=1e-9)
        scene = moved(rng, scene)
    assert compared >= 20


def test_running_output_and_measurement_carry_every_field() -> None:
    # The output is built by filling its __dict__ (speed): every field must be there, not left to a class
    # default; the measurement is a NamedTuple of the same values.
    seen = []

    class Capture:
        name, converged = "capture", False

        def reset(self) -> None: ...

        def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
            seen.append(meas)
            return 0.1, 0.2

    s = scene(-0.8, -0.4, -0.2)
    v = VisualServo([0, 1, 2, 3], s.m_star, WIDE, law=Capture())
    v.start(0.0)
    out = v.update([0, 1, 2, 3], s.m, 1.3)
    assert set(vars(out)) == {f.name for f in dataclasses.fields(ServoOutput)}
    (meas,) = seen
    assert isinstance(meas, ServoMeasurement)
    assert (meas.theta, meas.depth_ratio, meas.point, meas.t) == (out.theta, out.depth_ratio, 0, 1.3)
    assert meas.n_star == out.n_star and (meas.e_tx, meas.e_ty) == (out.e_tx, out.e_ty)
    np.testing.assert_array_equal(meas.m, s.m)
    np.testing.assert_array_equal(meas.m_star, s.m_star)
    with pytest.raises(AttributeError):
        meas.theta = 0.0  # type: ignore[misc]


def _reference_target(m_star):
    """planar_target without its fast paths: the homography by the pass over the points."""
    from wmr_hil.geometry.homography import planar_target

    return dataclasses.replace(planar_target(m_star), m_star_inverse=None, features=None)


@pytest.mark.parametrize("n_points", [3, 4, 16])
def test_fast_path_steps_equal_the_reference_path(monkeypatch, n_points) -> None:
    # Seeded random poses of a tilted target, with pixel noise: a servo on the fast paths (three-point
    # exact solve, matrix-product sums) and one on the pass over the points give the same steps, through
    # unresolved, held and refined n* (a policy that resolves within a few views).
    from tests.geometry.scenes import moved, random_scene
    from wmr_hil.control import visual_servo
    from wmr_hil.geometry.estimate import NormalPolicy

    rng = np.random.default_rng(30 + n_points)
    s = random_scene(rng, tilted=True, n_points=n_points)
    ids = list(range(n_points))
    config = dataclasses.replace(WIDE, normal=NormalPolicy(min_votes=3.0, dominance=2.0), envelope=NO_ENVELOPE)
    fast = VisualServo(ids, s.m_star, config)
    with monkeypatch.context() as patch:
        patch.setattr(visual_servo, "planar_target", _reference_target)
        reference = VisualServo(ids, s.m_star, config)
        reference.update(ids, s.m, 0.0)  # the view (and its target) is prepared on first sight
    fast.update(ids, s.m, 0.0)
    sources = set()
    for step in range(1, 60):
        s = moved(rng, s)
        m = s.m + np.concatenate([np.zeros((n_points, 1)), rng.normal(0, 1e-3, (n_points, 2))], axis=1)
        a, b = fast.update(ids, m, 0.01 * step), reference.update(ids, m, 0.01 * step)
        assert (a.mode, a.reason, a.normal_source, a.point) == (b.mode, b.reason, b.normal_source, b.point)
        for name in ("theta", "e_tx", "e_ty", "depth_ratio", "depth_ratio_eq15", "v_raw", "w_raw", "v_c", "w_c"):
            assert getattr(a, name) == pytest.approx(getattr(b, name), abs=1e-8, nan_ok=True), name
        np.testing.assert_allclose(a.n_star, b.n_star, atol=1e-8)
        sources.add(a.normal_source)
    assert {"held", "unique"} <= sources or {"held", "prior"} <= sources


@pytest.mark.parametrize("n_points", [3, 4, 16])
def test_degenerate_views_are_named_on_every_path(n_points) -> None:
    from tests.geometry.scenes import random_scene

    rng = np.random.default_rng(40 + n_points)
    s = random_scene(rng, tilted=False, n_points=n_points)
    ids = list(range(n_points))
    for bad, value, reason in (((1, 1), np.nan, "NaN"), ((0, 2), None, "opposite signs"), ((2, 0), -1.0, "behind")):
        m = s.m.copy()
        m[bad] = -m[bad] if value is None else value
        v = VisualServo(ids, s.m_star, WIDE)
        out = v.update(ids, m, 0.0)
        assert out.mode is ServoMode.DEGENERATE and (out.v_c, out.w_c) == (0.0, 0.0)
        assert reason in out.reason and out.n_points == n_points


class _StoppedLaw:
    """A law that says it is done at once (as polar_fov's own stop does) and would still drive."""

    name, converged = "stopped", True

    def reset(self) -> None: ...

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
        return 0.5, 0.5


def _looked(s_of_k, frames: int, config=WIDE, rate: float = 30.0):
    v = VisualServo([0, 1, 2, 3], scene(0.0, 0.0, 0.0).m_star, config, law=_StoppedLaw())
    v.start(0.0)
    return [v.update([0, 1, 2, 3], s_of_k(k), k / rate) for k in range(frames)]


def test_a_law_stop_at_the_goal_is_accepted_after_looking():
    # At 100 Hz the servo's own criterion needs 20 views (its 0.2 s hold), the law's stop decides: the
    # robot stands (zero twist) until MIN_LOOK_VIEWS views' mean is inside the tolerance, then CONVERGED.
    from wmr_hil.control.visual_servo import MIN_LOOK_VIEWS

    outs = _looked(lambda k: scene(-0.002, 0.0, 0.0).m, 20, rate=100.0)
    assert all((o.v_c, o.w_c) == (0.0, 0.0) for o in outs)
    assert [o.mode for o in outs[: MIN_LOOK_VIEWS - 1]] == [ServoMode.RUNNING] * (MIN_LOOK_VIEWS - 1)
    assert "looking" in outs[0].reason
    # e_t/x* = 0.001 and theta = 0, with no spread
    assert outs[MIN_LOOK_VIEWS - 1].mode is ServoMode.CONVERGED
    assert outs[-1].mode is ServoMode.CONVERGED


def test_a_law_stop_off_the_goal_ends_not_converged():
    # 3 cm short at x* = 2 m: e_t/x* = 0.015, outside 0.004 with no spread at all
    outs = _looked(lambda k: scene(-0.03, 0.0, 0.0).m, 120)
    look = ConvergenceCriterion().look_time
    stopped = [o for o in outs if o.mode is ServoMode.NOT_CONVERGED]
    assert stopped and stopped[0].t == pytest.approx(look, abs=1 / 30)
    assert "not converged: the law stopped off the goal: e_t/x* (0.0150" in stopped[0].reason
    assert all(o.mode is ServoMode.RUNNING and (o.v_c, o.w_c) == (0.0, 0.0) for o in outs[: outs.index(stopped[0])])
    assert all(
        o.mode is ServoMode.NOT_CONVERGED and o.reason == stopped[0].reason for o in outs[outs.index(stopped[0]) :]
    )


def test_a_law_stop_the_views_cannot_confirm_ends_at_the_sensor_limit():
    # 5 mm short (e_t/x* 0.0025, inside), but views scattered by 1.5 cm: after look_time (90 views) the
    # standard error 0.0008 of e_t/x* straddles the bound: "sensor limit", with the estimate and it
    rng = np.random.default_rng(5)
    outs = _looked(lambda k: scene(-0.005 + rng.normal(0.0, 0.015), rng.normal(0.0, 0.015), 0.0).m, 100)
    end = next(o for o in outs if o.mode is not ServoMode.RUNNING)
    assert end.mode is ServoMode.NOT_CONVERGED and "not converged: sensor limit: e_t/x*" in end.reason
    assert "+-" in end.reason and "views" in end.reason


def test_the_envelope_stops_a_robot_moving_away_and_latches():
    # A law driving backwards: the views go from 0.6 m to 2 m behind the goal (d* = 2 m). At
    # |q|/d* (plus the way it needs to stop) > 0.3 + 0.15 the servo stops, reports why, and stays
    # stopped with any later view.
    from wmr_hil.control.laws import Fang2002Law

    config = dataclasses.replace(WIDE, convergence=ConvergenceCriterion())
    v = VisualServo([0, 1, 2, 3], scene(0.0, 0.0, 0.0).m_star, config, law=Fang2002Law(Fang2002Gains()))
    v.start(0.0)
    outs = [v.update([0, 1, 2, 3], scene(-0.6 - 0.02 * k, 0.0, 0.0).m, k / 30.0) for k in range(60)]
    k = next(i for i, o in enumerate(outs) if o.mode is ServoMode.STOPPED)
    assert "envelope: |q|/d*" in outs[k].reason and (outs[k].v_c, outs[k].w_c) == (0.0, 0.0)
    # stopped before the robot is past the start (0.6 m) + 0.15 d* (0.3 m), stopping distance included
    assert 0.6 + 0.02 * k <= 0.6 + 0.15 * 2.0
    assert v.ended == (ServoMode.STOPPED, outs[k].reason)
    assert all(o.mode is ServoMode.STOPPED for o in outs[k:])
    back = v.update([0, 1, 2, 3], scene(-0.5, 0.0, 0.0).m, 3.0)
    assert back.mode is ServoMode.STOPPED and (back.v_c, back.w_c) == (0.0, 0.0)
    v.start(4.0)  # a new task starts afresh
    assert v.update([0, 1, 2, 3], scene(-0.5, 0.0, 0.0).m, 4.0).mode is ServoMode.RUNNING


def _yawed_scene(x, y, theta) -> Scene:
    n = np.array([math.cos(0.6), math.sin(0.6), 0.0])
    u = np.array([-math.sin(0.6), math.cos(0.6), 0.0])
    points = np.array(
        [2.0 * n + a * u + [0.0, 0.0, b] for a, b in ((-0.3, 0.2), (0.3, 0.25), (0.05, -0.3), (-0.2, -0.2))]
    )
    return Scene(n, 2.0, points, x, y, theta)


def test_a_taught_normal_is_held_from_the_start_and_released_when_the_views_contradict_it():
    from wmr_hil.geometry.baseline_normal import TaughtNormal

    config = dataclasses.replace(WIDE, envelope=NO_ENVELOPE)
    true_n = _yawed_scene(0, 0, 0).n_star
    right = VisualServo(
        [0, 1, 2, 3], _yawed_scene(0, 0, 0).m_star, config, taught_normal=TaughtNormal(tuple(true_n), 1.0, 2.0, 2, 30.0)
    )
    out = right.update([0, 1, 2, 3], _yawed_scene(-0.6, 0.1, 0.1).m, 0.0)
    assert out.normal_source == "held" and np.allclose(out.n_star, true_n, atol=1e-9)
    assert out.theta == pytest.approx(0.1, abs=1e-9)
    # A taught normal 29 deg off (on the side away from the false decomposition), claimed to 1 deg:
    # views from poses along an approach contradict it (both their candidates are far from it) and
    # it is released after min_votes of them; the views then hold the true one.
    wrong_n = (math.cos(0.6 + 0.5), math.sin(0.6 + 0.5), 0.0)
    wrong = VisualServo(
        [0, 1, 2, 3], _yawed_scene(0, 0, 0).m_star, config, taught_normal=TaughtNormal(wrong_n, 1.0, 2.0, 2, 30.0)
    )
    sources = []
    for k in range(400):
        x, y = -1.0 + 0.002 * k, 0.2 * math.sin(0.01 * k)
        sources.append(wrong.update([0, 1, 2, 3], _yawed_scene(x, y, 0.05).m, k / 30.0).normal_source)
    assert sources[0] == "held" and "prior" in sources  # released, then chosen by the prior meanwhile
    assert wrong.belief.n_star is None or _angle(wrong.belief.n_star, true_n) < 1.0


def _angle(a, b) -> float:
    return math.degrees(math.acos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))


class _FusedLaw:
    """A law with a scripted fused goal estimate in polar_fov's form (a log-polar ``last_state`` and
    ``estimate_std``, None before its first view) and a scripted twist; ``fused=False``: neither."""

    name = "fused"

    def __init__(self, s: float, eps: float, std: float | None, v: float = 0.0, converged: bool = False):
        self.s, self.eps, self.std, self.v, self.converged = s, eps, std, v, converged
        self.last_state = None

    @property
    def estimate_std(self) -> float | None:
        return None if self.last_state is None else self.std

    def reset(self) -> None:
        self.last_state = None

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
        from wmr_hil.control.polar_fov import LogPolarState

        self.last_state = LogPolarState(self.s, self.eps, 0.1, 0.1, 1.0, -0.5, 0.5)
        return self.v, 0.01


def _run_fused(law, frames: int = 45, x: float = -0.02, rate: float = 30.0, config=WIDE):
    # 2 cm short at x* = 2 m: every view says e_t/x* = 0.01, outside the tolerance (the views' test never fires)
    v = VisualServo([0, 1, 2, 3], scene(0.0, 0.0, 0.0).m_star, config, law=law)
    v.start(0.0)
    return v, [v.update([0, 1, 2, 3], scene(x, 0.0, 0.0).m, k / rate) for k in range(frames)]


def _precise_std() -> float:
    """Inside by confidence x FUSED_STD_INFLATION of it with s = 0.0005: 2 x 0.0004 per axis."""
    from wmr_hil.control.convergence import FUSED_STD_INFLATION

    return 0.0004 / FUSED_STD_INFLATION


def test_a_laws_fused_estimate_inside_by_its_std_converges_after_the_hold():
    v, outs = _run_fused(_FusedLaw(0.0005, 0.0, _precise_std()))
    hold = WIDE.convergence.hold_time
    first = next(k for k, o in enumerate(outs) if o.mode is ServoMode.CONVERGED)
    assert hold - 1e-9 <= outs[first].t <= hold + 1 / 30 + 1e-9  # held from the first view
    assert all(o.mode is ServoMode.RUNNING and o.w_c == 0.01 for o in outs[:first])  # the law drives meanwhile
    assert outs[first].reason.startswith("goal reached (law's estimate e_t/x* (0.0005")
    assert all(o.mode is ServoMode.CONVERGED and (o.v_c, o.w_c) == (0.0, 0.0) for o in outs[first:])
    assert v.converged


def test_a_fused_estimate_inside_in_mean_but_vague_does_not_converge():
    v, outs = _run_fused(_FusedLaw(0.0005, 0.0, 0.002))  # 2 x 2 x 0.002 per axis: far from inside 0.004
    assert all(o.mode is ServoMode.RUNNING for o in outs) and not v.converged


def test_a_fused_estimate_decides_only_while_the_law_stands():
    from wmr_hil.control.visual_servo import STILL_V

    _, outs = _run_fused(_FusedLaw(0.0005, 0.0, _precise_std(), v=2 * STILL_V))
    assert all(o.mode is ServoMode.RUNNING for o in outs)


def test_a_law_without_a_fused_estimate_converges_as_before():
    # estimate_std None (fang2002's case, or polar_fov before its first view): the views decide, exactly
    # as for a law without the attributes at all
    class Plain:
        name, converged = "plain", False

        def reset(self) -> None: ...

        def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
            return 0.0, 0.01

    rng = np.random.default_rng(16)
    noise = [rng.normal(0.0, 0.001, 3) for _ in range(40)]
    runs = []
    for law in (_FusedLaw(0.0005, 0.0, None), Plain()):
        v = VisualServo([0, 1, 2, 3], scene(0.0, 0.0, 0.0).m_star, WIDE, law=law)
        v.start(0.0)
        runs.append([v.update([0, 1, 2, 3], scene(*n).m, k / 30.0) for k, n in enumerate(noise)])
    assert [(o.mode, o.reason, o.v_c, o.w_c) for o in runs[0]] == [(o.mode, o.reason, o.v_c, o.w_c) for o in runs[1]]
    assert runs[0][-1].reason == "goal reached"  # the views' own test, at 1 mm of noise a view
    _, exact = _run_fused(_FusedLaw(0.0005, 0.0, None), x=0.0)  # the views at the goal: the views converge
    assert exact[-1].mode is ServoMode.CONVERGED and exact[-1].reason == "goal reached"


def test_a_law_stop_is_accepted_on_its_fused_estimate():
    _, outs = _run_fused(_FusedLaw(0.0005, 0.0, _precise_std(), converged=True), frames=3)
    assert outs[0].mode is ServoMode.CONVERGED and outs[0].reason.startswith("goal reached (law; law's estimate")


def test_a_law_stop_neither_estimate_confirms_ends_at_the_sensor_limit_with_both():
    rng = np.random.default_rng(5)
    law = _FusedLaw(0.0005, 0.0, 0.002, converged=True)
    v = VisualServo([0, 1, 2, 3], scene(0.0, 0.0, 0.0).m_star, WIDE, law=law)
    v.start(0.0)
    outs = [
        v.update([0, 1, 2, 3], scene(-0.005 + rng.normal(0.0, 0.015), rng.normal(0.0, 0.015), 0.0).m, k / 30.0)
        for k in range(100)
    ]
    end = next(o for o in outs if o.mode is not ServoMode.RUNNING)
    assert end.mode is ServoMode.NOT_CONVERGED and "not converged: sensor limit: e_t/x*" in end.reason
    assert "views; law's estimate e_t/x* (0.0005" in end.reason and "+- (0.0020, 0.0020)" in end.reason
