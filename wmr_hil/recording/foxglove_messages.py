"""Foxglove's own message schemas for a recording: written with foxglove-sdk, images read back by hand.

Writing (``wmr-hil record``): foxglove-sdk's ``foxglove.messages`` encode protobuf and give each
schema as a FileDescriptorSet, so Foxglove's Image, 3D, Log and Plot panels read the file without
a layout of ours:

- ``foxglove.RawImage``: a camera frame (mono8), the image's only copy in the file;
- ``foxglove.ImageAnnotations``: the detected points of a frame, one POINTS annotation with each id
  as a text beside its point, stamped as the frame is, so the Image panel draws them on it;
- ``foxglove.PoseInFrame``: odometry (frame ``odom``) and the simulator's true pose (``world``);
- ``foxglove.Log``: a process's health when its level changes.

foxglove-sdk is imported on first use (``ConfigError`` naming the extra where it is missing), so a
reader of recordings needs none of it.

Reading back: ``decode_raw_image`` parses a RawImage's protobuf by hand (the wire format's varint,
fixed32 and length-delimited fields: what RawImage uses), held equal to foxglove-sdk's encoding in
tests/recording/test_foxglove_messages.py, so ``wmr-hil replay`` reads images without foxglove-sdk or
protobuf installed. Pixel coordinates: wmr-hil's (u, v) is OpenCV's, the centre of the top-left
pixel at (0, 0); Foxglove's image annotations put the top-left pixel's corner there, so a point is
drawn at (u + 0.5, v + 0.5).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from functools import cache
from types import ModuleType
from typing import Any, NamedTuple

from wmr_hil.errors import ConfigError, MessageError
from wmr_hil.messages import Health, HealthLevel, ImageMsg, PointTracks

RAW_IMAGE = "foxglove.RawImage"
IMAGE_ANNOTATIONS = "foxglove.ImageAnnotations"
POSE_IN_FRAME = "foxglove.PoseInFrame"
LOG = "foxglove.Log"
PROTOBUF = "protobuf"
#: where the pip extra that installs foxglove-sdk is named (pyproject.toml)
EXTRA = "view"
#: Foxglove's pixel origin is the top-left pixel's corner, wmr-hil's (OpenCV's) its centre.
PIXEL_ORIGIN_SHIFT = 0.5


@cache
def _messages() -> ModuleType:
    try:
        import foxglove.messages
    except ImportError as err:
        raise ConfigError(
            f"recordings are written with foxglove-sdk (foxglove.RawImage and the other Foxglove schemas): "
            f"pip install 'wmr-hil[{EXTRA}]'"
        ) from err
    return foxglove.messages


class Schema(NamedTuple):
    """A channel's schema as MCAP stores it."""

    name: str
    encoding: str
    data: bytes


def schema(name: str) -> Schema:
    """The protobuf schema (FileDescriptorSet) of a Foxglove message, by its full name."""
    cls = getattr(_messages(), name.removeprefix("foxglove."))
    s = cls.get_schema()
    return Schema(s.name, s.encoding, bytes(s.data))


#: foxglove.Timestamp's seconds are a uint32: stamps from 1970 to 2106.
MAX_STAMP_NS = 2**32 * 1_000_000_000


def stamp_in_foxglove_range(stamp_ns: int) -> bool:
    """Whether a stamp fits foxglove.Timestamp (a stamp outside raises in foxglove-sdk's encoding)."""
    return 0 <= stamp_ns < MAX_STAMP_NS


def _timestamp(stamp_ns: int) -> Any:
    return _messages().Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)


def raw_image_message(msg: ImageMsg, frame_id: str) -> bytes:
    """``msg`` as foxglove.RawImage (mono8, step = width), stamped with its capture time."""
    m = _messages()
    return m.RawImage(
        timestamp=_timestamp(msg.stamp_ns),
        frame_id=frame_id,
        width=msg.width,
        height=msg.height,
        encoding="mono8",
        step=msg.width,
        data=bytes(msg.pixels),
    ).encode()


def image_annotations_message(msg: PointTracks) -> bytes:
    """The frame's detected points as foxglove.ImageAnnotations: a POINTS annotation, each id as a text."""
    m = _messages()
    stamp = _timestamp(msg.stamp_ns)
    uv = msg.uv.reshape(-1, 2)
    points = [m.Point2(x=float(u) + PIXEL_ORIGIN_SHIFT, y=float(v) + PIXEL_ORIGIN_SHIFT) for u, v in uv]
    green = m.Color(r=0.1, g=0.9, b=0.2, a=1.0)
    annotation = m.PointsAnnotation(
        timestamp=stamp, type=m.PointsAnnotationType.Points, points=points, outline_color=green, thickness=6.0
    )
    texts = [
        m.TextAnnotation(timestamp=stamp, position=p, text=str(i), font_size=12.0, text_color=green)
        for i, p in zip(msg.ids, points, strict=True)
    ]
    return m.ImageAnnotations(timestamp=stamp, points=[annotation] if points else [], texts=texts).encode()


