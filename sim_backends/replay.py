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
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from wmr_hil.drivers.camera import REPLAY_PREFIX, Camera, CameraScene, GrabberSettings

from wmr_hil.errors import ConfigError, DeviceError, EndOfStreamError
from wmr_hil.messages import ImageMsg
from wmr_hil.recording.mcap_writer import (
    RAW_ENCODING,
    check_recording_file,
    decode_payload,
    iter_recorded,
    read_messages,
)

#: Key suffix of the servo's commands (any robot name).
CMD_SUFFIX = "/servo/cmd_vel"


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
        start = first_answered_frame(self.path) or 0
        self._frames = iter_recorded(self.path, ImageMsg, f"/camera/{self.camera}/image")
        self._next = next(self._frames, None)
        while self._next is not None and self._next.seq < start:
            self._next = next(self._frames, None)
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

    def _grab(self) -> tuple[NDArray[np.uint8], int, int]:
        msg = self._next
        if msg is None or self._frames is None:
            raise EndOfStreamError(f"replay: end of {self.path}")
        self._next = next(self._frames, None)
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
