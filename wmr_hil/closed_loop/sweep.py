"""``wmr-hil sim --sweep``: the regulator on cases drawn at random, each run through the servo's own path.

Issue 16's evaluation. ``--compare`` runs seven hand-picked starts with n* held at its prior
(``realistic(known_normal=True)``), which the robot never does; here every case is a scenario dict
(``case_scenario``) that goes through ``scenario_from_dict`` and ``run_closed_loop`` exactly as
``wmr-hil sim --scenario F --json`` does with that dict written out (``scenario_toml``): the same n*
policy, the same law settings completed from the camera and the actuator, nothing only an evaluation
would switch. ``--case ID`` prints any case as a scenario file.

The distribution, per (target, camera, condition) cell and law:

- start: x uniform in [-2.0, -0.4] m (0.4-2.0 m behind the goal), y in [-0.6, 0.6] m, heading in
  [-0.5, 0.5] rad, redrawn until every point of the target is in the true image (``START_RANGE``);
- targets (``TARGETS``): the default 4-dot wall 2 m ahead, its first 3 dots, the wall shrunk to 10 cm
  at 1.5 m, the wall yawed 35 deg, pitched back 35 deg (its top farther), and shifted off the optical
  axis (0.35 m left, 0.1 m up);
- cameras (``CAMERAS``): 640x480 with fx = fy = 600 and 900 px;
- conditions (``CONDITIONS``), all at 30 Hz: ``ideal`` (no noise, exact focal length, the twist done as
  sent); ``noisy`` (0.5 px, focal length believed 5 % off, the sign drawn per case); ``actuator``
  (``noisy`` with the robot's ramps, motor lag and latency, ``compare.REALISTIC_ACTUATOR``);
  ``noise1px`` (``noisy`` at 1 px); ``focal10`` (``noisy`` with 10 % focal error); ``noodom``
  (``actuator`` without wheel odometry: the degraded case). Every other condition gives the servo the
  simulated base's odometry ([sim] odometry, its default error model).

Seeds. Case k of a cell draws its start, the sign of its focal error and the simulation's noise seed
from ``numpy.random.default_rng([SEED_SETS[seeds], crc32(target), crc32(camera), k])``: the laws and the
conditions of a (target, camera) see the same starts and noise seeds (paired comparisons), ``--n 10``
holds ``--n 8``'s cases, and filtering targets or cameras changes no case. Two disjoint sets:
**``tune``** (entropy 16001) is the one to tune gains and settings on; **``report``** (16002) is the one
figures are reported on (docs/sweep.md) and must never be tuned on.

A case is a **success** when its true error (the simulator's pose, not the servo's estimate) is within
the scenario's tolerances (1 cm, 0.5 deg) before ``--duration`` and stays so to the end. Also counted:
**runaways** (ended more than ``simulate.RUNAWAY_MARGIN`` farther from the goal than it started, or the
camera went past the target's plane), **false convergences** (the servo said converged while the true
error was over the tolerance), **target losses** (some point out of view at some update), degenerate
frames (updates in the servo's ``degenerate`` mode), and how each run ended (``simulate.END_REASONS``).

**What the sensor allows** (issue 16 item 6). Per cell, ``sensor_bound`` is the Cramer-Rao bound of the
goal pose (``geometry.pose_bound``) at the condition's pixel noise from every view the run's duration
gives at 30 Hz, all taken at the goal: the best any estimator of that camera could do standing there
the whole time, knowing the target's geometry exactly. A cell whose 3-sigma bound exceeds the
tolerance is **beyond the bound**: 1 cm is not reachable from vision alone in that time; its cases are
counted apart (``success within the bound``) and the table says what would help.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import statistics
import zlib
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from wmr_hil.closed_loop.compare import REALISTIC_ACTUATOR
from wmr_hil.closed_loop.scenario import DEFAULT_POINTS, scenario_from_dict
from wmr_hil.closed_loop.simulate import RUNAWAY_MARGIN, project_target, run_closed_loop, summary
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.pose_bound import pose_bound
from wmr_hil.kinematics.unicycle import Pose2D

Point = tuple[float, float, float]

#: The two seed sets (module docstring): tune on ``tune``, report on ``report``.
SEED_SETS = {"tune": 16001, "report": 16002}

SWEEP_LAWS = ("fang2002", "polar_fov")


class StartRange(NamedTuple):
    """Uniform ranges of the start pose in F* (m, m, rad)."""

    x: tuple[float, float] = (-2.0, -0.4)
    y: tuple[float, float] = (-0.6, 0.6)
    theta: tuple[float, float] = (-0.5, 0.5)


START_RANGE = StartRange()

#: Draws per case before a start seeing the whole target is given up on.
MAX_START_DRAWS = 10_000


def _rotated(points: Iterable[Point], angle: float, axis: str, centre: Point = (2.0, 0.0, 0.0)) -> tuple[Point, ...]:
    """``points`` turned by ``angle`` (rad) about the vertical ('z') or horizontal ('y') axis through centre."""
    c, s = math.cos(angle), math.sin(angle)
    out = []
    for x, y, z in points:
        dx, dy, dz = x - centre[0], y - centre[1], z - centre[2]
        if axis == "z":  # yaw: counter-clockwise seen from above
            dx, dy = c * dx - s * dy, s * dx + c * dy
        else:  # pitch back: the top (z > 0) moves away from the camera (+x)
            dx, dz = c * dx + s * dz, -s * dx + c * dz
        out.append((centre[0] + dx, centre[1] + dy, centre[2] + dz))
    return tuple(out)


#: The targets of issue 16 (module docstring), points in F* (m).
TARGETS: dict[str, tuple[Point, ...]] = {
    "wall": DEFAULT_POINTS,
    "three": DEFAULT_POINTS[:3],
    "small": tuple((1.5, y / 6.0, z / 6.0) for _, y, z in DEFAULT_POINTS),  # 10 cm wide, 9 cm high
    "yawed35": _rotated(DEFAULT_POINTS, math.radians(35.0), "z"),
    "pitched35": _rotated(DEFAULT_POINTS, math.radians(35.0), "y"),
    "offaxis": tuple((x, y + 0.35, z + 0.1) for x, y, z in DEFAULT_POINTS),
}

#: The cameras: [camera] tables (640x480, principal point at the centre).
CAMERAS: dict[str, dict[str, float | int]] = {
    f"fx{f}": {"fx": float(f), "fy": float(f), "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    for f in (600, 900)
}


class Condition(NamedTuple):
    """A simulation condition: pixel noise (px), |focal-length error| (its sign is drawn per case), and
    whether the robot's actuator (``REALISTIC_ACTUATOR``) is on, and whether its odometry reaches the servo."""

    pixel_noise: float
    focal_error: float
    actuator: bool = False
    odometry: bool = True


