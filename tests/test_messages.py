"""Wire codecs: round trips, and every malformed payload rejected with a reason."""

from __future__ import annotations

import contextlib
import logging
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wmr_hil.errors import MessageError
from wmr_hil.messages import (
    CanFrameMsg,
    Health,
    ImageMsg,
    Odometry,
    PointTracks,
    RejectCounter,
    ServoState,
    TruePose,
    VelocityCommand,
)

stamps = st.integers(min_value=0, max_value=2**63 - 1)
seqs = st.integers(min_value=0, max_value=2**64 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e6, max_value=1e6)


@settings(derandomize=True, max_examples=200, deadline=None)
@given(stamps, seqs, st.floats(-20, 20), st.floats(-50, 50), stamps, seqs)
def test_velocity_command_round_trip(stamp, seq, v, w, fstamp, fseq) -> None:
    msg = VelocityCommand(stamp, seq, v, w, fstamp, fseq)
    assert VelocityCommand.decode(msg.encode()) == msg


@settings(derandomize=True, max_examples=100, deadline=None)
@given(
    stamps,
    seqs,
    st.integers(0, 65535),
    st.lists(st.integers(0, 2**32 - 1), unique=True, max_size=40),
    st.data(),
)
def test_point_tracks_round_trip(stamp, seq, cam, ids, data) -> None:
    uv = np.array([[data.draw(st.floats(-1e5, 1e5)), data.draw(st.floats(-1e5, 1e5))] for _ in ids]).reshape(-1, 2)
    msg = PointTracks(stamp, seq, cam, tuple(ids), uv)
    back = PointTracks.decode(msg.encode())
    assert (back.stamp_ns, back.seq, back.camera_id, back.ids) == (stamp, seq, cam, tuple(ids))
    np.testing.assert_array_equal(back.uv, uv)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_decode_to_a_command(blob) -> None:
    # Any payload either decodes to a fully valid command or raises MessageError: nothing else.
    try:
        msg = VelocityCommand.decode(blob)
    except MessageError:
        return
    assert math.isfinite(msg.v_c) and abs(msg.v_c) <= 20 and abs(msg.w_c) <= 50


@settings(derandomize=True, max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_the_decoders(blob) -> None:
    for cls in (PointTracks, Odometry, ServoState, Health, TruePose, CanFrameMsg, ImageMsg):
        with contextlib.suppress(MessageError):
            cls.decode(blob)


def _command_bytes(v: float, w: float, version: int = 1) -> bytes:
    return struct.pack("<BBqQddqQ", 2, version, 1, 2, v, w, 3, 4)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (_command_bytes(math.nan, 0.0), "v_c is not finite"),
        (_command_bytes(0.0, math.inf), "w_c is not finite"),
        (_command_bytes(25.0, 0.0), "beyond"),
        (_command_bytes(0.0, 0.0, version=9), "codec version 9"),
        (_command_bytes(0.0, 0.0)[:-1], "expected 50"),
        (_command_bytes(0.0, 0.0) + b"\0", "expected 50"),
        (b"\x03\x01" + _command_bytes(0, 0)[2:], "message type 3"),
        (b"", "shorter than the header"),
    ],
)
def test_bad_commands_are_rejected_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(MessageError, match=reason):
        VelocityCommand.decode(payload)


def test_tracks_validation() -> None:
    with pytest.raises(MessageError, match="not unique"):
        PointTracks(0, 0, 0, (1, 1), np.zeros((2, 2))).encode()
    with pytest.raises(MessageError, match="NaN"):
        PointTracks(0, 0, 0, (1,), np.array([[np.nan, 0.0]])).encode()
    good = PointTracks(0, 0, 0, (1, 2), np.zeros((2, 2))).encode()
    with pytest.raises(MessageError, match="bytes, expected"):
        PointTracks.decode(good[:-3])
    # A NaN smuggled into a well-formed payload is caught on decode too.
    bad = bytearray(good)
    bad[-8:] = struct.pack("<d", math.nan)
    with pytest.raises(MessageError, match="NaN"):
        PointTracks.decode(bytes(bad))


