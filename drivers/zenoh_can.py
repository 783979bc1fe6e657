"""A python-can interface that carries CAN frames between processes over Zenoh.

Where SocketCAN is missing (this kernel has no AF_CAN) the driver and the simulated base still talk
CAN: each frame is a ``messages.CanFrameMsg`` put on ``topics.can_bus(robot, channel)``. Registered as
the ``zenoh`` entry point of ``can.interface``, so::

    bus = can.Bus(interface="zenoh", channel="can0", robot="wmr1")                    # client of the robot router
    bus = can.Bus(interface="zenoh", channel="can0", zenoh_connect=["tcp/127.0.0.1:7447"])
    bus = ZenohCanBus("can0", session=node.session, remote_only=True)                # a process's only bus

Like a SocketCAN socket: a bus never receives its own frames (each instance has a random sender id),
every other bus on the channel receives them, and the receive queue is bounded (the oldest frame is
dropped when it is full, and counted in ``dropped``). Only classic CAN (up to 8 data bytes) is carried.

**One owner per identifier.** On a real bus a frame's identifier names its one transmitter (the
driver sends the command ids, the base the feedback and status ids); on Zenoh anyone may put a
frame, and copies of real frames with only the wrapper's sender changed drove the simulated base
0.36-0.53 m while every genuine wheel command was zero. So a bus accepts an identifier only from its
owner, ``CanFrameMsg.sender``:

- **configured**: ``owners={0x100: 7}`` fixes the owner of an id, and the owner's bus is built with
  ``sender_id=7`` (a stable id instead of a random one, so a restarted driver keeps it);
- **learnt** (the default for an id not configured): the first sender seen owns it; the id is free
  again after its owner has been silent for ``owner_timeout`` s (1 s: longer than any ``[base]
  cmd_timeout``, so the base has stopped before another sender can take the id; a restarted driver
  has a new random sender id and takes over after that silence).

A frame from another sender is dropped, counted in ``rejected_sender`` (``rejected`` counts
undecodable ones) and logged once per episode per identifier. This is the in-process defence: a
sender id is a field anyone may copy, and a driver that is dead leaves a learnt id to whoever takes
it after ``owner_timeout``; keeping other hosts off the robot's keys is transport-level
authentication and access control (the across-hosts work, docs/across-hosts.md).
"""

from __future__ import annotations

import logging
import queue
import random
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import can
import zenoh

from wmr_hil import topics
from wmr_hil.errors import DeviceError, MessageError
from wmr_hil.messages import CanFrameMsg
from wmr_hil.transport import ZenohSettings, open_session

log = logging.getLogger(__name__)


