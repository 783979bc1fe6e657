"""MCAP recordings of wmr-hil messages: Foxglove's own schemas for viewers, the payloads for replay.

Recording format 2 (the file's ``wmr-hil`` metadata record says ``recording_format``):

- **images** once, on topic ``<key>`` (e.g. ``wmr/wmr1/camera/cam0/image``) as protobuf
  ``foxglove.RawImage`` (mono8), which Foxglove's Image panel shows; the frame's ``seq`` is the MCAP
  message's sequence (mod 2**32) and its ``camera_id`` the channel's metadata, so ``iter_raw`` gives
  back the ImageMsg that was received. Format 1 stored each image twice, as JSON+base64 and raw: a
  640x480 frame cost 717 kB before compression and its JSON ~1.5 ms to encode (bench/recording.py).
- **every other message** on two channels: topic ``<key>``, ``json`` with a ``jsonschema`` (a flat
  object of its fields, ``wmr_hil.<Type>``: Foxglove's Plot and Raw Message panels read it), and
  topic ``raw/<key>``, message encoding ``wmr-hil``, schema ``wmr_hil.<Type>.v<version>``: the
  payload exactly as received, for lossless replay (``iter_raw``).
- **Foxglove-native companions** where a schema exists (wmr_hil/recording/foxglove_messages.py):
  the tracks' points as ``foxglove.ImageAnnotations`` on ``.../camera/<cam>/annotations``, odometry
  and the true pose as ``foxglove.PoseInFrame`` on ``<key>/pose``, and each process's health as a
  ``foxglove.Log`` line on ``wmr/<robot>/log`` when its level changes.
- CAN frames (``wmr-hil record --topics can``) as any other message: JSON and raw.

Log time is the message's capture stamp (``stamp_ns``), publish time the recorder's receive time
(both CLOCK_REALTIME ns); a payload that fails validation is kept on the raw channel only, logged at
its receive time. Files of format 1 read the same through ``iter_raw`` (their images from the raw
channel; tests/recording/data/recording_v1.mcap is one).

Files can be stored with the recording (``attach``: ``wmr-hil record`` stores its config and the
servo's teach file, which ``wmr-hil replay --check`` reuses); ``read_attachments`` reads them back.

Crash safety: messages go into chunks (zstd); ``flush()`` closes the chunk in progress and flushes the
file, so a recorder killed with SIGKILL leaves a file whose every flushed chunk is readable with a
non-seeking reader (``read_messages(..., unfinished=True)``; a seeking reader needs the footer that
``close()`` writes). ``close()`` writes the summary and footer: a cleanly stopped file is complete.

Off the callback: ``write`` (a Zenoh callback in ``wmr-hil record``) decodes the payload and builds
its records, then queues them; one writer thread of the recorder hands them to the MCAP writer,
which compresses each 4 MB chunk (~380 ms on this host with a camera's images: held inside the
callback, that stalled every other subscription of the recorder and, with Zenoh's receive thread
blocked, its session). ``flush`` and ``close`` wait for the writer to catch up, so what they
promise still holds when they return. The queue holds at most ``MAX_BACKLOG_BYTES``; a payload
beyond is dropped and counted (``stats.dropped``), never blocking the callback.
"""

from __future__ import annotations

import base64
import functools
import json
import logging
import queue
import threading
import time
from collections.abc import Generator, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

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
from wmr_hil.recording.foxglove_messages import (
    IMAGE_ANNOTATIONS,
    LOG,
    POSE_IN_FRAME,
    PROTOBUF,
    RAW_IMAGE,
    decode_raw_image,
    image_annotations_message,
    image_from_raw_image,
    log_message,
    pose_in_frame_message,
    raw_image_message,
    stamp_in_foxglove_range,
)
from wmr_hil.recording.foxglove_messages import schema as foxglove_schema

log = logging.getLogger(__name__)

RAW_ENCODING = "wmr-hil"
RAW_PREFIX = "raw/"
PROFILE = ""  # no ROS profile: JSON and custom channels
LIBRARY = "wmr-hil recorder"
#: What ``write`` stores (the module docstring); format 1 files have no metadata record saying so.
RECORDING_FORMAT = 2
FORMAT_METADATA = "wmr-hil"
#: The frames the Foxglove companions' poses are in.
ODOM_FRAME = "odom"
WORLD_FRAME = "world"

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


def _json_type(value: Any) -> dict[str, Any]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int):
        return {"type": "integer"}
    if isinstance(value, float):
        return {"type": "number"}
    return {"type": "string"}


