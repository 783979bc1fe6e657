"""Bad input never crashes a process: every bad file or argument is exit 2 and one clear message.

Each case goes through the verb's own ``main`` (as ``wmr-hil VERB`` runs it), with the file or the
argument the issue found: a binary teach file gave a UnicodeDecodeError traceback, ``sim --starts
'nan,0,0'`` ran, ``demo --timeout -5`` started the stack, a collinear teach file was accepted, a bad
CAN spec was found after waiting for the router, an empty or text file was a 0-second recording.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from wmr_hil import cli
from wmr_hil.closed_loop.scenario import DEFAULT_POINTS
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import VelocityCommand
from wmr_hil.recording.mcap_writer import McapRecorder, read_attachments
from wmr_hil.teach import TeachFile, load_teach, save_teach

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
GARBAGE = bytes(range(256)) * 4  # not UTF-8 from byte 128 on, and no format anyone reads
UNUSED_ROUTER = 'mode = "client"\nconnect = ["tcp/127.0.0.1:9"]\n'  # nobody listens: a wait would show


def _exit_status(main, argv: list[str]) -> int:
    with pytest.raises(SystemExit) as stop:
        main(argv)
    return int(stop.value.code)


@pytest.fixture
def good_teach(tmp_path: Path) -> Path:
    img = project_target(np.array(DEFAULT_POINTS), Pose2D(0, 0, 0), CAMERA)
    path = tmp_path / "teach.json"
    save_teach(TeachFile(tuple(range(len(DEFAULT_POINTS))), img.uv, CAMERA, {"kind": "dots"}), path)
    return path


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (GARBAGE, "is not a text (UTF-8) file"),
        (b"", "is not JSON"),
        (b"[1, 2, 3]", "not a wmr-hil teach file (a JSON list"),
        (b'{"format": "wmr-hil-teach", "version": 1, "ids": [0, 1, 2]}', "key 'intrinsics' is missing"),
        (b"[" * 100_000, "is not JSON"),  # nesting deep enough to exhaust the recursion limit
    ],
    ids=["binary", "empty", "list", "missing-key", "deep"],
)
def test_a_bad_teach_file_is_exit_2_naming_it(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, content: bytes, message: str
) -> None:
    from wmr_hil.nodes.servo import main

    path = tmp_path / "teach.json"
    path.write_bytes(content)
    assert _exit_status(main, ["--teach", str(path)]) == 2
    assert message in caplog.text and str(path) in caplog.text
    assert "Traceback" not in caplog.text


def test_collinear_taught_points_are_refused_when_the_file_is_read(
    good_teach: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from wmr_hil.nodes.servo import main

    assert load_teach(good_teach).ids == (0, 1, 2, 3)  # a real target's teach file still loads
    u = np.linspace(100.0, 500.0, 4)
    path = tmp_path / "collinear.json"
    save_teach(TeachFile((0, 1, 2, 3), np.column_stack([u, 0.5 * u + 20.0]), CAMERA), path)
    with pytest.raises(ConfigError, match="collinear"):
        load_teach(path)
    assert _exit_status(main, ["--teach", str(path)]) == 2
    assert "collinear" in caplog.text and str(path) in caplog.text


@pytest.mark.parametrize("content", [GARBAGE, b"[servo\nteach_file = 3"], ids=["binary", "bad-toml"])
def test_a_bad_config_file_is_exit_2_naming_it(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, content: bytes
) -> None:
    from wmr_hil.nodes.servo import main

    path = tmp_path / "robot.toml"
    path.write_bytes(content)
    assert _exit_status(main, ["--config", str(path)]) == 2
    assert f"config {path}" in caplog.text


def test_a_bad_scenario_file_is_exit_2_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from wmr_hil.closed_loop.cli import main

    path = tmp_path / "scenario.toml"
    path.write_bytes(GARBAGE)
    assert main(["--scenario", str(path)]) == 2
    assert str(path) in capsys.readouterr().err


@pytest.mark.parametrize("starts", ["nan,0,0", "0,inf,0", "-1,0.3,0.3;0,0,-inf"])
def test_sim_refuses_a_start_that_is_not_finite(starts: str, capsys: pytest.CaptureFixture[str]) -> None:
    from wmr_hil.closed_loop.cli import main

    assert main([f"--starts={starts}"]) == 2
    assert "not finite" in capsys.readouterr().err


@pytest.mark.parametrize("timeout", ["-5", "0"])
def test_demo_refuses_a_timeout_that_is_not_positive(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, timeout: str
) -> None:
    from wmr_hil.nodes.demo import main

    run_dir = tmp_path / "run"
    assert _exit_status(main, ["--timeout", timeout, "--run-dir", str(run_dir)]) == 2
    assert "[demo] timeout" in caplog.text and "must be > 0" in caplog.text
    assert not run_dir.exists()  # refused before the run folder, before any child


def test_a_bogus_log_level_is_exit_2_naming_the_valid_ones(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("WMR_HIL_LOG", "bogus")
    assert cli.main(["sim", "--help"]) == 2
    err = capsys.readouterr().err
    assert "WMR_HIL_LOG='bogus'" in err and "DEBUG, INFO, WARNING, ERROR, CRITICAL" in err
    monkeypatch.setenv("WMR_HIL_LOG", "warning")  # any case of a valid level
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        with pytest.raises(SystemExit) as stop:
            cli.main(["sim", "--help"])
        assert stop.value.code == 0
    finally:
        root.handlers[:], root.level = handlers, level


@pytest.mark.parametrize("spec", ["foo", "socketcan:", "slcan:/dev/ttyUSB0@fast"])
def test_sim_base_refuses_a_bad_can_spec_before_waiting_for_the_router(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, spec: str
) -> None:
    from wmr_hil.nodes.sim_base import main

    config = tmp_path / "robot.toml"
    config.write_text(f"[zenoh]\n{UNUSED_ROUTER}")
    assert _exit_status(main, ["--config", str(config), "--can", spec]) == 2
    assert f"CAN bus {spec!r}" in caplog.text and "waiting for the Zenoh router" not in caplog.text


@pytest.mark.parametrize("spec", ["foo", "socketcan:"])
def test_base_refuses_a_bad_can_spec(tmp_path: Path, caplog: pytest.LogCaptureFixture, spec: str) -> None:
    from wmr_hil.nodes.base import main

    config = tmp_path / "robot.toml"
    config.write_text(f"[zenoh]\n{UNUSED_ROUTER}")
    assert _exit_status(main, ["--config", str(config), "--can", spec]) == 2
    assert f"CAN bus {spec!r}" in caplog.text and "waiting for the Zenoh router" not in caplog.text


# Recordings: a non-MCAP or empty file is refused; a file cut short keeps what was read before the cut.


@pytest.mark.parametrize(
    ("content", "message"), [(b"", "is empty"), (b"hello\n", "is not an MCAP file"), (GARBAGE, "is not an MCAP file")]
)
@pytest.mark.parametrize("check", [False, True], ids=["summary", "check"])
def test_replay_refuses_a_file_that_is_no_recording(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, content: bytes, message: str, check: bool
) -> None:
    from wmr_hil.nodes.replay import main

    path = tmp_path / "run.mcap"
    path.write_bytes(content)
    assert _exit_status(main, [str(path), *(["--check"] if check else [])]) == 2
    assert f"recording {path} {message}" in caplog.text


def _recording_with_attachments(path: Path, frames: int = 400) -> bytes:
    with McapRecorder(path, chunk_size=4096) as recorder:  # attachments first, as `wmr-hil record` writes them
        recorder.attach("config.toml", b'[robot]\nname = "cut1"\n', "application/toml")
        recorder.attach("teach.json", b"{}", "application/json")
        for k in range(frames):
            cmd = VelocityCommand(1_000_000_000 + k * 33_000_000, k, 0.1, 0.0, 1_000_000_000 + k * 33_000_000, k)
            recorder.write("wmr/cut1/servo/cmd_vel", cmd.encode(), cmd.stamp_ns)
            if k % 20 == 0:
                recorder.flush()
    return path.read_bytes()


@pytest.mark.parametrize("fraction", [0.6, 0.3, 0.95])
def test_a_recording_cut_short_keeps_its_attachments(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, fraction: float
) -> None:
    from wmr_hil.nodes.replay import main

    data = _recording_with_attachments(tmp_path / "full.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    assert set(read_attachments(cut)) == {"config.toml", "teach.json"}
    with caplog.at_level(logging.INFO, logger="wmr_hil.replay"):
        status = _exit_status(main, [str(cut), "--check"])
    assert "stores no config" not in caplog.text and "using the config stored in" in caplog.text
    assert status == 2  # this synthetic run's config has no target: refused as bad input, not a crash


def test_the_replay_camera_refuses_a_file_that_is_no_recording(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, good_teach: Path
) -> None:
    from wmr_hil.nodes.camera import main

    path = tmp_path / "run.mcap"
    path.write_text("not a recording\n")
    config = tmp_path / "robot.toml"
    config.write_text(f'[zenoh]\n{UNUSED_ROUTER}\n[grabber]\nteach_file = "{good_teach}"\n')
    assert _exit_status(main, ["--config", str(config), "--source", f"replay:{path}"]) == 2
    assert f"recording {path} is not an MCAP file" in caplog.text


@pytest.mark.parametrize("argv", [["--payloads", "1"], ["--payloads", "-5"], ["--repeat", "0"]])
def test_bench_faults_refuses_a_bad_count_before_starting_anything(argv: list[str], caplog) -> None:
    from wmr_hil.nodes.bench import main

    with caplog.at_level(logging.ERROR):
        assert _exit_status(main, ["faults", *argv]) == 2
    assert argv[0] in caplog.text and "Traceback" not in caplog.text
