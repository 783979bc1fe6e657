"""A replayed recording that vanishes while it plays (issue 17): cut short, deleted, its medium gone.

The replay camera says so (``SourceLostError`` naming the file and the last frame played), the
camera process exits 1 with that one line and no traceback, and nothing after the loss is played.
A deleted file plays on to its end: the open file keeps its data.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from wmr_hil.drivers.camera import SourceLostError
from wmr_hil.sim_backends import replay
from wmr_hil.sim_backends.replay import ReplayCamera, is_complete

from wmr_hil import topics
from wmr_hil.errors import EndOfStreamError
from wmr_hil.messages import ImageMsg, PointTracks
from wmr_hil.nodes.camera import main
from wmr_hil.recording.mcap_writer import McapRecorder
from wmr_hil.transport import ZenohSettings, open_session

FRAMES = 30
W, H = 260, 260  # tests/sim_backends/scenes.py's SMALL camera
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 33_333_333


def record(path: Path, frames: int = FRAMES, finish: bool = True) -> Path:
    """``frames`` noise images of cam0, one a chunk (so the file is read chunk by chunk as it plays);
    ``finish=False``: its last fifth cut off, summary and footer with it, as a killed recorder leaves it."""
    rng = np.random.default_rng(7)
    with McapRecorder(path, chunk_size=W * H // 2) as recorder:
        for k in range(frames):
            image = rng.integers(0, 256, (H, W), dtype=np.uint8)
            msg = ImageMsg(T0_NS + k * PERIOD_NS, k, 0, W, H, image.tobytes())
            recorder.write(topics.image("rec1"), msg.encode(), T0_NS + k * PERIOD_NS + 20)
    if not finish:
        os.truncate(path, path.stat().st_size * 4 // 5)
    return path


def _play(camera: ReplayCamera, before: int) -> list[int]:
    return [camera.grab().seq for _ in range(before)]


def test_a_complete_recording_cut_short_while_it_plays_is_lost_not_ended(tmp_path: Path) -> None:
    path = record(tmp_path / "run.mcap")
    assert is_complete(path)
    camera = ReplayCamera(path, rate=0.0)
    with camera:
        seqs = _play(camera, 5)
        os.truncate(path, path.stat().st_size // 2)
        with pytest.raises(SourceLostError) as lost:
            while True:
                seqs.append(camera.grab().seq)
    assert seqs == list(range(len(seqs))) and 5 <= len(seqs) < FRAMES  # the recording's frames, then none
    assert str(path) in str(lost.value) and f"the last seq {seqs[-1]}" in str(lost.value)
    assert isinstance(lost.value, EndOfStreamError)  # over for good: nothing waits for it


def test_a_recording_cut_at_a_records_boundary_is_lost_too(tmp_path: Path) -> None:
    """A cut between two records: the reader misses the footer a complete file had."""
    from mcap.reader import make_reader

    path = record(tmp_path / "run.mcap")
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    camera = ReplayCamera(path, rate=0.0)
    with camera:
        seqs = _play(camera, 5)
        os.truncate(path, chunks[len(chunks) // 2].chunk_start_offset)
        with pytest.raises(SourceLostError, match="cut short while it played"):
            while True:
                seqs.append(camera.grab().seq)
    assert seqs == list(range(len(seqs))) and 5 <= len(seqs) < FRAMES


def test_a_recording_deleted_while_it_plays_plays_on_to_its_end(tmp_path: Path) -> None:
    path = record(tmp_path / "run.mcap")
    camera = ReplayCamera(path, rate=0.0)
    with camera:
        seqs = _play(camera, 5)
        path.unlink()
        with pytest.raises(EndOfStreamError) as ended:
            while True:
                seqs.append(camera.grab().seq)
    assert not isinstance(ended.value, SourceLostError)
    assert seqs == list(range(FRAMES))


def test_a_recording_whose_medium_goes_is_lost(tmp_path: Path, monkeypatch) -> None:
    """A USB stick pulled: every read fails with EIO (the file object's reads made to fail here)."""
    path = record(tmp_path / "run.mcap")
    gone = threading.Event()
    real_open = open

    class Medium:
        def __init__(self, f) -> None:
            self._f = f

        def read(self, *args):
            if gone.is_set():
                raise OSError(errno.EIO, "Input/output error")
            return self._f.read(*args)

        def __getattr__(self, name):
            return getattr(self._f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc) -> None:
            self._f.close()

    monkeypatch.setattr(replay, "open", lambda *a, **k: Medium(real_open(*a, **k)), raising=False)
    camera = ReplayCamera(path, rate=0.0)
    with camera:
        seqs = _play(camera, 5)
        gone.set()
        with pytest.raises(SourceLostError, match="Input/output error") as lost:
            while True:
                seqs.append(camera.grab().seq)
    assert seqs == list(range(len(seqs))) and len(seqs) < FRAMES
    assert "cannot be read on" in str(lost.value)


def test_an_unfinished_recording_cut_shorter_while_it_plays_is_lost(tmp_path: Path) -> None:
    path = record(tmp_path / "crashed.mcap", finish=False)
    assert not is_complete(path)
    camera = ReplayCamera(path, rate=0.0)
    with camera:
        seqs = _play(camera, 5)
        os.truncate(path, path.stat().st_size // 2)
        with pytest.raises(SourceLostError, match="cut short while it played") as lost:
            while True:
                seqs.append(camera.grab().seq)
    assert seqs == list(range(len(seqs))) and len(seqs) < FRAMES
    assert str(path) in str(lost.value)
    # the same file untouched plays to its end, as an unfinished recording always did
    with ReplayCamera(path, rate=0.0) as again, pytest.raises(EndOfStreamError) as ended:
        while True:
            again.grab()
    assert not isinstance(ended.value, SourceLostError)


CONFIG = (
    '[robot]\nname = "rv1"\n[zenoh]\nconnect = ["{endpoint}"]\n'
    "[camera]\nfx = 250.0\nfy = 250.0\ncx = 130.0\ncy = 130.0\nwidth = 260\nheight = 260\n"
    "[target]\npoints = [[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]]\n"
    '[grabber]\nbackend = "replay"\n[grabber.replay]\nsource = "{source}"\nreplay_rate = 1.0\n'
)


def test_the_camera_process_exits_1_with_one_line_and_publishes_nothing_after(
    tmp_path: Path, zenoh_router: ZenohSettings, caplog
) -> None:
    path = record(tmp_path / "run.mcap")
    config = tmp_path / "camera.toml"
    config.write_text(CONFIG.format(endpoint=zenoh_router.connect[0], source=path))
    heard: list[int] = []
    probe = open_session(zenoh_router)
    status: list[int] = []

    def camera_main() -> None:
        try:
            status.append(main(["--config", str(config)]))
        except SystemExit as done:
            status.append(int(done.code or 0))

    caplog.set_level(logging.INFO)
    try:
        probe.declare_subscriber(
            topics.tracks("rv1", "cam0"), lambda s: heard.append(PointTracks.decode(s.payload.to_bytes()).seq)
        )
        thread = threading.Thread(target=camera_main)
        thread.start()
        deadline = time.monotonic() + 30.0  # liveness: the process's start and its first frames
        while len(heard) < 3 and thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(heard) >= 3, caplog.text
        os.truncate(path, path.stat().st_size // 2)
        thread.join(timeout=30.0)
        assert not thread.is_alive()
        time.sleep(0.2)  # anything still on its way
    finally:
        probe.close()
    assert status == [1]
    assert heard == list(range(len(heard))) and len(heard) < FRAMES  # the recording's frames once, then none
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "was cut short while it played" in errors[0].getMessage()
    assert str(path) in errors[0].getMessage() and "stopped after" in errors[0].getMessage()
    assert "Traceback" not in caplog.text and all(r.exc_info is None for r in caplog.records)
