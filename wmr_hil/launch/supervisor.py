"""The processes of a run: each ``wmr-hil VERB`` started with its own log, watched, stopped in order.

A child runs in a session of its own, so a Ctrl-C at the terminal reaches the launcher only, which
then stops the children in order; and it gets SIGTERM should the launcher die without stopping it
(Linux ``PR_SET_PDEATHSIG``). ``stop_on_signals`` makes the launcher's own SIGINT and SIGTERM set its
stop event.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from wmr_hil.runtime import set_from_signal_handler

log = logging.getLogger(__name__)

#: s the children have, together, between SIGTERM and SIGKILL.
STOP_TIMEOUT = 5.0

#: Linux prctl option: the signal a process gets when its parent dies.
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the launcher dies."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Child:
    """One started process: its verb, its Popen and the file its stdout and stderr go to."""

    verb: str
    proc: subprocess.Popen
    log_path: Path


class Supervisor:
    """The children of one run, in start order, their logs in ``log_dir`` (``VERB.log``)."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.children: list[Child] = []

    def spawn(self, verb: str, args: Sequence[str]) -> Child:
        """Start ``python -m wmr_hil.cli VERB ARGS...`` (this interpreter, unbuffered output)."""
        log_path = self.log_dir / f"{verb}.log"
        with open(log_path, "wb") as out:  # the child holds its own copy of the descriptor
            proc = subprocess.Popen(
                [sys.executable, "-m", "wmr_hil.cli", verb, *args],
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,  # Ctrl-C reaches the launcher only; it stops the children in order
                preexec_fn=_die_with_parent,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        child = Child(verb, proc, log_path)
        self.children.append(child)
        return child

    def child(self, verb: str) -> Child:
        """The child started as ``verb`` (StopIteration if none)."""
        return next(c for c in self.children if c.verb == verb)

    def dead(self) -> Child | None:
        """The first child that has exited, if any."""
        return next((c for c in self.children if c.proc.poll() is not None), None)

    def stop_one(self, child: Child, timeout: float) -> bool:
        """SIGTERM ``child`` and wait up to ``timeout`` s, then kill it; False when it had to be killed."""
        if child.proc.poll() is not None:
            return True
        child.proc.send_signal(signal.SIGTERM)
        try:
            child.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop on SIGTERM: killing it", child.verb)
            child.proc.kill()
            child.proc.wait()
            return False
        return True

    def stop_all(self) -> None:
        """SIGTERM every running child in reverse start order, then up to STOP_TIMEOUT s for them all;
        kill whichever is still running then."""
        for child in reversed(self.children):
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT
        for child in reversed(self.children):
            try:
                child.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop on SIGTERM: killing it", child.verb)
                child.proc.kill()
                child.proc.wait()


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Inside the block SIGINT and SIGTERM set ``stop`` (from a short-lived thread: see
    ``wmr_hil.runtime.set_from_signal_handler``); the previous handlers are back after it."""

    def handler(_signum: int, _frame: object) -> None:
        set_from_signal_handler(stop)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
