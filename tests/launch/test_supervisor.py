"""The supervisor: a child's exit is noticed with its log, children stop on SIGTERM, signals set the stop event."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

from wmr_hil.config import dump_toml
from wmr_hil.launch.supervisor import Supervisor, stop_on_signals


def test_a_child_that_exits_is_noticed_and_its_output_is_in_its_log(tmp_path: Path) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(dump_toml({"robot": {"nme": "x"}}))
    supervisor = Supervisor(tmp_path)
    child = supervisor.spawn("router", ["--config", str(config)])
    assert supervisor.child("router") is child
    assert child.proc.wait(60) == 2 and supervisor.dead() is child
    assert "[robot] has unknown keys ['nme']" in (tmp_path / "router.log").read_text()


def test_stop_all_stops_a_running_child_with_sigterm(tmp_path: Path) -> None:
    config = tmp_path / "router.toml"
    config.write_text(dump_toml({"robot": {"name": "sup1"}, "zenoh": {"listen": ["tcp/127.0.0.1:0"]}}))
    supervisor = Supervisor(tmp_path)
    child = supervisor.spawn("router", ["--config", str(config)])
    deadline = time.monotonic() + 60.0  # a loaded machine takes seconds to start Python and Zenoh
    while "router listening" not in child.log_path.read_text():
        assert supervisor.dead() is None and time.monotonic() < deadline, child.log_path.read_text()
        time.sleep(0.05)
    supervisor.stop_all()
    assert supervisor.children[0].proc.returncode == 0  # stopped cleanly, not killed
    assert supervisor.stop_one(supervisor.children[0], 1.0)  # already stopped: nothing to do


def test_signals_set_the_stop_event_inside_the_block_only() -> None:
    before = signal.getsignal(signal.SIGTERM)
    stop = threading.Event()
    with stop_on_signals(stop):
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(5.0)
    assert signal.getsignal(signal.SIGTERM) is before
