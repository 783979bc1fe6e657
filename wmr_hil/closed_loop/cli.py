"""``wmr-hil sim``: run the closed-loop simulation of a scenario and report it."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="wmr-hil sim", description=__doc__)
    parser.add_argument("--scenario", help="scenario TOML (default: the built-in scenario)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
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
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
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
