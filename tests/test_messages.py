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


# Issue 17: no input crashes a process. Every codec, fuzzed with the boundary values included (seq 0
# and 2**64 - 1, stamps 0 and far future, NaN and infinities, empty and maximal arrays): decode
# raises nothing but MessageError, whatever decodes encodes again to the same message, and encode
# raises nothing but MessageError for any value a field can hold.

from hypothesis import HealthCheck, example  # noqa: E402

from wmr_hil.messages import U64_MAX, FixedMessage, reason_key, saturate_u64  # noqa: E402

U64_EDGES = st.sampled_from([0, 1, 2**63 - 1, 2**63, U64_MAX - 1, U64_MAX])
STAMP_EDGES = st.sampled_from([0, 1, 10**18, 7_258_118_400 * 10**9, 2**63 - 1])  # 2**63 - 1 ns: year 2262
any_u64 = st.one_of(U64_EDGES, seqs)
any_stamp = st.one_of(STAMP_EDGES, stamps, st.integers(-(2**63), -1), st.integers(2**63, 2**64))
any_float = st.one_of(st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1e308, -5e-324]), st.floats())
any_int = st.one_of(st.integers(-(2**65), 2**65), st.sampled_from([0, 255, 256, 65535, 65536, U64_MAX, U64_MAX + 1]))
FIXED = (VelocityCommand, Odometry, TruePose, ServoState, Health)


def _field_strategy(name: str, kind: str):
    if name.endswith("stamp_ns"):
        return any_stamp
    if name in ("seq", "frame_seq", "received", "sent", "rejected", "dropped", "rejected_sender", "silent", "frozen"):
        return st.one_of(any_u64, any_int)
    if kind == "float":
        return any_float
    if kind == "bool":
        return st.booleans()
    if kind == "bytes":
        return st.binary(max_size=20)
    return any_int


def _fixed_message(cls):
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    kinds = {f.name: getattr(hints[f.name], "__name__", str(hints[f.name])) for f in dataclasses.fields(cls)}
    return st.builds(cls, **{name: _field_strategy(name, kind) for name, kind in kinds.items()})


def _same(a: object, b: object) -> bool:
    if isinstance(a, Health):  # the process name is NUL padded (and cut) to its 15 bytes on the wire
        import dataclasses

        a, b = (dataclasses.replace(m, process=m.process[:15].rstrip(b"\0")) for m in (a, b))
    if isinstance(a, PointTracks):
        return (a.stamp_ns, a.seq, a.camera_id, a.ids) == (b.stamp_ns, b.seq, b.camera_id, b.ids) and bool(
            np.array_equal(a.uv, b.uv)
        )
    return a == b


def _round_trips(msg: object) -> None:
    """Encode raises MessageError or gives bytes that decode to the same message."""
    try:
        raw = msg.encode()
    except MessageError:
        return
    assert _same(type(msg).decode(raw), msg)


@pytest.mark.parametrize("cls", FIXED, ids=lambda c: c.__name__)
def test_fixed_messages_encode_any_field_value_or_refuse_it(cls: type[FixedMessage]) -> None:
    @settings(derandomize=True, max_examples=300, deadline=None)
    @given(_fixed_message(cls))
    def check(msg) -> None:
        _round_trips(msg)

    check()


def _tracks_strategy():
    coords = st.one_of(any_float, st.floats(-1e5, 1e5))
    return st.builds(
        lambda stamp, seq, cam, ids, data: PointTracks(
            stamp, seq, cam, tuple(ids), np.array([[data.draw(coords), data.draw(coords)] for _ in ids]).reshape(-1, 2)
        ),
        any_stamp,
        st.one_of(any_u64, any_int),
        st.one_of(st.integers(0, 65535), any_int),
        st.lists(st.one_of(st.integers(0, 2**32 - 1), any_int), max_size=70),  # both the struct and numpy paths
        st.data(),
    )


@settings(derandomize=True, max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_tracks_strategy())
def test_tracks_encode_any_value_or_refuse_it(msg: PointTracks) -> None:
    _round_trips(msg)


def test_tracks_at_the_array_bounds_round_trip() -> None:
    for n in (0, 4096):
        msg = PointTracks(2**63 - 1, U64_MAX, 65535, tuple(range(n)), np.full((n, 2), 1e5))
        _round_trips(msg)
        assert PointTracks.decode(msg.encode()).seq == U64_MAX
    with pytest.raises(MessageError, match="at most 4096"):
        PointTracks(0, 0, 0, tuple(range(4097)), np.zeros((4097, 2))).encode()


