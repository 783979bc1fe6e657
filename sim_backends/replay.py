"""The ``replay`` camera backend: the mono8 frames of an MCAP recording, at their recorded timing.

    [grabber]
    backend = "replay"
    [grabber.replay]
    source = "run.mcap"          # or ``wmr-hil camera --source replay:run.mcap`` (selects the backend)
    replay_rate = 1.0

Its settings are [grabber.replay] (``ReplaySettings``) and [grabber] ``camera`` (whose frames).

Frames are the ImageMsg payloads recorded on the raw channel of ``.../camera/<camera>/image``
(``wmr_hil.recording``), any robot name, in file order. Frame k is handed out at t0 + (stamp_k -
stamp_0) / ``rate`` on the monotonic clock (``rate`` 2.0: twice as fast; 0: as fast as asked), and
keeps its recorded capture stamp and sequence number, so the tracks published from it carry them: the
servo's law time (the frame stamps) and the recorded commands line up. Play starts at the first frame
the recorded servo answered (the lowest ``frame_seq`` on ``.../servo/cmd_vel``; from the first frame
without recorded commands): frames the camera sent before the servo was up would otherwise start the
replayed servo's task (eq. 27's t) earlier than the recorded one's. Frames the recording lacks
show as sequence gaps (``Camera.dropped``). At the end of the recording ``grab`` raises
EndOfStreamError. The file is read as it is played (one frame in memory), and an unfinished
recording (the recorder was killed) plays up to its last flushed chunk.

A recording that vanishes while it plays: deleted, it plays on to its end (the open file keeps its
data); cut short (truncated) or its medium gone (a read fails: OSError), ``grab`` raises
``SourceLostError`` naming the file and the last frame played, and the camera process exits 1 with
that line. Cut short means: a record that cannot be read in a file that was complete at configure
(its footer there), or an unfinished one (a killed recorder's) shorter than it was at configure;
an unfinished file read up to its first truncated record is at its end, as ever. The frame read
before the failure is still played (it was the recording's); nothing after it. (The frames are read
here, not with ``mcap_writer.iter_recorded``, which ends quietly at any failure, a failing read
included; a seeking reader would read the whole file before its first frame in file order.)
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import NonSeekingReader
from numpy.typing import NDArray
from wmr_hil.drivers.camera import REPLAY_PREFIX, Camera, CameraScene, GrabberSettings, SourceLostError

from wmr_hil.errors import ConfigError, DeviceError, EndOfStreamError, MessageError
from wmr_hil.messages import ImageMsg
from wmr_hil.recording.mcap_writer import (
    MCAP_MAGIC,
    RAW_ENCODING,
    check_recording_file,
    decode_payload,
    read_messages,
    recorded_from,
    recorded_message,
)

#: Key suffix of the servo's commands (any robot name).
CMD_SUFFIX = "/servo/cmd_vel"


def is_complete(path: Path) -> bool:
    """Does the file end as a closed MCAP file does (its footer's magic: a summary to seek with)?"""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size < 2 * len(MCAP_MAGIC):
            return False
        f.seek(size - len(MCAP_MAGIC))
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


class _TruncatedError(Exception):
    """A record of the file that cannot be parsed (its bytes end, or are not a record): the file's end
    if it was unfinished, else it was cut."""


def recorded_frames(path: Path, camera: str) -> Generator[ImageMsg, None, None]:
    """The frames of ``camera`` in file order, read as they are asked for (as ``iter_recorded``);
    a read that fails raises its OSError, a record that cannot be parsed ``_TruncatedError``."""
    suffix = f"/camera/{camera}/image"
    with open(path, "rb") as f:
        messages = NonSeekingReader(f).iter_messages(log_time_order=False)
        while True:
            try:
                item = next(messages, None)
            except OSError:
                raise
            except Exception as err:  # a cut record fails anywhere in mcap, struct or zstd parsing
                raise _TruncatedError(f"{type(err).__name__}: {err}") from err
            if item is None:
                return
            schema, channel, message = item
            if not channel.metadata.get("zenoh_key", channel.topic).endswith(suffix):
                continue
            rec = recorded_from(schema, channel, message)
            try:
                msg = recorded_message(rec)
            except MessageError:
                continue
            if isinstance(msg, ImageMsg):
                yield msg


def first_answered_frame(path: Path) -> int | None:
    """The lowest frame sequence number the recorded servo answered; None without recorded commands."""
    first = None
    for rec in read_messages(path, unfinished=True):
        if rec.encoding == RAW_ENCODING and rec.key.endswith(CMD_SUFFIX):
            try:
                seq = decode_payload(rec.data).frame_seq
            except (ValueError, AttributeError):
                continue
            first = seq if first is None else min(first, seq)
    return first


log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplaySettings:
    """[grabber.replay]: the recording to play and how fast."""

    source: str = ""  # the MCAP recording (a "replay:" prefix, as --source takes it, is allowed)
    replay_rate: float = 1.0  # speed-up of the recorded timing (0: as fast as asked)

    def __post_init__(self) -> None:
        if self.replay_rate < 0:
            raise ConfigError(f"[grabber.replay] replay_rate must be >= 0, got {self.replay_rate}")

    @property
    def path(self) -> Path:
        """The recording: ``source`` without its ``replay:`` prefix."""
        return Path(self.source.removeprefix(REPLAY_PREFIX))


class ReplayCamera(Camera):
    """Plays the recorded frames of ``camera`` from the MCAP file ``path`` at ``rate`` x their timing."""

    settings_type = ReplaySettings

    def __init__(self, path: str | Path, camera: str = "cam0", rate: float = 1.0) -> None:
        super().__init__()
        if rate < 0:
            raise ConfigError(f"replay rate must be >= 0, got {rate}")
        self.path = Path(path)
        self.camera = camera
        self.rate = float(rate)
        self._frames: Generator[ImageMsg, None, None] | None = None
        self._next: ImageMsg | None = None
        self._stop = threading.Event()
        self._t0_ns = 0
        self._stamp0 = 0
        self._complete = False  # read through the file's index (its footer was there at configure)
        self._size0 = 0  # the file's size at configure
        self._lost: SourceLostError | None = None  # why the frames after the last read cannot come
        self.played = 0  # frames handed out

    @classmethod
    def from_settings(cls, grabber: GrabberSettings, settings: ReplaySettings, scene: CameraScene) -> ReplayCamera:
        if not settings.source.removeprefix(REPLAY_PREFIX):
            raise ConfigError("[grabber.replay] source names no recording (or give --source replay:FILE.mcap)")
        if settings.path.is_file():  # an empty or a text file is bad input (exit 2), not a recording of no frames
            check_recording_file(settings.path)
        return cls(settings.path, grabber.camera, settings.replay_rate)

    def describe(self) -> str:
        return f"replay {self.path}"

    def stop_waiting(self) -> None:
        self._stop.set()

    def _on_configure(self) -> None:
        if not self.path.is_file():
            raise DeviceError(f"replay: no recording {self.path}")
        self._size0 = self.path.stat().st_size
        self._complete = is_complete(self.path)
        self._lost = None
        start = first_answered_frame(self.path) or 0
        self._frames = recorded_frames(self.path, self.camera)
        self._next = self._read_next()
        while self._next is not None and self._next.seq < start:
            self._next = self._read_next()
        if self._lost is not None:
            raise DeviceError(f"replay: {self._lost}")
        if start:
            log.info("replay: from frame %d, the first the recorded servo answered", start)
        if self._next is None:
            raise DeviceError(
                f"replay: {self.path} holds no image of camera {self.camera!r} "
                "(record with images: `wmr-hil record` without --no-images)"
            )
        self._stamp0 = self._next.stamp_ns

    def _on_activate(self) -> None:
        self._stop.clear()
        self._t0_ns = time.monotonic_ns()

    def _read_next(self) -> ImageMsg | None:
        """The next recorded frame; None at the end, with ``_lost`` set when it came early."""
        assert self._frames is not None
        try:
            msg = next(self._frames, None)
        except OSError as err:  # the medium gone, or the file system failing
            self._lost = SourceLostError(f"{self.path} cannot be read on ({err})")
            return None
        except _TruncatedError as err:
            if self._complete:
                self._lost = SourceLostError(f"{self.path} was cut short while it played ({err})")
            else:  # an unfinished recording ends in a cut record: its end, unless it was cut further
                self._lost = self._shortened()
            return None
        if msg is None:  # a clean end; a cut at a record's boundary ends cleanly too
            self._lost = self._shortened()
        return msg

    def _shortened(self) -> SourceLostError | None:
        """At a recording's end: was it its end, or was the file cut or its medium lost meanwhile?"""
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return None  # deleted while it played: the open file kept its data, all of it was read
        except OSError as err:
            return SourceLostError(f"{self.path} can no longer be seen ({err})")
        if size < self._size0:
            return SourceLostError(f"{self.path} was cut short while it played ({size} of {self._size0} bytes)")
        return None

    def _grab(self) -> tuple[NDArray[np.uint8], int, int]:
        msg = self._next
        if msg is None or self._frames is None:
            if self._lost is not None:
                raise SourceLostError(
                    f"replay: {self._lost}: stopped after {self.played} frames (the last seq {self._last_seq})"
                )
            raise EndOfStreamError(f"replay: end of {self.path}")
        self._next = self._read_next()
        self.played += 1
        if self.rate > 0:
            delay = self._t0_ns + (msg.stamp_ns - self._stamp0) / self.rate - time.monotonic_ns()
            if delay > 0:
                self._stop.wait(delay * 1e-9)
        return msg.as_array(), msg.stamp_ns, msg.seq

    def _on_close(self) -> None:
        self._stop.set()
        if self._frames is not None:
            self._frames.close()  # closes the file
        self._frames = None
        self._next = None
