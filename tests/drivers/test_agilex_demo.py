"""The whole stack on the AgileX protocol: ``wmr-hil demo --protocol agilex`` converges as the DBC
protocol's demo does (the driver and the simulated base each its process, the frames on Zenoh's CAN)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from wmr_hil.config import dump_toml
from wmr_hil.nodes.demo import demo_scenario_dict

pytestmark = pytest.mark.slow


def test_demo_converges_on_the_agilex_protocol(tmp_path) -> None:
    data = demo_scenario_dict()
    data["start"] = {"x": -0.6, "y": 0.0, "theta": 0.0}  # the short run of tests/nodes/test_demo.py
    scenario = tmp_path / "short.toml"
    scenario.write_text(dump_toml(data))
    run_dir = tmp_path / "run"
    argv = ["demo", "--protocol", "agilex", "--scenario", str(scenario), "--run-dir", str(run_dir)]
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_hil.cli", *argv, "--timeout", "40", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["converged"] and summary["e_t_norm"] < 0.02 and abs(summary["e_o"]) < 0.02
    assert 'protocol = "agilex"' in (run_dir / "config.toml").read_text()
    base_log = (run_dir / "logs" / "base.log").read_text()
    assert "AgileX base in CAN command mode" in base_log and "(agilex protocol)" in base_log
    assert "(agilex protocol)" in (run_dir / "logs" / "sim-base.log").read_text()
