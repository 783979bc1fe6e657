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
