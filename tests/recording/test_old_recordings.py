"""Recordings of format 1 (before images were stored once as foxglove.RawImage) still read and check.

tests/recording/data/recording_v1.mcap was written by the format-1 recorder (commit aff2b4c's
wmr_hil/recording/mcap_writer.py) from tests/sim_backends/recorded_run.py's run, 4 frames of the
dots target: each image on a JSON channel (foxglove.RawImage as JSON, base64) and a raw one, tracks
and commands JSON and raw, the config and teach file attached.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from mcap.reader import make_reader

from wmr_hil.messages import ImageMsg, PointTracks, VelocityCommand
from wmr_hil.recording.mcap_writer import iter_raw, read_attachments

OLD = Path(__file__).parent / "data" / "recording_v1.mcap"


def test_the_fixture_is_format_1() -> None:
    with open(OLD, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        assert not list(reader.iter_metadata())  # format 1 wrote no format record
    assert channels["wmr/rec1/camera/cam0/image"].message_encoding == "json"
    assert "raw/wmr/rec1/camera/cam0/image" in channels


def test_an_old_recording_reads_its_images_once_from_the_raw_channel() -> None:
    got = list(iter_raw(OLD))
    kinds = [type(m) for _k, _t, m in got]
    assert kinds.count(ImageMsg) == kinds.count(PointTracks) == kinds.count(VelocityCommand) == 4
    images = [m for _k, _t, m in got if isinstance(m, ImageMsg)]
    assert [m.seq for m in images] == sorted({m.seq for m in images})  # once each, in order
    assert all(len(m.pixels) == m.width * m.height > 0 for m in images)
    assert set(read_attachments(OLD)) == {"config.toml", "teach.json"}


def test_replay_check_works_on_an_old_recording() -> None:
    # The check recomputes tracks from the recorded images and commands from the law: the commands'
    # tolerance is opened wide so a later change of the law (not of the format) does not fail this.
    proc = subprocess.run(
        [sys.executable, "-m", "wmr_hil.cli", "replay", str(OLD), "--check", "--json", "--cmd-tol", "1e9"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert result["images"] == 4 and result["frames_compared"] == 4 and result["id_mismatches"] == 0
    assert result["commands_compared"] == 4 and result["px_max"] <= result["px_tol"]