CONDITIONS: dict[str, Condition] = {
    "ideal": Condition(0.0, 0.0),
    "noisy": Condition(0.5, 0.05),
    "actuator": Condition(0.5, 0.05, actuator=True),
    "noise1px": Condition(1.0, 0.05),
    "focal10": Condition(0.5, 0.10),
    "noodom": Condition(0.5, 0.05, actuator=True, odometry=False),
}

#: s, the control period of every condition: the camera's 30 Hz.
SWEEP_PERIOD = 1.0 / 30.0


class CaseDraw(NamedTuple):
    """What case k of a (target, camera) cell draws: its start, the sign of its focal error, its noise seed."""

    start: Pose2D
    focal_sign: float
    seed: int


class SweepCase(NamedTuple):
    """One case: its id (``seeds/law/target/camera/condition/k``) and its scenario dict."""

    id: str
    law: str
    target: str
    camera: str
    condition: str
    index: int
    scenario: dict[str, dict[str, Any]]


def _crc(name: str) -> int:
    return zlib.crc32(name.encode())


def draw_case(seeds: str, target: str, camera: str, k: int) -> CaseDraw:
    """Case k of a cell: a start from START_RANGE seeing every point in the true image (module docstring)."""
    if seeds not in SEED_SETS:
        raise ConfigError(f"--seeds must be one of {sorted(SEED_SETS)}, got {seeds!r}")
    rng = np.random.default_rng([SEED_SETS[seeds], _crc(target), _crc(camera), k])
    points = np.array(TARGETS[target])
    intrinsics = Intrinsics(**CAMERAS[camera])  # type: ignore[arg-type]
    for _ in range(MAX_START_DRAWS):
        pose = Pose2D(*(float(rng.uniform(lo, hi)) for lo, hi in START_RANGE))
        if project_target(points, pose, intrinsics).visible.all():
            break
    else:
        raise ConfigError(f"no start in {MAX_START_DRAWS} draws sees all of target {target!r} with {camera}")
    return CaseDraw(pose, float(rng.choice((-1.0, 1.0))), int(rng.integers(0, 2**31 - 1)))


