"""Every message the processes exchange, with its versioned binary wire codec.

Each payload starts with a 2-byte header ``<BB``: message type, codec version. The body is a fixed
little-endian ``struct`` layout (plus a counted array for tracks, frames and images). ``decode``
checks type, version, exact size, finiteness and ranges, and raises MessageError naming the first
problem; a node counts and logs the reason with ``RejectCounter`` and never acts on the payload.

Stamps are integer nanoseconds of CLOCK_REALTIME (``time.time_ns()``): all processes of a robot
share the host clock, so a command's ``frame_stamp_ns`` traces frame-to-wheel latency directly.
"""

from __future__ import annotations

import functools
import logging
import math
import re
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from enum import IntEnum
from operator import attrgetter
from typing import ClassVar, Self, TypeVar

import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import MessageError

_HEADER = struct.Struct("<BB")

#: Largest speeds a command may carry at all; the driver applies the robot's own, tighter limits.
MAX_ABS_V = 20.0  # m/s
MAX_ABS_W = 50.0  # rad/s
MAX_POINTS = 4096
MAX_PIXEL = 1e5

#: Largest value of a u64 wire counter (seq, Health's counters): a counter saturates here, it never wraps.
U64_MAX = 2**64 - 1


def saturate_u64(value: int) -> int:
    """``value`` clamped to 0..U64_MAX: what a u64 wire field can carry. Counters are Python ints
    that may grow past 64 bits (a sequence jump of 2**64 - 1 counted as dropped frames); the wire
    carries U64_MAX from there on, so a well-formed message never makes an encoder raise."""
    return 0 if value < 0 else min(value, U64_MAX)


def _pack_error(cls: str, err: struct.error) -> MessageError:
    """An out-of-range field found by struct while packing, as the MessageError callers expect."""
    return MessageError(f"{cls}: a field is out of its wire range ({err})")


class MessageType(IntEnum):
    TRACKS = 1
    COMMAND = 2
    ODOMETRY = 3
    SERVO_STATE = 4
    HEALTH = 5
    TRUE_POSE = 6
    IMAGE = 7
    CAN_FRAME = 8


def _check_header(payload: bytes | bytearray | memoryview, kind: MessageType, version: int, cls: str) -> None:
    if len(payload) < _HEADER.size:
        raise MessageError(f"{cls}: payload of {len(payload)} bytes is shorter than the header")
    got_kind, got_version = _HEADER.unpack_from(payload)
    if got_kind != kind:
        raise MessageError(f"{cls}: message type {got_kind} is not {int(kind)} ({kind.name})")
    if got_version != version:
        raise MessageError(f"{cls}: codec version {got_version}, this build reads version {version}")


def _check_size(payload: bytes | bytearray | memoryview, expected: int, cls: str) -> None:
    if len(payload) != expected:
        raise MessageError(f"{cls}: payload is {len(payload)} bytes, expected {expected}")


def _check_finite(cls: str, **values: float) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise MessageError(f"{cls}: {name} is not finite ({value})")


def _check_stamp(cls: str, **stamps: int) -> None:
    for name, value in stamps.items():
        if value < 0:
            raise MessageError(f"{cls}: {name} is negative ({value})")