@settings(derandomize=True, max_examples=300, deadline=None)
@given(any_stamp, any_int, st.booleans(), st.booleans(), st.booleans(), st.binary(max_size=70), any_int)
def test_can_frames_encode_any_value_or_refuse_it(stamp, arb, ext, rtr, err, data, sender) -> None:
    _round_trips(CanFrameMsg(stamp, arb, ext, rtr, err, data, sender))


@settings(derandomize=True, max_examples=200, deadline=None)
@given(any_stamp, any_int, any_int, st.integers(0, 70_000), st.integers(0, 3), st.data())
def test_images_encode_any_value_or_refuse_it(stamp, seq, cam, width, height, data) -> None:
    size = width * height if width * height <= 4096 and data.draw(st.booleans()) else data.draw(st.integers(0, 64))
    _round_trips(ImageMsg(stamp, seq, cam, width, height, bytes(size)))


def _valid_payloads() -> list[bytes]:
    return [
        *(m.encode() for m in _fixed_samples()),
        PointTracks(1, 2, 0, (0, 1, 2, 3), np.arange(8.0).reshape(4, 2)).encode(),
        PointTracks(1, 2, 0, tuple(range(70)), np.ones((70, 2))).encode(),
        CanFrameMsg(5, 0x123, False, False, False, b"\x01\x02", 77).encode(),
        ImageMsg(1, 2, 0, 4, 3, bytes(range(12))).encode(),
    ]


ALL_CODECS = (PointTracks, *FIXED, CanFrameMsg, ImageMsg)


@settings(derandomize=True, max_examples=1000, deadline=None)
@given(st.sampled_from(_valid_payloads()), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6))
@example(_valid_payloads()[0], [])
def test_mutated_payloads_decode_to_a_valid_message_or_a_message_error(payload: bytes, flips) -> None:
    """Copies of real messages with bytes changed (the issue's fuzzing): decode raises MessageError or
    gives a message that encodes again and decodes to itself; nothing else is ever raised."""
    raw = bytearray(payload)
    for at, value in flips:
        raw[at % len(raw)] = value
    for cls in ALL_CODECS:
        try:
            msg = cls.decode(bytes(raw))
        except MessageError:
            continue
        assert _same(cls.decode(msg.encode()), msg)


@settings(derandomize=True, max_examples=500, deadline=None)
@given(st.sampled_from([int(k) for k in range(1, 9)]), st.binary(max_size=120))
def test_random_bodies_behind_a_valid_header_never_crash_the_decoders(kind: int, body: bytes) -> None:
    raw = bytes([kind, 1]) + body
    for cls in ALL_CODECS:
        try:
            msg = cls.decode(raw)
        except MessageError:
            continue
        assert _same(cls.decode(msg.encode()), msg)


def test_health_counters_saturate_at_the_wire_width() -> None:
    h = Health(1, 2**65, 0, b"servo", 2**64, U64_MAX + 5, -3, 2**70, 1.0, 2**64, -1, U64_MAX + 1)
    assert (h.seq, h.received, h.sent, h.rejected, h.dropped) == (U64_MAX, U64_MAX, U64_MAX, 0, U64_MAX)
    assert (h.rejected_sender, h.silent, h.frozen) == (U64_MAX, 0, U64_MAX)
    assert _same(Health.decode(h.encode()), h)
    assert saturate_u64(2**200) == U64_MAX and saturate_u64(-1) == 0 and saturate_u64(7) == 7


@pytest.mark.parametrize("value", [0, 1, 2**63, U64_MAX - 1, U64_MAX])
def test_health_v2_counters_at_their_boundaries_round_trip(value: int) -> None:
    h = Health(2**63 - 1, value, 2, b"base", value, value, value, value, 50.0, value, value, value)
    back = Health.decode(h.encode())
    assert (back.rejected_sender, back.silent, back.frozen, back.seq) == (value,) * 4


def test_a_version_1_health_still_decodes_with_the_new_counters_zero() -> None:
    """Recordings made before version 2 hold version 1 Health: the same fields up to rate_hz."""
    v1 = struct.pack("<BBqQB15sQQQQd", 5, 1, 10, 2, 1, b"servo", 3, 4, 5, 6, 30.0)
    h = Health.decode(v1)
    assert (h.seq, h.process_name, h.received, h.dropped, h.rate_hz) == (2, "servo", 3, 6, 30.0)
    assert (h.rejected_sender, h.silent, h.frozen) == (0, 0, 0)
    assert Health.decode(h.encode()) == h  # written again as version 2
    for bad in (v1[:-1], v1 + b"\0", struct.pack("<BBqQB15sQQQQd", 5, 1, 10, 2, 7, b"x", 0, 0, 0, 0, 1.0)):
        with pytest.raises(MessageError):
            Health.decode(bad)  # a wrong size, a level that is no HealthLevel
    with pytest.raises(MessageError, match="codec version 3"):
        Health.decode(bytes([5, 3]) + h.encode()[2:])


