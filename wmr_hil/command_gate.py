"""Which velocity commands the motor driver acts on: fresh ones, from the servo, in sequence.

A ``VelocityCommand`` that decodes is not yet a command to obey: anyone on the Zenoh network can put
one (mutated tracks and ``cmd_vel`` drove a robot that should stand at 0.34 m/s), a stalled servo
answers its queued frames in a burst (commands answering frames 470-500 ms old reached CAN after a
0.5 s SIGSTOP), and a replayed or reordered command undoes a newer one. ``CommandGate`` is the
acceptance rule, pure (no clock, no I/O), so scripted sequences test it:

- **sender**: only the session that holds the servo role. The servo's session declares a liveliness
  token ``wmr/<robot>/role/servo/<zid>`` (``ServoRole``) and stamps each command with Zenoh's
  source info (its publisher's id: the session's zid, and the command's seq). The driver watches
  those tokens (``RoleWatcher``): the holder is the session whose token it saw first; a second
  claimant is logged and refused until the holder's token goes (its session closed, or its lease
  expired: a killed servo), then the next claimant holds the role. No token: no command is obeyed.
  This is an in-process defence against a confused or stray publisher: a zid and a token can be
  forged by anyone who may put on the robot's keys; keeping them out is transport-level
  authentication and access control, the across-hosts work (docs/across-hosts.md).
- **staleness**: the frame a command answers (``frame_stamp_ns``, CLOCK_REALTIME) is at most
  ``max_age_ns`` old when the command arrives, and neither it nor the command's own stamp is more
  than ``max_ahead_ns`` in the future (stamp 0 is 56 years old; the year 2200 is in the future).
- **sequence**: per sender, each seq follows the last accepted one in serial-number arithmetic
  mod 2**64 (RFC 1982): ``0 < (seq - last) mod 2**64 < 2**63``, so the servo's wrap from
  2**64 - 1 to 0 is a step of one, and a replayed, duplicated or reordered command is refused. A
  sender's first command may not be seq 0 (the servo counts from 1; 0 comes only after a wrap).

Only an accepted command moves the sequence on: a refused one never re-synchronises it.
"""

from __future__ import annotations

import logging
import threading
from enum import Enum
from typing import Any

import zenoh

from wmr_hil import topics

log = logging.getLogger(__name__)

#: ns a command's frame may be old when the command arrives: [servo] max_track_age's default (0.2 s,
#: beyond which the servo drops tracks) plus the servo's own step and the hop to the driver.
MAX_FRAME_AGE_NS = 250_000_000
#: ns a stamp may be ahead of the driver's clock (another host's clock, synchronised by NTP/PTP).
MAX_AHEAD_NS = 100_000_000
#: Sequence numbers are u64 and wrap (the servo's ``(seq + 1) & U64_MAX``).
SEQ_MODULO = 2**64
#: The role whose commands the driver obeys.
SERVO_ROLE = "servo"
#: The sender of a command handed over inside a process (``wmr-hil robot``): no Zenoh sender.
IN_PROCESS = "in-process"


class Verdict(Enum):
    """What the gate says of one command; every value but ACCEPTED is a reason to drop it."""

    ACCEPTED = "accepted"
    NO_HOLDER = "no session holds the servo role"
    WRONG_SENDER = "not from the session holding the servo role"
    STALE = "answers a frame older than the bound"
    AHEAD = "stamped in the future"
    NOT_NEWER = "seq not after the last accepted one (replayed, duplicated or reordered)"
    FIRST_SEQ_ZERO = "a sender's first command has seq 0"


def seq_after(seq: int, last: int) -> bool:
    """Whether ``seq`` comes after ``last`` in serial-number arithmetic mod 2**64 (RFC 1982)."""
    return 0 < (seq - last) % SEQ_MODULO < SEQ_MODULO // 2


