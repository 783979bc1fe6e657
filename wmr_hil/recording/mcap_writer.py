"""MCAP recordings of wmr-hil messages: a JSON channel for viewers and a raw channel for replay.

Each Zenoh key gets two MCAP channels:

- topic ``<key>`` (e.g. ``wmr/wmr1/camera/cam0/image``), message encoding ``json``, schema encoding
  ``jsonschema``: images as ``foxglove.RawImage`` (mono8, ``data`` base64), which Foxglove Studio's
  Image panel shows; every other message as a flat object of its fields (``wmr_hil.<Type>``), which
  its Plot and Raw Message panels read.
- topic ``raw/<key>``, message encoding ``wmr-hil``, schema ``wmr_hil.<Type>.v<version>`` with
  encoding ``wmr-hil``: the payload exactly as received, for lossless replay (``iter_raw``).

Log time is the message's capture stamp (``stamp_ns``), publish time the recorder's receive time
(both CLOCK_REALTIME ns); a payload that fails validation is kept on the raw channel only, logged at
its receive time.

Files can be stored with the recording (``attach``: ``wmr-hil record`` stores its config and the
servo's teach file, which ``wmr-hil replay --check`` reuses); ``read_attachments`` reads them back.

Crash safety: messages go into chunks (zstd); ``flush()`` closes the chunk in progress and flushes the
file, so a recorder killed with SIGKILL leaves a file whose every flushed chunk is readable with a
non-seeking reader (``read_messages(..., unfinished=True)``; a seeking reader needs the footer that
``close()`` writes). ``close()`` writes the summary and footer: a cleanly stopped file is complete.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from collections.abc import Generator, Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, BinaryIO

from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from wmr_hil.errors import ConfigError, MessageError
from wmr_hil.messages import (
    CanFrameMsg,
    Health,
    ImageMsg,
    MessageType,
    NormalSourceCode,
    Odometry,
    PointTracks,
    ServoModeCode,
    ServoState,
    TruePose,
    VelocityCommand,
)

log = logging.getLogger(__name__)

RAW_ENCODING = "wmr-hil"
RAW_PREFIX = "raw/"
PROFILE = ""  # no ROS profile: JSON and custom channels
LIBRARY = "wmr-hil recorder"

MESSAGE_CLASSES: dict[int, type] = {
    MessageType.TRACKS: PointTracks,
    MessageType.COMMAND: VelocityCommand,
    MessageType.ODOMETRY: Odometry,
    MessageType.SERVO_STATE: ServoState,
    MessageType.HEALTH: Health,
    MessageType.TRUE_POSE: TruePose,
    MessageType.IMAGE: ImageMsg,
    MessageType.CAN_FRAME: CanFrameMsg,
}

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}

#: foxglove.RawImage, JSON encoding (as Foxglove's published JSON schemas define it).
RAW_IMAGE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.RawImage",
    "description": "A raw image",
    "$comment": "Generated for wmr-hil after the foxglove schemas (JSON encoding)",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of image"},
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "width": {"type": "integer", "minimum": 0, "description": "Image width"},
        "height": {"type": "integer", "minimum": 0, "description": "Image height"},
        "encoding": {"type": "string", "description": "Encoding of the raw image data"},
        "step": {"type": "integer", "minimum": 0, "description": "Byte length of a single row"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Raw image data"},
    },
}


def _json_type(value: Any) -> dict[str, Any]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float):
        return {"type": "number"}
    return {"type": "string"}


def message_schema(cls: type) -> dict[str, Any]:
    """The JSON schema of ``to_json(cls)`` objects (flat fields, plus per-type extras)."""
    if cls is ImageMsg:
        return RAW_IMAGE_SCHEMA
    props: dict[str, Any] = {"timestamp": _TIME}
    for f in fields(cls):
        kind = {"int": "integer", "float": "number", "bool": "boolean"}.get(str(f.type), "string")
        props[f.name] = {"type": kind}
    if cls is PointTracks:
        props["ids"] = {"type": "array", "items": {"type": "integer"}}
        props["uv"] = {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}
        props["u"] = {"type": "array", "items": {"type": "number"}}
        props["v"] = {"type": "array", "items": {"type": "number"}}
        props["n_points"] = {"type": "integer"}
    if cls is ServoState:
        props["mode_name"] = {"type": "string"}
        props["normal_source_name"] = {"type": "string"}
    if cls is Health:
        props["process"] = {"type": "string"}
    if cls is CanFrameMsg:
        props["data"] = {"type": "string", "contentEncoding": "base64"}
    return {"title": f"wmr_hil.{cls.__name__}", "type": "object", "properties": props}


def _timestamp(stamp_ns: int) -> dict[str, int]:
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def to_json(msg: Any, frame_id: str = "") -> dict[str, Any]:
    """The JSON object recorded for a decoded message (foxglove.RawImage for an image)."""
    if isinstance(msg, ImageMsg):
        return {
            "timestamp": _timestamp(msg.stamp_ns),
            "frame_id": frame_id,
            "width": msg.width,
            "height": msg.height,
            "encoding": "mono8",
            "step": msg.width,
            "data": base64.b64encode(msg.pixels).decode("ascii"),
        }
    out: dict[str, Any] = {"timestamp": _timestamp(msg.stamp_ns)}
    for f in fields(msg):
        out[f.name] = getattr(msg, f.name)
    if isinstance(msg, PointTracks):
        uv = msg.uv.reshape(-1, 2)
        out["ids"] = list(msg.ids)
        out["uv"] = uv.tolist()
        out["u"] = uv[:, 0].tolist()
        out["v"] = uv[:, 1].tolist()
        out["n_points"] = len(msg.ids)
    elif isinstance(msg, ServoState):
        out["mode_name"] = ServoModeCode(msg.mode).name
        out["normal_source_name"] = NormalSourceCode(msg.normal_source).name
    elif isinstance(msg, Health):
        out["process"] = msg.process_name
    elif isinstance(msg, CanFrameMsg):
        out["data"] = base64.b64encode(msg.data).decode("ascii")
    return out


def decode_payload(payload: bytes) -> Any:
    """The message a wmr-hil payload holds, by its header's type byte; MessageError if unknown/invalid."""
    if not payload:
        raise MessageError("empty payload")
    cls = MESSAGE_CLASSES.get(payload[0])
    if cls is None:
        raise MessageError(f"unknown message type {payload[0]}")
    return cls.decode(payload)


