"""The lifecycle every process shares: a Zenoh session, a liveliness token, clean stop on signals.

    with Node("servo", robot, zenoh_settings) as node:
        node.subscribe(key, on_sample)
        while not node.stopping.wait(period):
            ...

SIGINT and SIGTERM set ``node.stopping``; leaving the block undeclares the token and closes the
session (an unclosed session with a callback subscriber would keep the process alive). Subscriber
callbacks run in Zenoh's threads: ``subscribe`` wraps them so that one exception is logged and
counted instead of silently ending the subscriber. ``subscribe_latest`` is for a stream where only
the newest sample matters (frames, velocity commands): the samples wait in a ring of two (Zenoh's
RingChannel), so a callback slower than the stream skips to the newest instead of answering ever
older ones from a growing queue (the caller counts what was skipped from the messages' sequence
numbers).
"""

from __future__ import annotations

import faulthandler
import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType, TracebackType
from typing import Any

import zenoh

from wmr_hil import topics
from wmr_hil.errors import DeviceError
from wmr_hil.messages import Health, HealthLevel
from wmr_hil.transport import ZenohSettings, open_session

log = logging.getLogger(__name__)

#: s after SIGINT/SIGTERM at which a process still running prints every thread's stack (a hung stop;
#: the units' TimeoutStopSec= is 10 s).
STOP_STACKS_AFTER_S = 5.0

#: Longest wait in ``close`` for a ``subscribe_latest`` thread to finish its callback (s).
WORKER_JOIN_TIMEOUT = 2.0


@dataclass
class Counters:
    """Per-process message counters reported in Health. Python ints, so they never overflow here;
    Health saturates them at its u64 wire width (``messages.U64_MAX``) when they are published."""

    received: int = 0
    sent: int = 0
    rejected: int = 0
    dropped: int = 0
    # Health version 2's (issue 17): 0 where a process has none of them (messages.Health)
    rejected_sender: int = 0
    silent: int = 0
    frozen: int = 0


class EpisodeLog:
    """A condition logged once when it starts and once when it ends, however often it is seen.

    A lost router, missing frames or tracks, a burst of stale tracks: each reported every loop would
    flood the journal, reported never would be a silent failure. ``start`` logs a warning the first
    time (``what``: detail), ``end`` logs the recovery with the episode's length; ``episodes`` counts
    them. Not thread-safe beyond what one logging call is: each condition has one owner thread."""

    def __init__(self, logger: logging.Logger, what: str) -> None:
        self._log = logger
        self.what = what
        self.episodes = 0
        self._since: float | None = None

    @property
    def active(self) -> bool:
        return self._since is not None

    def start(self, detail: str = "") -> bool:
        """The condition holds; True when this begins an episode (and was logged)."""
        if self._since is not None:
            return False
        self._since = time.monotonic()
        self.episodes += 1
        self._log.warning("%s%s", self.what, f" ({detail})" if detail else "")
        return True

    def end(self) -> bool:
        """The condition is over; True when an episode ended (and its recovery was logged)."""
        if self._since is None:
            return False
        lasted = time.monotonic() - self._since
        self._since = None
        self._log.info("over after %.2f s: %s", lasted, self.what)
        return True


def set_from_signal_handler(event: threading.Event) -> None:
    """``event.set()`` for a signal handler, which must not call it itself.

    Python runs a handler in the main thread between two bytecodes, possibly while that thread is
    inside ``event.wait()`` holding the event's (non-reentrant) lock: ``set()`` there waits for the
    lock forever. Seen in the VM's systemd bench: a simulated base hung on SIGTERM until systemd's
    SIGKILL, its stack dump showing ``Event.set`` called inside ``Event.wait``; a flood of signals
    at a loop of ``wait`` calls hangs 4 runs in 5 that way. A short-lived thread takes the lock as
    soon as the main thread lets go of it."""
    threading.Thread(target=event.set, name="stop-on-signal", daemon=True).start()


