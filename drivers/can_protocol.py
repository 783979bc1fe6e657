"""The base's CAN protocol (drivers/wmr_base.dbc), encoded and decoded with cantools.

Frames (classic CAN, 11-bit ids, Intel byte order; see the DBC's comments)::

    0x100 SYNCHRO_CMD       host -> base  DriveSpeed 0.001 m/s, SteerRate 0.001 rad/s (int16), Enable, ClearFault
    0x101 DIFF_CMD          host -> base  LeftWheelSpeed, RightWheelSpeed 0.001 rad/s (int16), Enable, ClearFault
    0x180 SYNCHRO_FB_DRIVE  base -> host  DriveSpeed 0.001 m/s (int16), DriveDistance 0.1 mm (int32, wraps)
    0x181 SYNCHRO_FB_STEER  base -> host  SteerRate 0.001 rad/s (int16), SteerAngle 0.1 mrad (int32, wraps)
    0x182 DIFF_FB_LEFT      base -> host  WheelSpeed 0.001 rad/s (int16), WheelAngle 0.1 mrad (int32, wraps)
    0x183 DIFF_FB_RIGHT     base -> host  (as left)
    0x1F0 BASE_STATUS       base -> host  DriveState, CmdTimeout, Kinematics, fault bits, RejectedCmds, SupplyVoltage

Every frame carries a 4-bit rolling ``Counter`` (byte 6, bits 0-3) and a ``Checksum`` (byte 7):
CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, not reflected, xorout 0xFF) over bytes 0-6.

The two axes of a drive are called ``a`` and ``b``: synchro (drive m/s, steer rad/s), differential
(left rad/s, right rad/s), as in ``wmr_hil.kinematics.drive``. Values are converted to raw integers
here and encoded with ``scaling=False`` so that wrapping positions stay exact; cantools' strict mode
then rejects anything outside the DBC's ranges (``pack_reference``, the path to read first). Frames
whose signals are plain Intel integers (the command and feedback frames) take a shortcut,
``_RawPacker``: the same checks and bytes as cantools' strict encode at under half its cost (10.6-12.5
-> 4.5-5.7 us a command frame), with ``pack_reference`` deciding whatever it declines;
tests/drivers/test_can_protocol.py holds the two equal.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import can
import cantools
import cantools.database
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

from wmr_hil.errors import MessageError
from wmr_hil.kinematics.drive import DriveKind

DBC_PATH = Path(__file__).with_name("wmr_base.dbc")
COUNTER_MODULO = 16
POSITION_BITS = 32


class DriveState(IntEnum):
    DISABLED = 0
    ENABLED = 1
    TIMEOUT = 2
    FAULT = 3


FAULT_SIGNALS = ("FaultOvercurrent", "FaultOvertemp", "FaultEncoder", "FaultUndervoltage", "FaultEStop")


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()


def crc8_sae_j1850(data: bytes | bytearray) -> int:
    """CRC-8/SAE-J1850 of ``data``: poly 0x1D, init 0xFF, no reflection, xorout 0xFF (check 0x4B)."""
    crc = 0xFF
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc ^ 0xFF


def counter_accepted(last: int | None, counter: int, max_jump: int = 3) -> bool:
    """Whether a rolling counter follows ``last``: it must advance by 1..max_jump (mod 16).

    ``last`` None (first frame, or after a timeout) accepts any counter. A repeated counter means a
    frozen sender; a larger jump means lost frames or a second sender.
    """
    if last is None:
        return True
    return 1 <= (counter - last) % COUNTER_MODULO <= max_jump


def load_database(path: str | Path = DBC_PATH) -> Database:
    """The protocol's DBC as a cantools database."""
    db = cantools.database.load_file(str(path))
    if not isinstance(db, Database):
        raise MessageError(f"{path} is not a CAN database")
    return db


@dataclass(frozen=True)
class WheelCommandFrame:
    """A decoded command frame (physical units)."""

    a: float
    b: float
    enable: bool
    clear_fault: bool
    counter: int