class ZenohCanBus(can.BusABC):
    """CAN over Zenoh. ``zenoh_*`` kwargs are ZenohSettings fields (loopback client defaults)."""

    def __init__(
        self,
        channel: Any = "can0",
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        robot: str = "wmr1",
        session: zenoh.Session | None = None,
        zenoh_settings: ZenohSettings | None = None,
        zenoh_mode: str | None = None,
        zenoh_connect: Sequence[str] | None = None,
        zenoh_listen: Sequence[str] | None = None,
        zenoh_lease_ms: int | None = None,
        zenoh_config_file: str | None = None,
        receive_own_messages: bool = False,
        remote_only: bool | None = None,
        rx_queue_size: int = 1000,
        owners: Mapping[int, int] | None = None,
        sender_id: int | None = None,
        owner_timeout: float = 1.0,
        **kwargs: Any,
    ) -> None:
        if rx_queue_size < 1:
            raise ValueError("rx_queue_size must be at least 1")
        if not owner_timeout > 0:
            raise ValueError("owner_timeout must be > 0")
        self.channel = str(channel)
        self.channel_info = f"Zenoh CAN {robot}/{self.channel}"
        self.key = topics.can_bus(robot, self.channel)
        self.receive_own_messages = receive_own_messages
        self.dropped = 0
        self.rejected = 0
        self.rejected_sender = 0  # frames from a sender that does not own their identifier
        self._sender = random.getrandbits(63) if sender_id is None else sender_id
        self._configured_owners = dict(owners or {})
        self._owner_timeout_ns = int(owner_timeout * 1e9)
        self._owners: dict[int, tuple[int, int]] = {}  # learnt: id -> (sender, monotonic ns last seen)
        self._intruded: set[int] = set()  # ids in an episode of frames from another sender
        self._queue: queue.Queue[can.Message] = queue.Queue(rx_queue_size)
        self._queue_lock = threading.Lock()
        self._owns_session = session is None
        if session is None:
            base = zenoh_settings or ZenohSettings()
            settings = ZenohSettings(
                mode=zenoh_mode or base.mode,
                connect=tuple(zenoh_connect) if zenoh_connect is not None else base.connect,
                listen=tuple(zenoh_listen) if zenoh_listen is not None else base.listen,
                lease_ms=zenoh_lease_ms or base.lease_ms,
                config_file=zenoh_config_file if zenoh_config_file is not None else base.config_file,
                runtime=base.runtime,
            )
            try:
                session = open_session(settings)
            except DeviceError as err:
                raise can.CanInitializationError(f"{self.channel_info}: {err}") from err
        self._session = session
        self._publisher = session.declare_publisher(self.key)
        # Zenoh hands a session its own puts too: for a bus alone on its session (its own, or a
        # process's with ``remote_only``) they are not even delivered, which saves a Python callback
        # per frame sent; on a shared session the sender id below tells them apart.
        if remote_only is None:
            remote_only = self._owns_session
        origin = zenoh.Locality.REMOTE if remote_only and not receive_own_messages else zenoh.Locality.ANY
        self._subscriber = session.declare_subscriber(self.key, self._on_sample, allowed_origin=origin)
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            frame = CanFrameMsg.decode(sample.payload.to_bytes())
        except MessageError as err:
            self.rejected += 1
            if self.rejected <= 5:
                log.warning("%s: rejected a frame: %s", self.channel_info, err)
            return
        if frame.sender == self._sender and not self.receive_own_messages:
            return
        if not self.owner_accepts(frame.arbitration_id, frame.sender, time.monotonic_ns()):
            return
        msg = can.Message(
            timestamp=frame.stamp_ns / 1e9,
            arbitration_id=frame.arbitration_id,
            is_extended_id=frame.is_extended_id,
            is_remote_frame=frame.is_remote_frame,
            is_error_frame=frame.is_error_frame,
            dlc=len(frame.data),
            data=frame.data,
            channel=self.channel,
            is_rx=True,
        )
        with self._queue_lock:
            while True:
                try:
                    self._queue.put_nowait(msg)
                    return
                except queue.Full:
                    try:
                        self._queue.get_nowait()
                        self.dropped += 1
                    except queue.Empty:
                        pass

    def owner_accepts(self, arbitration_id: int, sender: int, now_ns: int) -> bool:
        """Whether ``sender`` owns ``arbitration_id`` (configured, or learnt: first seen, free after
        ``owner_timeout`` of its owner's silence); a refusal is counted and logged once per episode."""
        owner = self._configured_owners.get(arbitration_id)
        if owner is None:
            learnt = self._owners.get(arbitration_id)
            if learnt is None or now_ns - learnt[1] > self._owner_timeout_ns or learnt[0] == sender:
                if learnt is not None and learnt[0] != sender:
                    log.info("%s: id %#x has a new owner (the last was silent)", self.channel_info, arbitration_id)
                self._owners[arbitration_id] = (sender, now_ns)
                owner = sender
            else:
                owner = learnt[0]
        if owner == sender:
            if arbitration_id in self._intruded:
                self._intruded.discard(arbitration_id)
                log.info("%s: id %#x only from its owner again", self.channel_info, arbitration_id)
            return True
        self.rejected_sender += 1
        if arbitration_id not in self._intruded:
            self._intruded.add(arbitration_id)
            log.warning(
                "%s: frames with id %#x from sender %x, not its owner %x: dropped",
                self.channel_info,
                arbitration_id,
                sender,
                owner,
            )
        return False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        try:
            return self._queue.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        if msg.is_fd or len(msg.data) > 8:
            raise can.CanOperationError(f"{self.channel_info} carries classic CAN only ({len(msg.data)} bytes)")
        frame = CanFrameMsg(
            time.time_ns(),  # like SocketCAN: the frame is stamped when it goes on the bus
            msg.arbitration_id,
            msg.is_extended_id,
            msg.is_remote_frame,
            msg.is_error_frame,
            bytes(msg.data),
            self._sender,
        )
        try:
            self._publisher.put(frame.encode())
        except MessageError as err:
            raise can.CanOperationError(f"{self.channel_info}: {err}") from err
        except Exception as err:  # zenoh.ZError: the session is closed or broken
            raise can.CanOperationError(f"{self.channel_info}: put failed: {err}") from err

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        for entity in (self._subscriber, self._publisher):
            try:
                entity.undeclare()
            except Exception:  # the session may already be closed
                log.debug("undeclare failed", exc_info=True)
        if self._owns_session:
            self._session.close()