class Node:
    """One process's session, token and stop flag. Not reentrant; use as a context manager."""

    def __init__(
        self,
        process: str,
        robot: str,
        zenoh_settings: ZenohSettings,
        *,
        open_timeout: float = 30.0,
        handle_signals: bool = True,
        stopping: threading.Event | None = None,
    ) -> None:
        self.process = process
        self.robot = robot
        self.settings = zenoh_settings
        self.open_timeout = open_timeout
        # Nodes of one process (``wmr-hil robot``) share one stop flag; one of them handles the signals.
        self.stopping = stopping if stopping is not None else threading.Event()
        self.counters = Counters()
        self.callback_errors = 0
        self._handle_signals = handle_signals
        self._session: zenoh.Session | None = None
        self._token: Any = None
        self._declared: list[Any] = []
        self._workers: dict[int, threading.Thread] = {}  # id(subscriber) -> its subscribe_latest thread
        self._previous_handlers: dict[int, Any] = {}
        self._health_pub: zenoh.Publisher | None = None
        self._health_seq = 0
        self._log = logging.getLogger(f"wmr_hil.{process}")
        self._router = EpisodeLog(self._log, "lost the Zenoh router")
        self._router_seen = False

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise DeviceError(f"{self.process}: the Zenoh session is not open")
        return self._session

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self._log.info("%s received, stopping", signal.Signals(signum).name)
        # A stop that hangs would leave no trace of where; every thread's stack on stderr (the journal)
        # does (it found the deadlock set_from_signal_handler avoids: a simulated base silent after
        # SIGTERM until systemd's SIGKILL).
        # A C-level timer: it fires even when the main thread is stuck in native code.
        faulthandler.dump_traceback_later(STOP_STACKS_AFTER_S, exit=False)
        set_from_signal_handler(self.stopping)

    def __enter__(self) -> Node:
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[sig] = signal.signal(sig, self._on_signal)
        deadline = time.monotonic() + self.open_timeout
        delay = 0.05
        while True:
            try:
                self._session = open_session(self.settings, self.robot)
                break
            except DeviceError as err:
                if time.monotonic() + delay > deadline or self.stopping.is_set():
                    self._restore_signals()
                    raise
                self._log.info("waiting for the Zenoh router: %s", err)
                self.stopping.wait(delay)
                delay = min(delay * 2, 1.0)
        self._token = self.session.liveliness().declare_token(topics.alive(self.robot, self.process))
        self._health_pub = self.session.declare_publisher(topics.health(self.robot, self.process))
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        session, self._session = self._session, None
        waiting: list[threading.Thread] = []
        try:
            for entity in reversed(self._declared):
                try:
                    entity.undeclare()
                except Exception:  # already gone with a failing session: nothing left to release
                    log.debug("undeclare failed", exc_info=True)
                worker = self._workers.pop(id(entity), None)
                if worker is not None:  # undeclared: its channel is closed and the thread returns
                    worker.join(WORKER_JOIN_TIMEOUT)  # its last callback ends before what it publishes on goes
                    if worker.is_alive():
                        waiting.append(worker)
            self._declared.clear()
            if self._token is not None:
                self._token.undeclare()
                self._token = None
        finally:
            if session is not None:
                session.close()  # closes a channel that a failed undeclare left open
            for worker in waiting:  # not left in Zenoh's recv() at interpreter exit: that aborts
                worker.join(WORKER_JOIN_TIMEOUT)
            self._restore_signals()

    def _restore_signals(self) -> None:
        for sig, handler in self._previous_handlers.items():
            signal.signal(sig, handler)
        self._previous_handlers.clear()

    @property
    def router_lost(self) -> bool:
        """True between a ``check_router`` that found no router and one that found it back."""
        return self._router.active

    @property
    def router_losses(self) -> int:
        return self._router.episodes

    def check_router(self) -> bool:
        """The session's link to its router, logged once when lost and once when back; True when
        connected. A client always has one to lose; a peer only once it has been linked to one (its
        connect endpoints may name other peers, and peers go on talking to each other without it); a
        router has none."""
        if self._session is None or self.settings.mode == "router":
            return True
        try:
            connected = any(True for _ in self._session.info.routers_zid())
        except Exception:  # a session failing underneath: as good as no router
            connected = False
        if connected:
            self._router_seen = True
            self._router.end()
        elif self.settings.mode == "client" or self._router_seen:
            self._router.start(f"{', '.join(self.settings.connect) or self.settings.config_file}")
        return connected

    def publisher(self, key: str, *, express: bool = False, block: bool = False) -> zenoh.Publisher:
        """A publisher on ``key``. DROP congestion control by default: a slow reader never stalls us."""
        pub = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            express=express,
        )
        self._declared.append(pub)
        return pub

    def _guarded(self, key: str, callback: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
        def guarded(sample: zenoh.Sample) -> None:
            try:
                callback(sample)
            except Exception:
                self.callback_errors += 1
                if self.callback_errors <= 5:
                    self._log.exception("callback for %s failed", key)

        return guarded

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        """Subscribe with a callback that may raise: the error is logged and counted, never lost."""
        sub = self.session.declare_subscriber(key, self._guarded(key, callback))
        self._declared.append(sub)
        return sub

    def subscribe_latest(self, key: str, callback: Callable[[zenoh.Sample], None], depth: int = 2) -> Any:
        """Subscribe keeping only the newest ``depth`` samples (a ring): one thread hands ``callback``
        the oldest of them each time it is free; older samples are dropped uncounted. A depth of 2
        keeps a sample that arrives right behind another one (a rejected message, then a good one).

        The ring is Zenoh's RingChannel and the thread waits in its handler's ``recv()``: Zenoh's
        receive thread only pushes the sample (no Python, no GIL), so a frame costs one thread
        wake-up instead of a Python callback taking the GIL to wake a Python waiter (~30 us less per
        hop here). The thread receives from the handler, not the subscriber: ``undeclare`` closes
        the channel, ``recv()`` then raises, and the thread returns before ``close`` goes on (a
        thread still waiting in Zenoh's native code at interpreter exit aborts the process)."""
        sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(depth))
        handler = sub.handler
        guarded = self._guarded(key, callback)

        def work() -> None:
            while True:
                try:
                    sample = handler.recv()
                except zenoh.ZError:  # the channel is closed: undeclared
                    return
                guarded(sample)

        worker = threading.Thread(target=work, name=f"{self.process} {key}", daemon=True)
        self._declared.append(sub)
        self._workers[id(sub)] = worker
        worker.start()
        return sub

    def publish_health(self, level: HealthLevel = HealthLevel.OK, rate_hz: float = 0.0) -> None:
        """Publish this process's counters on its health key (after ``check_router``, so every process
        counts a lost router in Health silent, whether or not its own loop asks for the router)."""
        if self._health_pub is None:
            return
        self.check_router()
        self._health_seq += 1  # Health saturates it (and the counters) at the wire's 2**64 - 1
        c = self.counters
        msg = Health(
            time.time_ns(),
            self._health_seq,
            int(level),
            self.process.encode("ascii")[:15],
            c.received,
            c.sent,
            c.rejected,
            c.dropped,
            float(rate_hz),
            c.rejected_sender,
            c.silent + self.router_losses,  # a lost router is what every process depends on falling silent
            c.frozen,
        )
        self._health_pub.put(msg.encode())
