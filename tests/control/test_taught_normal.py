"""A taught n* in the servo (issue 16 item 3: "the held normal must be right or not held"): held fixed
from the start, never moved by the views, not released by views near the goal, released by views
that contradict it from afar (tests/control/test_visual_servo.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from tests.control.test_visual_servo import NO_ENVELOPE, WIDE, _yawed_scene
from wmr_hil.control.visual_servo import VisualServo
from wmr_hil.geometry.baseline_normal import TaughtNormal


def _noisy(m: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    out = np.array(m, dtype=float)
    out[:, 1:] += rng.normal(0.0, std, (len(m), 2))
    return out


def test_a_taught_normal_is_not_moved_by_the_views_nor_released_near_the_goal() -> None:
    config = dataclasses.replace(WIDE, envelope=NO_ENVELOPE)
    true_n = _yawed_scene(0, 0, 0).n_star
    taught = (math.cos(0.6 + 0.02), math.sin(0.6 + 0.02), 0.0)  # 1.1 deg off, as a teach leaves it
    taught_normal = TaughtNormal(taught, 1.0, 2.0, 2, 30.0)
    v = VisualServo([0, 1, 2, 3], _yawed_scene(0, 0, 0).m_star, config, taught_normal=taught_normal)
    rng = np.random.default_rng(1)
    outs = []
    # an approach from 1 m, then 300 views standing 5-15 cm from the goal, 0.5 px at f = 600
    poses = [(-1.0 + 0.003 * k, 0.1, 0.05) for k in range(300)] + [
        (-0.05 - 0.1 * (k % 2), 0.02, 0.0) for k in range(300)
    ]
    for k, (x, y, th) in enumerate(poses):
        outs.append(v.update([0, 1, 2, 3], _noisy(_yawed_scene(x, y, th).m, rng, 0.5 / 600.0), k / 30.0))
    measured = [o for o in outs if o.normal_source]  # a few near-goal frames are degenerate: no fit
    held = [o for o in measured if o.normal_source == "held"]
    assert len(held) == len(measured) > 590  # never released
    assert all(np.allclose(o.n_star, np.asarray(taught) / np.linalg.norm(taught), atol=1e-12) for o in held)
    assert v.belief.n_star is not None and math.degrees(math.acos(np.clip(v.belief.n_star @ true_n, -1, 1))) < 1.2
