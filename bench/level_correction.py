"""What the effective-pitch correction of item 3 (docs/mount.md E4) is worth in the loop: docs/mount.md's
table "What the correction is worth in the loop".

The sweep's cases through ``bench.mount_sweep.mount_cases`` (polar_fov, its six targets, the ``report``
seeds): the believed principal point ``cy`` px off, uncorrected and with [mount] pitch set to the
effective pitch cy / fy that ``wmr-hil calibrate --check-level`` measures (here exact); and a roll the
servo does not know. One process (``--jobs`` 1): the machine is shared.

    .venv/bin/python -m bench.level_correction cy --cy 2,0.5 [--condition ideal] [--mount centred] [--n 6]
    .venv/bin/python -m bench.level_correction roll --roll 0.05,0.2,0.5
    .venv/bin/python -m bench.level_correction estimate --cy 2 [--noise 0.1]
    .venv/bin/python -m bench.level_correction online [--repeat 20]

``estimate``: the correction as the check would make it. Each case runs uncorrected; the target's
pixels along its true trajectory (every 5th frame, ``--noise`` px, the goal's averaged over 300 frames,
seen by the true mounted camera, read through the believed intrinsics and [mount]) give
``level_tilt_from_views``; the case runs again with [mount] pitch and roll moved by the estimate
(as it was where the views give none: a three-point target has no redundancy). The rows say how many
estimates ``tilt_resolved`` would accept, and how far their pitch is from the effective one (E4).

``online``: what the servo's online estimate (``control.online_level``) costs: ``OnlineLevel.step`` a
frame between fits (the view check and the correction), a fit of 20 views of 4, 9 and 16 points, and
the frame step's median while a fit runs on the worker thread (the GIL is shared), medians.
"""

from __future__ import annotations

import argparse
import math
import statistics
from typing import Any

import numpy as np

from bench.mount_sweep import CENTRED, HEADER, REALISTIC, _run, mount_cases, row
from wmr_hil.closed_loop import sweep
from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.closed_loop.simulate import project_target, run_closed_loop, summary
from wmr_hil.geometry.camera import m_from_pixels
from wmr_hil.geometry.mount import level_m
from wmr_hil.geometry.mount_estimate import level_tilt_from_views, tilt_resolved, views_with
from wmr_hil.geometry.planar import points_in_current_frame
from wmr_hil.kinematics.unicycle import Pose2D

#: The sweep camera's focal length (px): ``mount_cases`` runs ``fx600``.
FY = 600.0


def estimated_correction(case: sweep.SweepCase, noise: float, seed: int) -> tuple[dict[str, Any], float | None, bool]:
    """Run ``case`` uncorrected; the tilt its trajectory's views give (module docstring): the scenario
    dict with [mount] pitch and roll moved by it (the case's own without one), the estimate's pitch
    error in px of cy (None without one) and whether ``tilt_resolved`` accepts it."""
    sc = scenario_from_dict(case.scenario)
    trace = run_closed_loop(sc).trace
    rng = np.random.default_rng(seed)

    def seen(pose: Pose2D, sigma: float) -> np.ndarray | None:
        img = project_target(sc.target_points, pose, sc.camera, mount=sc.true_mount)
        if not img.visible.all():
            return None
        uv = img.uv + rng.normal(0.0, sigma, img.uv.shape)
        return level_m(m_from_pixels(uv, sc.believed_camera), sc.mount)

    m_star = seen(Pose2D(0.0, 0.0, 0.0), noise / math.sqrt(300))
    kept: tuple[np.ndarray, ...] = ()
    for x, y, theta in zip(trace.x[::5], trace.y[::5], trace.theta[::5], strict=True):
        m = seen(Pose2D(float(x), float(y), float(theta)), noise)
        if m is not None and m_star is not None:
            kept = views_with(kept, m)
    fy = sc.believed_camera.fy
    if m_star is None or len(kept) < 3:
        return dict(case.scenario), None, False
    try:
        tilt = level_tilt_from_views(list(kept), m_star, reference_frames=300)
    except ValueError:  # GeometryError: too few points or views
        return dict(case.scenario), None, False
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in case.scenario.items()}
    mount = dict(data.get("mount", {}))
    mount["pitch"] = mount.get("pitch", 0.0) + math.degrees(tilt.pitch)
    mount["roll"] = mount.get("roll", 0.0) + math.degrees(tilt.roll)
    data["mount"] = mount
    truth = (sc.true_mount.pitch - sc.mount.pitch) + sc.sim.cy_error / fy  # E4: the effective pitch to find
    return data, abs(tilt.pitch - truth) * fy, tilt_resolved(tilt, fy)


def _estimate_rows(label: str, cases: list[sweep.SweepCase], noise: float) -> None:
    before, after, errors = [], [], []
    resolved = 0
    for k, case in enumerate(cases):
        before.append({"summary": sweep.run_case(case)["summary"]})
        data, error, ok = estimated_correction(case, noise, k)
        resolved += ok
        if error is not None:
            errors.append(error)
        after.append({"summary": summary(run_closed_loop(scenario_from_dict(data)))})
    print(row(f"{label}, uncorrected", before), flush=True)
    what = f"{len(errors)}/{len(cases)} estimated, {resolved} resolved"
    if errors:
        what += f", |pitch error| median {statistics.median(errors):.3f} px of cy, max {max(errors):.3f}"
    print(row(f"{label}, corrected by the check's estimate ({what})", after), flush=True)


