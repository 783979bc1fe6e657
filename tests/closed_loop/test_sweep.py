"""``wmr-hil sim --sweep``: its distribution, its seeds, its cases as scenario files, and the honest simulator
it relies on (visibility from behind a plane, why a run ended)."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib

import numpy as np
import pytest

from wmr_hil.cli import main
from wmr_hil.closed_loop import sweep
from wmr_hil.closed_loop.scenario import load_scenario, scenario_from_dict
from wmr_hil.closed_loop.simulate import (
    END_REASONS,
    RUNAWAY_MARGIN,
    end_reason,
    project_target,
    run_closed_loop,
    summary,
    target_plane,
)
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.unicycle import Pose2D

CELLS = [("wall", "fx600"), ("small", "fx900"), ("yawed35", "fx900"), ("offaxis", "fx600")]


@pytest.mark.parametrize("target, camera", CELLS)
def test_starts_are_in_range_and_see_every_point(target: str, camera: str) -> None:
    points, intrinsics = np.array(sweep.TARGETS[target]), Intrinsics(**sweep.CAMERAS[camera])
    for k in range(20):
        draw = sweep.draw_case("report", target, camera, k)
        pose = (draw.start.x, draw.start.y, draw.start.theta)
        for value, (lo, hi) in zip(pose, sweep.START_RANGE, strict=True):
            assert lo <= value <= hi
        assert project_target(points, draw.start, intrinsics).visible.all()
        assert draw.focal_sign in (-1.0, 1.0)


def test_targets_are_what_the_issue_names() -> None:
    def normal_angle(name: str) -> float:
        n = target_plane(np.array(sweep.TARGETS[name])).n_star
        return math.degrees(math.acos(abs(n[0])))

    assert normal_angle("wall") == pytest.approx(0.0, abs=1e-9)
    assert normal_angle("yawed35") == pytest.approx(35.0)
    assert normal_angle("pitched35") == pytest.approx(35.0)
    small = np.array(sweep.TARGETS["small"])
    assert np.ptp(small[:, 1]) == pytest.approx(0.10) and (small[:, 0] == 1.5).all()
    assert len(sweep.TARGETS["three"]) == 3
    # Every target is wholly in view from the goal with both cameras (the taught image).
    for points in sweep.TARGETS.values():
        for cam in sweep.CAMERAS.values():
            assert project_target(np.array(points), Pose2D(0.0, 0.0, 0.0), Intrinsics(**cam)).visible.all()


def test_seed_sets_are_disjoint_and_reproducible() -> None:
    def draws(seeds: str) -> list[sweep.CaseDraw]:
        return [sweep.draw_case(seeds, t, c, k) for t, c in CELLS for k in range(10)]

    tune, report = draws("tune"), draws("report")
    assert draws("tune") == tune and draws("report") == report
    assert not {d.start for d in tune} & {d.start for d in report}
    assert not {d.seed for d in tune} & {d.seed for d in report}
    # Case k does not depend on how many are drawn, nor on the other cells chosen.
    few = sweep.sweep_cases(["polar_fov"], 2, "report", ["wall"], ["fx600"], ["noisy"])
    more = sweep.sweep_cases(["polar_fov"], 3, "report", ["small", "wall"], ["fx600"], ["noisy", "ideal"])
    by_id = {c.id: c.scenario for c in more}
    assert all(by_id[c.id] == c.scenario for c in few)


def test_cases_go_through_the_scenario_path_unswitched() -> None:
    cases = sweep.sweep_cases(["fang2002", "polar_fov"], 1, "report", ["wall"], ["fx900"], ["actuator"])
    assert [c.law for c in cases] == ["fang2002", "polar_fov"]
    sc = cases[1].scenario
    assert sc["controller"] == {"law": "polar_fov"}  # the law's defaults, as a scenario file gives them
    assert abs(sc["sim"]["intrinsics_error"]) == 0.05 and sc["sim"]["pixel_noise"] == 0.5
    assert sc["sim"]["a_max"] == 1.0 and sc["sim"]["latency_periods"] == 1
    built = scenario_from_dict(sc)
    # n* is estimated from views as on the robot (compare's known_normal holds it: min_translation inf).
    assert math.isfinite(built.servo.normal.min_translation)


def test_a_case_written_out_gives_the_same_summary(tmp_path, capsys) -> None:
    case = sweep.case_by_id("report/polar_fov/wall/fx600/actuator/0", duration=3.0)
    text = sweep.scenario_toml(case.scenario, "a case")
    assert tomllib.loads(text) == case.scenario  # floats written exactly
    path = tmp_path / "case.toml"
    path.write_text(text)
    assert main(["sim", "--scenario", str(path), "--json"]) == 0
    from_file = json.loads(capsys.readouterr().out)
    assert from_file == json.loads(json.dumps(sweep.run_case(case)["summary"]))
    # --case prints the same file.
    assert main(["sim", "--case", case.id, "--duration", "3"]) == 0
    assert tomllib.loads(capsys.readouterr().out) == case.scenario


def test_a_camera_past_the_wall_sees_nothing() -> None:
    sc = load_scenario(None)
    front = project_target(sc.target_points, Pose2D(1.0, 0.0, 0.0), sc.camera)
    assert front.visible.all()
    # 0.5 m past the wall at x = 2, turned back to face it: every point is in front of the camera and
    # projects inside the image, but the camera sees the wall's back.
    behind = Pose2D(2.5, 0.0, math.pi)
    for fov in (True, False):
        img = project_target(sc.target_points, behind, sc.camera, field_of_view=fov)
        assert np.isfinite(img.uv).all() and not img.visible.any()
    # A yawed wall: beside it on its back side, also nothing.
    yawed = np.array(sweep.TARGETS["yawed35"])
    assert project_target(yawed, Pose2D(0.0, 0.0, 0.0), sc.camera).visible.all()
    assert not project_target(yawed, Pose2D(3.2, 1.0, math.pi), sc.camera, field_of_view=False).visible.any()


def _run(start: tuple[float, float, float], **sim: object) -> dict:
    data = {"target": {"points": [list(p) for p in sweep.TARGETS["wall"]]}}
    data["start"] = dict(zip(("x", "y", "theta"), start, strict=True))
    data["sim"] = {"control_period": 0.01, **sim}
    return summary(run_closed_loop(scenario_from_dict(data)))


def test_end_reasons() -> None:
    converged = _run((-0.05, 0.0, 0.0), duration=30.0, field_of_view=False)
    assert converged["end_reason"] == "converged" and not converged["false_convergence"]
    assert converged["true_error"]["within_tolerance"]
    timeout = _run((-0.8, 0.1, 0.0), duration=0.5)
    assert timeout["end_reason"] == "timeout" and timeout["target_visible"]
    lost = _run((-0.8, 0.0, 1.2), duration=0.2)  # turned away: no point in the image
    assert lost["end_reason"] == "target lost" and not lost["target_visible"]
    assert lost["frames"] == {"lost": 20} and lost["min_points_visible"] == 0
    behind = _run((2.5, 0.0, math.pi), duration=0.2, field_of_view=False)
    assert behind["end_reason"] == "behind target" and behind["behind_target"] and not behind["target_visible"]
    assert {s["end_reason"] for s in (converged, timeout, lost, behind)} <= set(END_REASONS)


def test_runaway_and_false_convergence_are_read_from_the_truth() -> None:
    sc = scenario_from_dict({"target": {"points": [list(p) for p in sweep.TARGETS["wall"]]}, "sim": {"duration": 0.1}})
    result = run_closed_loop(dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, control_period=0.01)))
    start = math.hypot(sc.start.x, sc.start.y)
    far = dataclasses.replace(result.trace, x=result.trace.x - (RUNAWAY_MARGIN + 0.1 + start))
    assert end_reason(dataclasses.replace(result, trace=far)) == "runaway"
    # Degenerate at every update of the last second: it stood for want of a measurement; at the last
    # update only: it was still running (the frame is counted, the run timed out).
    n = len(result.trace.modes)
    stood = dataclasses.replace(result.trace, modes=("degenerate",) * n)
    assert end_reason(dataclasses.replace(result, final_mode="degenerate", trace=stood)) == "degenerate"
    flicker = dataclasses.replace(result.trace, modes=("running",) * (n - 2) + ("degenerate",) * 2)
    assert end_reason(dataclasses.replace(result, final_mode="degenerate", trace=flicker)) == "timeout"
    assert summary(result)["estimate"]["n_star_error_deg"] < 1.0  # noise-free: the wall's normal
    said_done = summary(dataclasses.replace(result, converged=True))
    assert said_done["end_reason"] == "converged" and said_done["false_convergence"]
    assert sweep.failure_cause(said_done) == "false convergence"


def test_tiny_sweep_through_the_cli(tmp_path, capsys) -> None:
    out = tmp_path / "cases.json"
    argv = ["sim", "--sweep", "--n", "1", "--targets", "wall", "--conditions", "ideal", "--cameras", "fx600"]
    assert main([*argv, "--duration", "2", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 cases" in text
    for law in sweep.SWEEP_LAWS:
        assert f"law **{law}**" in text
    lines = [line for line in text.splitlines() if line.startswith("| ideal |") or line.startswith("| all |")]
    assert len(lines) == 4 and all(line.split("|")[2].strip() == "1" for line in lines)  # cases counted
    records = json.loads(out.read_text())["cases"]
    assert [r["id"] for r in records] == ["report/fang2002/wall/fx600/ideal/0", "report/polar_fov/wall/fx600/ideal/0"]
    assert all(set(r) >= {"scenario", "summary"} and "end_reason" in r["summary"] for r in records)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--targets", "moon"], "--targets must list some of"),
        (["--seeds", "both"], "--seeds must be one of"),
        (["--law", "pid"], "--law must be one of"),
        (["--n", "0"], "--n must be >= 1"),
    ],
)
def test_bad_sweep_options_exit_2(capsys, argv: list[str], message: str) -> None:
    assert main(["sim", "--sweep", *argv]) == 2
    assert message in capsys.readouterr().err


def test_a_scenario_gives_its_law_gains_to_the_sweep(tmp_path, capsys) -> None:
    # What tuning on the tune seeds uses: the file's [controller] table goes into its law's cases.
    path = tmp_path / "gains.toml"
    path.write_text(
        "[target]\npoints = [[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3]]\n"
        '[controller]\nlaw = "polar_fov"\nk_u = 2.0\n'
    )
    argv = ["sim", "--sweep", "--scenario", str(path), "--seeds", "tune", "--n", "1", "--targets", "wall"]
    argv += ["--cameras", "fx600", "--conditions", "ideal", "--duration", "1", "--json"]
    assert main(argv) == 0
    records = json.loads(capsys.readouterr().out)
    controllers = {r["law"]: r["scenario"]["controller"] for r in records}
    assert controllers == {"fang2002": {"law": "fang2002"}, "polar_fov": {"law": "polar_fov", "k_u": 2.0}}
    assert all(r["id"].startswith("tune/") for r in records)


def test_the_sensor_bound_sorts_cells_and_is_counted_apart() -> None:
    def bound(target: str, condition: str) -> dict:
        case = sweep.sweep_cases(["polar_fov"], n=1, targets=[target], cameras=["fx600"], conditions=[condition])[0]
        return sweep.sensor_bound(case)

    assert bound("wall", "ideal") == {"position": 0.0, "theta": 0.0, "views": 0, "within": True}
    wall, small = bound("wall", "noisy"), bound("small", "noisy")
    assert wall["views"] == 450 and wall["within"] and 3 * wall["position"] < 0.01
    assert not small["within"] and small["position"] > 0.01  # 10 cm at 1.5 m: beyond 1 cm in 15 s
    records = [
        {"law": "polar_fov", "bound": wall, "summary": {"time_to_tolerance": 3.0}},
        {"law": "polar_fov", "bound": small, "summary": {"time_to_tolerance": None}},
    ]
    summaries = [
        {
            **r["summary"],
            "frames": {},
            "false_convergence": False,
            "target_visible": True,
            "end_reason": "timeout",
            "behind_target": False,
            "final_distance": 0.0,
            "start_distance": 1.0,
        }
        for r in records
    ]
    st = sweep.cell_stats([{**r, "summary": s} for r, s in zip(records, summaries, strict=True)])
    assert (st.beyond_bound, st.successes_within_bound) == (1, 1)
