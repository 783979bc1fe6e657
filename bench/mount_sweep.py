"""The regulator sweep with the camera as mounted (issue 20, item 6's mount part): docs/mount.md's tables.

Cases are the sweep's (``closed_loop.sweep``: its targets, camera, conditions, seeds and success
rule), each scenario dict given a [mount] (what the servo believes) and [sim] true_mount / cy_error (what
the world is). The starts are drawn as ``sweep.draw_case`` draws them, with the same seeds, but seen by
the TRUE mounted camera (a start the mounted camera cannot see whole is redrawn), so a case's failure is
the method's, not an empty first image.

    .venv/bin/python -m bench.mount_sweep mounts [--n 6] [--conditions ideal,noisy] [--laws polar_fov]
    .venv/bin/python -m bench.mount_sweep errors [--n 6] [--conditions ideal,noisy] [--exact-focal] [--level off,on]
    .venv/bin/python -m bench.mount_sweep fang

``mounts``: the centred camera (the paper's), issue 20's realistic mount known (believed = true) with cy
1 px off, and the same mount believed centred (not known). ``errors``: the realistic mount known, with
one thing the calibration got wrong at a time: pitch 0-3 deg, cy 0-2 px, the forward offset 0-10 cm;
``--level``: each row without ([servo] level_estimate off) and with the servo's online estimate of the
residual tilt (on; ``control.online_level``), its label saying how many runs resolved it.
One process (``--jobs`` 1): the machine is shared.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from wmr_hil.closed_loop import sweep
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.mount import Mount, MountSettings
from wmr_hil.kinematics.unicycle import Pose2D

#: issue 20's robot: 0.25 m ahead of the axle, 0.5 m up, pitched down 15 deg, 1 deg yaw and roll off
REALISTIC = {"forward": 0.25, "left": 0.0, "up": 0.5, "yaw": 1.0, "pitch": 15.0, "roll": 1.0}
CENTRED = {"forward": 0.0, "left": 0.0, "up": 0.0, "yaw": 0.0, "pitch": 0.0, "roll": 0.0}


def mounted_draw(seeds: str, target: str, camera: str, k: int, mount: Mount) -> sweep.CaseDraw:
    """``sweep.draw_case`` with the start seen whole by the camera on ``mount`` (same seeds, same stream)."""
    rng = np.random.default_rng([sweep.SEED_SETS[seeds], sweep._crc(target), sweep._crc(camera), k])
    points = np.array(sweep.TARGETS[target])
    intrinsics = Intrinsics(**sweep.CAMERAS[camera])  # type: ignore[arg-type]
    for _ in range(sweep.MAX_START_DRAWS):
        pose = Pose2D(*(float(rng.uniform(lo, hi)) for lo, hi in sweep.START_RANGE))
        if project_target(points, pose, intrinsics, mount=mount).visible.all():
            break
    else:
        raise ConfigError(f"no start sees all of {target!r} from the mount {mount}")
    return sweep.CaseDraw(pose, float(rng.choice((-1.0, 1.0))), int(rng.integers(0, 2**31 - 1)))


def mount_cases(
    believed: Mapping[str, float],
    true: Mapping[str, float],
    cy_error: float,
    laws: Sequence[str],
    targets: Sequence[str],
    conditions: Sequence[str],
    n: int,
    seeds: str = "report",
    duration: float = 15.0,
    exact_focal: bool = False,
    level: str | None = None,
) -> list[sweep.SweepCase]:
    """The sweep's cases with [mount] = believed, [sim] true_mount = true and cy_error (px); exact_focal:
    the condition's focal-length error left out (its pixel noise kept); level: [servo] level_estimate
    (None: the default, auto)."""
    true_mount = MountSettings(**true).mount
    camera = "fx600"
    cases = []
    for target in targets:
        draws = [mounted_draw(seeds, target, camera, k, true_mount) for k in range(n)]
        for condition in conditions:
            for k, draw in enumerate(draws):
                for law in laws:
                    sc = sweep.case_scenario(law, target, camera, condition, draw, duration)
                    sc["mount"] = dict(believed)
                    sc["sim"]["true_mount"] = dict(true)
                    if cy_error:
                        sc["sim"]["cy_error"] = cy_error
                    if exact_focal:
                        sc["sim"]["intrinsics_error"] = 0.0
                    if level is not None:
                        sc["servo"] = {"level_estimate": level}
                    case_id = f"{seeds}/{law}/{target}/{camera}/{condition}/{k}"
                    cases.append(sweep.SweepCase(case_id, law, target, camera, condition, k, sc))
    return cases


def row(label: str, records: Sequence[Mapping[str, Any]]) -> str:
    """One table row: successes, the final true error's median and 90th percentile, runaways, end reasons."""
    s = [r["summary"] for r in records]
    ok = sum(sweep.is_success(x) for x in s)
    e_t = [x["e_t_norm"] * 1000.0 for x in s]
    e_o = [abs(x["e_o"]) * 57.29577951308232 for x in s]
    ends: dict[str, int] = {}
    for x in s:
        ends[x["end_reason"]] = ends.get(x["end_reason"], 0) + 1
    runaways = sum(sweep.is_runaway(x) for x in s)
    p90 = float(np.percentile(e_t, 90)) if e_t else float("nan")
    ends_text = ", ".join(f"{k} {v}" for k, v in sorted(ends.items(), key=lambda kv: -kv[1]))
    return (
        f"| {label} | {ok}/{len(s)} ({ok / max(len(s), 1):.0%}) | {statistics.median(e_t):.1f} | {p90:.0f} | "
        f"{statistics.median(e_o):.2f} | {runaways} | {ends_text} |"
    )