@dataclass(frozen=True)
class PointTracks:
    """Target points seen in one frame: ids and pixel coordinates (OpenCV convention, u right, v down)."""

    stamp_ns: int  # capture time of the frame
    seq: int  # frame sequence number
    camera_id: int
    ids: tuple[int, ...]
    uv: NDArray[np.float64] = field(repr=False)  # (N, 2) pixels

    KIND: ClassVar[MessageType] = MessageType.TRACKS
    VERSION: ClassVar[int] = 1
    _HEAD: ClassVar[struct.Struct] = struct.Struct("<qQHH")
    _POINT: ClassVar[np.dtype] = np.dtype([("id", "<u4"), ("u", "<f8"), ("v", "<f8")])

    def encode(self) -> bytes:
        pairs = self._validated()
        n = len(self.ids)
        try:
            head = _HEADER.pack(self.KIND, self.VERSION) + self._HEAD.pack(self.stamp_ns, self.seq, self.camera_id, n)
        except struct.error as err:
            raise _pack_error("PointTracks", err) from err
        if pairs is not None:
            records = [x for i, (u, v) in zip(self.ids, pairs, strict=True) for x in (i, u, v)]
            return head + _points_struct(n).pack(*records)
        rec = np.empty(n, dtype=self._POINT)
        rec["id"] = self.ids
        rec["u"] = self.uv[:, 0]
        rec["v"] = self.uv[:, 1]
        return head + rec.tobytes()

    def validate(self) -> None:
        self._validated()

    def _validated(self) -> list[list[float]] | None:
        """Check the message; the pixels as Python pairs for a few points (what encode packs), else None."""
        uv = np.asarray(self.uv, dtype=float).reshape(-1, 2)
        if uv.shape[0] != len(self.ids):
            raise MessageError(f"PointTracks: {len(self.ids)} ids but {uv.shape[0]} pixel pairs")
        pairs = uv.tolist() if len(self.ids) <= _SMALL else None
        _check_points(self.ids, [x for p in pairs for x in p] if pairs is not None else uv)
        _check_stamp("PointTracks", stamp_ns=self.stamp_ns)
        return pairs

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        _check_header(payload, cls.KIND, cls.VERSION, cls.__name__)
        if len(payload) < _HEADER.size + cls._HEAD.size:
            raise MessageError(f"PointTracks: payload of {len(payload)} bytes is shorter than its head")
        stamp, seq, cam, n = cls._HEAD.unpack_from(payload, _HEADER.size)
        offset = _HEADER.size + cls._HEAD.size
        _check_size(payload, offset + n * cls._POINT.itemsize, cls.__name__)
        if n <= _SMALL:
            # A few points: struct and Python floats, ~2 us where numpy's record view and checks take ~20.
            values = _points_struct(n).unpack_from(payload, offset)
            ids = values[0::3]
            _check_points(ids, values[1::3] + values[2::3])
            uv = np.array(values, dtype=np.float64).reshape(n, 3)[:, 1:] if n else np.empty((0, 2))
        else:
            rec = np.frombuffer(payload, dtype=cls._POINT, count=n, offset=offset)
            ids = tuple(int(i) for i in rec["id"])
            uv = np.stack([rec["u"], rec["v"]], axis=1)
            _check_points(ids, uv)
        _check_stamp("PointTracks", stamp_ns=stamp)
        return cls(stamp, seq, cam, ids, uv)


#: Up to this many points PointTracks is packed and checked in plain Python (faster than numpy there).
_SMALL = 64


@functools.lru_cache(maxsize=_SMALL + 1)
def _points_struct(n: int) -> struct.Struct:
    """PointTracks' n records (u32 id, f64 u, f64 v), little-endian and packed as its numpy dtype."""
    return struct.Struct("<" + "Idd" * n)


def _check_points(ids: tuple[int, ...], coords: list[float] | tuple[float, ...] | NDArray[np.float64]) -> None:
    """PointTracks' rules: at most MAX_POINTS, unique ids, every coordinate finite and within MAX_PIXEL."""
    if len(ids) > MAX_POINTS:
        raise MessageError(f"PointTracks: {len(ids)} points, at most {MAX_POINTS}")
    if len(set(ids)) != len(ids):
        raise MessageError("PointTracks: point ids are not unique")
    if ids and not (min(ids) >= 0 and max(ids) <= 0xFFFFFFFF):
        raise MessageError(f"PointTracks: point ids must be in 0..2^32-1, got {min(ids)}..{max(ids)}")
    if isinstance(coords, np.ndarray):
        finite, within = bool(np.isfinite(coords).all()), not bool((np.abs(coords) > MAX_PIXEL).any())
    else:
        within = all(-MAX_PIXEL <= x <= MAX_PIXEL for x in coords)  # NaN fails both comparisons
        finite = within or all(math.isfinite(x) for x in coords)
    if not finite:
        raise MessageError("PointTracks: a pixel coordinate is NaN or infinite")
    if not within:
        raise MessageError(f"PointTracks: a pixel coordinate is beyond +-{MAX_PIXEL:g}")