def pose_in_frame_message(stamp_ns: int, x: float, y: float, theta: float, frame_id: str) -> bytes:
    """A planar pose (m, rad) as foxglove.PoseInFrame: z = 0, the yaw as the quaternion (0, 0, sin, cos)."""
    m = _messages()
    pose = m.Pose(
        position=m.Vector3(x=x, y=y, z=0.0),
        orientation=m.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2)),
    )
    return m.PoseInFrame(timestamp=_timestamp(stamp_ns), frame_id=frame_id, pose=pose).encode()


def log_message(health: Health) -> bytes:
    """A process's health as a foxglove.Log line: its level, rate and counters."""
    m = _messages()
    level = HealthLevel(health.level)
    foxglove_level = {
        HealthLevel.OK: m.LogLevel.Info,
        HealthLevel.WARN: m.LogLevel.Warning,
        HealthLevel.ERROR: m.LogLevel.Error,
    }.get(level, m.LogLevel.Unknown)
    text = (
        f"{health.process_name} {level.name}: {health.rate_hz:.1f} Hz, {health.received} received, "
        f"{health.sent} sent, {health.rejected} rejected, {health.dropped} dropped"
    )
    stamp = _timestamp(health.stamp_ns)
    return m.Log(timestamp=stamp, level=foxglove_level, message=text, name=health.process_name).encode()


# --- reading a RawImage back, by hand ---------------------------------------------------------------

_VARINT, _FIXED64, _LEN, _FIXED32 = 0, 1, 2, 5


def _varint(data: memoryview, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(data):
            raise MessageError("protobuf: truncated varint")
        byte = data[i]
        i += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, i
        shift += 7
        if shift > 63:
            raise MessageError("protobuf: varint longer than 10 bytes")


def protobuf_fields(data: bytes | memoryview) -> Iterator[tuple[int, int, int | memoryview]]:
    """(field number, wire type, value) of each field of a protobuf message: an int for varint and
    fixed fields, a memoryview for length-delimited ones. MessageError on a truncated or unknown wire type."""
    view = memoryview(data)
    i = 0
    while i < len(view):
        tag, i = _varint(view, i)
        number, wire = tag >> 3, tag & 7
        value: int | memoryview
        if wire == _VARINT:
            value, i = _varint(view, i)
        elif wire == _FIXED32:
            if i + 4 > len(view):
                raise MessageError("protobuf: truncated fixed32")
            value = int.from_bytes(view[i : i + 4], "little")
            i += 4
        elif wire == _FIXED64:
            if i + 8 > len(view):
                raise MessageError("protobuf: truncated fixed64")
            value = int.from_bytes(view[i : i + 8], "little")
            i += 8
        elif wire == _LEN:
            size, i = _varint(view, i)
            if i + size > len(view):
                raise MessageError("protobuf: truncated length-delimited field")
            value = view[i : i + size]
            i += size
        else:
            raise MessageError(f"protobuf: wire type {wire} (groups are not used by Foxglove's schemas)")
        yield number, wire, value


class RawImageFields(NamedTuple):
    """What a foxglove.RawImage holds (proto3: an absent field is its zero value)."""

    stamp_ns: int
    frame_id: str
    width: int
    height: int
    encoding: str
    step: int
    data: bytes


def decode_raw_image(data: bytes | memoryview) -> RawImageFields:
    """A foxglove.RawImage's fields. Its schema's field numbers: timestamp 1 (seconds 1, nanos 2),
    width 2, height 3 (fixed32), encoding 4, step 5 (fixed32), data 6, frame_id 7."""
    got: dict[int, Any] = {}
    for number, _wire, value in protobuf_fields(data):
        got[number] = value
    sec = nsec = 0
    if 1 in got:
        stamp = {n: v for n, _w, v in protobuf_fields(got[1])}
        sec, nsec = int(stamp.get(1, 0)), int(stamp.get(2, 0))
        if sec >= 1 << 63:  # int64 seconds before 1970, as a varint
            sec -= 1 << 64
    try:
        return RawImageFields(
            stamp_ns=sec * 1_000_000_000 + nsec,
            frame_id=bytes(got.get(7, b"")).decode(),
            width=int(got.get(2, 0)),
            height=int(got.get(3, 0)),
            encoding=bytes(got.get(4, b"")).decode(),
            step=int(got.get(5, 0)),
            data=bytes(got.get(6, b"")),
        )
    except (TypeError, UnicodeDecodeError) as err:  # a field of another wire type than the schema's
        raise MessageError(f"foxglove.RawImage: {err}") from err


def image_from_raw_image(fields: RawImageFields, seq: int, camera_id: int) -> ImageMsg:
    """The ImageMsg a recorded RawImage was written from (``seq`` and ``camera_id`` kept beside it)."""
    if fields.encoding != "mono8" or fields.step != fields.width:
        raise MessageError(f"foxglove.RawImage: {fields.encoding} step {fields.step} is not a wmr-hil mono8 frame")
    if len(fields.data) != fields.width * fields.height:
        raise MessageError(f"foxglove.RawImage: {len(fields.data)} bytes for {fields.width}x{fields.height}")
    return ImageMsg(fields.stamp_ns, seq, camera_id, fields.width, fields.height, fields.data)
