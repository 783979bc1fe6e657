"""A station's stop that holds: latched at the motor driver, whatever the servo keeps sending.

The motor driver applies the newest command it accepts, and the servo sends one on every camera
frame; a station's zero command alone is overridden 20-30 ms later. So the stop is a latch on the
driver's side of the command gate (wmr_hil/command_gate.py decides *which* commands are the
servo's; this decides whether they may move the robot at all):

- **request**: a station puts ``stop`` or ``run`` (ASCII) on ``topics.control(robot, "mode")``. The
  robot's access control lets only a commander put under ``wmr/<robot>/control/**``
  (docs/across-hosts.md), so an identity outside the policy can neither stop nor resume: its put is
  denied and counted in the router and never reaches the latch. The robot's own processes
  (loopback) may put there too: ``wmr-hil station`` on the robot, the ROS 2 bridge.
- **held**: from ``stop`` until ``run``, every command the gate accepts reaches the driver as zero
  (its sequence and stamps still checked, so a stale or foreign command is still refused), and the
  driver is commanded zero at once when the stop arrives (``StationStop.on_mode``). The driver's
  own ramp and periodic send then take the wheels to zero and keep them there; its ``cmd_timeout``
  still stops a robot whose servo goes silent.
- **resume**: only ``run`` lifts it. Nothing else does: not a zero command, not a servo restart,
  not a station disconnecting (a station that loses its link cannot resume, so the robot stays held).
- **reported**: the driver puts its state (``held`` / ``running``) on ``held_key(robot)`` when it
  changes and, while held, with every command it zeroes, so the servo (``HeldWatcher``: its log says
  "held by station" once per episode, its Health is WARN) and the stations see it. Nobody from
  outside may put there (not under ``control/**``).

The latch lives in the driver process, and the servo remembers it: ``HeldWatcher`` answers queries
on ``held_key`` with the state it last heard, and a driver starting (``StationStop``, e.g. restarted
by systemd while held) asks that key first and holds if any answer says ``held``. So a restart can
re-engage a stop, never release one ("running" answers are ignored). Only the robot's own processes
can answer: the access control lets no remote identity declare a queryable. A driver and a servo
restarted together forget the stop (docs/across-hosts.md, "Open").

``StopLatch`` is the rule, pure (no clock, no I/O); the ROS 2 arbiter (wmr_hil/ros2_arbitration.py)
uses the same one, so teleop and the driver agree on what a stop and a resume are.
"""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING, NamedTuple

from wmr_hil import topics
from wmr_hil.kinematics.limits import Twist2D
from wmr_hil.runtime import EpisodeLog

if TYPE_CHECKING:
    import zenoh

    from wmr_hil.drivers.base_driver import BaseDriver
    from wmr_hil.runtime import Node

log = logging.getLogger(__name__)

#: The requests a station may put on ``topics.control(robot, "mode")``.
STOP = "stop"
RUN = "run"
#: The driver's state on ``held_key``.
HELD = b"held"
RUNNING = b"running"
#: Longest request read (a longer payload is not a request: counted as unknown).
MAX_REQUEST = 16
#: s a starting driver waits for the answers to "was a stop standing?"
RECALL_TIMEOUT = 0.5


def held_key(robot: str) -> str:
    """The driver's latch state: ``wmr/<robot>/base/held`` (beside its odometry and status)."""
    return f"{topics.root(robot)}/base/held"


class Change(NamedTuple):
    """What one request did: the latch's state after it, and whether it changed."""

    held: bool
    changed: bool


class StopLatch:
    """The rule: ``stop`` holds, ``run`` resumes, anything else is counted in ``unknown`` and ignored."""

    def __init__(self) -> None:
        self.held = False
        self.unknown = 0
        self.stops = 0  # requests that engaged the latch

    def on_request(self, request: str) -> Change | None:
        """One request's effect (None: not a request, counted)."""
        if request == STOP:
            changed = not self.held
            self.held = True
            self.stops += changed
            return Change(True, changed)
        if request == RUN:
            changed = self.held
            self.held = False
            return Change(False, changed)
        self.unknown += 1
        return None


