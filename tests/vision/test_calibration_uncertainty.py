"""The calibration's standard deviations (calibrateCameraExtended) against the spread of repeated
calibrations, and what they do to the pose at the teach distance (docs/mount.md, E11-E12)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from tests.vision.test_calibration import SIZE, K, _poses
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.mount_estimate import pose_effects_of_intrinsics_std
from wmr_hil.nodes.calibrate import uncertainty_lines
from wmr_hil.vision.calibration import BoardSpec, View, calibrate

BOARD = BoardSpec("chessboard", 10, 8, 0.03)
NOISE = 0.2  # px


def _calibration(seed: int, fix_k3: bool = True):
    obj = BOARD.object_points()
    rng = np.random.default_rng(seed)
    views = []
    for R, t in _poses(12, obj.mean(axis=0), seed=4):
        uv, _ = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K, None)
        views.append(View(obj, uv.reshape(-1, 2) + rng.normal(0, NOISE, (len(obj), 2))))
    return calibrate(views, SIZE, fix_k3=fix_k3)


def test_the_reported_stds_match_the_spread_of_repeated_calibrations():
    # The same 12 poses, 16 noise draws: the empirical std of each value against the mean reported one.
    results = [_calibration(seed) for seed in range(16)]
    for name in ("fx", "fy", "cx", "cy"):
        spread = float(np.std([getattr(r.intrinsics, name) for r in results], ddof=1))
        reported = float(np.mean([getattr(r.std, name) for r in results]))
        assert 0.5 < spread / reported < 2.0, (name, spread, reported)  # 16 draws: +-35 % at 2 sigma
    r = results[0]
    assert len(r.std.dist) == 5 and r.std.dist[4] == 0.0  # k3 fixed: no spread
    assert all(s > 0 for s in (*r.std[:4], *r.std.dist[:4]))


def test_a_principal_point_std_is_a_tilt_and_moves_the_pose():
    camera = Intrinsics(610.0, 610.0, 318.0, 243.0, 640, 480)
    effects = {e.parameter: e for e in pose_effects_of_intrinsics_std(camera, 0.5, 0.5, 0.3, 0.6, (), 1.0)}
    assert set(effects) == {"fx", "fy", "cx", "cy"}
    assert effects["cy"].tilt == pytest.approx(0.6 / 610.0) and effects["cx"].tilt == pytest.approx(0.3 / 610.0)
    assert effects["fx"].tilt == 0.0
    # The pose is read from the views alone: the same scene twice as far is the same image, so the
    # heading error is the same and the position error twice as large.
    far = {e.parameter: e for e in pose_effects_of_intrinsics_std(camera, 0.5, 0.5, 0.3, 0.6, (), 2.0)}
    for name in effects:
        assert far[name].theta == pytest.approx(effects[name].theta, rel=1e-6, abs=1e-12)
        assert far[name].position == pytest.approx(2.0 * effects[name].position, rel=1e-6, abs=1e-12)
    # First order: half the std, half the effect.
    half = {e.parameter: e for e in pose_effects_of_intrinsics_std(camera, 0.25, 0.25, 0.15, 0.3, (), 1.0)}
    assert half["cy"].position == pytest.approx(effects["cy"].position / 2, rel=0.05)
    # A cy error tilts the views out of planar motion: of these, it moves the pose most (~4 cm per px at 1 m).
    assert effects["cy"].position == max(e.position for e in effects.values())


def test_zero_stds_do_nothing_and_distortion_stds_are_propagated():
    camera = Intrinsics(610.0, 610.0, 318.0, 243.0, 640, 480, 0.0, (-0.1, 0.02, 0.0, 0.0, 0.0))
    for e in pose_effects_of_intrinsics_std(camera, 0.0, 0.0, 0.0, 0.0, (0.0,) * 5, 1.0):
        assert e.theta < 1e-12 and e.position < 1e-12
    effects = pose_effects_of_intrinsics_std(camera, 0.0, 0.0, 0.0, 0.0, (0.01, 0.0, 0.0, 0.0, 0.0), 1.0)
    assert [e.parameter for e in effects][4:] == ["k1", "k2", "p1", "p2", "k3"]
    assert effects[4].position > 0 and effects[5].position < 1e-12


def test_the_calibration_prints_its_uncertainties_at_the_teach_distance():
    lines = uncertainty_lines(_calibration(0), 1.5)
    assert lines[0].startswith("standard deviations: fx ")
    assert "d* = 1.50 m" in lines[1]
    cy = next(line for line in lines if line.strip().startswith("cy"))
    assert "acts as a pitch of" in cy and "heading" in cy and "position" in cy
    assert math.isfinite(float(cy.split("position ")[1].split(" mm")[0]))
