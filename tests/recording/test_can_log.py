"""CandumpLog: frames carried over Zenoh written as a candump log by python-can, read back by python-can."""

from __future__ import annotations

import time
from pathlib import Path

import can
import zenoh

from wmr_hil import topics
from wmr_hil.messages import CanFrameMsg
from wmr_hil.recording.can_log import CandumpLog, can_message, zenoh_channel
from wmr_hil.transport import ZenohSettings, open_session


def test_the_channel_of_a_bus_carried_over_zenoh() -> None:
    assert zenoh_channel("zenoh:can0") == "can0"
    assert zenoh_channel("socketcan:can0") is None and zenoh_channel("virtual:x") is None
    assert zenoh_channel("nonsense") is None


def test_a_frame_becomes_the_python_can_message() -> None:
    frame = CanFrameMsg(1_700_000_000_250_000_000, 0x18FF1234, True, False, False, b"\x01\x02", 9)
    msg = can_message(frame, "can0")
    assert (msg.arbitration_id, msg.is_extended_id, msg.data, msg.channel) == (0x18FF1234, True, b"\x01\x02", "can0")
    assert msg.timestamp == 1_700_000_000.25


def test_frames_on_the_bus_key_are_logged_in_candump_format(tmp_path: Path, zenoh_router: ZenohSettings) -> None:
    path = tmp_path / "can0.log"
    frames = [
        CanFrameMsg(1_700_000_000_000_000_000 + k * 1_000_000, 0x211 + k % 3, False, False, False, bytes([k] * 8), 5)
        for k in range(20)
    ]
    with open_session(zenoh_router) as listener, open_session(zenoh_router) as bus:
        log = CandumpLog(listener, "wmr1", "can0", path)
        pub = bus.declare_publisher(topics.can_bus("wmr1", "can0"), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 20  # liveness bound: the subscriber reaches the publisher
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        for frame in frames:
            pub.put(frame.encode())
        pub.put(b"not a frame")
        deadline = time.monotonic() + 20
        while log.frames + log.rejected < len(frames) + 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        log.close()
        log.close()  # idempotent
    assert (log.frames, log.rejected) == (len(frames), 1)
    text = path.read_text().splitlines()
    assert text[0] == "(1700000000.000000) can0 211#0000000000000000 R"  # R: received (candump -x)
    back = list(can.CanutilsLogReader(path))
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(f.arbitration_id, f.data) for f in frames]