class CommandGate:
    """The acceptance rule. ``holder``: the sender id that holds the servo role (None: nobody)."""

    def __init__(
        self, max_age_ns: int = MAX_FRAME_AGE_NS, max_ahead_ns: int = MAX_AHEAD_NS, holder: str | None = None
    ) -> None:
        if max_age_ns <= 0 or max_ahead_ns < 0:
            raise ValueError("max_age_ns must be > 0 and max_ahead_ns >= 0")
        self.max_age_ns = max_age_ns
        self.max_ahead_ns = max_ahead_ns
        self._holder = holder
        self._last_seq: int | None = None

    @property
    def holder(self) -> str | None:
        return self._holder

    def set_holder(self, holder: str | None) -> None:
        """A new holder of the role (or none): its sequence starts afresh."""
        if holder != self._holder:
            self._holder = holder
            self._last_seq = None

    @property
    def last_seq(self) -> int | None:
        return self._last_seq

    def check(self, sender: str | None, seq: int, stamp_ns: int, frame_stamp_ns: int, now_ns: int) -> Verdict:
        """The verdict on one command arriving at ``now_ns`` (CLOCK_REALTIME); ACCEPTED moves the sequence on."""
        holder = self._holder  # read once: a watcher thread may change it
        if holder is None:
            return Verdict.NO_HOLDER
        if sender != holder:
            return Verdict.WRONG_SENDER
        if frame_stamp_ns > now_ns + self.max_ahead_ns or stamp_ns > now_ns + self.max_ahead_ns:
            return Verdict.AHEAD
        if now_ns - frame_stamp_ns > self.max_age_ns:
            return Verdict.STALE
        if self._last_seq is None:
            if seq == 0:
                return Verdict.FIRST_SEQ_ZERO
        elif not seq_after(seq, self._last_seq):
            return Verdict.NOT_NEWER
        self._last_seq = seq
        return Verdict.ACCEPTED


def role_key(robot: str, role: str, zid: str) -> str:
    """The liveliness token of the session holding ``role``: ``wmr/<robot>/role/<role>/<zid>``.

    Not under ``alive/*``: the monitor's one-chunk wildcard there lists processes, not roles."""
    return f"{topics.root(robot)}/role/{role}/{zid}"


def role_all(robot: str, role: str) -> str:
    return f"{topics.root(robot)}/role/{role}/*"


def sample_sender(sample: Any) -> str | None:
    """The sender id a command sample carries: its source info's session zid (None: none given)."""
    info = getattr(sample, "source_info", None)
    if info is None:
        return None
    try:
        return str(info.source_id.zid)
    except AttributeError:
        return None


class ServoRole:
    """The servo's side: the role token on its session, and the source info for each command."""

    def __init__(self, session: zenoh.Session, robot: str, publisher: zenoh.Publisher) -> None:
        self.sender = str(session.zid())
        self._publisher_id = publisher.id
        self._token = session.liveliness().declare_token(role_key(robot, SERVO_ROLE, self.sender))

    def source_info(self, seq: int) -> zenoh.SourceInfo:
        return zenoh.SourceInfo(self._publisher_id, seq % 2**32)  # Zenoh's source sn is a u32

    def close(self) -> None:
        try:
            self._token.undeclare()
        except Exception:  # the session is already closed: the token went with it
            log.debug("role token undeclare failed", exc_info=True)


class RoleWatcher:
    """The driver's side: follows the role tokens and sets ``gate``'s holder (the first claimant seen)."""

    def __init__(self, session: zenoh.Session, robot: str, gate: CommandGate, role: str = SERVO_ROLE) -> None:
        self.gate = gate
        self.role = role
        self.claimants: list[str] = []  # in the order their tokens were seen; [0] holds the role
        self._lock = threading.Lock()
        self._prefix = role_all(robot, role)[:-1]
        self._sub = session.liveliness().declare_subscriber(role_all(robot, role), self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        zid = str(sample.key_expr).removeprefix(self._prefix)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if zid in self.claimants:
                    return
                self.claimants.append(zid)
                if len(self.claimants) > 1:
                    log.warning(
                        "a second session %s claims the %s role: refused while %s holds it",
                        zid,
                        self.role,
                        self.claimants[0],
                    )
            elif zid in self.claimants:
                self.claimants.remove(zid)
                log.info("session %s left the %s role", zid, self.role)
            holder = self.claimants[0] if self.claimants else None
            if holder != self.gate.holder and holder is not None:
                log.info("session %s holds the %s role: its commands are obeyed", holder, self.role)
            self.gate.set_holder(holder)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            log.debug("role watcher undeclare failed", exc_info=True)