class FixedMessage:
    """Base of the fixed-size messages: scalar dataclass fields packed in declaration order.

    A subclass sets KIND, VERSION and BODY (the struct of its fields) and implements ``check``.
    """

    KIND: ClassVar[MessageType]
    VERSION: ClassVar[int]
    BODY: ClassVar[struct.Struct]
    #: the body of version 1, for a message whose later version appended fields with defaults: a
    #: version 1 payload (recordings made before) decodes with those fields at their defaults
    BODY_V1: ClassVar[struct.Struct | None] = None

    def check(self) -> None:
        raise NotImplementedError

    def encode(self) -> bytes:
        self.check()
        values, wire = _codec(type(self))
        try:
            return wire.pack(self.KIND, self.VERSION, *values(self))
        except struct.error as err:  # a seq past 2**64 - 1, a stamp past 2**63 - 1, a byte field past 255
            raise _pack_error(type(self).__name__, err) from err

    @classmethod
    def size(cls) -> int:
        return _HEADER.size + cls.BODY.size

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        body = cls.BODY
        if cls.BODY_V1 is not None and len(payload) >= _HEADER.size and _HEADER.unpack_from(payload) == (cls.KIND, 1):
            body = cls.BODY_V1
        else:
            _check_header(payload, cls.KIND, cls.VERSION, cls.__name__)
        _check_size(payload, _HEADER.size + body.size, cls.__name__)
        try:
            msg = cls(*body.unpack_from(payload, _HEADER.size))
        except (ValueError, TypeError) as err:
            raise MessageError(f"{cls.__name__}: {err}") from err
        msg.check()
        return msg


@functools.cache
def _codec(cls: type[FixedMessage]) -> tuple[Callable[[FixedMessage], tuple[object, ...]], struct.Struct]:
    """A FixedMessage class's field reader (its values in declaration order, as a tuple) and the
    header and body as one struct (both little-endian without padding: the same bytes as packing
    them apart). Built once per class: ``dataclasses.fields`` and two packs cost a few microseconds
    per message, and the servo, the driver and the CAN bus encode one or more every frame."""
    names = [f.name for f in fields(cls)]  # type: ignore[arg-type]
    getter = attrgetter(*names)
    values = getter if len(names) > 1 else lambda msg: (getter(msg),)
    if not cls.BODY.format.startswith("<"):
        raise TypeError(f"{cls.__name__}.BODY must be little-endian without padding ('<')")
    return values, struct.Struct(_HEADER.format + cls.BODY.format[1:])


@dataclass(frozen=True)
class VelocityCommand(FixedMessage):
    """The servo's twist for the robot: v_c (m/s, forward), w_c (rad/s, counter-clockwise)."""

    KIND: ClassVar[MessageType] = MessageType.COMMAND
    VERSION: ClassVar[int] = 1
    BODY: ClassVar[struct.Struct] = struct.Struct("<qQddqQ")

    stamp_ns: int
    seq: int
    v_c: float
    w_c: float
    frame_stamp_ns: int  # capture stamp of the frame this command answers (latency tracing)
    frame_seq: int

    def check(self) -> None:
        _check_finite("VelocityCommand", v_c=self.v_c, w_c=self.w_c)
        if abs(self.v_c) > MAX_ABS_V or abs(self.w_c) > MAX_ABS_W:
            raise MessageError(
                f"VelocityCommand: ({self.v_c:g} m/s, {self.w_c:g} rad/s) is beyond "
                f"+-{MAX_ABS_V} m/s, +-{MAX_ABS_W} rad/s"
            )
        _check_stamp("VelocityCommand", stamp_ns=self.stamp_ns, frame_stamp_ns=self.frame_stamp_ns)