@dataclass(frozen=True)
class AxisFeedback:
    """One decoded feedback frame: axis ``"a"`` or ``"b"``, speed, raw wrapping position and its scale."""

    axis: str
    speed: float
    position_raw: int
    position_scale: float
    counter: int


@dataclass(frozen=True)
class BaseStatus:
    """A decoded BASE_STATUS frame."""

    state: DriveState
    cmd_timeout: bool
    kinematics: DriveKind
    faults: tuple[str, ...]  # names of the fault bits that are set
    rejected_cmds: int
    supply_voltage: float
    counter: int


_KIND_CODE = {DriveKind.SYNCHRO: 0, DriveKind.DIFFERENTIAL: 1}
_FRAMES = {
    DriveKind.SYNCHRO: ("SYNCHRO_CMD", ("DriveSpeed", "SteerRate"), "SYNCHRO_FB_DRIVE", "SYNCHRO_FB_STEER"),
    DriveKind.DIFFERENTIAL: ("DIFF_CMD", ("LeftWheelSpeed", "RightWheelSpeed"), "DIFF_FB_LEFT", "DIFF_FB_RIGHT"),
}
_FB_SIGNALS = {
    "SYNCHRO_FB_DRIVE": ("DriveSpeed", "DriveDistance"),
    "SYNCHRO_FB_STEER": ("SteerRate", "SteerAngle"),
    "DIFF_FB_LEFT": ("WheelSpeed", "WheelAngle"),
    "DIFF_FB_RIGHT": ("WheelSpeed", "WheelAngle"),
}


def _raw(message: DbcMessage, signal: str, value: float) -> int:
    """``value`` in the signal's raw integer units; MessageError if outside the DBC's range or not finite."""
    sig = message.get_signal_by_name(signal)
    if not math.isfinite(value):
        raise MessageError(f"{message.name}.{signal}: value {value} is not finite")
    if (sig.minimum is not None and value < sig.minimum) or (sig.maximum is not None and value > sig.maximum):
        raise MessageError(f"{message.name}.{signal}: {value:g} is outside [{sig.minimum:g}, {sig.maximum:g}]")
    return round((value - sig.offset) / sig.scale)


def pack_reference(message: DbcMessage, raw: dict[str, int]) -> bytes:
    """The data bytes of ``message`` carrying the raw signal values ``raw``, as cantools encodes them
    (strict: every signal given, each within its bits and the DBC's range); MessageError if it refuses."""
    try:
        return message.encode(raw, scaling=False, strict=True)
    except (cantools.database.EncodeError, ValueError, KeyError) as err:
        raise MessageError(f"{message.name}: {err}") from err


class _RawPacker:
    """``pack_reference`` (cantools' strict encode) for the frames it can do exactly:
    every signal Intel (little-endian) integer without a value table, no multiplexing.

    cantools spends ~7 us a frame on its strict checks and bitstruct (in the running loop ~3x that),
    and the driver encodes a command frame for every camera frame. ``pack`` makes the same checks
    with the same arithmetic (the raw value within the signal's bits; ``raw * scale + offset`` within
    the DBC's [minimum, maximum] widened by |scale| * 1e-6, as cantools does) and ORs the raw values
    into one little-endian integer. Anything it does not accept is left to cantools, which raises its
    own error for it (or encodes what this did not expect), so the outcome is cantools' in every case.
    """

    def __init__(self, message: DbcMessage) -> None:
        if message.is_multiplexed() or message.is_container:
            raise ValueError(f"{message.name}: multiplexed or container")
        specs = []
        for sig in message.signals:
            conv = sig.conversion
            if sig.byte_order != "little_endian" or conv.choices or conv.is_float:
                raise ValueError(f"{message.name}.{sig.name}: not a plain Intel integer signal")
            bits = sig.length
            low, high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if sig.is_signed else (0, (1 << bits) - 1)
            slack = abs(conv.scale) * 1e-6
            minimum = -math.inf if sig.minimum is None else sig.minimum - slack
            maximum = math.inf if sig.maximum is None else sig.maximum + slack
            specs.append((sig.name, sig.start, (1 << bits) - 1, low, high, conv.scale, conv.offset, minimum, maximum))
        self._specs = tuple(specs)
        self._length = message.length

    def pack(self, raw: dict[str, int]) -> bytes | None:
        """The frame's data bytes, or None for ``pack_reference`` to decide."""
        if len(raw) != len(self._specs):
            return None
        word = 0
        for name, start, mask, low, high, scale, offset, minimum, maximum in self._specs:
            value = raw.get(name)
            if type(value) is not int or not low <= value <= high:
                return None
            if not minimum <= value * scale + offset <= maximum:
                return None
            word |= (value & mask) << start
        return word.to_bytes(self._length, "little")


