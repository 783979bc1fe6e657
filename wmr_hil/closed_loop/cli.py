"""``wmr-hil sim``: run the closed-loop simulation of a scenario and report it."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import tomllib
from typing import Any

from wmr_hil.bundled import resolve_scenario
from wmr_hil.closed_loop.scenario import Scenario, load_scenario
from wmr_hil.closed_loop.simulate import run_closed_loop, summary, time_to_tolerance
from wmr_hil.errors import ConfigError
from wmr_hil.kinematics.unicycle import Pose2D


def _parse_starts(text: str) -> list[Pose2D]:
    try:
        poses = [Pose2D(*(float(v) for v in item.split(","))) for item in text.split(";") if item.strip()]
    except (TypeError, ValueError) as err:
        raise ConfigError(f"--starts wants 'x,y,theta;x,y,theta;...', got {text!r}") from err
    if not poses:
        raise ConfigError("--starts lists no pose")
    for pose in poses:  # float() reads 'nan' and 'inf': a start nowhere, simulated for 60 s
        if not all(math.isfinite(v) for v in (pose.x, pose.y, pose.theta)):
            raise ConfigError(f"--starts: a pose is not finite (x, y, theta = {pose.x}, {pose.y}, {pose.theta})")
    return poses


def _table(scenario: Scenario, starts: list[Pose2D], coarse: tuple[float, float]) -> str:
    head = (
        f"| start (x, y, theta) | time to {coarse[0] * 100:g} cm / {coarse[1]:.3g} rad | "
        f"time to {scenario.sim.tol_position * 100:g} cm / {scenario.sim.tol_angle:.3g} rad | "
        f"|e_t| at end (m) | |e_o| at end (deg) | target visible | end mode |"
    )
    lines = [head, "|" + "---|" * 7]
    for pose in starts:
        result = run_closed_loop(dataclasses.replace(scenario, start=pose))
        s = summary(result)
        t_coarse = time_to_tolerance(result.trace, *coarse)

        def fmt(v: float | None) -> str:
            return "never" if v is None else f"{v:.1f} s"

        lines.append(
            f"| ({pose.x:g}, {pose.y:g}, {pose.theta:g}) | {fmt(t_coarse)} | {fmt(s['time_to_tolerance'])} | "
            f"{s['e_t_norm']:.4f} | {abs(s['e_o']) * 57.29577951308232:.2f} | "
            f"{'yes' if s['target_visible'] else 'no (min ' + str(s['min_points_visible']) + ')'} | "
            f"{s['final_mode']} at {s['duration']:.1f} s |"
        )
    return "\n".join(lines)


def _names(text: str | None) -> list[str] | None:
    return None if text is None else [t.strip() for t in text.split(",") if t.strip()]


def _sweep(args: argparse.Namespace) -> int:
    """``--sweep`` (and ``--case``): see ``wmr_hil.closed_loop.sweep``."""
    from wmr_hil.closed_loop import sweep

    if args.case:
        case = sweep.case_by_id(args.case, args.duration)
        comment = f"wmr-hil sim --sweep case {case.id}\nre-run: wmr-hil sim --scenario THIS_FILE --json"
        print(sweep.scenario_toml(case.scenario, comment), end="")
        return 0
    laws = list(sweep.SWEEP_LAWS) if args.law == "both" else [args.law]
    if not set(laws) <= set(sweep.SWEEP_LAWS):
        raise ConfigError(f"--law must be one of {[*sweep.SWEEP_LAWS, 'both']}, got {args.law!r}")
    controllers: dict[str, dict[str, Any]] = {}
    if args.scenario:  # its [controller] table (gains) for its own law's cases
        with open(resolve_scenario(args.scenario), "rb") as f:
            table = dict(tomllib.load(f).get("controller", {}))
        controllers[str(table.get("law", "fang2002"))] = table
    cases = sweep.sweep_cases(
        laws,
        args.n,
        args.seeds,
        _names(args.targets),
        _names(args.cameras),
        _names(args.conditions),
        args.duration,
        controllers,
    )
    started = time.monotonic()
    records = sweep.run_sweep(cases, args.jobs)
    elapsed = time.monotonic() - started
    if args.json == "-":
        print(json.dumps(records))
        return 0
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"seeds": args.seeds, "n": args.n, "duration": args.duration, "cases": records}, f)
    print(
        f"sweep: {len(cases)} cases ({args.n} per target, camera and condition per law; seeds '{args.seeds}'; "
        f"{args.duration:g} s each), {elapsed:.0f} s with {args.jobs} job(s)\n"
    )
    print(sweep.sweep_table(records, _names(args.by) or []))
    print()
    print(sweep.failure_table(records))
    bounds = sweep.bound_table(records)
    if bounds.count("\n") > 1:
        print("\nWhat the sensor allows (Cramer-Rao bound at the goal, every view of the run there):\n")
        print(bounds)
    return 0


def main(argv: list[str] | None = None) -> int:
    from wmr_hil.nodes.process import DefaultsFormatter  # every verb's --help shows its defaults

    parser = argparse.ArgumentParser(prog="wmr-hil sim", description=__doc__, formatter_class=DefaultsFormatter)
    parser.add_argument("--scenario", help="scenario TOML (default: the built-in scenario)")
    parser.add_argument(
        "--json",
        nargs="?",
        const="-",
        metavar="FILE",
        help="print the summary as one JSON object; with --sweep, write every case (scenario, summary) to "
        "FILE ('-' or none: print them instead of the tables)",
    )
    parser.add_argument("--starts", help="run each start pose 'x,y,theta;...' and print a markdown table")
    parser.add_argument("--plot", help="write a PNG plot of the run (path, errors, v_c, w_c)")
    parser.add_argument(
        "--compare",
        action="store_true",
        help="run fang2002 and polar_fov from the same starts (--starts, or a built-in set) at 30 Hz with "
        "0.5 px noise, 5%% intrinsics error and the robot's actuator; print a markdown table "
        "(--plot: both paths from the first start)",
    )
    parser.add_argument(
        "--target",
        default="scenario",
        help="with --compare: 'scenario' (its own target), 'grid16' (16 dots over 0.8 m x 0.6 m) or 'both'",
    )
    parser.add_argument("--ideal", action="store_true", help="with --compare: no pixel noise, no intrinsics error")
    parser.add_argument(
        "--no-actuator",
        action="store_true",
        help="with --compare: without the robot's ramps, motor lag and latency (the twist is done as sent)",
    )
    sweep = parser.add_argument_group(
        "sweep", "--sweep: N cases per target, camera and condition drawn at random (wmr_hil.closed_loop.sweep)"
    )
    sweep.add_argument(
        "--sweep",
        action="store_true",
        help="run the laws on random cases through the scenario path and print success, time to tolerance, "
        "runaways, false convergences, target losses per condition (--scenario: its [controller] gains)",
    )
    sweep.add_argument("--law", default="both", help="fang2002, polar_fov or both (default)")
    sweep.add_argument("--n", type=int, default=8, help="cases per (target, camera, condition) and law (8)")
    sweep.add_argument("--seeds", default="report", help="'tune' (tune on these) or 'report' (figures; never tuned on)")
    sweep.add_argument("--conditions", help="comma list of: ideal, noisy, actuator, noise1px, focal10 (all)")
    sweep.add_argument("--targets", help="comma list of: wall, three, small, yawed35, pitched35, offaxis (all)")
    sweep.add_argument("--cameras", help="comma list of: fx600, fx900 (all)")
    sweep.add_argument("--jobs", type=int, default=1, help="worker processes (1)")
    sweep.add_argument("--duration", type=float, default=15.0, help="s per case (15)")
    sweep.add_argument("--by", default="condition", help="table lines per: comma list of condition, target, camera")
    sweep.add_argument("--case", metavar="ID", help="print case ID (seeds/law/target/camera/condition/k) as a scenario")
    args = parser.parse_args(argv)
    try:
        if args.sweep or args.case:
            if args.scenario:
                load_scenario(args.scenario)  # its errors as for a run
            return _sweep(args)
        scenario = load_scenario(args.scenario)
        if args.plot:
            from wmr_hil.closed_loop.plot import require_matplotlib

            require_matplotlib()  # before the run, not after it
        if args.compare:
            from wmr_hil.closed_loop.compare import (
                COMPARE_STARTS,
                COMPARE_TARGETS,
                compare_laws,
                ideal,
                markdown_table,
                plot_comparison,
                realistic,
            )

            starts = _parse_starts(args.starts) if args.starts else list(COMPARE_STARTS)
            targets = list(COMPARE_TARGETS) if args.target == "both" else [args.target]
            if not set(targets) <= set(COMPARE_TARGETS):
                raise ConfigError(f"--target must be one of {[*COMPARE_TARGETS, 'both']}, got {args.target!r}")
            run = ideal(scenario) if args.ideal else realistic(scenario, actuator=not args.no_actuator)
            rows = compare_laws(run, starts, targets=targets)
            print(markdown_table(rows))
            if args.plot:
                plot_comparison(rows, args.plot)
            return 0
        if args.starts:
            print(_table(scenario, _parse_starts(args.starts), (0.05, 0.0349066)))
            return 0
    except ConfigError as err:
        print(f"wmr-hil sim: {err}", file=sys.stderr)
        return 2
    result = run_closed_loop(scenario)
    s = summary(result)
    if args.plot:
        from wmr_hil.closed_loop.plot import plot_trace

        plot_trace(result.trace, scenario.target_points, args.plot, title=f"law {scenario.servo.law}")
    if args.json:
        print(json.dumps(s))
    else:
        for key, value in s.items():
            print(f"{key:>18}: {value}")
    return 0
