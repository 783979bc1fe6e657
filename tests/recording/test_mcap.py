"""McapRecorder: every message read back with mcap's reader, JSON and raw, complete and truncated files."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from wmr_hil.messages import (
    Health,
    ImageMsg,
    Odometry,
    PointTracks,
    ServoState,
    TruePose,
    VelocityCommand,
)
from wmr_hil.recording.mcap_writer import RAW_ENCODING, McapRecorder, iter_raw, read_messages

ROBOT = "wmr/r1"


def _messages(seq: int) -> list[tuple[str, object]]:
    base = 1_700_000_000_000_000_000 + seq * 33_000_000
    pixels = ((np.arange(32 * 24) * 7 + seq) % 256).astype(np.uint8).tobytes()
    return [
        (f"{ROBOT}/camera/cam0/image", ImageMsg(base, seq, 0, 32, 24, pixels)),
        (f"{ROBOT}/camera/cam0/tracks", PointTracks(base, seq, 0, (4, 5, 6), np.array([[1.5, 2.25], [3, 4], [5, 6]]))),
        (f"{ROBOT}/servo/cmd_vel", VelocityCommand(base + 1000, seq, 0.25, -0.5, base, seq)),
        (f"{ROBOT}/base/odom", Odometry(base + 2000, seq, 1.0, 2.0, 0.1, 0.2, 0.3)),
        (f"{ROBOT}/sim/true_pose", TruePose(base + 3000, seq, -1.0, 0.5, 0.25)),
        (
            f"{ROBOT}/servo/state",
            ServoState(base + 4000, seq, base, 1, 2, True, 3, 4, 0.5, 0.1, 0.2, 0.3, 0.0, 0.0, -1.0, 1.1, 1.2, 0.01),
        ),
        (f"{ROBOT}/health/servo", Health(base + 5000, seq, 0, b"servo", 10, 9, 1, 0, 30.0)),
    ]


def _record(path: Path, frames: int) -> list[tuple[str, object, int]]:
    sent = []
    with McapRecorder(path, chunk_size=4096) as recorder:
        for seq in range(frames):
            for key, msg in _messages(seq):
                receive = msg.stamp_ns + 777
                recorder.write(key, msg.encode(), receive)
                sent.append((key, msg, receive))
    return sent


def test_every_message_reads_back_raw_and_json(tmp_path: Path):
    path = tmp_path / "run.mcap"
    sent = _record(path, 3)
    records = list(read_messages(path))
    raw = [r for r in records if r.encoding == RAW_ENCODING]
    js = [r for r in records if r.encoding == "json"]
    assert len(raw) == len(js) == len(sent)
    for (key, msg, receive), r, j in zip(sent, raw, js, strict=True):
        assert r.topic == "raw/" + key and r.key == key and j.topic == key
        assert r.data == msg.encode()  # lossless
        assert r.log_time == j.log_time == msg.stamp_ns and r.publish_time == j.publish_time == receive
        obj = json.loads(j.data)
        assert obj["timestamp"] == {"sec": msg.stamp_ns // 10**9, "nsec": msg.stamp_ns % 10**9}
        if isinstance(msg, ImageMsg):
            assert j.schema == "foxglove.RawImage"
            assert (obj["width"], obj["height"], obj["encoding"], obj["step"]) == (32, 24, "mono8", 32)
            assert obj["frame_id"] == "cam0" and base64.b64decode(obj["data"]) == msg.pixels
        elif isinstance(msg, PointTracks):
            assert obj["ids"] == [4, 5, 6] and obj["uv"] == msg.uv.tolist() and obj["n_points"] == 3
        elif isinstance(msg, ServoState):
            assert obj["mode_name"] == "RUNNING" and obj["normal_source_name"] == "UNIQUE"
            assert obj["depth_ratio"] == 1.1
        elif isinstance(msg, Health):
            assert obj["process"] == "servo" and obj["rate_hz"] == 30.0
        else:
            assert obj["seq"] == msg.seq and obj["stamp_ns"] == msg.stamp_ns
    decoded = list(iter_raw(path))
    assert [(k, t, type(m), m.encode()) for k, t, m in decoded] == [(k, t, type(m), m.encode()) for k, m, t in sent]


def test_summary_schemas_and_foxglove_raw_image_schema(tmp_path: Path):
    path = tmp_path / "run.mcap"
    _record(path, 2)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 2 * 2 * 7
        schemas = {s.name: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
    image_schema = schemas["foxglove.RawImage"]
    assert image_schema.encoding == "jsonschema"
    props = json.loads(image_schema.data)["properties"]
    assert set(props) == {"timestamp", "frame_id", "width", "height", "encoding", "step", "data"}
    assert props["data"]["contentEncoding"] == "base64"
    assert channels[f"{ROBOT}/camera/cam0/image"].message_encoding == "json"
    assert channels[f"raw/{ROBOT}/servo/cmd_vel"].message_encoding == RAW_ENCODING
    assert schemas["wmr_hil.VelocityCommand.v1"].encoding == RAW_ENCODING
    for name in ("wmr_hil.PointTracks", "wmr_hil.ServoState", "wmr_hil.Health", "wmr_hil.Odometry"):
        assert json.loads(schemas[name].data)["title"] == name


def test_invalid_payload_is_kept_raw_only(tmp_path: Path):
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as recorder:
        recorder.write(f"{ROBOT}/servo/cmd_vel", b"\x02\x01short", 123)
        recorder.write(f"{ROBOT}/servo/cmd_vel", b"", 124)
        assert recorder.stats.rejected == 2 and recorder.stats.messages == 0
    records = list(read_messages(path))
    assert [(r.encoding, r.data, r.log_time) for r in records] == [
        (RAW_ENCODING, b"\x02\x01short", 123),
        (RAW_ENCODING, b"", 124),
    ]
    assert list(iter_raw(path)) == []


def test_truncated_file_reads_up_to_the_last_flushed_chunk(tmp_path: Path):
    path = tmp_path / "run.mcap"
    recorder = McapRecorder(path, chunk_size=1 << 20)
    sizes = []
    for seq in range(5):
        for key, msg in _messages(seq):
            recorder.write(key, msg.encode(), msg.stamp_ns)
        recorder.flush()
        sizes.append(path.stat().st_size)
    for key, msg in _messages(5):  # never flushed: lost with the "crash"
        recorder.write(key, msg.encode(), msg.stamp_ns)
    data = path.read_bytes()  # the file as a SIGKILL would leave it: no summary, no footer
    recorder.close()
    for cut in (len(data), (sizes[3] + sizes[4]) // 2):  # also a torn last chunk
        crashed = tmp_path / f"crashed{cut}.mcap"
        crashed.write_bytes(data[:cut])
        with pytest.raises(Exception):  # noqa: B017 - the seeking reader needs the footer
            list(read_messages(crashed))
        got = list(read_messages(crashed, unfinished=True))
        frames = 5 if cut == len(data) else 4
        assert len(got) == frames * 7 * 2
    assert len(list(read_messages(path))) == 6 * 7 * 2
