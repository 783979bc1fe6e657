"""Which velocity commands the motor driver acts on: fresh ones, in sequence, from a role, by priority.

A ``VelocityCommand`` that decodes is not yet a command to obey: anyone on the Zenoh network can put
one (mutated tracks and ``cmd_vel`` drove a robot that should stand at 0.34 m/s), a stalled servo
answers its queued frames in a burst (commands answering frames 470-500 ms old reached CAN after a
0.5 s SIGSTOP), and a replayed or reordered command undoes a newer one. And two parties may want to
drive: the servo, and teleop (a ROS 2 Twist through ``wmr-hil ros2-bridge``, a navigation stack).
``CommandGate`` is the acceptance rule and the arbitration between them, pure (no clock, no I/O),
so scripted sequences test it. The motor driver is the one process that touches the motors, so
the arbitration lives here, in front of its station-stop latch:

- **sender**: only a session holding a role. A session declares a liveliness token
  ``wmr/<robot>/role/<role>/<zid>`` (``Role``: ``ServoRole`` for the servo, ``TeleopRole`` for the
  bridge) and stamps each command with Zenoh's source info (its publisher's id: the session's zid,
  and the command's seq). The driver watches each role's tokens (``RoleWatcher``): a role's holder
  is the session whose token it saw first; a second claimant is logged and refused until the
  holder's token goes (its session closed, or its lease expired: a killed process), then the next
  claimant holds the role. No token: no command is obeyed. This is an in-process defence against
  a confused or stray publisher: a zid and a token can be forged by anyone who may put on the
  robot's keys; keeping them out is transport-level authentication and access control, the
  across-hosts work (docs/across-hosts.md).
- **staleness**: the frame a command answers (``frame_stamp_ns``, CLOCK_REALTIME) is at most
  ``max_age_ns`` old when the command arrives, and neither it nor the command's own stamp is more
  than ``max_ahead_ns`` in the future (stamp 0 is 56 years old; the year 2200 is in the future).
- **sequence**: per role (each holder counts its own), each seq follows the last accepted one in
  serial-number arithmetic mod 2**64 (RFC 1982): ``0 < (seq - last) mod 2**64 < 2**63``, so the
  servo's wrap from 2**64 - 1 to 0 is a step of one, and a replayed, duplicated or reordered
  command is refused. A sender's first command may not be seq 0 (the servo counts from 1; 0 comes
  only after a wrap). Only a command that passes these three moves its role's sequence on: a
  refused one never re-synchronises it. One that passes and then loses the arbitration below moves
  it too (it was authentic and in order; replaying it later is refused as NOT_NEWER).
- **arbitration** (who drives, by priority; the station's stop is above all of it, at the driver:
  wmr_hil/station_stop.py drives every command accepted here as zero while held):
  1. the **servo while it is servoing**: its commands say whether it is. A servo whose mode is idle
     (no goal, converged, not converged, stopped by its envelope) puts its zero commands with the
     attachment ``IDLE_MARK``; every other command of the servo role (running, and lost, degenerate
     or inconsistent: on its task, holding the robot while the view is bad) is *active*, and so is
     any command without the mark (``wmr-hil teach``, the CAN bench, an older servo): a command that
     does not say it yields never yields. The servo counts as servoing for ``hold_ns`` after its
     last active command, or until it says idle or its token goes (not running).
  2. **teleop when the servo is idle**: a teleop-role command while the servo is servoing is
     refused (``SERVO_ACTIVE``, counted and logged once per episode by the driver); otherwise it
     drives, and teleop counts as driving for ``hold_ns`` after it.
  3. the **idle servo's zeros** drive when teleop does not (they keep the wheels held and the
     driver's watchdog fed, as before teleop existed); while teleop drives they are set aside
     (``YIELDED``: not driven, not a refusal).
  Which command drives changes only the driver's target: the driver's ramp (``a_max``,
  ``alpha_max``) takes the wheels from one to the other, so a switch never jumps them. Silence is
  the driver's ``cmd_timeout``: whoever drove, no command for that long stops the wheels.

Why the activity comes from the servo's own commands, not from its ServoState or a mode topic: each
command then says what it is, atomically, on the one stream the driver already checks (no second
subscription to correlate, no race of a frame between a state and its command), and a command
payload recorded before stays byte-identical (the mark travels in the Zenoh attachment).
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
#: The roles whose commands the driver obeys, highest priority first.
SERVO_ROLE = "servo"
TELEOP_ROLE = "teleop"
ROLES = (SERVO_ROLE, TELEOP_ROLE)
#: The sender of a command handed over inside a process (``wmr-hil robot``): no Zenoh sender.
IN_PROCESS = "in-process"
#: The attachment of an idle servo's command: "nothing to do, teleop may drive".
IDLE_MARK = b"wmr-hil:idle"
#: ns a role counts as driving after its last driven command: ten of the servo's frames at 30 Hz,
#: six of the bridge's re-sends at 20 Hz, so neither loses its turn between two of its commands.
HOLD_NS = 300_000_000


class Verdict(Enum):
    """What the gate says of one command; every value but ACCEPTED is a reason not to drive it."""

    ACCEPTED = "accepted"
    NO_HOLDER = "no session holds the servo or the teleop role"
    WRONG_SENDER = "not from a session holding the servo or the teleop role"
    STALE = "answers a frame older than the bound"
    AHEAD = "stamped in the future"
    NOT_NEWER = "seq not after the last accepted one (replayed, duplicated or reordered)"
    FIRST_SEQ_ZERO = "a sender's first command has seq 0"
    SERVO_ACTIVE = "teleop while the servo is servoing"
    #: not a refusal: an idle servo's zero while teleop drives, set aside (not counted as rejected)
    YIELDED = "an idle servo's command while teleop drives"


def seq_after(seq: int, last: int) -> bool:
    """Whether ``seq`` comes after ``last`` in serial-number arithmetic mod 2**64 (RFC 1982)."""
    return 0 < (seq - last) % SEQ_MODULO < SEQ_MODULO // 2


class CommandGate:
    """The acceptance rule and the arbitration. ``holder``: the sender id that holds the servo role
    (None: nobody); the teleop role's holder is set by ``set_holder(zid, TELEOP_ROLE)``."""

    def __init__(
        self,
        max_age_ns: int = MAX_FRAME_AGE_NS,
        max_ahead_ns: int = MAX_AHEAD_NS,
        holder: str | None = None,
        hold_ns: int = HOLD_NS,
    ) -> None:
        if max_age_ns <= 0 or max_ahead_ns < 0 or hold_ns <= 0:
            raise ValueError("max_age_ns and hold_ns must be > 0 and max_ahead_ns >= 0")
        self.max_age_ns = max_age_ns
        self.max_ahead_ns = max_ahead_ns
        self.hold_ns = hold_ns
        self._lock = threading.Lock()  # watcher threads set holders while a command is checked
        self._holders: dict[str, str | None] = {SERVO_ROLE: holder, TELEOP_ROLE: None}
        self._last_seq: dict[str, int | None] = dict.fromkeys(ROLES)
        self._driven_ns: dict[str, int | None] = dict.fromkeys(ROLES)  # the servo's: its last *active* command

    @property
    def holder(self) -> str | None:
        """The servo role's holder."""
        return self._holders[SERVO_ROLE]

    def holder_of(self, role: str) -> str | None:
        return self._holders[role]

    def set_holder(self, holder: str | None, role: str = SERVO_ROLE) -> None:
        """A new holder of ``role`` (or none): its sequence starts afresh, and it drives nothing yet."""
        with self._lock:
            if holder != self._holders[role]:
                self._holders[role] = holder
                self._last_seq[role] = None
                self._driven_ns[role] = None  # a servo whose token went is not running: idle

    @property
    def last_seq(self) -> int | None:
        """The servo role's last accepted seq."""
        return self._last_seq[SERVO_ROLE]

    def last_seq_of(self, role: str) -> int | None:
        return self._last_seq[role]

    def role_of(self, sender: str | None) -> str | None:
        """The role ``sender`` holds (None: none)."""
        if sender is None:  # no source info: nobody's (a role with no holder has None too)
            return None
        holders = self._holders
        if sender == holders[SERVO_ROLE]:
            return SERVO_ROLE
        return TELEOP_ROLE if sender == holders[TELEOP_ROLE] else None

    def driving(self, role: str, now_ns: int) -> bool:
        """Whether ``role`` drove (the servo: actively) within ``hold_ns`` before ``now_ns``."""
        last = self._driven_ns[role]
        return last is not None and 0 <= now_ns - last < self.hold_ns

    def check(
        self, sender: str | None, seq: int, stamp_ns: int, frame_stamp_ns: int, now_ns: int, idle: bool = False
    ) -> Verdict:
        """The verdict on one command arriving at ``now_ns`` (CLOCK_REALTIME); ``idle``: it carries
        ``IDLE_MARK``. ACCEPTED: drive it. A command that passes sender, staleness and sequence moves
        its role's sequence on, whatever the arbitration then says."""
        with self._lock:
            role = self.role_of(sender)
            if role is None:
                nobody = self._holders[SERVO_ROLE] is None and self._holders[TELEOP_ROLE] is None
                return Verdict.NO_HOLDER if nobody else Verdict.WRONG_SENDER
            if frame_stamp_ns > now_ns + self.max_ahead_ns or stamp_ns > now_ns + self.max_ahead_ns:
                return Verdict.AHEAD
            if now_ns - frame_stamp_ns > self.max_age_ns:
                return Verdict.STALE
            last = self._last_seq[role]
            if last is None:
                if seq == 0:
                    return Verdict.FIRST_SEQ_ZERO
            elif not seq_after(seq, last):
                return Verdict.NOT_NEWER
            self._last_seq[role] = seq
            return self._arbitrate(role, idle, now_ns)

    def _arbitrate(self, role: str, idle: bool, now_ns: int) -> Verdict:
        if role == SERVO_ROLE:
            if not idle:
                self._driven_ns[SERVO_ROLE] = now_ns  # servoing: it drives, teleop waits
                return Verdict.ACCEPTED
            self._driven_ns[SERVO_ROLE] = None  # it says it is idle: teleop may drive at once
            return Verdict.YIELDED if self.driving(TELEOP_ROLE, now_ns) else Verdict.ACCEPTED
        if self.driving(SERVO_ROLE, now_ns):
            return Verdict.SERVO_ACTIVE
        self._driven_ns[TELEOP_ROLE] = now_ns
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


