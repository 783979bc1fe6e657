"""The monitor fed known messages, and the summary and plot of what it saw (no processes, no Zenoh)."""

from __future__ import annotations

import io
import json
import math
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.health_report import COUNTERS
from wmr_hil.launch.monitor import Monitor, ProgressLine
from wmr_hil.launch.summary import (
    CONVERGED,
    TIMEOUT,
    RunFolder,
    frame_to_can_ns,
    health_lines,
    summarize,
    write_plot,
    write_summary,
)
from wmr_hil.messages import Health, HealthLevel, ServoModeCode, ServoState, TruePose, VelocityCommand
from wmr_hil.nodes.demo import demo_scenario_dict

T0 = 1_700_000_000_000_000_000  # ns, any realistic CLOCK_REALTIME stamp


def _state(mode: ServoModeCode) -> bytes:
    zeros = [0.0] * 10
    return ServoState(T0, 1, T0, int(mode), 0, False, 4, 0, *zeros).encode()


def _monitor(poses: int = 50) -> Monitor:
    """A straight drive from (-0.5, 0, 0) to the goal at 10 Hz, one command per pose 2 ms after its frame."""
    monitor = Monitor()
    for k in range(poses):
        x = -0.5 * (1 - k / (poses - 1))
        monitor.on_cmd(VelocityCommand(T0 + k * 100_000_000 + 2_000_000, k, 0.1, 0.0, T0 + k * 100_000_000, k).encode())
        monitor.on_pose(TruePose(T0 + k * 100_000_000, k, x, 0.0, 0.0).encode())
    monitor.on_state(_state(ServoModeCode.CONVERGED))
    return monitor


def test_the_monitor_keeps_the_path_the_commands_and_the_convergence() -> None:
    monitor = _monitor()
    assert monitor.rows[0].t == 0.0 and monitor.rows[-1].t == pytest.approx(4.9)
    assert monitor.rows[-1].x == pytest.approx(0.0) and monitor.rows[-1].v == 0.1  # the command in force
    assert monitor.counts == {"cmd_vel": 50, "true_pose": 50, "servo_state": 1}
    assert monitor.cmd_latency_ns == [2_000_000] * 50
    assert monitor.settled(0.0, time.monotonic()) and not monitor.settled(60.0, time.monotonic())
    e_t, e_o, t = monitor.errors_now()
    assert e_t == pytest.approx(0.0, abs=1e-12) and e_o == 0.0 and t == pytest.approx(4.9)


def test_a_bad_payload_is_counted_by_the_monitor_not_raised() -> None:
    monitor = Monitor()
    sample = SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: b"\x00\x01"))  # a zenoh.Sample's shape
    monitor._callback("cmd_vel", monitor.on_cmd)(sample)
    assert sum(monitor.errors.values()) == 1 and next(iter(monitor.errors)).startswith("cmd_vel: ")


def test_summary_has_the_sim_keys_and_the_run_figures(tmp_path: Path) -> None:
    scenario = scenario_from_dict(demo_scenario_dict())
    folder = RunFolder(tmp_path)
    # frame_stamp,arrival,sent: two rows, a header and a line cut short when the driver stopped
    folder.frame_to_can.write_text("frame,arrival,sent\n100,150,1100\n200,260,3200\n300,3\n")
    summary = summarize(scenario, _monitor(), CONVERGED, 7.5, folder)
    assert summary["converged"] and summary["outcome"] == CONVERGED and summary["wall_time"] == 7.5
    assert summary["law"] == "fang2002" and summary["steps"] == 50
    assert summary["duration"] == pytest.approx(4.9) and summary["e_t_norm"] == pytest.approx(0.0, abs=1e-12)
    assert summary["rates_hz"]["true_pose"] == pytest.approx(50 / 4.9)
    assert summary["frame_to_command_latency"] == {"p50_ms": 2.0, "p99_ms": 2.0, "n": 50}
    assert summary["frame_to_can_latency"]["n"] == 2 and summary["frame_to_can_latency"]["p50_ms"] == 2e-3
    assert summary["target_visible"] and summary["min_points_visible"] == 4
    assert "recording" not in summary and summary["run_dir"] == str(tmp_path)
    write_summary(folder, summary)
    assert json.loads(folder.summary.read_text()) == summary


def _health(process: str, level: HealthLevel, *counters: int, rate: float = 30.0, version: int = 2) -> bytes:
    """A synthetic Health payload of ``process`` (received, sent, rejected, dropped, rejected_sender,
    silent, frozen); ``version=1``: as an older recording holds it (no version 2 counters)."""
    msg = Health(T0, 1, int(level), process.encode(), *counters[:4], rate, *counters[4:])
    payload = msg.encode()
    if version == 1:  # the header's version byte, and the body without the three counters version 2 added
        payload = payload[:1] + bytes([1]) + payload[2 : 2 + Health.BODY_V1.size]
    return payload


