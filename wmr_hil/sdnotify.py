"""The systemd notification protocol (sd_notify), written here: stdlib only, nothing happens at import.

A service started with ``Type=notify`` tells systemd it is up by sending the datagram ``READY=1`` to the
unix socket named in ``$NOTIFY_SOCKET``; with ``WatchdogSec=`` set, it must then send ``WATCHDOG=1`` more
often than that, or systemd kills and (``Restart=on-failure``) restarts it. See sd_notify(3).

- ``$NOTIFY_SOCKET`` is an absolute path, or starts with ``@`` for a socket in the abstract namespace
  (the ``@`` stands for a leading NUL byte).
- Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op that returns ``False``, so a process runs
  the same from a shell, a test or a unit.

A node's main loop::

    watchdog = Watchdog.from_env()
    sdnotify.ready()
    while running:
        ...one iteration: decode -> math -> act -> publish...
        watchdog.kick()          # sends WATCHDOG=1 only when half of WatchdogSec has passed
    sdnotify.stopping()

Kick only where the loop is known to make progress (after a completed iteration), not from a side thread:
the point of the watchdog is to catch a stuck loop.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

__all__ = ["Watchdog", "notify", "ready", "status", "stopping", "watchdog"]


def _socket_address(name: str) -> str | bytes | None:
    """The address to ``sendto`` for a ``$NOTIFY_SOCKET`` value, or None if it is not a unix socket name."""
    if name.startswith("@"):
        return b"\0" + name[1:].encode()
    if name.startswith("/"):
        return name
    return None  # e.g. "vsock:..." (systemd >= 253): not used by a service on this machine


def notify(state: str, environ: Mapping[str, str] | None = None) -> bool:
    """Send one notification such as ``"READY=1"`` or ``"STATUS=tracking\\nWATCHDOG=1"`` to systemd.

    Returns True if the datagram was sent; False if there is no ``$NOTIFY_SOCKET`` (not under systemd,
    or not ``Type=notify``) or sending failed (logged). Never raises for a socket problem: a service must
    not die because its supervisor is gone.
    """
    environ = os.environ if environ is None else environ
    name = environ.get("NOTIFY_SOCKET", "")
    if not name:
        return False
    address = _socket_address(name)
    if address is None:
        log.warning("NOTIFY_SOCKET=%r is not a unix socket path or @abstract name: not notifying", name)
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.sendto(state.encode(), address)
    except OSError as err:
        log.warning("sd_notify %r to %s failed: %s", state, name, err)
        return False
    return True


def ready() -> bool:
    """Tell systemd start-up is finished (``READY=1``): ``systemctl start`` returns, dependents start."""
    return notify("READY=1")


def watchdog() -> bool:
    """Send one watchdog keep-alive (``WATCHDOG=1``) now; a loop normally uses :class:`Watchdog` instead."""
    return notify("WATCHDOG=1")


#: s a shutdown may take before the watchdog fires: the units' TimeoutStopSec=, which bounds it anyway.
SHUTDOWN_WATCHDOG_S = 10.0


def stopping(environ: Mapping[str, str] | None = None) -> bool:
    """Tell systemd the service is shutting down (``STOPPING=1``).

    With a watchdog armed, also a last keep-alive and ``WATCHDOG_USEC`` raised to ``SHUTDOWN_WATCHDOG_S``:
    systemd keeps the watchdog running while a unit stops, and a shutdown has no loop to kick it (closing
    three Zenoh sessions took over 2 s in a slow emulated VM, and the stop ended in SIGABRT)."""
    message = "STOPPING=1"
    if Watchdog.from_env(environ).enabled:
        message += f"\nWATCHDOG=1\nWATCHDOG_USEC={int(SHUTDOWN_WATCHDOG_S * 1e6)}"
    return notify(message, environ)


def status(text: str) -> bool:
    """Set the one-line status shown by ``systemctl status`` (``STATUS=text``)."""
    return notify("STATUS=" + text.replace("\n", " "))


@dataclass
class Watchdog:
    """Decides when a main loop must send ``WATCHDOG=1``: every ``interval_s``, i.e. half of ``WatchdogSec``.

    ``kick()`` is cheap enough to call on every iteration; it sends only when due (the first call sends
    at once). A disabled watchdog (no ``WatchdogSec=``, or the variables meant for another process) never
    sends. ``clock`` is a monotonic clock in seconds, injectable for tests; ``send`` defaults to
    :func:`watchdog`.
    """

    interval_s: float | None
    clock: Callable[[], float] = time.monotonic
    send: Callable[[], bool] = watchdog
    _last: float | None = field(default=None, init=False, repr=False)

    @classmethod
    def from_env(
        cls,
        environ: Mapping[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        send: Callable[[], bool] = watchdog,
    ) -> Watchdog:
        """Read ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``, which must be this process if set), as systemd sets them."""
        environ = os.environ if environ is None else environ
        usec_text = environ.get("WATCHDOG_USEC", "")
        pid_text = environ.get("WATCHDOG_PID", "")
        interval_s = None
        try:
            usec = int(usec_text) if usec_text else 0
            pid = int(pid_text) if pid_text else None
        except ValueError:
            log.warning("ignoring malformed WATCHDOG_USEC=%r WATCHDOG_PID=%r", usec_text, pid_text)
        else:
            if usec > 0 and pid in (None, os.getpid()):
                interval_s = usec / 2e6
        return cls(interval_s, clock=clock, send=send)

    @property
    def enabled(self) -> bool:
        return self.interval_s is not None

    def due(self) -> bool:
        """True if a keep-alive should be sent now."""
        if self.interval_s is None:
            return False
        return self._last is None or self.clock() - self._last >= self.interval_s

    def kick(self) -> bool:
        """Send ``WATCHDOG=1`` if due; returns True if it sent one."""
        if not self.due():
            return False
        self._last = self.clock()
        return self.send()
