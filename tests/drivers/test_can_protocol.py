"""The DBC and its codec: frames checked byte by byte against hand-computed values."""

from __future__ import annotations

import math
import subprocess
import sys

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st
from wmr_hil.drivers.can_protocol import (
    DBC_PATH,
    BaseProtocol,
    DriveState,
    counter_accepted,
    crc8_sae_j1850,
    load_database,
    pack_reference,
)

from wmr_hil.errors import MessageError
from wmr_hil.kinematics.drive import DriveKind


def crc8_bitwise(data: bytes) -> int:
    """Reference CRC-8/SAE-J1850, bit by bit: poly x^8+x^4+x^3+x^2+1 (0x1D), init 0xFF, xorout 0xFF."""
    crc = 0xFF
    for byte in data:
        for bit in range(7, -1, -1):
            top = ((crc >> 7) ^ (byte >> bit)) & 1
            crc = ((crc << 1) & 0xFF) ^ (0x1D if top else 0)
    return crc ^ 0xFF


def test_crc_check_value() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogue's check value of CRC-8/SAE-J1850


@given(st.binary(max_size=16))
def test_crc_matches_the_bitwise_reference(data: bytes) -> None:
    assert crc8_sae_j1850(data) == crc8_bitwise(data)


def test_synchro_command_bytes_by_hand() -> None:
    # v = 0.5 m/s -> 500 = 0x01F4 -> F4 01; w = -0.1 rad/s -> -100 = 0xFF9C -> 9C FF;
    # byte 4: Enable (bit 0) = 01; byte 5: 00; byte 6: Counter 3 = 03; byte 7: CRC over those 7 bytes.
    msg = BaseProtocol(DriveKind.SYNCHRO).encode_command(0.5, -0.1, enable=True, counter=3)
    body = bytes.fromhex("f4019cff010003")
    assert crc8_bitwise(body) == 0x8D
    assert (msg.arbitration_id, msg.is_extended_id) == (0x100, False)
    assert bytes(msg.data) == body + b"\x8d"
    raw = {"DriveSpeed": 500, "SteerRate": -100, "Enable": 1, "ClearFault": 0, "Counter": 3, "Checksum": 0}
    reference = BaseProtocol(DriveKind.SYNCHRO).command_message
    assert pack_reference(reference, raw) == body + b"\x00"  # the reference path: the checksum byte left 0


def test_frame_decodes_with_plain_cantools() -> None:
    db = load_database()
    msg = BaseProtocol(DriveKind.DIFFERENTIAL).encode_command(-2.5, 7.25, enable=True, counter=15)
    decoded = db.decode_message(msg.arbitration_id, msg.data)
    assert decoded["LeftWheelSpeed"] == pytest.approx(-2.5)
    assert decoded["RightWheelSpeed"] == pytest.approx(7.25)
    assert (decoded["Enable"], decoded["Counter"]) == (1, 15)


def test_counter_wraps_modulo_16() -> None:
    proto = BaseProtocol(DriveKind.SYNCHRO)
    assert proto.encode_command(0, 0, enable=False, counter=17).data[6] == 1


def test_bad_checksum_is_rejected() -> None:
    proto = BaseProtocol(DriveKind.SYNCHRO)
    data = bytearray(proto.encode_command(0.1, 0.0, enable=True, counter=0).data)
    data[0] ^= 0x01
    with pytest.raises(MessageError, match="checksum"):
        proto.decode_command(can.Message(arbitration_id=0x100, data=bytes(data), is_extended_id=False))


@pytest.mark.parametrize(("a", "b"), [(math.nan, 0.0), (0.0, math.inf), (5.001, 0.0), (0.0, -10.5)])
def test_values_outside_the_dbc_are_not_encoded(a: float, b: float) -> None:
    with pytest.raises(MessageError):
        BaseProtocol(DriveKind.SYNCHRO).encode_command(a, b, enable=True, counter=0)


@pytest.mark.parametrize("kind", list(DriveKind))
@given(speed=st.floats(-30, 30), position=st.integers(-(2**40), 2**40), counter=st.integers(0, 100))
def test_feedback_round_trip(kind: DriveKind, speed: float, position: int, counter: int) -> None:
    proto = BaseProtocol(kind)
    for axis in "ab":
        fb = proto.decode_feedback(proto.encode_feedback(axis, speed, position, counter))
        assert fb.axis == axis
        assert fb.speed == pytest.approx(speed, abs=5e-4)
        assert (fb.position_raw - position) % 2**32 == 0  # wraps like the int32 on the wire
        assert fb.counter == counter % 16


