"""Fixtures of the driver tests: a settable clock and python-can virtual bus pairs on fresh channels."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import can
import pytest

_channels = itertools.count()


class FakeClock:
    """Monotonic seconds that only move when a test says so."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(host, base): two virtual buses on a channel of their own."""
    channel = f"test-{next(_channels)}"
    host = can.Bus(interface="virtual", channel=channel)
    base = can.Bus(interface="virtual", channel=channel)
    yield host, base
    host.shutdown()
    base.shutdown()