def message_schema(cls: type) -> dict[str, Any]:
    """The JSON schema of ``to_json(cls)`` objects (flat fields, plus per-type extras); not for images."""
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


def to_json(msg: Any) -> dict[str, Any]:
    """The JSON object recorded for a decoded message (an image has none: it is a foxglove.RawImage)."""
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
    dropped: int = 0  # payloads not recorded: the writer's queue was full (MAX_BACKLOG_BYTES)
    backlog_bytes: int = 0  # queued for the writer thread now
    backlog_peak: int = 0


#: Bytes the writer thread's queue may hold (a few seconds of a camera's images at 30 fps).
MAX_BACKLOG_BYTES = 256 * 1024 * 1024


class _Record(NamedTuple):
    """One MCAP message for the writer thread, with what registering its schema and channel needs."""

    topic: str
    encoding: str
    schema: str
    schema_encoding: str
    schema_data: bytes
    key: str
    metadata: dict[str, str] | None
    log_time: int
    data: bytes
    publish_time: int
    sequence: int


class _Attachment(NamedTuple):
    name: str
    media_type: str
    data: bytes
    stamp_ns: int


class _Flush(NamedTuple):
    done: threading.Event


_FINISH = object()


@functools.cache
def _json_schema_bytes(cls: type) -> bytes:
    return json.dumps(message_schema(cls)).encode()


class Companion(NamedTuple):
    """A Foxglove-native message recorded beside a wmr-hil one: its topic, schema name and bytes."""

    topic: str
    schema: str
    data: bytes


def robot_root(key: str) -> str:
    """``wmr/<robot>`` of a key (the recorder takes any robot's keys)."""
    return "/".join(key.split("/", 2)[:2])