def request_text(payload: bytes) -> str:
    """A request's text: ASCII, stripped; anything longer than MAX_REQUEST is no request ("")."""
    if len(payload) > MAX_REQUEST:
        return ""
    return payload.decode("ascii", "replace").strip()


class StationStop:
    """The driver's side: the latch on ``node``'s session, zeroing ``driver`` while held.

    ``CommandInput`` (wmr-hil base) asks ``twist(v, w)`` for each command the gate accepted.
    ``recall``: ask the robot's other processes whether a stop stood before this driver started."""

    def __init__(self, node: Node, driver: BaseDriver, *, recall: bool = True) -> None:
        self.node = node
        self.driver = driver
        self.latch = StopLatch()
        self.zeroed = 0  # commands accepted and sent as zero while held
        self._lock = threading.Lock()
        self._episode = EpisodeLog(log, "held by a station's stop: every command sent as zero until 'run'")
        self._state = node.publisher(held_key(node.robot))
        node.subscribe(topics.control(node.robot, "mode"), self.on_mode)
        if recall and self.recalled(node.session, node.robot):
            log.warning("a station's stop stood before this driver started (the servo remembered it)")
            self.request(STOP)

    @staticmethod
    def recalled(session: zenoh.Session, robot: str, timeout: float = RECALL_TIMEOUT) -> bool:
        """Whether any of the robot's processes answers that the driver's latch was ``held``."""
        try:
            replies = session.get(held_key(robot), timeout=timeout)
            return any(reply.ok is not None and reply.ok.payload.to_bytes() == HELD for reply in replies)
        except Exception as err:  # no answer is no stop known: the driver starts running, as before
            log.warning("could not ask whether a stop stood: %s", err)
            return False

    @property
    def held(self) -> bool:
        return self.latch.held

    def on_mode(self, sample: zenoh.Sample) -> None:
        self.request(request_text(sample.payload.to_bytes()))

    def request(self, text: str) -> None:
        """A request (from the Zenoh sample, or handed over in this process)."""
        with self._lock:
            change = self.latch.on_request(text)
            if change is None:
                log.warning("ignored a mode request %r: known are %r, %r", text, STOP, RUN)
                return
            if change.held:
                self._episode.start()
                try:
                    self.driver.command(0.0, 0.0)
                except Exception as err:  # an inactive driver sends nothing anyway; the latch stands
                    log.warning("zero command at the stop failed: %s", err)
            elif change.changed:
                self._episode.end()
                log.warning("resumed by a station's 'run': commands drive again")
            self._state.put(HELD if change.held else RUNNING)

    def twist(self, v: float, w: float) -> Twist2D:
        """What an accepted command (v, w) may drive: itself, or zero while held (the state put again)."""
        if not self.latch.held:
            return Twist2D(v, w)
        self.zeroed += 1
        self._state.put(HELD)
        return Twist2D(0.0, 0.0)


class HeldWatcher:
    """The servo's view of the driver's latch: ``held``, logged once per episode; with ``answer``, a
    queryable on ``held_key`` tells a starting driver what it last heard."""

    def __init__(self, node: Node, logger: logging.Logger = log, *, answer: bool = True) -> None:
        self.held = False
        self._key = held_key(node.robot)
        self._episode = EpisodeLog(logger, "held by station: the driver sends zero whatever the servo commands")
        node.subscribe(self._key, self.on_state)
        self._queryable = node.session.declare_queryable(self._key, self.on_query) if answer else None

    def on_query(self, query: zenoh.Query) -> None:
        query.reply(self._key, HELD if self.held else RUNNING)

    def on_state(self, sample: zenoh.Sample) -> None:
        self.set(sample.payload.to_bytes())

    def set(self, state: bytes) -> None:
        self.held = state == HELD
        if self.held:
            self._episode.start()
        else:
            self._episode.end()