HEADER = (
    "| case | success (1 cm, 0.5 deg) | median final error (mm) | p90 (mm) | median final heading error (deg) "
    "| runaways | ended |\n|---|---|---|---|---|---|---|"
)


def level_note(records: Sequence[Mapping[str, Any]]) -> str:
    """How the runs' online estimates ended: resolved ones, by the views or the teach's pitch alone, and
    the median |pitch error| of the correction in use (px of c_y at the sweep's f_y 600); "" when off."""
    levels = [r["summary"].get("level") for r in records]
    levels = [x for x in levels if x is not None]
    if not levels:
        return ""
    views = sum(x["resolved"] for x in levels)
    teach = sum(x["source"] == "teach" for x in levels)
    used = [abs(x["pitch_error_deg"]) * 600.0 * 0.017453292519943295 for x in levels if x["source"] != "none"]
    error = f", |pitch error| median {statistics.median(used):.2f} px" if used else ""
    return f" (resolved {views}/{len(levels)}, teach's pitch alone {teach}{error})"


def _run(label: str, cases: list[sweep.SweepCase]) -> str:
    t0 = time.monotonic()
    records = sweep.run_sweep(cases, jobs=1)
    line = row(label + level_note(records), records)
    print(line, f"<!-- {len(cases)} cases, {time.monotonic() - t0:.0f} s -->", flush=True)
    return line


#: near-axial starts, where the paper's law keeps the target in view with a centred camera
FANG_STARTS = ((-1.2, 0.0, 0.0), (-1.5, 0.05, 0.0), (-1.0, -0.05, 0.05), (-0.8, 0.1, -0.05), (-1.6, -0.1, 0.0))


