"""n* from a baseline of known motion, against ground truth over random planes (walls and tilted)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.geometry.scenes import Scene, normal, plane_points, well_placed
from wmr_hil.errors import DegenerateHomographyError
from wmr_hil.geometry.baseline_normal import BaselineView, motion_score, normal_from_baseline
from wmr_hil.geometry.decomposition import candidate_pair
from wmr_hil.geometry.homography import planar_homography_top_rows, planar_target


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))


def _baseline_scene(rng, tilted: bool):
    """A random plane and the teach baseline: views from 0.2-0.5 m straight back, a little turned."""
    while True:
        elevation = rng.uniform(0.2, 0.6) * rng.choice([-1.0, 1.0]) if tilted else 0.0
        n_star = normal(rng.uniform(-0.7, 0.7), elevation)
        d_star = rng.uniform(1.0, 3.0)
        points = plane_points(rng, n_star, d_star, int(rng.integers(4, 8)), half_size=0.3)
        poses = [(-b, rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05)) for b in (0.2, 0.3, 0.4, 0.5)]
        scenes = [Scene(n_star, d_star, points, *p) for p in poses]
        if all(well_placed(s) for s in scenes):
            return n_star, d_star, scenes


@pytest.mark.parametrize("tilted", [False, True])
def test_noise_free_baselines_give_the_true_normal_and_distance(tilted):
    rng = np.random.default_rng(7 + tilted)
    wrong_prior = 0
    for _ in range(100):
        n_star, d_star, scenes = _baseline_scene(rng, tilted)
        views = [BaselineView(s.m, s.x, s.y, s.theta) for s in scenes]
        taught = normal_from_baseline(scenes[0].m_star, views)
        assert _angle_deg(taught.n_star, n_star) < 1e-6
        assert taught.d_star == pytest.approx(d_star, rel=1e-6)
        assert taught.views >= 1
        # what the prior [1, 0, 0] alone would have chosen in the last view, to show the case was ambiguous
        target = planar_target(scenes[0].m_star)
        h, *_ = planar_homography_top_rows(target, scenes[-1].m)
        by_prior = max(candidate_pair(h, target.m_star_sum), key=lambda c: c.n_x)
        wrong_prior += _angle_deg((by_prior.n_x, by_prior.n_y, by_prior.n_z), n_star) > 1.0
    if not tilted:
        assert wrong_prior >= 20  # the default prior picks the false wall in a good share of them


def test_noisy_baselines_stay_within_their_reported_error():
    # 0.5 px at fx = 600, averaged over 30 frames per view as teach does: 0.09 px per view. The error
    # is the geometry's (a 0.6 m target, a 0.2-0.5 m baseline at 1-3 m: 0.4-40 deg); what must hold is
    # that the reported standard error says so, and that a normal precise enough to be held
    # (NormalPolicy.hold_std_deg, 3 deg) is right.
    rng = np.random.default_rng(3)
    point_std = 0.5 / 600.0 / math.sqrt(30.0)
    errors, stds = [], []
    for _ in range(60):
        n_star, _, scenes = _baseline_scene(rng, tilted=False)

        def noisy(m):
            return m + np.concatenate([np.zeros((len(m), 1)), rng.normal(0.0, point_std, (len(m), 2))], axis=1)

        m_star = noisy(scenes[0].m_star)
        views = [BaselineView(noisy(s.m), s.x, s.y, s.theta) for s in scenes]
        taught = normal_from_baseline(m_star, views, point_std=point_std)
        errors.append(_angle_deg(taught.n_star, n_star))
        stds.append(taught.std_deg)
    errors, stds = np.asarray(errors), np.asarray(stds)
    assert np.mean(errors <= 3.0 * stds) >= 0.9
    held = stds <= 3.0
    assert held.sum() >= 10 and errors[held].max() < 9.0


def test_the_true_candidate_scores_zero_and_the_false_one_does_not():
    rng = np.random.default_rng(11)
    _, _, scenes = _baseline_scene(rng, tilted=False)
    s = scenes[-1]
    target = planar_target(s.m_star)
    h, *_ = planar_homography_top_rows(target, s.m)
    q = s.q_over_d_star * s.d_star
    scores = sorted(motion_score(c, (q[0], q[1]), s.theta) for c in candidate_pair(h, target.m_star_sum))
    assert scores[0] == pytest.approx(0.0, abs=1e-9) and scores[1] > 0.05


def test_a_baseline_too_short_decides_nothing():
    rng = np.random.default_rng(2)
    n_star, d_star, scenes = _baseline_scene(rng, tilted=False)
    near = Scene(n_star, d_star, scenes[0].points_star, -0.01, 0.0, 0.0)  # |q|/d* < 0.05
    with pytest.raises(DegenerateHomographyError, match="baseline"):
        normal_from_baseline(near.m_star, [BaselineView(near.m, near.x, near.y, near.theta)])


def test_the_teach_file_keeps_the_taught_normal():
    from wmr_hil.geometry.baseline_normal import TaughtNormal
    from wmr_hil.geometry.camera import Intrinsics
    from wmr_hil.teach import TeachFile, teach_from_json

    taught = TaughtNormal((0.819, 0.574, 0.0), 1.5, 2.0, 2, 38.0)
    uv = np.array([[100.0, 200.0], [300.0, 220.0], [200.0, 400.0]])
    teach = TeachFile((0, 1, 2), uv, Intrinsics(600, 600, 320, 240, 640, 480), n_star=taught)
    assert teach_from_json(teach.to_json()).n_star == taught
    without = {k: v for k, v in teach.to_json().items() if k != "n_star"}
    assert teach_from_json(without).n_star is None  # older teach files hold none


def test_the_simulated_teach_measures_the_yawed_wall():
    # The deployed path in the simulator (closed_loop.simulate.teach_in_sim): the wall yawed 35 deg,
    # where the default prior [1, 0, 0] is the false decomposition's normal. Noise-free the baseline
    # gives the true normal (the odometry's 1 % radius error scales d* only); at 0.5 px over 30 frames
    # its standard error says how well.
    import dataclasses

    from wmr_hil.closed_loop.scenario import load_scenario
    from wmr_hil.closed_loop.simulate import target_plane, teach_in_sim

    base = load_scenario(None)
    yaw = math.radians(35.0)
    rotation = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    centre = base.target_points.mean(axis=0)
    points = (base.target_points - centre) @ rotation.T + centre  # the wall turned about its centre
    sc = dataclasses.replace(base, target_points=points)
    true_n = target_plane(points).n_star
    _, _, exact = teach_in_sim(sc)
    assert exact is not None and _angle_deg(exact.n_star, true_n) < 1e-6
    assert exact.d_star == pytest.approx(target_plane(points).d_star * 1.01, rel=1e-6)
    noisy = dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, pixel_noise=0.5))
    _, _, taught = teach_in_sim(noisy)
    assert taught is not None and _angle_deg(taught.n_star, true_n) <= 3.0 * taught.std_deg
    assert _angle_deg(taught.n_star, (1.0, 0.0, 0.0)) > 20.0  # not the false wall


@pytest.mark.parametrize("tilted", [False, True])
def test_the_motion_fit_gives_the_true_normal_and_distance_noise_free(tilted):
    from wmr_hil.geometry.baseline_normal import normal_from_motion

    rng = np.random.default_rng(21 + tilted)
    for _ in range(40):
        n_star, d_star, scenes = _baseline_scene(rng, tilted)
        views = [BaselineView(s.m, s.x, s.y, s.theta) for s in scenes]
        taught = normal_from_motion(scenes[0].m_star, views, point_std=0.0)
        assert _angle_deg(taught.n_star, n_star) < 1e-4
        assert taught.d_star == pytest.approx(d_star, rel=1e-5)
        assert taught.views == len(views)


def test_the_motion_fit_decides_straight_back_from_a_wall_and_its_error_is_reported():
    # Straight back from a wall facing the camera (the teach's own baseline on the default wall): the
    # two candidates of a view nearly coincide and noise pulls them apart with nearly equal motion
    # scores, so the candidate choice may decide nothing; the fit always decides, and its reported
    # standard error covers its error (3 sigma in 90 % of 60 draws, as for the candidate choice).
    from wmr_hil.geometry.baseline_normal import normal_from_motion

    rng = np.random.default_rng(5)
    point_std = 0.5 / 600.0 / math.sqrt(300.0)  # 0.5 px at fx = 600, 300 frames averaged
    wall = np.array([[0.0, 0.3, 0.2], [0.0, -0.3, 0.25], [0.0, 0.05, -0.3], [0.0, -0.2, -0.2]])  # the default's
    errors, stds = [], []
    while len(errors) < 60:
        yaw = rng.uniform(-0.2, 0.2)
        n_star = normal(yaw, 0.0)
        turn = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        points = 2.0 * n_star + (wall + rng.normal(0.0, 0.02, wall.shape) * [0, 1, 1]) @ turn.T
        scenes = [Scene(n_star, 2.0, points, -b, 0.0, 0.0) for b in (0.15, 0.3)]

        def noisy(m):
            return m + np.concatenate([np.zeros((len(m), 1)), rng.normal(0.0, point_std, (len(m), 2))], axis=1)

        views = [BaselineView(noisy(s.m), s.x, s.y, s.theta) for s in scenes]
        taught = normal_from_motion(noisy(scenes[0].m_star), views, point_std)
        errors.append(_angle_deg(taught.n_star, n_star))
        stds.append(taught.std_deg)
    errors, stds = np.asarray(errors), np.asarray(stds)
    assert np.mean(errors <= 3.0 * stds) >= 0.9
    assert np.median(stds) <= 3.0  # precise enough to be held (NormalPolicy.hold_std_deg)


def test_the_motion_fit_needs_a_baseline():
    from wmr_hil.geometry.baseline_normal import normal_from_motion

    rng = np.random.default_rng(2)
    n_star, d_star, scenes = _baseline_scene(rng, tilted=False)
    near = Scene(n_star, d_star, scenes[0].points_star, -0.01, 0.0, 0.0)  # |q|/d* < 0.05
    with pytest.raises(DegenerateHomographyError, match="baseline"):
        normal_from_motion(near.m_star, [BaselineView(near.m, near.x, near.y, near.theta)], 0.0)
    with pytest.raises(DegenerateHomographyError, match="baseline"):
        normal_from_motion(near.m_star, [], 0.0)


def test_the_run_summary_reports_the_taught_normal_and_its_error():
    import dataclasses

    from wmr_hil.closed_loop.scenario import load_scenario
    from wmr_hil.closed_loop.simulate import run_closed_loop, summary

    base = load_scenario(None)
    sc = dataclasses.replace(base, sim=dataclasses.replace(base.sim, duration=0.1))
    taught = summary(run_closed_loop(sc))["taught_normal"]
    assert taught["error_deg"] < 1e-3 and taught["held"] and taught["std_deg"] >= 0.5
    untaught = dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, teach_baseline=0.0))
    assert summary(run_closed_loop(untaught))["taught_normal"] is None


def test_the_motion_fit_takes_the_heading_from_the_views_not_the_odometry():
    # The odometry's heading is its weak part (slip turns a differential base by ~0.005 rad over a
    # teach leg: 3 px of image shift at f = 600, which no plane explains): each view's heading and
    # sideways offset are fitted about the odometry's. Views from a 35 deg wall with the odometry's
    # heading 0.005-0.01 rad off: the normal stays within 0.1 deg.
    from wmr_hil.geometry.baseline_normal import normal_from_motion

    n_star = normal(math.radians(35.0), 0.0)
    rng = np.random.default_rng(4)
    while True:
        points = plane_points(rng, n_star, 2.0, 5, half_size=0.3)
        scenes = [Scene(n_star, 2.0, points, -b, 0.0, 0.0) for b in (0.15, 0.3)]
        if all(well_placed(s) for s in scenes):
            break
    views = [BaselineView(s.m, s.x, 0.002, turn) for s, turn in zip(scenes, (0.005, -0.01), strict=True)]
    taught = normal_from_motion(scenes[0].m_star, views, point_std=0.0)
    assert _angle_deg(taught.n_star, n_star) < 0.1