def _fits(views: list[np.ndarray], m_star: np.ndarray, k: int) -> None:
    from wmr_hil.control.online_level import fit_tilt

    for _ in range(k):
        fit_tilt(views, m_star, 300)


def _online_cost(repeat: int) -> None:
    import time
    from concurrent.futures import ThreadPoolExecutor

    from wmr_hil.control.online_level import OnlineLevel, fit_tilt
    from wmr_hil.control.visual_servo import ServoConfig, VisualServo

    rng = np.random.default_rng(0)

    def seen(grid: np.ndarray, x: float, y: float, theta: float) -> np.ndarray:
        P = points_in_current_frame(grid, x, y, theta)
        noise = rng.normal(0.0, 0.05 / 600, (len(grid), 2))  # 0.05 px at f 600
        return P / P[:, :1] + np.concatenate([np.zeros((len(grid), 1)), noise], axis=1)

    for n in (4, 9, 16):
        side = math.ceil(math.sqrt(n))
        grid = np.array([[1.5, y, z] for y in np.linspace(-0.25, 0.25, side) for z in np.linspace(-0.4, 0.0, side)])[:n]
        m_star = seen(grid, 0.0, 0.0, 0.0)
        poses = [(rng.uniform(-0.8, -0.1), rng.uniform(-0.3, 0.3), rng.uniform(-0.25, 0.25)) for _ in range(20)]
        views = [seen(grid, *pose) for pose in poses]
        fits = []
        for _ in range(max(3, repeat // 4)):
            t0 = time.perf_counter()
            fit_tilt(views, m_star, 300)
            fits.append(time.perf_counter() - t0)
        ids = list(range(n))
        servo = VisualServo(ids, m_star, ServoConfig(law="polar_fov", point=0))
        level = OnlineLevel(ids, m_star, 600.0, reference_frames=300)
        steps = []
        for k in range(1000 * max(1, repeat // 20)):
            m = views[k % 20]
            t0 = time.perf_counter()
            level.step(servo, ids, m, k / 955.0)  # the composed robot's frame rate
            steps.append(time.perf_counter() - t0)
        busy = []
        with ThreadPoolExecutor(max_workers=1) as pool:
            future = pool.submit(_fits, views, m_star, 3)
            level = OnlineLevel(ids, m_star, 600.0, reference_frames=300)
            k = 0
            while not future.done():
                t0 = time.perf_counter()
                level.step(servo, ids, views[k % 20], k / 955.0)
                busy.append(time.perf_counter() - t0)
                k += 1
        print(
            f"{n} points: fit of 20 views median {statistics.median(fits) * 1e3:.0f} ms; step a frame median "
            f"{statistics.median(steps) * 1e6:.1f} us (p99 {np.percentile(steps, 99) * 1e6:.1f}); while a fit runs on "
            f"the thread median {statistics.median(busy) * 1e6:.1f} us (p99 {np.percentile(busy, 99) * 1e6:.1f}, "
            f"{len(busy)} frames)",
            flush=True,
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", choices=("cy", "roll", "estimate", "online"))
    p.add_argument("--repeat", type=int, default=20, help="online: repetitions")
    p.add_argument("--cy", default="2,0.5", help="believed cy errors, px")
    p.add_argument("--roll", default="0.05,0.2,0.5", help="true rolls the servo does not know, deg")
    p.add_argument("--condition", default="ideal")
    p.add_argument("--mount", choices=("centred", "realistic"), default="centred")
    p.add_argument("--n", type=int, default=6)
    p.add_argument("--noise", type=float, default=0.1, help="estimate: the views' pixel noise, px")
    args = p.parse_args(argv)
    if args.table == "online":
        _online_cost(args.repeat)
        return 0
    base = CENTRED if args.mount == "centred" else REALISTIC
    common = {"laws": ["polar_fov"], "targets": list(sweep.TARGETS), "conditions": [args.condition], "n": args.n}
    print(HEADER)
    if args.table == "estimate":
        for cy in (float(v) for v in args.cy.split(",")):
            label = f"{args.condition}, {args.mount}: cy {cy:g} px off, views at {args.noise:g} px"
            _estimate_rows(label, mount_cases(base, base, cy, **common), args.noise)
        return 0
    if args.table == "cy":
        _run(f"{args.condition}, {args.mount}: true cy", mount_cases(base, base, 0.0, **common))
        for cy in (float(v) for v in args.cy.split(",")):
            _run(f"{args.condition}, {args.mount}: cy {cy:g} px off", mount_cases(base, base, cy, **common))
            corrected = {**base, "pitch": base["pitch"] + math.degrees(cy / FY)}
            _run(
                f"{args.condition}, {args.mount}: cy {cy:g} px off, pitch + cy/fy",
                mount_cases(corrected, base, cy, **common),
            )
        return 0
    for roll in (float(v) for v in args.roll.split(",")):
        true = {**base, "roll": base["roll"] + roll}
        _run(f"{args.condition}, {args.mount}: roll {roll:g} deg unknown", mount_cases(base, true, 0.0, **common))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
