"""McapRecorder: every message read back with mcap's reader (JSON and raw, images once as foxglove.RawImage, the
Foxglove companions), complete and truncated files."""

from __future__ import annotations

import json
import struct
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
from wmr_hil.recording.foxglove_messages import RAW_IMAGE, decode_raw_image, protobuf_fields
from wmr_hil.recording.mcap_writer import RAW_ENCODING, McapRecorder, iter_raw, read_messages

ROBOT = "wmr/r1"
#: records per frame of _messages: the image once, tracks/odometry/true pose 3 each, the others 2
PER_FRAME = 1 + 3 * 3 + 3 * 2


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


def _double(value: int) -> float:
    return struct.unpack("<d", value.to_bytes(8, "little"))[0]


def test_every_message_reads_back_raw_and_json_images_once_as_raw_image(tmp_path: Path):
    path = tmp_path / "run.mcap"
    sent = _record(path, 3)
    records = list(read_messages(path))
    raw = [r for r in records if r.encoding == RAW_ENCODING]
    js = [r for r in records if r.encoding == "json"]
    images = [r for r in records if r.schema == RAW_IMAGE]
    not_images = [(k, m, t) for k, m, t in sent if not isinstance(m, ImageMsg)]
    assert len(raw) == len(js) == len(not_images) and len(images) == 3
    for (key, msg, receive), r, j in zip(not_images, raw, js, strict=True):
        assert r.topic == "raw/" + key and r.key == key and j.topic == key
        assert r.data == msg.encode()  # lossless
        assert r.log_time == j.log_time == msg.stamp_ns and r.publish_time == j.publish_time == receive
        obj = json.loads(j.data)
        assert obj["timestamp"] == {"sec": msg.stamp_ns // 10**9, "nsec": msg.stamp_ns % 10**9}
        if isinstance(msg, PointTracks):
            assert obj["ids"] == [4, 5, 6] and obj["uv"] == msg.uv.tolist() and obj["n_points"] == 3
        elif isinstance(msg, ServoState):
            assert obj["mode_name"] == "RUNNING" and obj["normal_source_name"] == "UNIQUE"
            assert obj["depth_ratio"] == 1.1
        elif isinstance(msg, Health):
            assert obj["process"] == "servo" and obj["rate_hz"] == 30.0
        else:
            assert obj["seq"] == msg.seq and obj["stamp_ns"] == msg.stamp_ns
    # each image once: protobuf foxglove.RawImage on the image's key, nothing else on it
    sent_images = [(k, m, t) for k, m, t in sent if isinstance(m, ImageMsg)]
    for (key, msg, receive), rec in zip(sent_images, images, strict=True):
        assert rec.topic == key and rec.encoding == "protobuf" and rec.publish_time == receive
        assert rec.log_time == msg.stamp_ns and rec.sequence == msg.seq
        fields = decode_raw_image(rec.data)
        assert (fields.width, fields.height, fields.encoding, fields.step, fields.frame_id) == (
            32,
            24,
            "mono8",
            32,
            "cam0",
        )
        assert fields.stamp_ns == msg.stamp_ns and fields.data == msg.pixels
    assert not [r for r in records if r.topic.endswith("/image") and r.schema != RAW_IMAGE]
    decoded = list(iter_raw(path))
    assert [(k, t, type(m), m.encode()) for k, t, m in decoded] == [(k, t, type(m), m.encode()) for k, m, t in sent]


def test_foxglove_companions_of_tracks_poses_and_health(tmp_path: Path):
    path = tmp_path / "run.mcap"
    _record(path, 3)
    by_topic: dict[str, list] = {}
    for r in read_messages(path):
        by_topic.setdefault(r.topic, []).append(r)
    # the points, drawn on the image: stamped as the frame, each at (u + 0.5, v + 0.5), ids as texts
    annotations = by_topic[f"{ROBOT}/camera/cam0/annotations"]
    assert len(annotations) == 3 and {a.schema for a in annotations} == {"foxglove.ImageAnnotations"}
    first = {n: v for n, _w, v in protobuf_fields(annotations[0].data) if n != 3}  # 3: texts (repeated)
    points = first[2]  # ImageAnnotations.points (one PointsAnnotation)
    annotation_points = [v for n, _w, v in protobuf_fields(points) if n == 3]
    xy = [[_double(v) for _n, _w, v in protobuf_fields(p)] for p in annotation_points]
    assert xy == [[2.0, 2.75], [3.5, 4.5], [5.5, 6.5]]
    texts = [
        bytes(dict((n, v) for n, _w, v in protobuf_fields(t))[3])
        for n, _w, t in protobuf_fields(annotations[0].data)
        if n == 3
    ]
    assert texts == [b"4", b"5", b"6"]
    # odometry in "odom", the true pose in "world": position and yaw as the quaternion (0, 0, sin, cos)
    for topic, frame, (x, y, theta) in (
        (f"{ROBOT}/base/odom/pose", b"odom", (1.0, 2.0, 0.1)),
        (f"{ROBOT}/sim/true_pose/pose", b"world", (-1.0, 0.5, 0.25)),
    ):
        poses = by_topic[topic]
        assert len(poses) == 3 and poses[0].schema == "foxglove.PoseInFrame"
        top = {n: v for n, _w, v in protobuf_fields(poses[0].data)}
        assert bytes(top[2]) == frame
        pose = {n: v for n, _w, v in protobuf_fields(top[3])}
        position = {n: _double(v) for n, _w, v in protobuf_fields(pose[1])}
        orientation = {n: _double(v) for n, _w, v in protobuf_fields(pose[2])}
        assert (position[1], position[2]) == (x, y)
        assert orientation[3] == pytest.approx(np.sin(theta / 2)) and orientation[4] == pytest.approx(np.cos(theta / 2))
    # health: one Log line when the level is first seen (it never changed here)
    logs = by_topic[f"{ROBOT}/log"]
    assert len(logs) == 1 and logs[0].schema == "foxglove.Log"
    line = {n: v for n, _w, v in protobuf_fields(logs[0].data)}
    assert line[2] == 2  # foxglove.LogLevel INFO for OK
    assert bytes(line[3]).startswith(b"servo OK: 30.0 Hz") and bytes(line[4]) == b"servo"


def test_a_health_level_change_is_a_log_line(tmp_path: Path):
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as recorder:
        for seq, level in enumerate((0, 0, 1, 1, 2, 0)):
            health = Health(1_700_000_000_000_000_000 + seq, seq, level, b"base", 1, 1, 0, 0, 50.0)
            recorder.write(f"{ROBOT}/health/base", health.encode(), health.stamp_ns)
    levels = [
        dict((n, v) for n, _w, v in protobuf_fields(r.data))[2]
        for r in read_messages(path)
        if r.schema == "foxglove.Log"
    ]
    assert levels == [2, 3, 4, 2]  # INFO, WARNING, ERROR, INFO


def test_summary_schemas_and_the_recording_format(tmp_path: Path):
    path = tmp_path / "run.mcap"
    _record(path, 2)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        # per frame: the image once; tracks, odometry, true pose json + raw + a companion; 3 more json + raw;
        # one Log line in all
        assert summary is not None and summary.statistics.message_count == 2 * (1 + 3 * 3 + 3 * 2) + 1
        schemas = {s.name: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert metadata["wmr-hil"] == {"recording_format": "2"}
    image_schema = schemas["foxglove.RawImage"]
    assert image_schema.encoding == "protobuf" and image_schema.data  # a FileDescriptorSet
    image = channels[f"{ROBOT}/camera/cam0/image"]
    assert image.message_encoding == "protobuf" and image.metadata["camera_id"] == "0"
    assert f"raw/{ROBOT}/camera/cam0/image" not in channels
    assert channels[f"raw/{ROBOT}/servo/cmd_vel"].message_encoding == RAW_ENCODING
    assert schemas["wmr_hil.VelocityCommand.v1"].encoding == RAW_ENCODING
    for name in ("wmr_hil.PointTracks", "wmr_hil.ServoState", "wmr_hil.Health", "wmr_hil.Odometry"):
        assert json.loads(schemas[name].data)["title"] == name


def test_a_stamp_foxglove_cannot_hold_keeps_the_image_raw_and_a_message_without_companion(tmp_path: Path):
    path = tmp_path / "run.mcap"
    late = 2**32 * 10**9 + 5  # after 2106: foxglove.Timestamp's seconds are a uint32
    image = ImageMsg(late, 1, 0, 4, 2, bytes(8))
    odom = Odometry(late, 1, 1.0, 2.0, 0.0, 0.0, 0.0)
    with McapRecorder(path) as recorder:
        recorder.write(f"{ROBOT}/camera/cam0/image", image.encode(), 10)
        recorder.write(f"{ROBOT}/base/odom", odom.encode(), 11)
        assert recorder.stats.rejected == 1 and recorder.stats.messages == 1
    records = list(read_messages(path))
    assert [(r.topic, r.encoding) for r in records] == [
        (f"raw/{ROBOT}/camera/cam0/image", RAW_ENCODING),  # kept, for wmr-hil only
        (f"{ROBOT}/base/odom", "json"),
        (f"raw/{ROBOT}/base/odom", RAW_ENCODING),
    ]
    assert [type(m) for _k, _t, m in iter_raw(path)] == [ImageMsg, Odometry]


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
        assert len(got) == frames * PER_FRAME + 1  # and the first frame's Log line
    assert len(list(read_messages(path))) == 6 * PER_FRAME + 1