@dataclass(frozen=True)
class Odometry(FixedMessage):
    """Dead-reckoned pose of the base from its feedback frames, and its measured twist."""

    KIND: ClassVar[MessageType] = MessageType.ODOMETRY
    VERSION: ClassVar[int] = 1
    BODY: ClassVar[struct.Struct] = struct.Struct("<qQddddd")

    stamp_ns: int
    seq: int
    x: float
    y: float
    theta: float
    v: float
    w: float

    def check(self) -> None:
        _check_finite("Odometry", x=self.x, y=self.y, theta=self.theta, v=self.v, w=self.w)
        _check_stamp("Odometry", stamp_ns=self.stamp_ns)


@dataclass(frozen=True)
class TruePose(FixedMessage):
    """The simulated base's true pose in F* (metres, radians): what the simulated camera renders from."""

    KIND: ClassVar[MessageType] = MessageType.TRUE_POSE
    VERSION: ClassVar[int] = 1
    BODY: ClassVar[struct.Struct] = struct.Struct("<qQddd")

    stamp_ns: int
    seq: int
    x: float
    y: float
    theta: float

    def check(self) -> None:
        _check_finite("TruePose", x=self.x, y=self.y, theta=self.theta)
        _check_stamp("TruePose", stamp_ns=self.stamp_ns)


class ServoModeCode(IntEnum):
    IDLE = 0
    RUNNING = 1
    CONVERGED = 2
    LOST = 3
    DEGENERATE = 4
    INCONSISTENT = 5
    STOPPED = 6  # the servo's safety envelope tripped (control.envelope)
    NOT_CONVERGED = 7  # the law stopped and the views could not confirm the goal


class NormalSourceCode(IntEnum):
    NONE = 0
    HELD = 1
    UNIQUE = 2
    PRIOR = 3
    BEST_FIT = 4


class OdometryCode(IntEnum):
    """What a ServoState says of the base's motion the law got with its frame (version 2)."""

    UNKNOWN = 0  # a version 1 state: not said
    NONE = 1  # none (the first frame, odometry missing or stale): the law predicted with its twist
    MEASURED = 2  # ds, dtheta, dt and their stds: the driver's odometry between two answered frames


class LevelCode(IntEnum):
    """The servo's online estimate of the camera's residual tilt (version 2; docs/mount.md)."""

    OFF = 0  # no estimate ([servo] level_estimate off, or a version 1 state)
    UNRESOLVED = 1  # estimating: no n* of the views is held, pitch/roll the correction in use (0: none)
    RESOLVED = 2  # resolved: pitch/roll the correction the points are levelled by


