"""The AgileX frames byte by byte, against westonrobot/ugv_sdk's protocol v2 parser.

Every expected value is worked out by hand from ugv_sdk (commit 58436e9, v0.10.0):

* src/protocol_v2/agilex_protocol_v2.h: the ids (CAN_MSG_*_ID) and the frame structs, whose 16- and
  32-bit fields are struct16_t {high_byte, low_byte} and struct32_t {msb, high_byte, low_byte, lsb},
  so every field is big-endian on the wire;
* src/protocol_v2/agilex_msg_parser_v2.c, EncodeCanFrameV2 (case AgxMsgMotionCommand: ``(int16_t)(v *
  1000)``, high byte first; case AgxMsgControlModeConfig: ``mode`` in byte 0, DLC 8) and DecodeCanFrameV2
  (case CAN_MSG_SYSTEM_STATE_ID, CAN_MSG_MOTION_STATE_ID, CAN_MSG_ODOMETRY_ID,
  CAN_MSG_STATE_RESET_CONFIG_ID);
* include/ugv_sdk/details/interface/agilex_types.h (AgxControlMode, AgxVehicleState) and agilex_message.h
  (SYSTEM_ERROR_*_MASK).

``_sdk_*`` below are line-by-line Python transcriptions of those C decoders, the judge of the DBC's
decoding over random frames.
"""

from __future__ import annotations

import random

import can
import pytest
from wmr_hil.drivers.agilex import (
    BIT_RATE,
    ERROR_BITS,
    AgilexProtocol,
    ControlMode,
    SystemState,
    VehicleState,
    load_database,
    status_from_system_state,
)
from wmr_hil.drivers.can_protocol import DriveState

from wmr_hil.errors import MessageError
from wmr_hil.kinematics.drive import DriveKind

PROTOCOL = AgilexProtocol()


def _frame(frame_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=frame_id, is_extended_id=False, data=data)


def _int16(high: int, low: int) -> int:
    """(int16_t)((uint16_t)low | (uint16_t)high << 8)"""
    value = low | high << 8
    return value - 0x10000 if value & 0x8000 else value


def _sdk_motion_state(data: bytes) -> tuple[float, float, float, float]:
    """DecodeCanFrameV2, case CAN_MSG_MOTION_STATE_ID (and CAN_MSG_MOTION_COMMAND_ID)."""
    return tuple(_int16(data[2 * i], data[2 * i + 1]) / 1000.0 for i in range(4))  # type: ignore[return-value]


def _sdk_system_state(data: bytes) -> tuple[int, int, float, int]:
    """DecodeCanFrameV2, case CAN_MSG_SYSTEM_STATE_ID."""
    return data[0], data[1], _int16(data[2], data[3]) * 0.1, data[5] | data[4] << 8


def _sdk_odometry(data: bytes) -> tuple[int, int]:
    """DecodeCanFrameV2, case CAN_MSG_ODOMETRY_ID: (int32_t)(lsb | low << 8 | high << 16 | msb << 24)."""

    def int32(b: bytes) -> int:
        value = b[3] | b[2] << 8 | b[1] << 16 | b[0] << 24
        return value - (1 << 32) if value & 0x80000000 else value

    return int32(data[0:4]), int32(data[4:8])


def test_the_ids_are_ugv_sdks() -> None:
    ids = {m.name: m.frame_id for m in load_database().messages}
    assert ids == {
        "MOTION_COMMAND": 0x111,  # CAN_MSG_MOTION_COMMAND_ID
        "SYSTEM_STATE": 0x211,  # CAN_MSG_SYSTEM_STATE_ID
        "MOTION_STATE": 0x221,  # CAN_MSG_MOTION_STATE_ID
        "ODOMETRY": 0x311,  # CAN_MSG_ODOMETRY_ID
        "CTRL_MODE_CONFIG": 0x421,  # CAN_MSG_CTRL_MODE_CONFIG_ID
        "STATE_RESET_CONFIG": 0x441,  # CAN_MSG_STATE_RESET_CONFIG_ID
    }
    assert all(m.length == 8 and not m.is_extended_frame for m in load_database().messages)
    assert BIT_RATE == 500_000