def test_status_round_trip() -> None:
    proto = BaseProtocol(DriveKind.DIFFERENTIAL)
    msg = proto.encode_status(
        DriveState.TIMEOUT, cmd_timeout=True, faults=("FaultEncoder",), rejected_cmds=300, counter=4
    )
    st_ = proto.decode_status(msg)
    assert st_.state is DriveState.TIMEOUT and st_.cmd_timeout and st_.kinematics is DriveKind.DIFFERENTIAL
    assert st_.faults == ("FaultEncoder",) and st_.rejected_cmds == 300 % 256
    assert st_.supply_voltage == pytest.approx(24.0)


@pytest.mark.parametrize(
    ("last", "new", "ok"), [(None, 9, True), (3, 4, True), (15, 0, True), (3, 6, True), (3, 3, False), (3, 7, False)]
)
def test_counter_rule(last: int | None, new: int, ok: bool) -> None:
    assert counter_accepted(last, new, max_jump=3) is ok


def test_cantools_decodes_a_candump_capture() -> None:
    proto = BaseProtocol(DriveKind.SYNCHRO)
    frames = [
        proto.encode_command(0.5, -0.1, enable=True, counter=3),
        proto.encode_feedback("a", 0.25, 12345, 1),
        proto.encode_status(DriveState.ENABLED, cmd_timeout=False, counter=2),
    ]
    log = "".join(
        f"(1700000000.{i:06d}) vcan0 {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}\n"
        for i, m in enumerate(frames)
    )
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(DBC_PATH)],
        input=log,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "SYNCHRO_CMD" in out and "DriveSpeed: 0.5 m/s" in out and "SteerRate: -0.1 rad/s" in out
    assert "DriveDistance: 1.2345" in out  # 12345 x 0.0001 m (printed with float rounding)
    assert "DriveState: ENABLED" in out


def _cantools_frame(message, raw: dict[str, int]) -> bytes | str:
    """What the reference (cantools alone) makes of ``raw``: the frame's bytes, or the fact that it refused."""
    try:
        data = bytearray(pack_reference(message, raw))
    except MessageError:
        return "refused"
    data[7] = crc8_sae_j1850(data[:7])
    return bytes(data)


_ENCODABLE = [m for m in load_database().messages if m.frame_id in BaseProtocol(DriveKind.SYNCHRO)._packers]


@pytest.mark.parametrize("message", _ENCODABLE, ids=lambda m: m.name)
@given(data=st.data())
def test_fast_packer_gives_cantools_bytes_or_leaves_it_to_cantools(message, data) -> None:
    """The per-frame packer is an exact shortcut: for raw values in and around every signal's range
    (and past its bits), the frame is cantools' bytes, or the packer declines and cantools decides;
    a value cantools refuses is never packed."""
    protocol = BaseProtocol(DriveKind.SYNCHRO)
    packer = protocol._packers[message.frame_id]
    raw = {}
    for sig in message.signals:
        lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        edges = [lo - 1, lo, 0, hi, hi + 1]
        for limit in (sig.minimum, sig.maximum):  # the DBC's range, in raw counts, and its neighbours
            if limit is not None:
                at = round((limit - sig.offset) / sig.scale)
                edges += [at - 1, at, at + 1]
        raw[sig.name] = data.draw(st.one_of(st.integers(lo, hi), st.sampled_from(edges), st.integers(-(2**40), 2**40)))
    raw["Checksum"] = 0
    expected = _cantools_frame(message, raw)
    packed = packer.pack(raw)
    if packed is not None:
        data_bytes = bytearray(packed)
        data_bytes[7] = crc8_sae_j1850(data_bytes[:7])
        assert bytes(data_bytes) == expected
    try:
        got = bytes(protocol._frame(message, {k: v for k, v in raw.items() if k != "Checksum"}).data)
    except MessageError:
        got = "refused"
    assert got == expected


def test_fast_packer_declines_what_it_cannot_check() -> None:
    message = BaseProtocol(DriveKind.SYNCHRO).command_message
    packer = BaseProtocol(DriveKind.SYNCHRO)._packers[message.frame_id]
    good = {"DriveSpeed": 100, "SteerRate": -100, "Enable": 1, "ClearFault": 0, "Counter": 3, "Checksum": 0}
    assert packer.pack(good) is not None
    assert packer.pack({**good, "DriveSpeed": 100.0}) is None  # a float: cantools' call
    assert packer.pack({k: v for k, v in good.items() if k != "Counter"}) is None  # a missing signal
    assert packer.pack({**good, "Typo": 1}) is None  # an unknown one
    assert packer.pack({**good, "DriveSpeed": 5001}) is None  # past the DBC's +-5 m/s