def case_scenario(
    law: str,
    target: str,
    camera: str,
    condition: str,
    draw: CaseDraw,
    duration: float = 15.0,
    controller: Mapping[str, Any] | None = None,
) -> dict[str, dict[str, Any]]:
    """The scenario dict of one case: what a scenario file would hold (``scenario_toml`` writes it).

    controller: the [controller] table (gains) for ``law``; its ``law`` key is replaced.
    """
    cond = CONDITIONS[condition]
    sim: dict[str, Any] = {
        "duration": float(duration),
        "control_period": SWEEP_PERIOD,
        "pixel_noise": cond.pixel_noise,
        "intrinsics_error": cond.focal_error * draw.focal_sign if cond.focal_error else 0.0,
        "seed": draw.seed,
    }
    if cond.actuator:
        sim.update(REALISTIC_ACTUATOR)
    if not cond.odometry:
        sim["odometry"] = False
    return {
        "camera": dict(CAMERAS[camera]),
        "target": {"points": [list(p) for p in TARGETS[target]]},
        "start": {"x": draw.start.x, "y": draw.start.y, "theta": draw.start.theta},
        "controller": {**(controller or {}), "law": law},
        "sim": sim,
    }


def _names(kind: str, chosen: Sequence[str] | None, known: Iterable[str]) -> list[str]:
    known = list(known)
    if chosen is None:
        return known
    unknown = [c for c in chosen if c not in known]
    if unknown or not chosen:
        raise ConfigError(f"--{kind} must list some of {known}, got {list(chosen)}")
    return list(chosen)


