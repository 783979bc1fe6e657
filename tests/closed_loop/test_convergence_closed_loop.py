"""The servo says "converged" on polar_fov's fused estimate when it truly is there (issue 16, item 5),
through the sweep's own path (a case's scenario dict, ``scenario_from_dict``, ``run_closed_loop``)."""

from __future__ import annotations

import copy

from wmr_hil.closed_loop import sweep
from wmr_hil.closed_loop.compare import GRID16_POINTS
from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.closed_loop.simulate import run_closed_loop, summary


def test_a_noisy_run_ends_converged_on_the_laws_estimate_with_the_true_error_inside() -> None:
    # The sweep's noisy case (5 % focal error, 30 Hz, odometry) of a tune-seed start, with the 16-dot
    # grid and 0.2 px. With polar_fov as it was when this test was added, the law's fused estimate was
    # inside by twice its inflated standard deviation at 9.3 s ("goal reached (law's estimate ...)"),
    # before the views' own test could tell; which of the servo's tests fires first depends on the law,
    # that the servo says converged here, with the truth inside, does not.
    sc = copy.deepcopy(sweep.case_by_id("tune/polar_fov/wall/fx600/noisy/0").scenario)
    sc["sim"]["pixel_noise"] = 0.2
    sc["target"]["points"] = [list(p) for p in GRID16_POINTS]
    sc["controller"].update({"theta_noise": 0.013, "s_noise": 0.003})  # the grid's per-view noise (compare)
    s = summary(run_closed_loop(scenario_from_dict(sc)))
    assert s["end_reason"] == "converged" and not s["false_convergence"]
    assert s["final_reason"].startswith("goal reached")
    assert s["true_error"]["within_tolerance"]
    assert s["duration"] < sc["sim"]["duration"]  # it stopped there, before the run's end


def test_the_sweeps_noisy_wall_does_not_say_converged_off_the_goal() -> None:
    # The default wall at 0.5 px: the fused estimate is not precise enough within 15 s; whatever the run
    # ends with, it is not a convergence the truth contradicts.
    for k in range(2):
        s = summary(
            run_closed_loop(scenario_from_dict(sweep.case_by_id(f"tune/polar_fov/wall/fx600/noisy/{k}").scenario))
        )
        assert not s["false_convergence"]
        assert s["end_reason"] != "converged" or s["true_error"]["within_tolerance"]