@dataclass(frozen=True)
class ServoState(FixedMessage):
    """What the servo measured and decided for one frame. Without an estimate the values are 0.

    Version 2 added the base's motion the law got with the frame (``odometry``: an OdometryCode, and
    the increment), so ``replay --check`` hands the replayed law exactly what the live one had, and the
    online tilt estimate (``level``: a LevelCode; pitch, roll and their stds in rad, a std 0: not
    estimated). A version 1 payload still decodes, with ``odometry`` UNKNOWN and ``level`` OFF."""

    KIND: ClassVar[MessageType] = MessageType.SERVO_STATE
    VERSION: ClassVar[int] = 2
    BODY: ClassVar[struct.Struct] = struct.Struct("<qQqBB?HHddddddddddBdddddBdddd")
    #: the body of version 1: the same fields up to ``disagreement``
    BODY_V1: ClassVar[struct.Struct | None] = struct.Struct("<qQqBB?HHdddddddddd")

    stamp_ns: int
    seq: int
    frame_stamp_ns: int
    mode: int  # ServoModeCode
    normal_source: int  # NormalSourceCode
    has_estimate: bool
    n_points: int
    point: int  # id of O_i
    t: float  # s since the task started
    theta: float
    e_tx: float  # e_t/x_i*
    e_ty: float
    n_x: float
    n_y: float
    n_z: float
    depth_ratio: float  # eq. (28)
    depth_ratio_eq15: float  # eq. (15), 0 when O_i is at camera height
    disagreement: float
    odometry: int = OdometryCode.UNKNOWN
    ds: float = 0.0  # m
    dtheta: float = 0.0  # rad
    dt: float = 0.0  # s
    ds_std: float = 0.0
    dtheta_std: float = 0.0
    level: int = LevelCode.OFF
    pitch: float = 0.0  # rad, > 0 down
    roll: float = 0.0  # rad
    pitch_std: float = 0.0  # 0: not estimated (level OFF, or a roll the teach held)
    roll_std: float = 0.0

    def check(self) -> None:
        _check_finite(
            "ServoState",
            **{
                k: getattr(self, k)
                for k in (
                    "t",
                    "theta",
                    "e_tx",
                    "e_ty",
                    "n_x",
                    "n_y",
                    "n_z",
                    "depth_ratio",
                    "depth_ratio_eq15",
                    "disagreement",
                    "ds",
                    "dtheta",
                    "dt",
                    "ds_std",
                    "dtheta_std",
                    "pitch",
                    "roll",
                    "pitch_std",
                    "roll_std",
                )
            },
        )
        if self.mode not in ServoModeCode._value2member_map_:
            raise MessageError(f"ServoState: mode {self.mode} is not a ServoModeCode")
        if self.normal_source not in NormalSourceCode._value2member_map_:
            raise MessageError(f"ServoState: normal_source {self.normal_source} is not a NormalSourceCode")
        if self.odometry not in OdometryCode._value2member_map_:
            raise MessageError(f"ServoState: odometry {self.odometry} is not an OdometryCode")
        if self.level not in LevelCode._value2member_map_:
            raise MessageError(f"ServoState: level {self.level} is not a LevelCode")
        _check_stamp("ServoState", stamp_ns=self.stamp_ns, frame_stamp_ns=self.frame_stamp_ns)


class HealthLevel(IntEnum):
    OK = 0
    WARN = 1
    ERROR = 2


#: Health's counters: u64 on the wire, saturating (never wrapping) at U64_MAX.
_HEALTH_COUNTERS = ("received", "sent", "rejected", "dropped", "rejected_sender", "silent", "frozen")


@dataclass(frozen=True)
class Health(FixedMessage):
    """A process's periodic health: level, counters and its main-loop rate.

    ``seq`` and the counters saturate at U64_MAX (and 0): a process whose counters outgrow the
    wire reports U64_MAX instead of failing to encode its health (two tracks with seq 2**64 - 1 once
    made the servo's "dropped" 2**65 and Health.encode raise struct.error: exit 1).

    Version 2 added three counters, 0 where a process has none of them (issue 17): ``rejected_sender``
    (messages refused for their sender alone: the driver's commands from a session that does not hold
    the servo role, or with none holding it, part of ``rejected``, and the CAN frames on the Zenoh
    medium from a sender that does not own their identifier), ``silent`` and ``frozen`` (episodes
    in which what the process depends on fell silent or froze: the Zenoh router lost, for every
    process; the driver's base sending no feedback while commanded, its odometry unchanged while the
    wheels are commanded; the servo's tracks, the camera's device). A version 1 payload
    (recordings made before) still decodes, with those three 0."""

    KIND: ClassVar[MessageType] = MessageType.HEALTH
    VERSION: ClassVar[int] = 2
    BODY: ClassVar[struct.Struct] = struct.Struct("<qQB15sQQQQdQQQ")
    #: the body of version 1: the same fields up to ``rate_hz``
    BODY_V1: ClassVar[struct.Struct | None] = struct.Struct("<qQB15sQQQQd")

    stamp_ns: int
    seq: int
    level: int  # HealthLevel
    process: bytes  # up to 15 ASCII bytes, NUL padded
    received: int
    sent: int
    rejected: int
    dropped: int
    rate_hz: float
    rejected_sender: int = 0
    silent: int = 0
    frozen: int = 0

    def __post_init__(self) -> None:
        for name in ("seq", *_HEALTH_COUNTERS):
            value = getattr(self, name)
            if not 0 <= value <= U64_MAX:
                object.__setattr__(self, name, saturate_u64(value))

    def check(self) -> None:
        if self.level not in HealthLevel._value2member_map_:
            raise MessageError(f"Health: level {self.level} is not a HealthLevel")
        _check_finite("Health", rate_hz=self.rate_hz)
        _check_stamp("Health", stamp_ns=self.stamp_ns)

    @property
    def process_name(self) -> str:
        return self.process.rstrip(b"\0").decode("ascii", "replace")


