"""wmr_hil.sdnotify against a real unix datagram socket standing in for systemd's notify socket."""

from __future__ import annotations

import os
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from wmr_hil import sdnotify
from wmr_hil.sdnotify import Watchdog


@pytest.fixture
def systemd_socket(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[socket.socket]:
    """A bound datagram socket at a path, exported as $NOTIFY_SOCKET as systemd does for Type=notify."""
    path = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(5)
        monkeypatch.setenv("NOTIFY_SOCKET", str(path))
        yield sock


def received(sock: socket.socket) -> list[str]:
    """Every datagram waiting on ``sock``, without blocking."""
    messages = []
    sock.setblocking(False)
    try:
        while True:
            messages.append(sock.recv(4096).decode())
    except BlockingIOError:
        return messages
    finally:
        sock.settimeout(5)


class FakeClock:
    """A settable monotonic clock; tests step it by binary fractions (0.125 s) so sums stay exact."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_ready_sends_ready_1(systemd_socket: socket.socket) -> None:
    assert sdnotify.ready() is True
    assert systemd_socket.recv(4096) == b"READY=1"


def test_each_helper_sends_its_state(systemd_socket: socket.socket) -> None:
    assert sdnotify.watchdog()
    assert sdnotify.stopping()
    assert sdnotify.status("tracking 4 points\nsecond line")
    assert sdnotify.notify("READY=1\nSTATUS=up")
    assert received(systemd_socket) == [
        "WATCHDOG=1",
        "STOPPING=1",
        "STATUS=tracking 4 points second line",
        "READY=1\nSTATUS=up",
    ]


def test_abstract_namespace_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    name = f"wmr-hil-test-{uuid.uuid4().hex}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(b"\0" + name.encode())
        sock.settimeout(5)
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert sdnotify.ready()
        assert sock.recv(4096) == b"READY=1"


def test_no_socket_is_a_no_op(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sdnotify.ready() is False
    assert sdnotify.notify("WATCHDOG=1", environ={}) is False


def test_socket_gone_returns_false_and_does_not_raise(tmp_path: Path) -> None:
    assert sdnotify.notify("READY=1", environ={"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")}) is False


def test_not_a_unix_socket_name_is_refused() -> None:
    assert sdnotify.notify("READY=1", environ={"NOTIFY_SOCKET": "vsock:2:1234"}) is False


def test_watchdog_sends_at_half_of_watchdog_sec(systemd_socket: socket.socket) -> None:
    clock = FakeClock()
    # WatchdogSec=2s -> WATCHDOG_USEC=2000000 -> keep-alive every 1 s
    dog = Watchdog.from_env({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}, clock=clock)
    assert dog.enabled
    assert dog.interval_s == pytest.approx(1.0)

    sent_at = []
    for _ in range(30):  # a main loop at 8 Hz for 3.75 s of fake time
        if dog.kick():
            sent_at.append(clock.now - 1000.0)
        clock.now += 0.125
    assert sent_at == [0.0, 1.0, 2.0, 3.0]
    assert received(systemd_socket) == ["WATCHDOG=1"] * 4


def test_watchdog_does_not_send_between_deadlines(systemd_socket: socket.socket) -> None:
    clock = FakeClock()
    dog = Watchdog.from_env({"WATCHDOG_USEC": "500000"}, clock=clock)  # no WATCHDOG_PID: meant for us
    assert dog.kick()
    clock.now += 0.125
    assert not dog.due()
    assert not dog.kick()
    clock.now += 0.125
    assert dog.due()
    assert dog.kick()
    assert received(systemd_socket) == ["WATCHDOG=1", "WATCHDOG=1"]


@pytest.mark.parametrize(
    "environ",
    [
        {},
        {"WATCHDOG_USEC": "0"},
        {"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"},  # another process's watchdog
        {"WATCHDOG_USEC": "two seconds"},
    ],
    ids=["unset", "zero", "other-pid", "malformed"],
)
def test_watchdog_disabled_never_sends(environ: dict[str, str], systemd_socket: socket.socket) -> None:
    clock = FakeClock()
    dog = Watchdog.from_env(environ, clock=clock)
    assert not dog.enabled
    for _ in range(10):
        assert not dog.kick()
        clock.now += 10.0
    assert received(systemd_socket) == []


def test_watchdog_with_injected_sender() -> None:
    clock = FakeClock()
    sent = []
    dog = Watchdog(interval_s=0.5, clock=clock, send=lambda: sent.append(clock.now) or True)
    for _ in range(5):
        dog.kick()
        clock.now += 0.375
    assert sent == [1000.0, 1000.75, 1001.5]


def test_stopping_raises_the_watchdog_for_the_shutdown_when_one_is_armed(
    systemd_socket: socket.socket, monkeypatch: pytest.MonkeyPatch
) -> None:
    """systemd keeps the watchdog running while a unit stops; a shutdown has no loop to kick it."""
    assert sdnotify.stopping()
    assert received(systemd_socket) == ["STOPPING=1"]  # no watchdog armed: nothing to extend
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert sdnotify.stopping()
    usec = int(sdnotify.SHUTDOWN_WATCHDOG_S * 1e6)
    assert received(systemd_socket) == [f"STOPPING=1\nWATCHDOG=1\nWATCHDOG_USEC={usec}"]
