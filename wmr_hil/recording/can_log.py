"""A candump log of the CAN bus carried over Zenoh: every frame the driver and the base exchanged.

The ``zenoh`` python-can interface (``[base] can = "zenoh:can0"``, the demo's bus) puts each frame
as a ``CanFrameMsg`` on ``topics.can_bus(robot, channel)``, the driver's and the simulated base's
alike. ``CandumpLog`` subscribes there and writes each frame with python-can's own log writer
(``can.CanutilsLogWriter``: ``candump -L`` lines, ``(1700000000.123456) can0 211#0A00... R``), so
python-can's ``can.CanutilsLogReader`` reads it as a log of a real bus.
A frame's time is its sender's stamp (CLOCK_REALTIME), not the arrival. A payload that is not a
CanFrameMsg is counted in ``rejected`` and left out.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

import can
import zenoh

from wmr_hil import topics
from wmr_hil.drivers.can_bus import parse_bus_spec
from wmr_hil.errors import ConfigError, MessageError
from wmr_hil.messages import CanFrameMsg

log = logging.getLogger(__name__)


def can_message(frame: CanFrameMsg, channel: str) -> can.Message:
    """The python-can Message of a frame carried over Zenoh (time in s since the epoch)."""
    return can.Message(
        timestamp=frame.stamp_ns * 1e-9,
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        is_remote_frame=frame.is_remote_frame,
        is_error_frame=frame.is_error_frame,
        data=frame.data,
        channel=channel,
    )


def zenoh_channel(spec: str) -> str | None:
    """The channel of a ``zenoh:<channel>`` bus spec; None for a bus not carried over Zenoh."""
    try:
        interface, channel, _ = parse_bus_spec(spec)
    except ConfigError:
        return None
    return channel if interface == "zenoh" else None


class CandumpLog:
    """Frames on ``topics.can_bus(robot, channel)`` of ``session``, written to ``path`` until ``close``."""

    def __init__(self, session: zenoh.Session, robot: str, channel: str, path: str | Path) -> None:
        self.channel = channel
        self.path = Path(path)
        self.frames = 0
        self.rejected = 0
        self._lock = threading.Lock()
        self._closed = False
        self._writer = can.CanutilsLogWriter(self.path, channel=channel)
        self._sub: Any = session.declare_subscriber(topics.can_bus(robot, channel), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            frame = CanFrameMsg.decode(sample.payload.to_bytes())
        except MessageError:
            self.rejected += 1
            return
        with self._lock:
            if not self._closed:
                self._writer.on_message_received(can_message(frame, self.channel))
                self.frames += 1

    def close(self) -> None:
        """Stop listening and finish the file; safe to call twice."""
        try:
            self._sub.undeclare()
        except Exception:  # the session closed first: the subscriber went with it
            log.debug("CAN log subscriber undeclare failed", exc_info=True)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.stop()
        log.info("CAN log %s: %d frames (%d payloads not CAN frames)", self.path, self.frames, self.rejected)
