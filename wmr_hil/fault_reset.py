"""The operator's fault reset of a running motor driver, over Zenoh (issue 18: "fault reset by operator
command only, never automatically while a non-zero command stands").

- **request**: the operator (``wmr-hil drive reset-fault``, the CAN bench) puts a request id (ASCII,
  at most ``MAX_REQUEST`` bytes) on ``topics.control(robot, "reset_fault")``. A put, not a queryable:
  the robot's access control lets only a commander put under ``wmr/<robot>/control/**``, while an
  observer may query every key (wmr_hil/transport.py's read rules), so a queryable would let an
  observer reset a drive.
- **served**: the driver process queues it (Zenoh's callback thread must not run the reset: its SDO
  walk holds the driver's lock for up to seconds) and its loop runs ``BaseDriver.reset_fault`` between
  two spins (``FaultResetServer.serve``). The driver refuses while a non-zero command stands or the
  wheels still turn (``drivers/reset_rule.py``, for CiA 402's walk and AgileX's 0x441 alike); a
  protocol without a fault reset refuses always.
- **answered**: ``FaultResetReply`` (JSON: the request id, done or not, and why) on ``reply_key(robot)``,
  beside the driver's status. Nobody from outside may put there (not under ``control/**``).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
import uuid
from typing import TYPE_CHECKING, Any, NamedTuple

from wmr_hil import topics
from wmr_hil.errors import MessageError, WmrError
from wmr_hil.transport import payload_bytes

if TYPE_CHECKING:
    import zenoh

    from wmr_hil.drivers.base_driver import BaseDriver
    from wmr_hil.runtime import Node

log = logging.getLogger(__name__)

REQUEST = "reset_fault"
#: Longest request id read (a longer payload is not a request: logged and dropped).
MAX_REQUEST = 64


def request_key(robot: str) -> str:
    """Where the operator asks: ``wmr/<robot>/control/reset_fault`` (commanders only)."""
    return topics.control(robot, REQUEST)


def reply_key(robot: str) -> str:
    """Where the driver answers: ``wmr/<robot>/base/reset_fault`` (beside its odometry and status)."""
    return f"{topics.root(robot)}/base/reset_fault"


class FaultResetReply(NamedTuple):
    """The driver's answer to one request: ``done`` (the drives are enabled again) or why not."""

    request: str
    done: bool
    detail: str

    def encode(self) -> bytes:
        return json.dumps(self._asdict()).encode("utf-8")

    @classmethod
    def decode(cls, payload: bytes) -> FaultResetReply:
        try:
            data = json.loads(payload)
            return cls(str(data["request"]), bool(data["done"]), str(data["detail"]))
        except (ValueError, KeyError, TypeError) as err:
            raise MessageError(f"not a fault reset reply: {payload[:60]!r}") from err


def reset(driver: BaseDriver, request: str) -> FaultResetReply:
    """Run the driver's fault reset; its refusal or failure is the reply's detail, never raised."""
    was = getattr(driver, "fault", None)
    try:
        driver.reset_fault()
    except WmrError as err:  # CommandError: refused; DeviceError: a drive did not follow
        log.warning("fault reset (request %s) not done: %s", request, err)
        return FaultResetReply(request, False, str(err))
    return FaultResetReply(
        request, True, f"drives enabled again (was: {was})" if was else "no trip stood; drives enabled"
    )


class FaultResetServer:
    """The driver process's side: requests queued from Zenoh's thread, run by ``serve`` in the loop."""

    def __init__(self, node: Node, driver: BaseDriver) -> None:
        self.driver = driver
        self._requests: queue.SimpleQueue[str] = queue.SimpleQueue()
        # DROP, not BLOCK: a frozen operator's session must never stall the driver's loop (and with it
        # the host's heartbeat, which the drives' consumers would answer with a quick stop)
        self._pub = node.publisher(reply_key(node.robot))
        node.subscribe(request_key(node.robot), self._on_request)

    def _on_request(self, sample: zenoh.Sample) -> None:
        payload = payload_bytes(sample)
        try:
            request = payload.decode("ascii")
        except UnicodeDecodeError:
            request = ""
        if not request or len(payload) > MAX_REQUEST or not request.isprintable():
            log.warning("fault reset request dropped: not a request id (%d bytes)", len(payload))
            return
        self._requests.put(request)

    def serve(self) -> None:
        """Run the queued requests, one reset each, and answer each (call from the driver's loop)."""
        while True:
            try:
                request = self._requests.get_nowait()
            except queue.Empty:
                return
            log.warning("fault reset requested by the operator (request %s)", request)
            self._pub.put(reset(self.driver, request).encode())


def request_reset(session: Any, robot: str, timeout: float) -> FaultResetReply:
    """Ask the running driver of ``robot`` for a fault reset and wait for its answer (``timeout`` s for
    the driver to be found and as long again for its answer); WmrError when nobody answers."""
    request = uuid.uuid4().hex
    replies: list[FaultResetReply] = []
    answered = threading.Event()

    def on_reply(sample: Any) -> None:
        try:
            reply = FaultResetReply.decode(payload_bytes(sample))
        except MessageError:
            return
        if reply.request == request:
            replies.append(reply)
            answered.set()

    sub = session.declare_subscriber(reply_key(robot), on_reply)
    pub = session.declare_publisher(request_key(robot))
    try:
        deadline = time.monotonic() + timeout
        while not pub.matching_status.matching:  # a put before the driver's subscriber is heard is lost
            if time.monotonic() > deadline:
                raise WmrError(
                    f"no motor driver of robot {robot!r} listens on {request_key(robot)} within {timeout:g} s"
                )
            time.sleep(0.02)
        pub.put(request.encode("ascii"))
        if not answered.wait(timeout):
            raise WmrError(f"the motor driver of robot {robot!r} did not answer the fault reset within {timeout:g} s")
        return replies[0]
    finally:
        pub.undeclare()
        sub.undeclare()