@pytest.mark.parametrize(
    ("linear", "angular", "data"),
    [
        # The manual's example (Scout 2.0 v1.3.0, 3.3.1 note 3): forward at 0.15 m/s is 00 96 00 00 ...
        (0.15, 0.0, "0096000000000000"),
        # 0.15 * 1000 = 150 = 0x0096; -0.5 * 1000 = -500 = 0xFE0C (two's complement), high byte first
        (0.15, -0.5, "0096fe0c00000000"),
        # -1.5 m/s -> -1500 = 0xFA24; 1.234 rad/s -> 1234 = 0x04D2
        (-1.5, 1.234, "fa2404d200000000"),
        # the int16 ends: 32.767 -> 0x7FFF, -32.768 -> 0x8000
        (32.767, -32.768, "7fff800000000000"),
    ],
)
def test_motion_command_bytes(linear: float, angular: float, data: str) -> None:
    """EncodeCanFrameV2, case AgxMsgMotionCommand: lateral and steering 0 as ScoutBase sends them."""
    msg = PROTOCOL.encode_motion_command(linear, angular)
    assert msg.arbitration_id == 0x111 and not msg.is_extended_id and msg.dlc == 8
    assert bytes(msg.data) == bytes.fromhex(data)
    assert PROTOCOL.decode_motion_command(msg)[:2] == pytest.approx((linear, angular), abs=1e-12)


def test_a_command_beyond_int16_is_refused_not_wrapped() -> None:
    with pytest.raises(MessageError, match="MOTION_COMMAND"):
        PROTOCOL.encode_motion_command(32.768, 0.0)


def test_control_mode_bytes() -> None:
    """EncodeCanFrameV2, case AgxMsgControlModeConfig: mode in byte 0, reserved 0, DLC 8;
    EnableCommandedMode sends CONTROL_MODE_CAN = 0x01."""
    assert bytes(PROTOCOL.encode_control_mode(ControlMode.CAN).data) == bytes.fromhex("0100000000000000")
    assert bytes(PROTOCOL.encode_control_mode(ControlMode.STANDBY).data) == bytes(8)
    assert PROTOCOL.decode_control_mode(PROTOCOL.encode_control_mode(ControlMode.CAN)) == 1


def test_error_clear_bytes() -> None:
    """StateResetConfigFrame: error_clear_byte in byte 0 (DecodeCanFrameV2, CAN_MSG_STATE_RESET_CONFIG_ID)."""
    assert bytes(PROTOCOL.encode_error_clear(0).data) == bytes(8)
    assert bytes(PROTOCOL.encode_error_clear(2).data) == bytes.fromhex("0200000000000000")


def test_motion_state_decodes_as_the_sdk() -> None:
    """CAN_MSG_MOTION_STATE_ID: FF 38 -> -200 -> -0.2 m/s; 00 64 -> 100 -> 0.1 rad/s."""
    state = PROTOCOL.decode_motion_state(_frame(0x221, bytes.fromhex("ff38006400000000")))
    assert state == pytest.approx((-0.2, 0.1, 0.0, 0.0), abs=1e-12)


def test_system_state_decodes_as_the_sdk() -> None:
    """CAN_MSG_SYSTEM_STATE_ID: vehicle_state byte 0, control_mode byte 1, battery bytes 2-3 x 0.1 V
    (0x00FD = 253 -> 25.3 V), error_code = byte 5 | byte 4 << 8 (02 01 -> 0x0201: HL comm + battery
    fault), byte 7 the count."""
    state = PROTOCOL.decode_system_state(_frame(0x211, bytes.fromhex("000100fd0201002a")))
    assert state == pytest.approx(SystemState(0, 1, 25.3, 0x0201, 42))
    assert state.errors == ("BatteryFault", "HlCommError")
    # and the frame the simulated base sends for it is those bytes
    sent = PROTOCOL.encode_system_state(0, 1, 25.3, 0x0201, 42)
    assert bytes(sent.data) == bytes.fromhex("000100fd0201002a")


