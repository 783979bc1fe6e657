"""The whole stack with issue 20's realistic mount (examples/demo_mounted.toml): the camera process
identifies and tracks the dots through the mount's level camera, and the robot converges."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import pytest

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("layout", ["processes", "composed"])
def test_the_mounted_demo_converges(tmp_path, layout: str) -> None:
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_hil.cli", "demo", "--scenario", "mounted", "--layout", layout,
         "--run-dir", str(run_dir), "--timeout", "40", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["converged"] and summary["outcome"] == "converged"
    assert summary["e_t_norm"] < 0.02 and abs(summary["e_o"]) < 0.02
    assert summary["target_visible"] and summary["min_points_visible"] == 4
    # the processes were told the mount: [mount] for the camera and the servo, the sim camera's own
    config = tomllib.loads((run_dir / "config.toml").read_text())
    mount = {"forward": 0.25, "left": 0.0, "up": 0.5, "yaw": 1.0, "pitch": 15.0, "roll": 1.0}
    assert config["mount"] == pytest.approx(mount)
    assert config["grabber"]["sim"]["mount"] == pytest.approx(list(mount.values()))


def test_a_mounted_run_replays_exactly(tmp_path) -> None:
    """The paper's law from straight behind on the mount, recorded; ``replay --check`` rebuilds the
    camera's pipeline and the servo from the stored config ([mount] in both): the same tracks, ids and
    commands. (polar_fov's commands do not replay exactly, with the centred camera too.)"""
    from wmr_hil.config import dump_toml
    from wmr_hil.nodes.demo import demo_scenario_dict

    data = demo_scenario_dict()
    data["mount"] = {"forward": 0.25, "up": 0.5, "yaw": 1.0, "pitch": 15.0, "roll": 1.0}
    scenario = tmp_path / "mounted_fang2002.toml"
    scenario.write_text(dump_toml(data))
    run_dir = tmp_path / "run"
    demo = [sys.executable, "-m", "wmr_hil.cli", "demo", "--scenario", str(scenario), "--record",
            "--run-dir", str(run_dir), "--timeout", "40", "--json"]  # fmt: skip
    proc = subprocess.run(demo, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout)["converged"]
    replay = [sys.executable, "-m", "wmr_hil.cli", "replay", str(run_dir / "run.mcap"), "--check", "--json"]
    proc = subprocess.run(replay, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    check = json.loads(proc.stdout)
    assert check["passed"] and check["id_mismatches"] == 0 and check["px_max"] == 0.0
    assert check["frames_compared"] > 100 and check["commands_compared"] > 100