def test_a_version_1_servo_state_still_decodes_saying_nothing_of_odometry_or_tilt() -> None:
    """Recordings made before version 2 hold version 1 ServoState: the same fields up to disagreement."""
    from wmr_hil.messages import LevelCode, OdometryCode

    body = (10, 2, 9, 1, 1, True, 4, 0, 1.5, 0.01, 0.02, 0.03, 1.0, 0.0, 0.0, 0.5, 0.4, 0.0)
    v1 = struct.pack("<BBqQqBB?HHdddddddddd", 4, 1, *body)
    state = ServoState.decode(v1)
    assert (state.seq, state.t, state.e_tx) == (2, 1.5, 0.02)
    assert (state.odometry, state.level) == (OdometryCode.UNKNOWN, LevelCode.OFF)
    assert ServoState.decode(state.encode()) == state  # written again as version 2
    with pytest.raises(MessageError):
        ServoState.decode(v1[:-1])
    measured = state.__class__(*body, OdometryCode.MEASURED, 0.01, 0.002, 0.033, 1e-4, 2e-5,
                               LevelCode.RESOLVED, 0.01, -0.002, 1e-4, 0.0)  # fmt: skip
    assert ServoState.decode(measured.encode()) == measured
    wire = measured.encode()
    k = len(wire) - (5 * 8 + 1 + 4 * 8) - 1  # the odometry code: before 5 doubles, the level code, 4 doubles
    with pytest.raises(MessageError, match="OdometryCode"):
        ServoState.decode(wire[:k] + bytes([7]) + wire[k + 1 :])


def test_a_value_beyond_its_field_is_a_message_error_not_struct_error() -> None:
    with pytest.raises(MessageError, match="wire range"):
        VelocityCommand(1, 2**64, 0.0, 0.0, 1, 1).encode()
    with pytest.raises(MessageError, match="wire range"):
        VelocityCommand(2**63, 1, 0.0, 0.0, 1, 1).encode()
    with pytest.raises(MessageError, match="wire range"):
        PointTracks(1, 1, 70_000, (), np.zeros((0, 2))).encode()


def test_reason_keys_leave_out_the_numbers() -> None:
    assert reason_key("VelocityCommand: payload is 13 bytes, expected 50") == reason_key(
        "VelocityCommand: payload is 49 bytes, expected 50"
    )
    assert reason_key("Odometry: x is not finite (nan)") == reason_key("Odometry: x is not finite (inf)")
    assert reason_key("CanFrameMsg: arbitration id 0x800 out of range") == "CanFrameMsg: arbitration id # out of range"
    assert reason_key("a: codec version 9") != reason_key("a: message type 9")


def test_ten_thousand_random_payloads_log_a_handful_of_lines_per_reason(caplog: pytest.LogCaptureFixture) -> None:
    """The "first 5 per reason" rule keyed on text with numbers in it: 10,000 random payloads gave
    ~2,400 warning lines. Keyed on the reason, then once per power of ten, it is a handful each."""
    rng = np.random.default_rng(17)
    valid = _valid_payloads()
    counters = {cls: RejectCounter(logging.getLogger(f"fuzz.{cls.__name__}")) for cls in ALL_CODECS}
    with caplog.at_level(logging.WARNING, logger="fuzz"):
        for k in range(10_000):
            if k % 2:
                raw = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
            else:  # a real message with a few bytes changed
                raw = bytearray(valid[k % len(valid)])
                for at in rng.integers(0, len(raw), 3):
                    raw[at] = int(rng.integers(0, 256))
                raw = bytes(raw)
            for cls, counter in counters.items():
                counter.decode(cls, raw, "wmr/fuzz")
    lines = [r for r in caplog.records if r.name.startswith("fuzz")]
    per_reason: dict[tuple[str, str], int] = {}
    for r in lines:
        key = (r.name, reason_key(r.getMessage().split(": ", 1)[1].split(" (", 1)[0]))
        per_reason[key] = per_reason.get(key, 0) + 1
    reasons = sum(len(c.by_reason) for c in counters.values())
    print(f"\n10,000 payloads x {len(counters)} codecs: {len(lines)} warning lines, {reasons} reasons")
    assert max(per_reason.values()) <= 5 + 3  # the first 5, then at 100, 1,000 and 10,000
    assert sum(c.total for c in counters.values()) > 50_000
    assert len(lines) <= 8 * reasons