def test_each_error_bit_sits_where_the_sdks_mask_puts_it() -> None:
    """SYSTEM_ERROR_*_MASK of the big-endian word in bytes 4-5."""
    assert ERROR_BITS == {
        "BatteryFault": 0x0001,
        "BatteryWarning": 0x0002,
        "RcSignalLoss": 0x0004,
        "Motor1CommError": 0x0008,
        "Motor2CommError": 0x0010,
        "Motor3CommError": 0x0020,
        "Motor4CommError": 0x0040,
        "SteerEncoderError": 0x0080,
        "MotorDriverError": 0x0100,
        "HlCommError": 0x0200,
    }
    for name, mask in ERROR_BITS.items():
        data = bytes(PROTOCOL.encode_system_state(0, 1, 24.0, mask, 0).data)
        assert data[4:6] == mask.to_bytes(2, "big"), name
        assert PROTOCOL.decode_system_state(_frame(0x211, data)).errors == (name,)


def test_an_error_bit_no_mask_names_is_still_reported() -> None:
    state = PROTOCOL.decode_system_state(_frame(0x211, bytes.fromhex("0001000080000000")))
    assert state.error_code == 0x8000 and state.errors == ("ErrorBit15",)
    assert status_from_system_state(state, DriveKind.SYNCHRO).faults == ("ErrorBit15",)


def test_odometry_decodes_as_the_sdk() -> None:
    """CAN_MSG_ODOMETRY_ID: 00 12 D6 87 -> 1234567 mm left; FF FF FF FE -> -2 mm right."""
    data = bytes.fromhex("0012d687fffffffe")
    assert tuple(PROTOCOL.decode_odometry(_frame(0x311, data))) == (1234567, -2) == _sdk_odometry(data)
    assert bytes(PROTOCOL.encode_odometry(1234567, -2).data) == data
    # an odometer past 2^31 - 1 wraps as the base's int32 does
    assert PROTOCOL.decode_odometry(PROTOCOL.encode_odometry(2**31, 0)).left_mm == -(2**31)


def test_the_dbc_decodes_random_frames_as_the_sdks_parser() -> None:
    rng = random.Random(18)
    for _ in range(500):
        data = bytes(rng.getrandbits(8) for _ in range(8))
        assert tuple(PROTOCOL.decode_motion_state(_frame(0x221, data))) == pytest.approx(_sdk_motion_state(data))
        assert tuple(PROTOCOL.decode_odometry(_frame(0x311, data))) == _sdk_odometry(data)
        state = PROTOCOL.decode_system_state(_frame(0x211, data))
        vehicle, mode, voltage, error_code = _sdk_system_state(data)
        assert (state.vehicle_state, state.control_mode, state.error_code) == (vehicle, mode, error_code)
        if voltage >= 0:  # the SDK reads the battery as int16, the manual (and the DBC) as unsigned
            assert state.battery_voltage == pytest.approx(voltage)


def test_a_short_frame_is_refused() -> None:
    with pytest.raises(MessageError, match="2 data bytes, expected 8"):
        PROTOCOL.decode_odometry(_frame(0x311, b"\x00\x01"))


@pytest.mark.parametrize(
    ("vehicle", "mode", "errors", "state", "faults", "timeout"),
    [
        (VehicleState.NORMAL, ControlMode.CAN, 0, DriveState.ENABLED, (), False),
        (VehicleState.NORMAL, ControlMode.CAN, 0x0200, DriveState.TIMEOUT, (), True),  # the base's own timeout
        (VehicleState.NORMAL, ControlMode.CAN, 0x0006, DriveState.ENABLED, (), False),  # warnings: logged only
        (VehicleState.ESTOP, ControlMode.CAN, 0, DriveState.FAULT, ("EStop",), False),
        (VehicleState.EXCEPTION, ControlMode.CAN, 0x0108, DriveState.FAULT,
         ("SystemException", "Motor1CommError", "MotorDriverError"), False),
        (VehicleState.NORMAL, ControlMode.RC, 0, DriveState.FAULT, ("ControlModeRC",), False),
        (VehicleState.NORMAL, ControlMode.STANDBY, 0, DriveState.FAULT, ("ControlModeSTANDBY",), False),
    ],
)  # fmt: skip
def test_the_bases_state_as_the_drivers_status(vehicle, mode, errors, state, faults, timeout) -> None:
    status = status_from_system_state(SystemState(int(vehicle), int(mode), 24.0, errors, 0), DriveKind.SYNCHRO)
    assert (status.state, status.faults, status.cmd_timeout) == (state, faults, timeout)
