"""What the effective-pitch correction of item 3 (docs/mount.md E4) is worth in the loop: docs/mount.md's
table "What the correction is worth in the loop".

The sweep's cases through ``bench.mount_sweep.mount_cases`` (polar_fov, its six targets, the ``report``
seeds): the believed principal point ``cy`` px off, uncorrected and with [mount] pitch set to the
effective pitch cy / fy that ``wmr-hil calibrate --check-level`` measures (here exact); and a roll the
servo does not know. One process (``--jobs`` 1): the machine is shared.

    .venv/bin/python -m bench.level_correction cy --cy 2,0.5 [--condition ideal] [--mount centred] [--n 6]
    .venv/bin/python -m bench.level_correction roll --roll 0.05,0.2,0.5
    .venv/bin/python -m bench.level_correction estimate --cy 2 [--noise 0.1]

``estimate``: the correction as the check would make it. Each case runs uncorrected; the target's
pixels along its true trajectory (every 5th frame, ``--noise`` px, the goal's averaged over 300 frames,
seen by the true mounted camera, read through the believed intrinsics and [mount]) give
``level_tilt_from_views``; the case runs again with [mount] pitch and roll moved by the estimate
(as it was where the views give none: a three-point target has no redundancy). The rows say how many
estimates ``tilt_resolved`` would accept, and how far their pitch is from the effective one (E4).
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", choices=("cy", "roll", "estimate"))
    p.add_argument("--cy", default="2,0.5", help="believed cy errors, px")
    p.add_argument("--roll", default="0.05,0.2,0.5", help="true rolls the servo does not know, deg")
    p.add_argument("--condition", default="ideal")
    p.add_argument("--mount", choices=("centred", "realistic"), default="centred")
    p.add_argument("--n", type=int, default=6)
    p.add_argument("--noise", type=float, default=0.1, help="estimate: the views' pixel noise, px")
    args = p.parse_args(argv)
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