def sweep_cases(
    laws: Sequence[str] = SWEEP_LAWS,
    n: int = 8,
    seeds: str = "report",
    targets: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    conditions: Sequence[str] | None = None,
    duration: float = 15.0,
    controllers: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[SweepCase]:
    """Every case of the sweep: n per (target, camera, condition) cell and law (None: all of a kind).

    controllers: per law, the [controller] table its cases use (default: the law's own defaults).
    """
    if n < 1:
        raise ConfigError(f"--n must be >= 1, got {n}")
    if not (math.isfinite(duration) and duration > SWEEP_PERIOD):
        raise ConfigError(f"--duration must exceed one control period, got {duration}")
    targets = _names("targets", targets, TARGETS)
    cameras = _names("cameras", cameras, CAMERAS)
    conditions = _names("conditions", conditions, CONDITIONS)
    cases = []
    for target in targets:
        for camera in cameras:
            draws = [draw_case(seeds, target, camera, k) for k in range(n)]
            for condition in conditions:
                for k, draw in enumerate(draws):
                    for law in laws:
                        table = (controllers or {}).get(law)
                        sc = case_scenario(law, target, camera, condition, draw, duration, table)
                        case_id = f"{seeds}/{law}/{target}/{camera}/{condition}/{k}"
                        cases.append(SweepCase(case_id, law, target, camera, condition, k, sc))
    return cases


def case_by_id(case_id: str, duration: float = 15.0) -> SweepCase:
    """The case named ``seeds/law/target/camera/condition/k`` (as ``sweep_cases`` names it)."""
    parts = case_id.split("/")
    if len(parts) != 6 or not parts[5].isdigit():
        raise ConfigError(f"--case wants 'seeds/law/target/camera/condition/k', got {case_id!r}")
    seeds, law, target, camera, condition, k = parts
    for kind, name, known in (("targets", target, TARGETS), ("cameras", camera, CAMERAS)):
        _names(kind, [name], known)
    _names("conditions", [condition], CONDITIONS)
    draw = draw_case(seeds, target, camera, int(k))
    return SweepCase(
        case_id, law, target, camera, condition, int(k), case_scenario(law, target, camera, condition, draw, duration)
    )


#: A cell is within the sensor's bound when BOUND_SIGMAS standard deviations of it fit in the tolerance.
BOUND_SIGMAS = 3.0


def sensor_bound(case: SweepCase) -> dict[str, Any]:
    """The cell's Cramer-Rao bound at the goal (module docstring): position (m) and theta (rad) standard
    deviations from every view of the run at the goal, and whether 3 of them fit in the tolerances."""
    sim = case.scenario["sim"]
    noise = float(sim["pixel_noise"])
    if noise <= 0.0:
        return {"position": 0.0, "theta": 0.0, "views": 0, "within": True}
    views = max(1, int(sim["duration"] / sim["control_period"]))
    intrinsics = Intrinsics(**CAMERAS[case.camera])  # type: ignore[arg-type]
    bound = pose_bound(np.array(TARGETS[case.target]), Pose2D(0.0, 0.0, 0.0), intrinsics, noise, views)
    tol_position = float(sim.get("tol_position", 0.01))
    tol_angle = float(sim.get("tol_angle", 0.00873))
    within = BOUND_SIGMAS * bound.position <= tol_position and BOUND_SIGMAS * bound.theta <= tol_angle
    return {"position": bound.position, "theta": bound.theta, "views": views, "within": within}


def run_case(case: SweepCase) -> dict[str, Any]:
    """Run one case through ``scenario_from_dict`` and ``run_closed_loop``: its id, cell, scenario and summary."""
    result = run_closed_loop(scenario_from_dict(case.scenario))
    return {
        "id": case.id,
        "law": case.law,
        "target": case.target,
        "camera": case.camera,
        "condition": case.condition,
        "index": case.index,
        "scenario": case.scenario,
        "summary": summary(result),
        "bound": sensor_bound(case),
    }


def run_sweep(cases: Sequence[SweepCase], jobs: int = 1) -> list[dict[str, Any]]:
    """Every case's ``run_case`` record, in the order given; ``jobs`` > 1 runs them in worker processes."""
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    if jobs == 1 or len(cases) < 2:
        return [run_case(c) for c in cases]
    with multiprocessing.get_context("fork").Pool(jobs) as pool:
        return pool.map(run_case, cases, chunksize=max(1, min(8, len(cases) // (4 * jobs))))


def is_success(s: Mapping[str, Any]) -> bool:
    """True error within tolerance before the end and staying so (``time_to_tolerance`` is not None)."""
    return s["time_to_tolerance"] is not None


def is_runaway(s: Mapping[str, Any]) -> bool:
    """Ended more than RUNAWAY_MARGIN farther from the goal than it started, or went past the target's plane."""
    return bool(s["behind_target"]) or s["final_distance"] > s["start_distance"] + RUNAWAY_MARGIN


#: m, a failed run ending closer than this to the goal is a near miss, farther it is stuck.
NEAR_MISS = 0.05


def failure_cause(s: Mapping[str, Any]) -> str | None:
    """Why a case failed, in a few words (None for a success): what ended it and the law's mode then."""
    if is_success(s):
        return None
    mode = f", law in {s['law_mode']}" if s.get("law_mode") else ""
    if s["false_convergence"]:
        return "false convergence"
    if is_runaway(s):
        return f"runaway ({s['end_reason']}){mode}"
    if s["end_reason"] == "converged":  # converged within tolerance but drifted out: cannot stay converged
        return "converged, then out of tolerance"
    where = "near miss" if s["true_error"]["position"] < NEAR_MISS else "far"
    return f"{s['end_reason']}{mode}, {where}"


class CellStats(NamedTuple):
    """The figures of one table line."""

    cases: int
    successes: int
    times: list[float]
    runaways: int
    false_convergences: int
    target_losses: int
    degenerate_cases: int
    degenerate_frames: int
    frames: int
    end_reasons: Counter[str]
    beyond_bound: int
    successes_within_bound: int


def cell_stats(records: Iterable[Mapping[str, Any]]) -> CellStats:
    """The table line's figures over ``records`` (``run_case`` records)."""
    records = list(records)
    summaries = [r["summary"] for r in records]
    within = [r.get("bound", {}).get("within", True) for r in records]
    degenerate = [s["frames"].get("degenerate", 0) for s in summaries]
    return CellStats(
        cases=len(summaries),
        successes=sum(is_success(s) for s in summaries),
        times=sorted(s["time_to_tolerance"] for s in summaries if is_success(s)),
        runaways=sum(is_runaway(s) for s in summaries),
        false_convergences=sum(bool(s["false_convergence"]) for s in summaries),
        target_losses=sum(not s["target_visible"] for s in summaries),
        degenerate_cases=sum(d > 0 for d in degenerate),
        degenerate_frames=sum(degenerate),
        frames=sum(sum(s["frames"].values()) for s in summaries),
        end_reasons=Counter(s["end_reason"] for s in summaries),
        beyond_bound=sum(not w for w in within),
        successes_within_bound=sum(is_success(s) for s, w in zip(summaries, within, strict=True) if w),
    )


GROUP_KEYS = ("condition", "target", "camera")


def sweep_table(records: Sequence[Mapping[str, Any]], by: Sequence[str] = ("condition",)) -> str:
    """Markdown tables, one per law: a line per group (``by``: some of GROUP_KEYS) and a line for all."""
    if not set(by) <= set(GROUP_KEYS) or not by:
        raise ConfigError(f"--by must list some of {list(GROUP_KEYS)}, got {list(by)}")
    out = []
    for law in dict.fromkeys(r["law"] for r in records):
        mine = [r for r in records if r["law"] == law]
        groups: dict[tuple[str, ...], list[Mapping[str, Any]]] = {}
        for r in mine:
            groups.setdefault(tuple(r[k] for k in by), []).append(r)
        tol = mine[0]["summary"]
        head = (
            f"| {' / '.join(by)} | cases | success ({tol['tol_position'] * 100:g} cm / "
            f"{math.degrees(tol['tol_angle']):.2g} deg, staying) | time to tol. median / max (s) | runaways | "
            "false conv. | target lost | degenerate: cases (frames) | beyond the bound | success within it | "
            "how runs ended |"
        )
        lines = [f"law **{law}**", "", head, "|" + "---|" * 11]
        for key, rows in [*groups.items(), (("all",) * len(by), mine)]:
            st = cell_stats(rows)
            times = f"{statistics.median(st.times):.1f} / {max(st.times):.1f}" if st.times else "-"
            share = f"{st.degenerate_frames / st.frames:.1%}" if st.frames else "-"
            ended = ", ".join(f"{reason} {n}" for reason, n in st.end_reasons.most_common())
            lines.append(
                f"| {' / '.join(key)} | {st.cases} | {st.successes} ({st.successes / st.cases:.0%}) | {times} | "
                f"{st.runaways} | {st.false_convergences} | {st.target_losses} | "
                f"{st.degenerate_cases} ({share}) | {st.beyond_bound} | {_within(st)} | {ended} |"
            )
        out.append("\n".join(lines))
    return "\n\n".join(out)


def _within(st: CellStats) -> str:
    reachable = st.cases - st.beyond_bound
    if not reachable:
        return "-"
    return f"{st.successes_within_bound}/{reachable} ({st.successes_within_bound / reachable:.0%})"


def bound_table(records: Sequence[Mapping[str, Any]]) -> str:
    """The sensor's bound per (target, camera, condition) cell with noise: what 1 cm needs."""
    cells: dict[tuple[str, str, str], Mapping[str, Any]] = {}
    for r in records:
        if r.get("bound", {}).get("views"):
            cells.setdefault((r["target"], r["camera"], r["condition"]), r["bound"])
    lines = [
        "| target / camera / condition | views at the goal | position std (mm) | theta std (deg) | 1 cm / 0.5 deg |",
        "|---|---|---|---|---|",
    ]
    for (target, camera, condition), b in sorted(cells.items()):
        verdict = "within the bound" if b["within"] else "beyond: more or larger points, odometry, a longer look"
        lines.append(
            f"| {target} / {camera} / {condition} | {b['views']} | {b['position'] * 1000:.1f} | "
            f"{math.degrees(b['theta']):.3f} | {verdict} |"
        )
    return "\n".join(lines)


def failure_table(records: Sequence[Mapping[str, Any]], examples: int = 2) -> str:
    """Markdown tables, one per law: failure causes (``failure_cause``), their counts and example case ids."""
    out = []
    for law in dict.fromkeys(r["law"] for r in records):
        causes: dict[str, list[Mapping[str, Any]]] = {}
        for r in records:
            cause = failure_cause(r["summary"]) if r["law"] == law else None
            if cause is not None:
                causes.setdefault(cause, []).append(r)
        lines = [
            f"law **{law}**: failure causes",
            "",
            "| cause | cases | conditions | e.g. (`--case`) |",
            "|---|---|---|---|",
        ]
        for cause, rows in sorted(causes.items(), key=lambda kv: -len(kv[1])):
            conditions = ", ".join(f"{c} {n}" for c, n in Counter(r["condition"] for r in rows).most_common())
            ids = ", ".join(f"`{r['id']}`" for r in rows[:examples])
            lines.append(f"| {cause} | {len(rows)} | {conditions} | {ids} |")
        if not causes:
            lines.append("| none | 0 | | |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"TOML scenario values must be finite, got {value}")
        return repr(value)  # the shortest string that reads back as the same float
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def scenario_toml(data: Mapping[str, Mapping[str, Any]], comment: str = "") -> str:
    """A scenario dict written as a scenario file (tables of scalars and lists; floats exactly)."""
    lines = [f"# {line}" for line in comment.splitlines()]
    for table, values in data.items():
        lines.append(f"[{table}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in values.items()]
    return "\n".join(lines) + "\n"