@dataclass(frozen=True)
class CanFrameMsg:
    """One CAN frame carried over Zenoh (the ``zenoh`` python-can interface, where SocketCAN is missing)."""

    stamp_ns: int
    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    is_error_frame: bool
    data: bytes
    sender: int  # random per bus instance, so a bus does not read back its own frames

    KIND: ClassVar[MessageType] = MessageType.CAN_FRAME
    VERSION: ClassVar[int] = 1
    _BODY: ClassVar[struct.Struct] = struct.Struct("<qIBBQ")
    _WIRE: ClassVar[struct.Struct] = struct.Struct("<BBqIBBQ")  # the header and _BODY in one pack

    def encode(self) -> bytes:
        if len(self.data) > 64:
            raise MessageError(f"CanFrameMsg: {len(self.data)} data bytes, at most 64")
        limit = 1 << (29 if self.is_extended_id else 11)
        if not 0 <= self.arbitration_id < limit:
            raise MessageError(f"CanFrameMsg: arbitration id {self.arbitration_id:#x} out of range")
        flags = int(self.is_extended_id) | int(self.is_remote_frame) << 1 | int(self.is_error_frame) << 2
        try:
            head = self._WIRE.pack(
                self.KIND, self.VERSION, self.stamp_ns, self.arbitration_id, flags, len(self.data), self.sender
            )
        except struct.error as err:
            raise _pack_error("CanFrameMsg", err) from err
        return head + bytes(self.data)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        _check_header(payload, cls.KIND, cls.VERSION, cls.__name__)
        if len(payload) < _HEADER.size + cls._BODY.size:
            raise MessageError(f"CanFrameMsg: payload of {len(payload)} bytes is too short")
        stamp, arb, flags, dlc, sender = cls._BODY.unpack_from(payload, _HEADER.size)
        _check_size(payload, _HEADER.size + cls._BODY.size + dlc, cls.__name__)
        if dlc > 64 or flags > 7:
            raise MessageError(f"CanFrameMsg: bad length {dlc} or flags {flags:#x}")
        data = bytes(payload[_HEADER.size + cls._BODY.size :])
        extended = bool(flags & 1)
        if not 0 <= arb < (1 << (29 if extended else 11)):
            raise MessageError(f"CanFrameMsg: arbitration id {arb:#x} out of range")
        return cls(stamp, arb, extended, bool(flags & 2), bool(flags & 4), data, sender)