def fang_table() -> int:
    """``fang2002`` (30 s, ideal, the default wall) from FANG_STARTS: the centred camera, the realistic
    mount with its offset accounted for, and the same with the laws taking the camera as the unicycle."""
    from wmr_hil.closed_loop.scenario import default_scenario_dict, scenario_from_dict
    from wmr_hil.closed_loop.simulate import run_closed_loop, summary

    print("| start (x, y, theta) | centred camera | realistic mount, offset accounted | offset not accounted |")
    print("|---|---|---|---|")
    for start in FANG_STARTS:
        cells = []
        for believed in (None, REALISTIC, {**REALISTIC, "forward": 0.0}):
            data = default_scenario_dict()
            data["start"] = dict(zip(("x", "y", "theta"), start, strict=True))
            data["controller"] = {"law": "fang2002"}
            data["sim"] = {"duration": 30.0, "control_period": sweep.SWEEP_PERIOD}
            if believed is not None:
                data["mount"] = dict(believed)
                data["sim"]["true_mount"] = dict(REALISTIC)
            s = summary(run_closed_loop(scenario_from_dict(data)))
            cells.append(
                f"{s['e_t_norm'] * 1000:.1f} mm, {abs(s['e_o']) * 57.29577951308232:.2f} deg, {s['end_reason']}"
            )
        print(f"| ({start[0]:g}, {start[1]:g}, {start[2]:g}) | " + " | ".join(cells) + " |", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", choices=("mounts", "errors", "fang"))
    p.add_argument("--n", type=int, default=6)
    p.add_argument("--laws", default="polar_fov")
    p.add_argument("--targets", default=",".join(sweep.TARGETS))
    p.add_argument("--conditions", default="ideal,noisy")
    p.add_argument("--seeds", default="report")
    p.add_argument("--exact-focal", action="store_true", help="the conditions without their focal-length error")
    p.add_argument("--level", default="", help="errors: [servo] level_estimate per row, e.g. off,on (default: auto)")
    p.add_argument("--rows", default="pitch,cy,offset", help="errors: which rows (pitch, cy, offset)")
    args = p.parse_args(argv)
    laws, targets, conditions = (a.split(",") for a in (args.laws, args.targets, args.conditions))
    common = {"laws": laws, "targets": targets, "conditions": conditions, "n": args.n, "seeds": args.seeds}
    common["exact_focal"] = args.exact_focal
    focal = ", focal length exact" if args.exact_focal else ""
    print(f"laws {laws}, targets {targets}, conditions {conditions}{focal}, n {args.n}, seeds {args.seeds}\n")
    if args.table == "fang":
        return fang_table()
    print(HEADER)
    if args.table == "mounts":
        for cond in conditions:
            one = {**common, "conditions": [cond]}
            _run(f"{cond}: centred camera", mount_cases(CENTRED, CENTRED, 0.0, **one))
            _run(f"{cond}: realistic mount known, cy 1 px off", mount_cases(REALISTIC, REALISTIC, 1.0, **one))
            _run(f"{cond}: realistic mount known, true cy", mount_cases(REALISTIC, REALISTIC, 0.0, **one))
            _run(f"{cond}: realistic mount believed centred", mount_cases(CENTRED, REALISTIC, 0.0, **one))
        return 0
    levels: list[str | None] = [v or None for v in args.level.split(",")] if args.level else [None]
    names = {None: "", "off": ", without the estimate", "on": ", with the online estimate", "auto": ", auto"}
    rows = args.rows.split(",")
    for cond in conditions:
        one = {**common, "conditions": [cond]}
        errors: list[tuple[str, dict[str, float], float]] = []
        if "pitch" in rows:
            for pitch in (0.0, 0.5, 1.0, -1.0, 2.0, 3.0):
                errors.append((f"pitch error {pitch:g} deg", {**REALISTIC, "pitch": REALISTIC["pitch"] + pitch}, 0.0))
        if "cy" in rows:
            errors += [(f"cy error {cy:g} px", dict(REALISTIC), cy) for cy in (0.5, 1.0, 2.0)]
        if "offset" in rows:
            for offset in (0.025, 0.05, 0.10):
                true = {**REALISTIC, "forward": REALISTIC["forward"] + offset}
                errors.append((f"forward offset error {offset * 100:g} cm", true, 0.0))
        for what, true, cy in errors:
            for level in levels:
                _run(f"{cond}: {what}{names[level]}", mount_cases(REALISTIC, true, cy, **one, level=level))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