class McapRecorder:
    """Writes received wmr-hil payloads to an MCAP file. Thread-safe: Zenoh callbacks may call ``write``
    concurrently; the MCAP writer itself runs in the recorder's own thread (module docstring). Use as
    a context manager or call ``close()``; after close, writes are ignored. A failure of the writer
    thread (a full disk) is raised by the next ``flush`` or by ``close``.

    ConfigError at once where foxglove-sdk is missing (the images are foxglove.RawImage)."""

    def __init__(self, output: str | Path | BinaryIO, *, chunk_size: int = 4 * 1024 * 1024) -> None:
        names = (RAW_IMAGE, IMAGE_ANNOTATIONS, POSE_IN_FRAME, LOG)
        self._foxglove_schemas = {name: foxglove_schema(name) for name in names}  # foxglove-sdk missing: ConfigError
        self._file: BinaryIO = open(output, "wb") if isinstance(output, str | Path) else output  # noqa: SIM115
        self._owns_file = isinstance(output, str | Path)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._writer.add_metadata(FORMAT_METADATA, {"recording_format": str(RECORDING_FORMAT)})
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._health_levels: dict[str, int] = {}  # key -> the level last logged as foxglove.Log
        self._closed = False
        self.stats = RecorderStats()
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(name, encoding, data)
        return self._schemas[name]

    def _channel_id(
        self, topic: str, encoding: str, schema_id: int, key: str, metadata: dict[str, str] | None = None
    ) -> int:
        if (topic, encoding) not in self._channels:
            self._channels[(topic, encoding)] = self._writer.register_channel(
                topic, encoding, schema_id, metadata={"zenoh_key": key, **(metadata or {})}
            )
        return self._channels[(topic, encoding)]

    def _protobuf_record(
        self,
        topic: str,
        schema_name: str,
        key: str,
        log_time: int,
        data: bytes,
        publish_time: int,
        sequence: int,
        metadata: dict[str, str] | None = None,
    ) -> _Record:
        s = self._foxglove_schemas[schema_name]
        return _Record(
            topic, PROTOBUF, s.name, s.encoding, s.data, key, metadata, log_time, data, publish_time, sequence
        )

    # --- the writer thread: the only caller of the MCAP writer after __init__ ----------------------------

    def _run(self) -> None:
        while True:
            op = self._queue.get()
            if op is _FINISH:
                self._finish()
                return
            if isinstance(op, _Flush):
                self._guarded(self._flush_file)
                op.done.set()
                continue
            if isinstance(op, list):  # one write's records, with their size in the backlog
                size = sum(len(r.data) for r in op)
                self._guarded(lambda records=op: self._add(records))
                with self._lock:
                    self.stats.backlog_bytes -= size
            elif isinstance(op, _Attachment):
                self._guarded(
                    lambda a=op: self._writer.add_attachment(a.stamp_ns, a.stamp_ns, a.name, a.media_type, a.data)
                )

    def _guarded(self, action: Any) -> None:
        """Run ``action`` unless the writer failed before; the first failure is kept for flush/close."""
        if self._error is not None:
            return
        try:
            action()
        except Exception as err:  # a full disk, a closed file: the recording cannot go on
            self._error = err
            log.error("the recording failed: %s", err)

    def _add(self, records: list[_Record]) -> None:
        for r in records:
            schema = self._schema_id(r.schema, r.schema_encoding, r.schema_data)
            channel = self._channel_id(r.topic, r.encoding, schema, r.key, r.metadata)
            self._writer.add_message(channel, r.log_time, r.data, r.publish_time, sequence=r.sequence)

    def _flush_file(self) -> None:
        self._writer.flush()
        self.stats.flushes += 1

    def _finish(self) -> None:
        self._guarded(self._writer.finish)
        try:
            self._file.flush()
            if self._owns_file:
                self._file.close()
        except Exception as err:
            self._error = self._error or err

    def _queue_records(self, records: list[_Record]) -> bool:
        """Hand one write's records to the writer thread (called with the lock held); False when the
        backlog is full and they are dropped (counted)."""
        size = sum(len(r.data) for r in records)
        if self.stats.backlog_bytes + size > MAX_BACKLOG_BYTES:
            self.stats.dropped += 1
            if self.stats.dropped == 1 or self.stats.dropped % 1000 == 0:
                log.warning(
                    "the recording falls behind: %d payloads dropped so far (%d MB queued)",
                    self.stats.dropped, self.stats.backlog_bytes // 2**20,
                )  # fmt: skip
            return False
        self.stats.backlog_bytes += size
        self.stats.backlog_peak = max(self.stats.backlog_peak, self.stats.backlog_bytes)
        self._queue.put(records)
        return True

    def _raise_error(self) -> None:
        if self._error is not None:
            raise self._error

    def _companions(self, key: str, msg: Any) -> list[Companion]:
        """The Foxglove-native messages recorded beside ``msg`` (encoded outside the lock)."""
        if isinstance(msg, PointTracks):
            topic = key.rsplit("/", 1)[0] + "/annotations"  # beside the camera's image and tracks
            return [Companion(topic, IMAGE_ANNOTATIONS, image_annotations_message(msg))]
        if isinstance(msg, Odometry):
            pose = pose_in_frame_message(msg.stamp_ns, msg.x, msg.y, msg.theta, ODOM_FRAME)
            return [Companion(f"{key}/pose", POSE_IN_FRAME, pose)]
        if isinstance(msg, TruePose):
            pose = pose_in_frame_message(msg.stamp_ns, msg.x, msg.y, msg.theta, WORLD_FRAME)
            return [Companion(f"{key}/pose", POSE_IN_FRAME, pose)]
        return []  # a Health's foxglove.Log is decided under the lock (its level against the last one)

    def write(self, key: str, payload: bytes, receive_ns: int) -> None:
        """Record one payload received on Zenoh key ``key`` at ``receive_ns``."""
        try:
            msg = decode_payload(payload)
        except MessageError as err:
            msg = None
            reason = str(err)
        if isinstance(msg, ImageMsg):
            if stamp_in_foxglove_range(msg.stamp_ns):
                self._write_image(key, msg, receive_ns)
                return
            msg, reason = None, f"image stamp {msg.stamp_ns} ns outside foxglove.Timestamp's range"
        json_data = None
        companions: list[Companion] = []
        if msg is not None:
            json_data = json.dumps(to_json(msg), separators=(",", ":")).encode()
            if stamp_in_foxglove_range(msg.stamp_ns):  # else no companion: the JSON and raw channels keep it
                companions = self._companions(key, msg)
        with self._lock:
            if self._closed:
                return
            if msg is None:
                self.stats.rejected += 1
                if self.stats.rejected <= 5:
                    log.warning("recording an invalid payload on %s (raw channel only): %s", key, reason)
                self._queue_records(
                    [_Record(RAW_PREFIX + key, RAW_ENCODING, "wmr_hil.unknown", RAW_ENCODING, b"", key, None,
                             receive_ns, payload, receive_ns, 0)]
                )  # fmt: skip
                return
            cls = type(msg)
            log_ns = int(msg.stamp_ns)
            name = f"wmr_hil.{cls.__name__}"
            seq = int(getattr(msg, "seq", 0)) & 0xFFFFFFFF
            raw_doc = (cls.__doc__ or "").strip().encode()
            records = [
                _Record(key, "json", name, "jsonschema", _json_schema_bytes(cls), key, None, log_ns, json_data or b"",
                        receive_ns, seq),
                _Record(RAW_PREFIX + key, RAW_ENCODING, f"{name}.v{cls.VERSION}", RAW_ENCODING, raw_doc, key, None,
                        log_ns, payload, receive_ns, seq),
            ]  # fmt: skip
            log_line = isinstance(msg, Health) and self._health_levels.get(key) != msg.level
            if log_line and stamp_in_foxglove_range(msg.stamp_ns):
                self._health_levels[key] = msg.level
                companions.append(Companion(f"{robot_root(key)}/log", LOG, log_message(msg)))
            for companion in companions:
                records.append(
                    self._protobuf_record(
                        companion.topic, companion.schema, key, log_ns, companion.data, receive_ns, seq
                    )
                )
            if self._queue_records(records):
                self.stats.messages += 1

    def _write_image(self, key: str, msg: ImageMsg, receive_ns: int) -> None:
        """An image's one copy: foxglove.RawImage, its seq the message's sequence, its camera_id the channel's."""
        frame_id = key.rsplit("/", 2)[-2]  # the camera's name: wmr/<robot>/camera/<name>/image
        data = raw_image_message(msg, frame_id)
        record = self._protobuf_record(
            key, RAW_IMAGE, key, msg.stamp_ns, data, receive_ns, msg.seq & 0xFFFFFFFF, {"camera_id": str(msg.camera_id)}
        )
        with self._lock:
            if self._closed:
                return
            if self._queue_records([record]):
                self.stats.messages += 1

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        """Store a file with the recording (the config and teach file a replay check reuses)."""
        with self._lock:
            if not self._closed:
                self._queue.put(_Attachment(name, media_type, bytes(data), time.time_ns()))

    def flush(self) -> None:
        """End the chunk in progress and flush the file once everything written so far is in it: all
        of it survives a crash. Raises the writer thread's failure, if any."""
        done = threading.Event()
        with self._lock:
            if self._closed:
                return
            self._queue.put(_Flush(done))
        done.wait()
        self._raise_error()

    def close(self) -> None:
        """Write what is queued, the summary and footer, and close the file; safe to call twice.
        Raises the writer thread's failure, if any."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(_FINISH)
        self._thread.join()
        self._raise_error()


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
    sequence: int = 0
    metadata: dict[str, str] = field(default_factory=dict, compare=False)


def recorded_from(schema: Any, channel: Any, message: Any) -> RecordedMessage:
    """One record of an mcap reader's ``iter_messages`` (schema, channel, message) as a RecordedMessage."""
    return RecordedMessage(
        channel.topic,
        channel.metadata.get("zenoh_key", channel.topic),
        channel.message_encoding,
        schema.name if schema is not None else "",
        message.log_time,
        message.publish_time,
        bytes(message.data),
        message.sequence,
        dict(channel.metadata),
    )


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
                yield recorded_from(schema, channel, message)
        except Exception as err:  # a truncated tail fails anywhere in mcap, struct or zstd parsing
            if not unfinished:
                raise
            log.info("%s ends in a truncated record (an unfinished recording): %s", path, err)


