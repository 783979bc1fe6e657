"""``wmr-hil sim --compare``: both laws on the same starts, one markdown row each."""

from __future__ import annotations

import pytest

from wmr_hil.closed_loop.cli import main
from wmr_hil.closed_loop.compare import compare_laws, markdown_table, realistic, with_law
from wmr_hil.closed_loop.scenario import load_scenario
from wmr_hil.kinematics.unicycle import Pose2D


def test_table_has_a_row_per_start_and_law() -> None:
    sc = realistic(load_scenario(None), duration=3.0)
    rows = compare_laws(sc, [Pose2D(-0.5, 0.0, 0.0), Pose2D(-1.0, 0.3, 0.1)])
    assert [r.law for r in rows] == ["fang2002", "polar_fov"] * 2
    table = markdown_table(rows).splitlines()
    assert len(table) == 2 + 4
    assert table[0].startswith("| target | start (x, y, theta) | law | time to 1 cm")
    assert all(line.count("|") == 10 for line in table)
    assert all(r.result.scenario.sim.pixel_noise == 0.5 for r in rows)


def test_polar_fov_keeps_the_target_where_fang2002_loses_it() -> None:
    sc = realistic(load_scenario(None), duration=15.0, actuator=False)
    fang, polar = compare_laws(sc, [Pose2D(-1.0, 0.3, 0.1)])
    assert not fang.summary["target_visible"]
    assert polar.summary["target_visible"]
    assert polar.summary["time_to_tolerance"] is not None and fang.summary["time_to_tolerance"] is None


def test_cli_prints_the_table_and_plots(tmp_path, capsys) -> None:
    png = tmp_path / "compare.png"
    assert main(["--compare", "--starts=-0.5,0,0", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "| fang2002 |" in out and "| polar_fov |" in out
    assert png.stat().st_size > 0


def test_cli_runs_both_targets_ideal(capsys) -> None:
    assert main(["--compare", "--ideal", "--target", "both", "--starts=-0.5,0,0"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if "polar_fov" in line]
    assert [line.split("|")[1].strip() for line in lines] == ["scenario", "grid16"]
    assert "| 0 px" not in lines[0]


def test_grid16_target_replaces_the_points() -> None:
    sc = with_law(realistic(load_scenario(None)), "polar_fov", "grid16")
    assert sc.target_points.shape == (16, 3)
    assert sc.servo.law_params["theta_noise"] == 0.013


def test_unknown_target_is_a_config_error(capsys) -> None:
    assert main(["--compare", "--target", "nope", "--starts=-0.5,0,0"]) == 2


def test_realistic_has_the_robots_actuator_and_the_law_is_told() -> None:
    sc = with_law(realistic(load_scenario(None)), "polar_fov")
    assert (sc.sim.a_max, sc.sim.alpha_max, sc.sim.motor_tau, sc.sim.latency_periods) == (1.0, 4.0, 0.05, 1)
    p = sc.servo.law_params
    assert (p["a_limit"], p["alpha_limit"]) == (1.0, 4.0)
    assert p["actuator_lag"] == pytest.approx(1.0 / 30.0 + 0.05)
    assert not realistic(load_scenario(None), actuator=False).sim.actuated


def test_cli_without_the_actuator_reaches_tolerance_where_fang2002_does_not(capsys) -> None:
    # The robustness case from one side start: 0.5 px, 5 % focal error, 30 Hz, saturation.
    assert main(["--compare", "--no-actuator", "--starts=-1,0.3,0.1"]) == 0
    rows = {line.split("|")[3].strip(): line for line in capsys.readouterr().out.splitlines() if "| scenario |" in line}
    assert "not within" in rows["fang2002"].split("|")[4]
    assert rows["polar_fov"].split("|")[4].strip().endswith(" s")  # a time to 1 cm / 0.5 deg
