"""Servo math per update (homography, decomposition, depth ratio, law) vs OpenCV's pair, same points.

    python -m bench.servo_math [--frames N] [--json out.json]

Every figure is a distribution of single calls (median, p99, min - max, in us). The whole
``VisualServo.update`` from a fresh task is the figure that matters; the n* path each step took is
printed with it (a mixed stream's median depends on it), and a second pass over the same views follows
(n* held, if the first pass resolved it), then a pass with n* never held (every step on the unresolved
path: both candidates, validity, the vote). The stages are timed both through the public API (which
prepares the desired points on every call) and as the update runs them (prepared once per task).
OpenCV's ``findHomography`` + ``decomposeHomographyMat`` on the same points (4 and 16; it needs 4) is
timed in the same run, so the ratio holds on a loaded machine too; the load average is recorded. The
numpy references of the homography and the decomposition are timed beside their fast paths.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.stats import fmt, time_calls
from wmr_hil.control.fang2002 import Fang2002Gains, fang2002_velocity
from wmr_hil.control.visual_servo import ServoConfig, VisualServo
from wmr_hil.geometry.decomposition import candidate_pair, decompose_planar_homography, decompose_reference
from wmr_hil.geometry.depth_ratio import depth_ratio_from_homography
from wmr_hil.geometry.estimate import NormalPolicy, choose_decomposition
from wmr_hil.geometry.frames import opencv_normalized_from_m
from wmr_hil.geometry.homography import (
    homography_top_rows_reference,
    planar_homography_from_points,
    planar_homography_top_rows,
    planar_target,
)
from wmr_hil.geometry.planar import normalized_points, points_in_current_frame

POINT_COUNTS = (3, 4, 16)


def _target(n: int, rng: np.random.Generator) -> np.ndarray:
    """n points on a wall 2 m ahead, spread over +-0.4 m, none at camera height."""
    y = rng.uniform(-0.4, 0.4, n)
    z = rng.uniform(0.05, 0.35, n) * rng.choice([-1.0, 1.0], n)
    return np.stack([np.full(n, 2.0), y, z], axis=1)


def _views(P: np.ndarray, frames: int) -> list[np.ndarray]:
    """The points seen along a slow sweep behind the goal (x -0.5..-1.1 m, y +-0.2 m, theta +-0.1 rad)."""
    poses = [(-0.8 + 0.3 * np.sin(k * 0.01), 0.2 * np.cos(k * 0.013), 0.1 * np.sin(k * 0.007)) for k in range(frames)]
    return [normalized_points(points_in_current_frame(P, *p)) for p in poses]


def _bench_points(n: int, frames: int, rng: np.random.Generator) -> dict[str, Any]:
    P = _target(n, rng)
    m_star = normalized_points(P)
    ms = _views(P, frames)
    ids = list(range(n))
    servo = VisualServo(ids, m_star, ServoConfig())
    servo.start(0.0)
    line: dict[str, Any] = {}
    # The whole update first, from a fresh task: n* unresolved, then held, as a servo sees it.
    # Which n* path the steps took: "prior"/"unique" decompose into both candidates and vote; "held"
    # refines on every refine_every-th step only and fits the others with the held n*.
    every = servo.config.normal.refine_every
    # Last, a servo whose n* is never held (min_votes = inf): every step decomposes into both candidates,
    # checks and votes, what a task's first views cost (and a whole task when its views never agree).
    unresolved = VisualServo(ids, m_star, dataclasses.replace(ServoConfig(), normal=NormalPolicy(min_votes=math.inf)))
    unresolved.start(0.0)
    passes = (
        ("servo_update", "", 0.0, servo),
        ("servo_update_second_pass", " (2nd pass)", frames, servo),
        ("servo_update_unresolved", " (n* never held)", 0.0, unresolved),
    )
    for key, label, t_offset, s in passes:
        sources: Counter[str] = Counter()

        def update(i: int, sources: Counter[str] = sources, t_offset: float = t_offset, s: VisualServo = s) -> None:
            sources[s.update(ids, ms[i % frames], (i + t_offset) * 1e-3).normal_source] += 1

        line[key] = time_calls(update, frames, warmup=0)
        line[key.replace("servo_update", "normal_sources")] = dict(sources)
        print(fmt(f"servo update, {n} points{label}", line[key]))
        print(f"  n* source per step: {dict(sources)} (held n* refined every {every}th step)")

    target = planar_target(m_star)
    h, m_iy, m_iz, _ = planar_homography_top_rows(target, ms[0])
    H0 = planar_homography_from_points(ms[0], m_star).H
    belief, policy = servo.belief, servo.config.normal
    th, ratio, m_iy0, m_iy0_star = 0.1, 1.3, float(ms[0][0, 1]), float(m_star[0, 1])
    gains = Fang2002Gains()
    p_i, p_i_star, n_wall, q = (1.0, 0.1, 0.2), (1.0, 0.12, 0.25), (1.0, 0.0, 0.0), (0.2, 0.05, 0.0)

    def homography(i: int) -> object:
        return planar_homography_from_points(ms[i % frames], m_star)

    def homography_prepared(i: int) -> object:
        return planar_homography_top_rows(target, ms[i % frames])

    stages = {
        "homography": ("planar homography (eqs. 15-17), API", homography),
        "homography_prepared": ("  ... as in the update (m* prepared)", homography_prepared),
        "homography_reference": (
            "  ... the numpy reference (lstsq)",
            lambda i: homography_top_rows_reference(ms[i % frames], m_star),
        ),
        "decomposition": ("decomposition (both candidates), API", lambda i: decompose_planar_homography(H0, m_star)),
        "decomposition_prepared": ("  ... as in the update", lambda i: candidate_pair(h, target.m_star_sum)),
        "decomposition_reference": ("  ... the numpy reference", lambda i: decompose_reference(H0, m_star)),
        "choice_of_n_star": (
            "  decomposition + validity + held n*",
            lambda i: choose_decomposition(h, target, m_iy, m_iz, belief, policy),
        ),
        "depth_ratio": ("depth ratio (eq. 28)", lambda i: depth_ratio_from_homography(p_i, p_i_star, th, n_wall, q)),
        "law": ("law (eq. 27)", lambda i: fang2002_velocity(th, ratio, m_iy0, m_iy0_star, i * 1e-3, gains)),
    }
    for key, (label, fn) in stages.items():
        line[key] = time_calls(fn, frames)
        print(fmt(f"  {label}", line[key]))
    if n >= 4:
        K = np.eye(3)
        src = opencv_normalized_from_m(m_star).astype(np.float64)
        dsts = [opencv_normalized_from_m(m).astype(np.float64) for m in ms]

        def opencv_pair(i: int) -> None:
            H, _ = cv2.findHomography(src, dsts[i % frames], 0)
            cv2.decomposeHomographyMat(H, K)

        line["opencv_find_decompose"] = time_calls(opencv_pair, frames)
        line["ratio_ours_to_opencv"] = line["servo_update"]["median_us"] / line["opencv_find_decompose"]["median_us"]
        print(fmt("  OpenCV findHomography + decomposeHomographyMat", line["opencv_find_decompose"]))
        print(f"  ratio (our whole update / OpenCV's pair, medians): {line['ratio_ours_to_opencv']:.2f}")
    return line


def run(frames: int = 3000) -> dict[str, Any]:
    """Time every stage for 3, 4 and 16 points; print the figures and return them (us)."""
    rng = np.random.default_rng(0)
    load_before = os.getloadavg()
    results: dict[str, Any] = {
        "frames": frames,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__},
    }
    for n in POINT_COUNTS:
        results[f"{n}_points"] = _bench_points(n, frames, rng)
    results["machine"]["load_average_1min"] = [load_before[0], os.getloadavg()[0]]
    print(f"load average (1 min) before/after: {load_before[0]:.2f} / {os.getloadavg()[0]:.2f}")
    print(
        f"\n{'points':>6} {'update median':>14} {'p99':>9} {'OpenCV median':>14} {'ratio':>6} {'2nd pass median':>16}"
        f" {'unresolved median':>18}   (us, target <= 20)"
    )
    for n in POINT_COUNTS:
        line = results[f"{n}_points"]
        cv = line.get("opencv_find_decompose")
        cv_median = f"{cv['median_us']:14.2f}" if cv else f"{'-':>14}"
        ratio = f"{line['ratio_ours_to_opencv']:6.2f}" if cv else f"{'-':>6}"
        up = line["servo_update"]
        second = line["servo_update_second_pass"]["median_us"]
        never = line["servo_update_unresolved"]["median_us"]
        print(f"{n:>6} {up['median_us']:14.2f} {up['p99_us']:9.2f} {cv_median} {ratio} {second:16.2f} {never:18.2f}")
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000, help="calls timed per figure")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    results = run(args.frames)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
