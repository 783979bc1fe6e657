"""wmr-hil record as a process: known messages published into a router, read back from the MCAP file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from wmr_hil import topics
from wmr_hil.config import dump_toml
from wmr_hil.messages import CanFrameMsg, ImageMsg, Odometry, PointTracks, VelocityCommand
from wmr_hil.recording.mcap_writer import RAW_ENCODING, iter_raw, read_messages
from wmr_hil.transport import ZenohSettings, open_session

ROBOT = "rec1"
WAIT = 20.0  # s: generous deadline for the subprocess to start (not a timing assertion)


def _start(tmp_path: Path, router: ZenohSettings, *extra: str) -> tuple[subprocess.Popen, Path]:
    config = tmp_path / "robot.toml"
    config.write_text(dump_toml({"robot": {"name": ROBOT}, "zenoh": {"connect": list(router.connect)}}))
    out = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "wmr_hil.cli", "record", "--config", str(config), "--out", str(out), *extra]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env={**os.environ, "WMR_HIL_LOG": "WARNING"})
    return proc, out


def _wait_matching(pubs, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + WAIT
    while not all(p.matching_status.matching for p in pubs):
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert time.monotonic() < deadline, "the recorder never subscribed"
        time.sleep(0.02)


def _recorded(out: Path, *, unfinished: bool = True) -> list[tuple[str, bytes]]:
    """(key, payload) of every wmr-hil message in the file: the raw channels and the images (RawImage)."""
    return [(key, msg.encode()) for key, _t, msg in iter_raw(out, unfinished=unfinished)]


def _wait_recorded(out: Path, count: int) -> None:
    """Until ``count`` messages are flushed to the (unfinished) file."""
    deadline = time.monotonic() + WAIT
    while True:
        if out.exists() and len(_recorded(out)) >= count:
            return
        assert time.monotonic() < deadline, "the recorder did not write the messages"
        time.sleep(0.05)


def _publish(session, n: int):
    keys = {
        "tracks": topics.tracks(ROBOT, "cam0"),
        "image": topics.image(ROBOT, "cam0"),
        "cmd": topics.cmd_vel(ROBOT),
        "odom": topics.odometry(ROBOT),
    }
    # BLOCK, not the default DROP: under load a burst of 80 puts may otherwise lose some, by design.
    pubs = {
        name: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for name, key in keys.items()
    }
    sent: list[tuple[str, bytes]] = []

    def send() -> None:
        for seq in range(n):
            stamp = 1_700_000_000_000_000_000 + seq * 10_000_000
            msgs = {
                "tracks": PointTracks(stamp, seq, 0, (0, 1, 2), np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.5]])),
                "image": ImageMsg(stamp, seq, 0, 64, 48, bytes([seq % 256]) * (64 * 48)),
                "cmd": VelocityCommand(stamp + 5, seq, 0.1 * seq, -0.05, stamp, seq),
                "odom": Odometry(stamp + 7, seq, float(seq), 0.0, 0.0, 0.1, 0.0),
            }
            for name, msg in msgs.items():
                payload = msg.encode()
                pubs[name].put(payload)
                sent.append((keys[name], payload))

    return pubs, send, sent


def test_record_writes_every_message_and_sigterm_finishes_the_file(tmp_path: Path, zenoh_router: ZenohSettings):
    extra = ["--flush-period", "0.1", "--duration", "1000"]
    session = open_session(zenoh_router)
    try:
        pubs, send, sent = _publish(session, 20)
        proc, out = _start(tmp_path, zenoh_router, *extra)
        try:
            _wait_matching(pubs.values(), proc)
            send()
            _wait_recorded(out, len(sent))
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(WAIT) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    finally:
        session.close()
    records = list(read_messages(out))  # the seeking reader: summary and footer were written
    raw = _recorded(out, unfinished=False)
    assert sorted(raw) == sorted(sent)  # Zenoh keeps order per key, not across keys
    for key in {k for k, _ in sent}:
        assert [d for k, d in raw if k == key] == [d for k, d in sent if k == key]
    assert {r.topic for r in records if r.encoding == "json"} == {k for k, _ in sent if not k.endswith("/image")}
    images = [r for r in records if r.topic == topics.image(ROBOT, "cam0")]
    assert len(images) == 20 and {r.schema for r in images} == {"foxglove.RawImage"}  # each image once
    for _key, receive_ns, msg in iter_raw(out):
        assert receive_ns >= msg.stamp_ns  # publish time is the receive time, after the capture stamp


def test_duration_ends_the_recording(tmp_path: Path, zenoh_router: ZenohSettings):
    proc, out = _start(tmp_path, zenoh_router, "--duration", "0.5", "--topics", "cmd_vel,odom")
    assert proc.wait(WAIT) == 0, proc.stderr.read() if proc.stderr else ""
    assert list(read_messages(out)) == []


def test_sigkill_leaves_a_readable_file(tmp_path: Path, zenoh_router: ZenohSettings):
    session = open_session(zenoh_router)
    try:
        pubs, send, sent = _publish(session, 15)
        proc, out = _start(tmp_path, zenoh_router, "--flush-period", "0.1", "--no-images")
        try:
            _wait_matching([p for name, p in pubs.items() if name != "image"], proc)
            assert not pubs["image"].matching_status.matching  # --no-images: the camera would not publish
            send()
            expected = [(k, d) for k, d in sent if not k.endswith("/image")]
            _wait_recorded(out, len(expected))
            proc.kill()  # SIGKILL: no summary, no footer
            proc.wait()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    finally:
        session.close()
    with pytest.raises(Exception):  # noqa: B017 - a seeking reader needs the footer
        list(read_messages(out))
    raw = [(r.key, r.data) for r in read_messages(out, unfinished=True) if r.encoding == RAW_ENCODING]
    assert sorted(raw) == sorted(expected) == sorted(_recorded(out))


def test_can_is_recorded_when_asked_for(tmp_path: Path, zenoh_router: ZenohSettings):
    session = open_session(zenoh_router)
    key = topics.can_bus(ROBOT, "can0")
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    frames = [
        CanFrameMsg(1_700_000_000_000_000_000 + k, 0x100 + k, False, False, False, bytes([k, 1, 2]), 7)
        for k in range(10)
    ]
    try:
        proc, out = _start(tmp_path, zenoh_router, "--flush-period", "0.1", "--topics", "can,cmd_vel")
        try:
            _wait_matching([pub], proc)
            for frame in frames:
                pub.put(frame.encode())
            _wait_recorded(out, len(frames))
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(WAIT) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    finally:
        session.close()
    assert [(k, m) for k, _t, m in iter_raw(out)] == [(key, f) for f in frames]
    assert {r.topic for r in read_messages(out)} == {key, "raw/" + key}  # JSON for viewers, raw for replay


def test_can_is_not_recorded_by_default():
    from wmr_hil.nodes.record import DEFAULT_TOPICS, TOPICS

    assert "can" in TOPICS and "can" not in DEFAULT_TOPICS and set(TOPICS) - set(DEFAULT_TOPICS) == {"can"}


def test_bad_arguments_are_refused(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    from wmr_hil.nodes.record import main

    with pytest.raises(SystemExit) as exit_:
        main(["--out", str(tmp_path / "x.mcap"), "--topics", "tracks,nope"])
    assert exit_.value.code == 2 and "unknown topics ['nope']" in caplog.text
    with pytest.raises(SystemExit) as exit_:
        main(["--out", str(tmp_path / "missing" / "x.mcap")])
    assert exit_.value.code == 2 and f"cannot write {tmp_path / 'missing' / 'x.mcap'}" in caplog.text


@pytest.mark.parametrize(
    ("table", "runtime"),
    [
        ({}, "separate"),  # "auto": Zenoh's own layout, which drains a burst better than the shared pool
        ({"runtime": "shared"}, "shared"),  # an explicit choice stands
        ({"mode": "peer", "runtime": "(rx: (worker_threads: 3))"}, "(rx: (worker_threads: 3))"),
    ],
)
def test_the_recorder_keeps_zenohs_own_runtime_unless_told(table: dict, runtime: str) -> None:
    from wmr_hil.nodes.record import recorder_zenoh_settings

    settings = recorder_zenoh_settings({"zenoh": table})
    assert settings.runtime == runtime
    if not table:
        assert settings.zenoh_runtime == ""  # no ZENOH_RUNTIME set: Zenoh's five runtimes


def test_without_foxglove_sdk_record_exits_2_naming_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
):
    from wmr_hil.nodes.record import main
    from wmr_hil.recording import foxglove_messages

    foxglove_messages._messages.cache_clear()
    monkeypatch.setitem(sys.modules, "foxglove.messages", None)  # import foxglove.messages raises ImportError
    try:
        with pytest.raises(SystemExit) as exit_:
            main(["--out", str(tmp_path / "x.mcap")])
    finally:
        foxglove_messages._messages.cache_clear()
    assert exit_.value.code == 2 and "pip install 'wmr-hil[view]'" in caplog.text
    assert not (tmp_path / "x.mcap").exists()  # refused before the file was opened