@dataclass(frozen=True)
class ImageMsg:
    """One mono8 camera frame (row-major, ``width`` x ``height`` bytes)."""

    stamp_ns: int
    seq: int
    camera_id: int
    width: int
    height: int
    pixels: bytes = field(repr=False)

    KIND: ClassVar[MessageType] = MessageType.IMAGE
    VERSION: ClassVar[int] = 1
    _BODY: ClassVar[struct.Struct] = struct.Struct("<qQHHH")

    def encode(self) -> bytes:
        if len(self.pixels) != self.width * self.height:
            raise MessageError(f"ImageMsg: {len(self.pixels)} bytes for {self.width}x{self.height} mono8")
        try:
            head = _HEADER.pack(self.KIND, self.VERSION) + self._BODY.pack(
                self.stamp_ns, self.seq, self.camera_id, self.width, self.height
            )
        except struct.error as err:
            raise _pack_error("ImageMsg", err) from err
        return head + bytes(self.pixels)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> Self:
        _check_header(payload, cls.KIND, cls.VERSION, cls.__name__)
        if len(payload) < _HEADER.size + cls._BODY.size:
            raise MessageError(f"ImageMsg: payload of {len(payload)} bytes is too short")
        stamp, seq, cam, w, h = cls._BODY.unpack_from(payload, _HEADER.size)
        _check_size(payload, _HEADER.size + cls._BODY.size + w * h, cls.__name__)
        return cls(stamp, seq, cam, w, h, bytes(payload[_HEADER.size + cls._BODY.size :]))

    def as_array(self) -> NDArray[np.uint8]:
        return np.frombuffer(self.pixels, dtype=np.uint8).reshape(self.height, self.width)


_M = TypeVar("_M", PointTracks, FixedMessage, CanFrameMsg, "ImageMsg")


#: Numbers in a MessageError's text (sizes, ids, values, hex ids, nan/inf): a reason without them is
#: the kind of problem, what RejectCounter keys its log rule on.
_NUMBERS = re.compile(r"[-+]?(?:0x[0-9a-fA-F]+|\d+(?:\.\d*)?(?:[eE][-+]?\d+)?|\bnan\b|\binf\b)")


def reason_key(text: str) -> str:
    """The kind of a rejection: its text with every number replaced by ``#``.

    ``MessageError`` texts carry the offending values ("payload is 13 bytes, expected 50"); keying a
    "first few per reason" rule on the full text logs every distinct size or value anew (10,000
    random payloads gave ~2,400 warning lines). The key keeps what went wrong, not the numbers."""
    return _NUMBERS.sub("#", text)


class RejectCounter:
    """Counts payloads that failed validation, by reason, and logs each reason's first few.

    A reason is ``reason_key`` of the error (its text without numbers). After the first ``log_first``
    of a reason, one line more at its 100th, 1,000th, 10,000th... so a flood is still seen growing
    at a handful of lines, never one per payload. ``by_reason`` counts per reason key."""

    def __init__(self, logger: logging.Logger, log_first: int = 5) -> None:
        self._log = logger
        self._log_first = log_first
        self.by_reason: Counter[str] = Counter()

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    def count(self, reason: str) -> bool:
        """Count one rejection of ``reason`` (a text; its numbers are left out of the key); True when
        this one is to be logged (the first few of its kind, then each power of ten)."""
        key = reason_key(reason)
        self.by_reason[key] += 1
        n = self.by_reason[key]
        return n <= self._log_first or (n >= 100 and _is_power_of_ten(n))

    def decode(self, cls: type[_M], payload: bytes | bytearray | memoryview, topic: str = "") -> _M | None:
        """``cls.decode(payload)``, or None after counting and logging why it was rejected."""
        try:
            return cls.decode(payload)
        except MessageError as err:
            reason = str(err)
            if self.count(reason):
                n = self.by_reason[reason_key(reason)]
                more = f" ({n} of this kind so far)" if n > self._log_first else ""
                self._log.warning("rejected %s payload on %s: %s%s", cls.__name__, topic or "?", reason, more)
            return None


def _is_power_of_ten(n: int) -> bool:
    while n % 10 == 0:
        n //= 10
    return n == 1
