"""``wmr-hil robot``: camera, servo and motor driver in one process drive the simulated robot to the
goal; a camera that hangs stops the wheels, one that fails stops the process. Who else may command it
(teleop while its servo is idle, nobody without a role) is tests/nodes/test_teleop_wheels.py's composed test."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from wmr_hil.drivers.can_protocol import BaseProtocol
from wmr_hil.sim_backends.sim_camera import SimCamera, SimSettings

from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.config import dump_toml
from wmr_hil.errors import EndOfStreamError
from wmr_hil.kinematics.drive import DriveKind
from wmr_hil.nodes import robot
from wmr_hil.nodes.demo import demo_scenario_dict, process_config, write_teach_from_scenario
from wmr_hil.transport import ROBOT_PEER_LISTEN


def _short_scenario() -> dict:
    data = demo_scenario_dict()
    data["start"] = {"x": -0.6, "y": 0.0, "theta": 0.0}
    return data


@pytest.mark.slow
def test_composed_demo_converges_with_the_three_parts_health(tmp_path: Path) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(dump_toml(_short_scenario()))
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [
            *(sys.executable, "-m", "wmr_hil.cli", "demo", "--layout", "composed", "--scenario", str(scenario)),
            *("--run-dir", str(run_dir), "--timeout", "40", "--json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["converged"] and summary["e_t_norm"] < 0.02
    assert summary["frame_to_can_latency"]["n"] > 10
    assert {"camera", "servo", "base"} <= set(summary["health"])
    servo = summary["health"]["servo"]
    assert servo["sent"] > 10 and servo["received"] >= servo["sent"]
    assert {p.name for p in (run_dir / "logs").iterdir()} == {"router.log", "sim-base.log", "robot.log"}


class _FaultyCamera(SimCamera):
    """The simulated camera, told by the test to hang in its grab, then to fail or end."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.hang = threading.Event()
        self.release = threading.Event()
        self.then: BaseException = EndOfStreamError("test: end of the stream")

    def _grab(self):  # type: ignore[no-untyped-def]
        if self.hang.is_set():
            self.release.wait(30)
            raise self.then
        return super()._grab()


def _parts(tmp_path: Path, bus_channel: str) -> robot.RobotParts:
    """The demo's config for one process on a python-can virtual bus, no router, no simulated base."""
    data = _short_scenario()
    data["grabber"] = {"fps": 100.0}
    scenario = scenario_from_dict(data)
    write_teach_from_scenario(scenario, tmp_path / "teach.json")
    doc = process_config(data, scenario, tmp_path, "robot-test", "tcp/127.0.0.1:1")
    doc["zenoh"] = {"mode": "peer", "listen": list(ROBOT_PEER_LISTEN)}
    doc["base"]["can"] = f"virtual:{bus_channel}"
    args = argparse.Namespace(**dict.fromkeys(robot.camera.GRABBER_KEYS), servo_teach=None, can=None)
    parts = robot.build_parts(doc, args)
    faulty = _FaultyCamera.from_settings(parts.grabber, SimSettings(), robot.camera.scene_from_config(doc))
    return dataclasses.replace(parts, camera=faulty)


def _wheel_commands(bus: can.BusABC, seconds: float) -> list[tuple[float, float, float]]:
    protocol = BaseProtocol(DriveKind.SYNCHRO)
    frames = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id == protocol.command_id:
            cmd = protocol.decode_command(msg)
            frames.append((time.monotonic(), cmd.a, cmd.b))
    return frames


@pytest.mark.parametrize("then", ["ends", "fails"])
def test_a_hung_camera_stops_the_wheels_and_a_failed_one_the_process(tmp_path: Path, then: str) -> None:
    parts = _parts(tmp_path, f"robot-{then}")
    camera: _FaultyCamera = parts.camera  # type: ignore[assignment]
    if then == "fails":
        camera.then = RuntimeError("test: the camera's driver crashed")
    observer = can.Bus(interface="virtual", channel=f"robot-{then}")
    seen: dict[str, list[tuple[float, float, float]]] = {}

    def script() -> None:
        seen["driving"] = _wheel_commands(observer, 1.0)
        camera.hang.set()
        seen["hung"] = _wheel_commands(observer, 0.6)
        camera.release.set()
        seen["after"] = _wheel_commands(observer, 0.5)

    thread = threading.Thread(target=script, daemon=True)
    thread.start()
    with contextlib.ExitStack() as stack:
        rc = robot.serve(parts, stack)
    thread.join(10)
    observer.shutdown()
    assert rc == (0 if then == "ends" else 1)
    assert any(abs(a) > 1e-3 for _, a, _ in seen["driving"]), "the servo never drove the base"
    hung = seen["hung"]
    assert hung and hung[-1][1:] == (0.0, 0.0), "the wheels still turn with the camera hung"
    # the driver's watchdog, not the camera's silence, stopped them: frames kept coming, zero
    assert sum(1 for _, a, b in hung if a == 0.0 and b == 0.0) >= 5
    assert seen["after"][-1][1:] == (0.0, 0.0)


def test_a_replayed_recording_lost_mid_play_stops_the_frame_thread_with_one_line(monkeypatch, caplog) -> None:
    """SourceLostError (a recording cut short or its medium gone) ends the composed robot's frame thread
    with its one line, no traceback, and the process stopping (exit 1 from ``frame_thread.error``)."""
    from wmr_hil.drivers.camera import SourceLostError

    def lost(*_args, **_kwargs) -> None:
        raise SourceLostError("run.mcap: cut short after frame 41")

    monkeypatch.setattr(robot.camera, "run", lost)
    node = type("N", (), {"stopping": threading.Event()})()
    process = type("P", (), {"camera": None, "last_step": time.monotonic()})()
    frames = robot.FrameThread(node, process, type("S", (), {"take": None})())  # type: ignore[arg-type]
    with caplog.at_level("ERROR", logger="wmr_hil.robot"):
        frames.thread.start()
        frames.thread.join(5)
    assert isinstance(frames.error, SourceLostError) and node.stopping.is_set()
    assert "cut short after frame 41" in caplog.text and "Traceback" not in caplog.text
    assert all(r.exc_info is None for r in caplog.records)
