"""Fixtures of the driver tests: a settable clock and python-can virtual bus pairs on fresh channels."""

from __future__ import annotations

import itertools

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