def test_the_summary_shows_every_health_counter_per_process_and_the_faults(tmp_path: Path) -> None:
    """Issue 17: the counters of the loud failures where a user sees them, from synthetic Health messages."""
    monitor = _monitor()
    monitor.on_health(_health("camera", HealthLevel.ERROR, 0, 350, 0, 2, 0, 1, 0))  # unplugged once, 2 frames lost
    monitor.on_health(_health("servo", HealthLevel.WARN, 350, 340, 0, 3, 0, 1, 0, rate=0.0))  # tracks missing once
    monitor.on_health(_health("base", HealthLevel.OK, 500, 1000, 4, 1, 7, 2, 1, rate=50.0))  # refused, silent, frozen
    monitor.on_health(_health("router", HealthLevel.OK, 0, 0, 0, 0, version=1, rate=0.0))  # an older process
    summary = summarize(scenario_from_dict(demo_scenario_dict()), monitor, CONVERGED, 7.5, RunFolder(tmp_path))
    assert summary["health"]["base"] == {
        "level": "OK",
        "received": 500,
        "sent": 1000,
        "rejected": 4,
        "dropped": 1,
        "rejected_sender": 7,
        "silent": 2,
        "frozen": 1,
        "rate_hz": 50.0,
    }
    assert summary["health"]["router"]["silent"] == 0 and summary["health"]["camera"]["level"] == "ERROR"
    assert summary["faults"] == {
        "base": {"rejected": 4, "dropped": 1, "rejected_sender": 7, "silent": 2, "frozen": 1},
        "camera": {"dropped": 2, "silent": 1},
        "servo": {"dropped": 3, "silent": 1},
    }  # received and sent are traffic, no fault; the router has none
    lines = health_lines(summary)
    assert lines[0].split() == ["process", "level", *COUNTERS]
    rows = {line.split()[0]: line.split() for line in lines[1:]}
    assert list(rows) == ["base", "camera", "router", "servo"]
    assert rows["camera"] == ["camera", "ERROR!", "0", "350", "0", "2!", "0", "1!", "0"]
    assert rows["router"] == ["router", "OK", "0", "0", "0", "0", "0", "0", "0"]  # nothing marked
    for name in COUNTERS:  # each number ends under its header's last letter, marked or not
        end = lines[0].index(name) + len(name) - 1
        assert all(line[end].isdigit() and line[end + 1 : end + 2] in ("", " ", "!") for line in lines[1:]), name
    colored = health_lines(summary, color=True)
    assert "\x1b[1;31m1!\x1b[0m" in colored[2] and "\x1b" not in colored[3]  # the router's line: nothing marked
    write_summary(RunFolder(tmp_path), summary)
    assert json.loads(RunFolder(tmp_path).summary.read_text())["faults"] == summary["faults"]


def test_no_pose_is_a_summary_saying_so(tmp_path: Path) -> None:
    summary = summarize(scenario_from_dict(demo_scenario_dict()), Monitor(), TIMEOUT, 1.0, RunFolder(tmp_path))
    assert summary == {"outcome": TIMEOUT, "converged": False, "error": "no pose was ever received"}
    assert frame_to_can_ns(tmp_path / "none.csv") == []


def test_the_plot_is_written_with_matplotlib(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    path = tmp_path / "plot.png"
    assert write_plot(_monitor().trace(), scenario_from_dict(demo_scenario_dict()), path)
    assert path.stat().st_size > 10_000


def test_without_matplotlib_there_is_no_plot_and_one_line_says_why(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` raises ImportError
    path = tmp_path / "plot.png"
    assert not write_plot(_monitor().trace(), scenario_from_dict(demo_scenario_dict()), path)
    assert not path.exists()
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "pip install 'wmr-hil[plot]'" in lines[0] and "plot.png" in lines[0]


def test_the_progress_line_off_a_terminal_is_a_line_every_period() -> None:
    out = io.StringIO()
    progress = ProgressLine(out)
    monitor = _monitor()
    for now in (10.0, 10.5, 12.0):  # the second is within the 2 s period: not drawn
        progress.update(monitor, now)
    progress.end()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and lines[0] == lines[1]
    assert lines[0].startswith("t=  4.90 s") and "mode converged" in lines[0]
    assert f"cmd {50 / 4.9:6.1f}/s" in lines[0] and not math.isnan(monitor.errors_now().e_t)