def sample_idle(sample: Any) -> bool:
    """Whether a command sample carries ``IDLE_MARK`` (an idle servo's command)."""
    attachment = getattr(sample, "attachment", None)
    return attachment is not None and attachment.to_bytes() == IDLE_MARK


class Role:
    """A sender's side: ``role``'s token on its session, and the source info for each command."""

    role = SERVO_ROLE

    def __init__(self, session: zenoh.Session, robot: str, publisher: zenoh.Publisher) -> None:
        self.sender = str(session.zid())
        self._publisher_id = publisher.id
        self._token = session.liveliness().declare_token(role_key(robot, self.role, self.sender))

    def source_info(self, seq: int) -> zenoh.SourceInfo:
        return zenoh.SourceInfo(self._publisher_id, seq % 2**32)  # Zenoh's source sn is a u32

    def close(self) -> None:
        try:
            self._token.undeclare()
        except Exception:  # the session is already closed: the token went with it
            log.debug("role token undeclare failed", exc_info=True)


class ServoRole(Role):
    """The servo's role (also held by ``wmr-hil teach`` and the CAN bench, which drive as it would)."""

    role = SERVO_ROLE


class TeleopRole(Role):
    """Teleop's role: the ROS 2 bridge's session, whose commands drive only while the servo is idle."""

    role = TELEOP_ROLE


class RoleWatcher:
    """The driver's side: follows ``role``'s tokens and sets its holder in ``gate`` (the first claimant seen)."""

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
            if holder != self.gate.holder_of(self.role) and holder is not None:
                log.info("session %s holds the %s role: its commands are obeyed", holder, self.role)
            self.gate.set_holder(holder, self.role)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            log.debug("role watcher undeclare failed", exc_info=True)
