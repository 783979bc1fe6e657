"""Shared fixtures: a Zenoh router on a free loopback port, never multicast."""

from __future__ import annotations

import itertools
import socket
from collections.abc import Iterator

import can
import pytest

from wmr_hil.transport import ZenohSettings, open_session


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def zenoh_router() -> Iterator[ZenohSettings]:
    """A router session listening on 127.0.0.1:<free port>; yields the client settings to reach it."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,))
    router = open_session(client.as_router())
    try:
        yield client
    finally:
        router.close()


_channels = itertools.count()


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(host, base): two python-can virtual buses on a channel of their own."""
    channel = f"test-{next(_channels)}"
    host = can.Bus(interface="virtual", channel=channel)
    base = can.Bus(interface="virtual", channel=channel)
    yield host, base
    host.shutdown()
    base.shutdown()
