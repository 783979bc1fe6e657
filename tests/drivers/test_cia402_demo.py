"""The whole stack on simulated CiA 402 drives, every part its own process: it converges, and a host
killed or frozen leaves the drives to their heartbeat consumers, which stop the wheels."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time

import can
import pytest

from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.config import dump_toml
from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict

pytestmark = pytest.mark.slow

HOST_HEARTBEAT = 0x77F  # 0x700 + [base.cia402] host_node_id 127
EMCY_HEARTBEAT = 0x8130


def _cia402_scenario() -> dict:
    """The paper's law from straight behind, 0.6 m, on a differential base of two CiA 402 drives."""
    data = demo_scenario_dict()
    data["start"] = {"x": -0.6, "y": 0.0, "theta": 0.0}
    data["controller"] = {"law": "fang2002"}
    data["base"] = {"protocol": "cia402", "kinematics": "differential"}
    data["sim_base"] = {"kinematics": "differential"}
    return data


@pytest.mark.parametrize("which", ["--protocol cia402 (synchro)", "differential, the paper's law from 0.6 m"])
def test_demo_converges_on_cia402_drives(tmp_path, which: str) -> None:
    args = ["--protocol", "cia402"]
    if which.startswith("differential"):
        scenario = tmp_path / "cia402.toml"
        scenario.write_text(dump_toml(_cia402_scenario()))
        args = ["--scenario", str(scenario)]
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_hil.cli", "demo", *args, "--run-dir", str(run_dir), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["converged"] and summary["e_t_norm"] < 0.02 and abs(summary["e_o"]) < 0.02
    sim_log = (run_dir / "logs" / "sim-base.log").read_text()
    assert "cia402 protocol" in sim_log and "consumer_timeouts=0" in sim_log
    base_log = (run_dir / "logs" / "base.log").read_text()
    assert "operation enabled" in base_log and "stopping every wheel" not in base_log


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["SIGKILL", "SIGSTOP"])
def test_a_dead_or_frozen_host_and_the_drives_quick_stop(tmp_path, sig: signal.Signals) -> None:
    data = _cia402_scenario()
    demo = Demo(scenario_from_dict(data), data, tmp_path, DemoSettings())
    config = demo.prepare()
    observer = None
    base = None
    try:
        demo.start(config)
        # Liveness bounds only (the stack's start-up on a loaded 2-core host took over 30 s once); the
        # guarantee checked is what the drives did, in their simulated time.
        deadline = time.monotonic() + 120
        while observer is None:
            try:
                observer = can.Bus(interface="zenoh", channel="can0", robot=demo.robot, zenoh_connect=[demo.endpoint])
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        moving = False
        last_heartbeat = None
        while not moving:  # an RPDO1 to drive 1 with a non-zero target velocity
            assert time.monotonic() < deadline, "the drives never received a non-zero command"
            msg = observer.recv(1.0)
            if msg is not None and msg.arbitration_id == HOST_HEARTBEAT:
                last_heartbeat = msg.timestamp
            if msg is not None and msg.arbitration_id == 0x201:
                moving = struct.unpack("<Hi", msg.data)[1] != 0
        base = demo.child("base").proc
        base.send_signal(sig)
        emcy: dict[int, float] = {}
        end = time.monotonic() + 10.0  # the loop ends at both EMCYs; 200 ms of consumer time in a quiet run
        while time.monotonic() < end and len(emcy) < 2:
            msg = observer.recv(0.1)
            if msg is None:
                continue
            if msg.arbitration_id == HOST_HEARTBEAT and not emcy:
                last_heartbeat = msg.timestamp
            if msg.arbitration_id in (0x81, 0x82) and struct.unpack_from("<H", msg.data)[0] == EMCY_HEARTBEAT:
                emcy.setdefault(msg.arbitration_id - 0x80, msg.timestamp)
    finally:
        if observer is not None:
            observer.shutdown()
        if base is not None and sig is signal.SIGSTOP:
            base.send_signal(signal.SIGCONT)
        demo.stop_children()
    assert set(emcy) == {1, 2}, "a drive's heartbeat consumer did not run out"
    assert last_heartbeat is not None
    # What the wire showed, for the record (the guarantee is the simulated time, tested in test_cia402.py)
    after_ms = [round(1e3 * (t - last_heartbeat)) for t in emcy.values()]
    print(f"{sig.name}: EMCY 0x8130 {after_ms} ms after the last host heartbeat")
    sim_log = (tmp_path / "logs" / "sim-base.log").read_text()
    assert "operation enabled -> quick stop active" in sim_log