def recorded_message(rec: RecordedMessage) -> Any:
    """The wmr-hil message a record holds: a raw payload decoded, or an ImageMsg from a foxglove.RawImage
    (its seq the record's sequence, its camera_id the channel's); None for the viewers' records.
    MessageError for an invalid one."""
    if rec.encoding == RAW_ENCODING:
        return decode_payload(rec.data)
    if rec.encoding == PROTOBUF and rec.schema == RAW_IMAGE:
        try:
            camera_id = int(rec.metadata.get("camera_id", "0"))
        except ValueError as err:
            raise MessageError(f"{rec.topic}: camera_id {rec.metadata.get('camera_id')!r} is not a number") from err
        return image_from_raw_image(decode_raw_image(rec.data), rec.sequence, camera_id)
    return None


def iter_raw(path: str | Path, *, unfinished: bool = False) -> Iterator[tuple[str, int, Any]]:
    """(Zenoh key, receive time ns, decoded message) of every valid wmr-hil message, in file order:
    the raw payloads, and the images (format 2's foxglove.RawImage, format 1's raw channel)."""
    for rec in read_messages(path, unfinished=unfinished):
        try:
            msg = recorded_message(rec)
        except MessageError:
            continue
        if msg is not None:
            yield rec.key, rec.publish_time, msg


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