@dataclass
class RecorderStats:
    messages: int = 0
    rejected: int = 0
    flushes: int = 0


class McapRecorder:
    """Writes received wmr-hil payloads to an MCAP file. Thread-safe: Zenoh callbacks may call ``write``
    concurrently. Use as a context manager or call ``close()``; after close, writes are ignored."""

    def __init__(self, output: str | Path | BinaryIO, *, chunk_size: int = 4 * 1024 * 1024) -> None:
        self._file: BinaryIO = open(output, "wb") if isinstance(output, str | Path) else output  # noqa: SIM115
        self._owns_file = isinstance(output, str | Path)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._closed = False
        self.stats = RecorderStats()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name, encoding, data)
        return self._schemas[name]

    def _channel_id(self, topic: str, encoding: str, schema_id: int, key: str) -> int:
        if (topic, encoding) not in self._channels:
            self._channels[(topic, encoding)] = self._writer.register_channel(
                topic, encoding, schema_id, metadata={"zenoh_key": key}
            )
        return self._channels[(topic, encoding)]

    def write(self, key: str, payload: bytes, receive_ns: int) -> None:
        """Record one payload received on Zenoh key ``key`` at ``receive_ns``."""
        try:
            msg = decode_payload(payload)
        except MessageError as err:
            msg = None
            reason = str(err)
        json_data = None
        if msg is not None:
            frame_id = key.rsplit("/", 2)[-2] if isinstance(msg, ImageMsg) else ""
            json_data = json.dumps(to_json(msg, frame_id), separators=(",", ":")).encode()
        with self._lock:
            if self._closed:
                return
            if msg is None:
                self.stats.rejected += 1
                if self.stats.rejected <= 5:
                    log.warning("recording an invalid payload on %s (raw channel only): %s", key, reason)
                raw_schema = self._schema_id("wmr_hil.unknown", RAW_ENCODING, b"")
                channel = self._channel_id(RAW_PREFIX + key, RAW_ENCODING, raw_schema, key)
                self._writer.add_message(channel, receive_ns, payload, receive_ns)
                return
            cls = type(msg)
            log_ns = int(msg.stamp_ns)
            name = f"wmr_hil.{cls.__name__}"
            json_schema = self._schema_id(
                RAW_IMAGE_SCHEMA["title"] if cls is ImageMsg else name,
                "jsonschema",
                json.dumps(message_schema(cls)).encode(),
            )
            raw_schema = self._schema_id(f"{name}.v{cls.VERSION}", RAW_ENCODING, (cls.__doc__ or "").strip().encode())
            seq = int(getattr(msg, "seq", 0)) & 0xFFFFFFFF
            json_channel = self._channel_id(key, "json", json_schema, key)
            raw_channel = self._channel_id(RAW_PREFIX + key, RAW_ENCODING, raw_schema, key)
            self._writer.add_message(json_channel, log_ns, json_data, receive_ns, sequence=seq)
            self._writer.add_message(raw_channel, log_ns, payload, receive_ns, sequence=seq)
            self.stats.messages += 1

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """Store a file with the recording (the config and teach file a replay check reuses)."""
        now = time.time_ns()
        with self._lock:
            if not self._closed:
                self._writer.add_attachment(now, now, name, media_type, bytes(data))

    def flush(self) -> None:
        """End the chunk in progress and flush the file: everything so far survives a crash."""
        with self._lock:
            if not self._closed:
                self._writer.flush()
                self.stats.flushes += 1

    def close(self) -> None:
        """Write the summary and footer and close the file; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.flush()
            if self._owns_file:
                self._file.close()


@dataclass(frozen=True)
class RecordedMessage:
    """One message read back: MCAP topic and channel encoding, Zenoh key, times and data."""

    topic: str
    key: str
    encoding: str
    schema: str
    log_time: int
    publish_time: int
    data: bytes


def read_messages(path: str | Path, *, unfinished: bool = False) -> Iterator[RecordedMessage]:
    """Every message of a recording in file order.

    ``unfinished=True`` reads a file without its summary (the recorder crashed) with a non-seeking
    reader and stops at the first truncated record (logged); a complete file reads the same either way.
    A chunk the recorder had not flushed is lost whole: it is the crash's loss, at most one flush
    period.
    """
    with open(path, "rb") as f:
        reader = NonSeekingReader(f) if unfinished else make_reader(f)
        try:
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                yield RecordedMessage(
                    channel.topic,
                    channel.metadata.get("zenoh_key", channel.topic),
                    channel.message_encoding,
                    schema.name if schema is not None else "",
                    message.log_time,
                    message.publish_time,
                    bytes(message.data),
                )
        except Exception as err:  # a truncated tail fails anywhere in mcap, struct or zstd parsing
            if not unfinished:
                raise
            log.info("%s ends in a truncated record (an unfinished recording): %s", path, err)


def iter_raw(path: str | Path, *, unfinished: bool = False) -> Iterator[tuple[str, int, Any]]:
    """(Zenoh key, receive time ns, decoded message) of every valid raw payload, in file order."""
    for rec in read_messages(path, unfinished=unfinished):
        if rec.encoding != RAW_ENCODING:
            continue
        try:
            yield rec.key, rec.publish_time, decode_payload(rec.data)
        except MessageError:
            continue


def read_attachments(path: str | Path) -> dict[str, bytes]:
    """The files stored with a recording (``McapRecorder.attach``), by name; {} for none. A file cut
    short keeps every attachment before the cut (the recorder writes them first): the dict was built
    in one expression, so the cut's exception dropped what had been read and a recording cut at 60 %
    "stored no config"."""
    found: dict[str, bytes] = {}
    with open(path, "rb") as f:
        try:
            for attachment in NonSeekingReader(f).iter_attachments():
                found[attachment.name] = bytes(attachment.data)
        except Exception as err:  # a truncated tail fails anywhere in mcap, struct or zstd parsing
            log.info(
                "%s: attachments after a truncated record unreadable (%d read before it): %s", path, len(found), err
            )
    return found


#: The first bytes of every MCAP file (the spec's magic: 0x89, "MCAP", the major version "0", CR LF).
MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_recording_file(path: str | Path) -> None:
    """ConfigError naming ``path`` unless it is a readable file that starts as an MCAP file does.

    An empty file or a text file read with the non-seeking reader is no records at all: it was
    accepted as a 0-second recording. A file with the magic but cut short is still a recording (what
    was flushed before the cut reads back)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as err:
        raise ConfigError(f"cannot read recording {path}: {err.strerror}") from err
    if not head:
        raise ConfigError(f"recording {path} is empty")
    if head != MCAP_MAGIC:
        raise ConfigError(f"recording {path} is not an MCAP file (it starts with {head[:8]!r}, not {MCAP_MAGIC!r})")


def iter_recorded(path: str | Path, cls: type, key_suffix: str, *, unfinished: bool = True) -> Generator[Any]:
    """The decoded ``cls`` messages recorded on keys ending in ``key_suffix`` (e.g. ``/camera/cam0/image``),
    from the raw channels, in file order (any robot name: a recording replays on another robot)."""
    for key, _receive_ns, msg in iter_raw(path, unfinished=unfinished):
        if key.endswith(key_suffix) and isinstance(msg, cls):
            yield msg
