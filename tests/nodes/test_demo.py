"""The whole stack as separate processes: it converges, and a killed servo stops the wheels."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import can
import pytest
from wmr_hil.drivers.can_protocol import BaseProtocol

from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.kinematics.drive import DriveKind
from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict

pytestmark = pytest.mark.slow


def _short_scenario() -> dict:
    """The paper's law from straight behind, 0.6 m: converges in a few seconds."""
    data = demo_scenario_dict()
    data["start"] = {"x": -0.6, "y": 0.0, "theta": 0.0}
    data["controller"] = {"law": "fang2002"}
    return data


@pytest.mark.parametrize("which", ["built-in", "paper's law from 0.6 m"])
def test_demo_processes_converge(tmp_path, which: str) -> None:
    from wmr_hil.config import dump_toml

    scenario_args: list[str] = []
    if which != "built-in":
        scenario = tmp_path / "short.toml"
        scenario.write_text(dump_toml(_short_scenario()))
        scenario_args = ["--scenario", str(scenario)]
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "wmr_hil.cli",
            "demo",
            *scenario_args,
            "--run-dir",
            str(run_dir),
            "--timeout",
            "40",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["converged"] and summary["outcome"] == "converged"
    assert summary["e_t_norm"] < 0.02 and abs(summary["e_o"]) < 0.02
    assert summary["target_visible"]
    for key in (
        "law",
        "final_pose",
        "e_t_norm",
        "e_o",
        "time_to_tolerance",
        "target_visible",
        "min_points_visible",
        "steps",
        "duration",
        "rates_hz",
        "frame_to_can_latency",
    ):
        assert key in summary
    assert summary["frame_to_can_latency"]["n"] > 10
    assert (run_dir / "plot.png").stat().st_size > 10_000
    assert {p.name for p in (run_dir / "logs").iterdir()} == {
        "router.log",
        "sim-base.log",
        "base.log",
        "camera.log",
        "servo.log",
    }
    json.loads((run_dir / "summary.json").read_text())


def test_sigkill_of_the_servo_zeroes_the_wheels_within_cmd_timeout(tmp_path) -> None:
    data = demo_scenario_dict()
    demo = Demo(scenario_from_dict(data), data, tmp_path, DemoSettings())
    config = demo.prepare()
    protocol = BaseProtocol(DriveKind.SYNCHRO)
    observer = None
    try:
        demo.start(config)
        deadline = time.monotonic() + 30
        while observer is None:
            try:
                observer = can.Bus(interface="zenoh", channel="can0", robot=demo.robot, zenoh_connect=[demo.endpoint])
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        # Wait until the servo drives the base.
        moving = False
        while not moving:
            assert time.monotonic() < deadline, "the base never received a non-zero command"
            msg = observer.recv(1.0)
            if msg is not None and msg.arbitration_id == protocol.command_id:
                moving = abs(protocol.decode_command(msg).a) > 1e-3
        servo = demo.child("servo").proc
        servo.send_signal(signal.SIGKILL)
        servo.wait(5)
        frames = []  # (receive time, drive speed) of command frames after the kill
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            msg = observer.recv(0.1)
            if msg is not None and msg.arbitration_id == protocol.command_id:
                cmd = protocol.decode_command(msg)
                frames.append((msg.timestamp, cmd.a, cmd.b))
    finally:
        if observer is not None:
            observer.shutdown()
        demo.stop_children()
    assert frames, "the driver stopped sending after the servo died: the base must keep hearing a live host"
    last_moving = max((t for t, a, b in frames if abs(a) > 1e-9 or abs(b) > 1e-9), default=None)
    zero_after = [t for t, a, b in frames if a == 0.0 and b == 0.0 and (last_moving is None or t > last_moving)]
    assert zero_after, "no zero wheel command after the servo was killed"
    # The frames keep coming at the driver's rate, all zero: the wheels stay stopped.
    assert all(a == 0.0 and b == 0.0 for t, a, b in frames if t > zero_after[0])
    base_log = (tmp_path / "logs" / "base.log").read_text()
    assert "no valid command for 0.100 s: wheels to zero" in base_log


def test_a_bad_demo_table_exits_2_with_one_log_line(tmp_path, caplog: pytest.LogCaptureFixture) -> None:
    from wmr_hil.config import dump_toml
    from wmr_hil.nodes.demo import main

    data = demo_scenario_dict()
    data["demo"] = {"layout": "sideways"}
    scenario = tmp_path / "bad.toml"
    scenario.write_text(dump_toml(data))
    with pytest.raises(SystemExit) as exit_:
        main(["--scenario", str(scenario), "--run-dir", str(tmp_path / "run")])
    assert exit_.value.code == 2
    assert [r.getMessage() for r in caplog.records] == [
        "[demo] layout must be one of processes, composed, got 'sideways'"
    ]
    assert not (tmp_path / "run").exists()  # refused before anything was written or started