def test_tracks_small_and_large_paths_share_the_wire_format() -> None:
    # Up to 64 points PointTracks packs with struct, above with a numpy record: the same bytes, the
    # same checks. The numpy record is the format's definition (u32 id, f64 u, f64 v, packed).
    rng = np.random.default_rng(5)
    for n in (0, 1, 4, 16, 64, 65, 300):
        ids = tuple(int(i) for i in rng.choice(100000, n, replace=False))
        uv = rng.uniform(-500.0, 1500.0, (n, 2))
        raw = PointTracks(7, 8, 9, ids, uv).encode()
        rec = np.empty(n, dtype=PointTracks._POINT)
        rec["id"], rec["u"], rec["v"] = ids, uv[:, 0], uv[:, 1]
        assert raw[-n * 20 :] == rec.tobytes() if n else len(raw) == 2 + PointTracks._HEAD.size
        back = PointTracks.decode(raw)
        assert back.ids == ids
        np.testing.assert_array_equal(back.uv, uv.reshape(-1, 2))
        if n:
            for value, match in ((math.inf, "NaN or infinite"), (2e5, "beyond")):
                bad = bytearray(raw)
                bad[-8:] = struct.pack("<d", value)
                with pytest.raises(MessageError, match=match):
                    PointTracks.decode(bytes(bad))
    with pytest.raises(MessageError, match="ids must be in"):
        PointTracks(0, 0, 0, (-1,), np.zeros((1, 2))).encode()


def test_servo_state_rejects_unknown_mode() -> None:
    state = ServoState(1, 2, 3, 1, 1, True, 4, 0, *[0.0] * 10)
    raw = bytearray(state.encode())
    raw[2 + 24] = 99  # mode byte after stamp, seq, frame stamp
    with pytest.raises(MessageError, match="mode 99"):
        ServoState.decode(bytes(raw))


def test_can_frame_round_trip_and_id_range() -> None:
    msg = CanFrameMsg(5, 0x123, False, False, False, b"\x01\x02", 77)
    assert CanFrameMsg.decode(msg.encode()) == msg
    with pytest.raises(MessageError, match="out of range"):
        CanFrameMsg(5, 0x800, False, False, False, b"", 1).encode()


def test_reject_counter_counts_and_logs(caplog: pytest.LogCaptureFixture) -> None:
    counter = RejectCounter(logging.getLogger("test"), log_first=2)
    with caplog.at_level(logging.WARNING):
        for _ in range(4):
            assert counter.decode(VelocityCommand, b"\x02\x01", "wmr/x/servo/cmd_vel") is None
    assert counter.total == 4
    assert len([r for r in caplog.records if "rejected" in r.message]) == 2
    ok = counter.decode(VelocityCommand, VelocityCommand(1, 1, 0.1, 0.2, 1, 1).encode())
    assert ok is not None and ok.v_c == 0.1


def _fixed_samples() -> list[object]:
    return [
        VelocityCommand(1, 2, 0.5, -0.25, 3, 4),
        Odometry(1, 2, 0.1, -0.2, 0.3, 0.4, -0.5),
        TruePose(1, 2, 0.1, -0.2, 0.3),
        ServoState(1, 2, 3, 1, 1, True, 4, 7, *[0.125 * k for k in range(10)]),
        Health(1, 2, 0, b"servo".ljust(15, b"\0"), 5, 6, 7, 8, 955.0),
    ]


@pytest.mark.parametrize("msg", _fixed_samples(), ids=lambda m: type(m).__name__)
def test_fixed_message_wire_is_header_then_body_in_field_order(msg) -> None:
    """The one-pack encoder writes exactly the documented layout: ``<BB`` type and version, then BODY
    over the dataclass fields in declaration order (the layout every recording holds)."""
    import dataclasses

    values = [getattr(msg, f.name) for f in dataclasses.fields(msg)]
    expected = struct.pack("<BB", msg.KIND, msg.VERSION) + msg.BODY.pack(*values)
    assert msg.encode() == expected
    assert type(msg).decode(expected) == msg


def test_can_frame_wire_is_header_body_then_data() -> None:
    msg = CanFrameMsg(5, 0x1ABCDEF, True, False, True, bytes(range(8)), 2**63 + 1)
    expected = struct.pack("<BB", msg.KIND, msg.VERSION) + struct.pack("<qIBBQ", 5, 0x1ABCDEF, 0b101, 8, 2**63 + 1)
    assert msg.encode() == expected + bytes(range(8))
