"""The recorder's MCAP writer runs off the Zenoh callback: ``write`` queues, one thread compresses.

A 4 MB chunk of a camera's images took ~380 ms to compress inside ``write`` (the callback of
``wmr-hil record``), stalling the recorder's other subscriptions. These pin that ``write`` returns
while the writer thread is held, that no chunk is compressed in the caller's thread, and that
``flush`` and ``close`` still mean what they did: everything written before them is in the file.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import mcap.writer
import numpy as np
import pytest

from wmr_hil.messages import ImageMsg, VelocityCommand
from wmr_hil.recording import mcap_writer
from wmr_hil.recording.mcap_writer import McapRecorder, iter_raw, read_messages

KEY = "wmr/wmr1/servo/cmd_vel"
IMAGE_KEY = "wmr/wmr1/camera/cam0/image"
BASE = 1_766_390_400_000_000_000


def _command(seq: int) -> bytes:
    return VelocityCommand(BASE + seq, seq, 0.1, 0.0, BASE + seq, seq).encode()


def test_write_returns_while_the_writer_thread_is_held(tmp_path: Path) -> None:
    path = tmp_path / "held.mcap"
    recorder = McapRecorder(path)
    release = threading.Event()
    add_message = recorder._writer.add_message

    def held(*args: Any, **kwargs: Any) -> None:
        release.wait(30)  # liveness bound only: the test releases it
        add_message(*args, **kwargs)

    recorder._writer.add_message = held  # type: ignore[method-assign]
    for seq in range(1, 51):
        recorder.write(KEY, _command(seq), BASE + seq)  # each returns though the writer is stuck
    assert recorder.stats.messages == 50 and recorder.stats.backlog_bytes > 0
    release.set()
    recorder.close()
    assert recorder.stats.backlog_bytes == 0
    commands = [msg.seq for key, _, msg in iter_raw(path) if key == KEY]
    assert commands == list(range(1, 51))  # all of them, in order


def test_no_chunk_is_compressed_in_the_caller_s_thread(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    threads: list[str] = []
    compress = mcap.writer.zstandard.compress

    def spy(data: bytes, *args: Any) -> bytes:
        threads.append(threading.current_thread().name)
        return compress(data, *args)

    monkeypatch.setattr(mcap.writer.zstandard, "compress", spy)
    pixels = np.random.default_rng(1).integers(0, 255, 64 * 48, dtype=np.uint8).tobytes()
    with McapRecorder(tmp_path / "chunks.mcap", chunk_size=16 * 1024) as recorder:
        for seq in range(1, 41):
            recorder.write(IMAGE_KEY, ImageMsg(BASE + seq, seq, 0, 64, 48, pixels).encode(), BASE + seq)
            recorder.write(KEY, _command(seq), BASE + seq)
        recorder.flush()
    assert len(threads) > 5, "the chunks were compressed"
    assert set(threads) == {"mcap-writer"}


def test_flush_waits_for_what_was_written_before_it(tmp_path: Path) -> None:
    path = tmp_path / "flushed.mcap"
    recorder = McapRecorder(path)
    try:
        for seq in range(1, 21):
            recorder.write(KEY, _command(seq), BASE + seq)
        recorder.flush()
        # the file as a crash would leave it now: every command written before the flush reads back
        copy = tmp_path / "copy.mcap"
        copy.write_bytes(path.read_bytes())
        seqs = [r.sequence for r in read_messages(copy, unfinished=True) if r.topic == "raw/" + KEY]
        assert seqs == list(range(1, 21)) and recorder.stats.flushes == 1
    finally:
        recorder.close()


def test_a_full_backlog_drops_and_counts_never_blocks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mcap_writer, "MAX_BACKLOG_BYTES", 200)
    recorder = McapRecorder(tmp_path / "full.mcap")
    release = threading.Event()
    add_message = recorder._writer.add_message
    recorder._writer.add_message = lambda *a, **k: (release.wait(30), add_message(*a, **k))  # type: ignore[method-assign]
    for seq in range(1, 11):
        recorder.write(KEY, _command(seq), BASE + seq)
    assert recorder.stats.dropped > 0 and recorder.stats.messages + recorder.stats.dropped == 10
    release.set()
    recorder.close()


def test_a_failing_writer_is_raised_by_close(tmp_path: Path) -> None:
    recorder = McapRecorder(tmp_path / "broken.mcap")

    def broken(*_: Any, **__: Any) -> None:
        raise OSError(28, "No space left on device")

    recorder._writer.add_message = broken  # type: ignore[method-assign]
    recorder.write(KEY, _command(1), BASE + 1)
    with pytest.raises(OSError, match="No space left"):
        recorder.close()
    deadline = time.monotonic() + 5
    while recorder._thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not recorder._thread.is_alive()
