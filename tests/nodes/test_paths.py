"""Paths go where the processes go: a teach file given on the command line reaches the recording,
and replay --check names the flag when the recording has none (issue 21)."""

from __future__ import annotations

from pathlib import Path

import pytest

from wmr_hil.nodes.record import attach_run_files
from wmr_hil.nodes.replay import main as replay
from wmr_hil.recording.mcap_writer import McapRecorder, read_attachments


def _recording(tmp_path: Path, teach: str | None) -> Path:
    config = tmp_path / "robot.toml"
    config.write_text('[servo]\nteach_file = "/nonexistent/teach.json"\n')
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as recorder:
        attach_run_files(recorder, str(config), {"servo": {"teach_file": "/nonexistent/teach.json"}}, teach)
    return path


def test_record_stores_the_teach_file_given_on_its_command_line(tmp_path: Path) -> None:
    teach = tmp_path / "teach.json"
    teach.write_text('{"format": "wmr-hil-teach"}')
    stored = read_attachments(_recording(tmp_path, str(teach)))
    assert stored["teach.json"] == teach.read_bytes()
    assert "config.toml" in stored


def test_without_a_teach_file_record_and_replay_name_the_flag(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING"):
        path = _recording(tmp_path, None)
    assert "give --teach FILE" in caplog.text
    assert "teach.json" not in read_attachments(path)
    caplog.clear()
    with pytest.raises(SystemExit) as exc, caplog.at_level("ERROR"):
        replay([str(path), "--check"])
    assert exc.value.code == 2
    assert "stores no teach file" in caplog.text and "give --teach FILE" in caplog.text
