"""``wmr-hil sim --scenario FILE --json``: one JSON object on stdout; exit 2 with a message on bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from wmr_hil.cli import main

SCENARIO = """
[target]
points = [[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]]
[start]
x = -0.8
y = -0.4
theta = -0.2
[sim]
field_of_view = false
control_period = 0.01
duration = 2.0
"""
KEYS = {
    "law",
    "final_pose",
    "e_t_norm",
    "e_o",
    "time_to_tolerance",
    "target_visible",
    "min_points_visible",
    "steps",
    "duration",
}


def test_json_contract(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text(SCENARIO)
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_hil.cli", "sim", "--scenario", str(path), "--json"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1  # exactly one JSON object
    s = json.loads(lines[0])
    assert set(s) >= KEYS
    assert s["law"] == "fang2002"
    assert set(s["final_pose"]) == {"x", "y", "theta"}
    assert all(isinstance(s["final_pose"][k], float) for k in ("x", "y", "theta"))
    assert s["steps"] == 200 and s["duration"] == pytest.approx(2.0)
    assert s["target_visible"] is True and s["min_points_visible"] == 4
    assert s["time_to_tolerance"] is None or isinstance(s["time_to_tolerance"], float)
    assert 0.0 < s["e_t_norm"] < 0.9  # it moved towards the goal (|e_t| = 0.894 at the start)


@pytest.mark.parametrize(
    "text, message",
    [
        (SCENARIO + "colour = 'red'\n", "[sim] has unknown keys ['colour']"),
        (SCENARIO.replace("duration = 2.0", "duration = 'two'"), "[sim] duration must be float, got 'two'"),
        (
            "[target]\npoints = [[2.0, 0.0, 0.0], [2.0, 0.1, 0.1], [2.0, 0.2, 0.2]]\n",
            "[target] points: target points are collinear",
        ),
        ("[target\n", "is not valid TOML"),
    ],
    ids=["unknown-key", "wrong-type", "degenerate-target", "bad-toml"],
)
def test_bad_scenarios_exit_2(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["sim", "--scenario", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("wmr-hil sim: ")
    assert message in captured.err


def test_missing_file_exits_2(tmp_path, capsys):
    assert main(["sim", "--scenario", str(tmp_path / "nope.toml"), "--json"]) == 2
    assert "cannot read scenario" in capsys.readouterr().err