def wrap_position_raw(raw: int) -> int:
    """A position count wrapped into the signed 32-bit range of the feedback frames."""
    half = 1 << (POSITION_BITS - 1)
    return (raw + half) % (1 << POSITION_BITS) - half


class BaseProtocol:
    """Encoder/decoder of the frames of one drive kind. Stateless; counters are the caller's."""

    def __init__(self, kind: DriveKind, db: Database | None = None) -> None:
        self.kind = kind
        self.db = db or load_database()
        cmd, self._cmd_signals, fb_a, fb_b = _FRAMES[kind]
        self.command_message = self.db.get_message_by_name(cmd)
        self.feedback_messages = {"a": self.db.get_message_by_name(fb_a), "b": self.db.get_message_by_name(fb_b)}
        self.status_message = self.db.get_message_by_name("BASE_STATUS")
        self._axis_by_id = {m.frame_id: axis for axis, m in self.feedback_messages.items()}
        self._packers: dict[int, _RawPacker] = {}
        for message in self.db.messages:
            with contextlib.suppress(ValueError):  # not one _RawPacker can do: cantools encodes it
                self._packers[message.frame_id] = _RawPacker(message)

    @property
    def command_id(self) -> int:
        return self.command_message.frame_id

    @property
    def feedback_ids(self) -> dict[str, int]:
        return {axis: m.frame_id for axis, m in self.feedback_messages.items()}

    @property
    def status_id(self) -> int:
        return self.status_message.frame_id

    def command_limits(self) -> tuple[float, float]:
        """Largest |a| and |b| a command frame can carry (the DBC's ranges)."""
        a, b = (self.command_message.get_signal_by_name(s) for s in self._cmd_signals)
        return (min(-a.minimum, a.maximum), min(-b.minimum, b.maximum))

    def _frame(self, message: DbcMessage, raw: dict[str, int]) -> can.Message:
        raw = {**raw, "Checksum": 0}
        packer = self._packers.get(message.frame_id)
        packed = packer.pack(raw) if packer is not None else None
        if packed is None:
            packed = pack_reference(message, raw)
        data = bytearray(packed)
        data[7] = crc8_sae_j1850(data[:7])
        return can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=bytes(data))

    def _checked(self, message: DbcMessage, msg: can.Message) -> dict[str, int]:
        if msg.arbitration_id != message.frame_id or msg.is_extended_id or msg.is_remote_frame:
            raise MessageError(f"frame {msg.arbitration_id:#x} is not {message.name}")
        data = bytes(msg.data)
        if len(data) != message.length:
            raise MessageError(f"{message.name}: {len(data)} data bytes, expected {message.length}")
        expected = crc8_sae_j1850(data[:7])
        if data[7] != expected:
            raise MessageError(f"{message.name}: checksum {data[7]:#04x}, expected {expected:#04x}")
        return message.decode(data, decode_choices=False, scaling=False)  # type: ignore[return-value]

    def encode_command(
        self, a: float, b: float, *, enable: bool, counter: int, clear_fault: bool = False
    ) -> can.Message:
        m = self.command_message
        sa, sb = self._cmd_signals
        raw = {
            sa: _raw(m, sa, a),
            sb: _raw(m, sb, b),
            "Enable": int(enable),
            "ClearFault": int(clear_fault),
            "Counter": counter % COUNTER_MODULO,
        }
        return self._frame(m, raw)

    def decode_command(self, msg: can.Message) -> WheelCommandFrame:
        m = self.command_message
        raw = self._checked(m, msg)
        sa, sb = (m.get_signal_by_name(s) for s in self._cmd_signals)
        return WheelCommandFrame(
            raw[sa.name] * sa.scale,
            raw[sb.name] * sb.scale,
            bool(raw["Enable"]),
            bool(raw["ClearFault"]),
            int(raw["Counter"]),
        )

    def encode_feedback(self, axis: str, speed: float, position_raw: int, counter: int) -> can.Message:
        m = self.feedback_messages[axis]
        speed_signal, position_signal = _FB_SIGNALS[m.name]
        raw = {
            speed_signal: _raw(m, speed_signal, speed),
            position_signal: wrap_position_raw(position_raw),
            "Counter": counter % COUNTER_MODULO,
        }
        return self._frame(m, raw)

    def position_scale(self, axis: str) -> float:
        m = self.feedback_messages[axis]
        return float(m.get_signal_by_name(_FB_SIGNALS[m.name][1]).scale)

    def feedback_axis(self, arbitration_id: int) -> str | None:
        """``"a"``/``"b"`` if the id is one of this drive's feedback frames, else None."""
        return self._axis_by_id.get(arbitration_id)

    def decode_feedback(self, msg: can.Message) -> AxisFeedback:
        axis = self._axis_by_id.get(msg.arbitration_id)
        if axis is None:
            raise MessageError(f"frame {msg.arbitration_id:#x} is not a {self.kind.value} feedback frame")
        m = self.feedback_messages[axis]
        raw = self._checked(m, msg)
        speed_signal, position_signal = (m.get_signal_by_name(s) for s in _FB_SIGNALS[m.name])
        return AxisFeedback(
            axis,
            raw[speed_signal.name] * speed_signal.scale,
            int(raw[position_signal.name]),
            float(position_signal.scale),
            int(raw["Counter"]),
        )

    def encode_status(
        self,
        state: DriveState,
        *,
        cmd_timeout: bool,
        faults: tuple[str, ...] = (),
        rejected_cmds: int = 0,
        supply_voltage: float = 24.0,
        counter: int = 0,
    ) -> can.Message:
        m = self.status_message
        unknown = set(faults) - set(FAULT_SIGNALS)
        if unknown:
            raise MessageError(f"BASE_STATUS: unknown faults {sorted(unknown)}")
        raw = {
            "DriveState": int(state),
            "CmdTimeout": int(cmd_timeout),
            "Kinematics": _KIND_CODE[self.kind],
            **{f: int(f in faults) for f in FAULT_SIGNALS},
            "RejectedCmds": rejected_cmds % 256,
            "SupplyVoltage": _raw(m, "SupplyVoltage", supply_voltage),
            "Counter": counter % COUNTER_MODULO,
        }
        return self._frame(m, raw)

    def decode_status(self, msg: can.Message) -> BaseStatus:
        m = self.status_message
        raw = self._checked(m, msg)
        kinds = {code: kind for kind, code in _KIND_CODE.items()}
        try:
            state = DriveState(raw["DriveState"])
            kind = kinds[raw["Kinematics"]]
        except (ValueError, KeyError) as err:
            raise MessageError(f"BASE_STATUS: bad drive state or kinematics ({err})") from err
        return BaseStatus(
            state,
            bool(raw["CmdTimeout"]),
            kind,
            tuple(f for f in FAULT_SIGNALS if raw[f]),
            int(raw["RejectedCmds"]),
            raw["SupplyVoltage"] * m.get_signal_by_name("SupplyVoltage").scale,
            int(raw["Counter"]),
        )
