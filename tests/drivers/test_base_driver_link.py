"""The driver when its CAN link fails (issue 17 item 1) and when it is told to cut (item 2).

With a python-can bus whose sends fail as SocketCAN's do with the interface down (ENETDOWN) or the
tx queue full (ENOBUFS): one episode, logged once and counted; the wheel command zero meanwhile and
commands refused; the first frame that goes out again is zero, and the next command ramps from
zero, never the last one from before the loss. The same on a real vcan0 in the VM:
tests/drivers/test_can_link_vcan.py.
"""

from __future__ import annotations

import errno
import logging
from dataclasses import replace

import can
import pytest
from can.interfaces.virtual import VirtualBus
from wmr_hil.drivers.base_driver import LINK_DOWN, BaseSettings, CanBase, CommandError
from wmr_hil.drivers.can_protocol import BaseProtocol

from tests.drivers.conftest import FakeClock
from wmr_hil.kinematics.drive import DriveKind
from wmr_hil.nodes.base import BaseWatch

SETTINGS = BaseSettings(can="virtual:test", v_max=1.0, w_max=2.0, a_max=1.0, alpha_max=4.0, cmd_timeout=0.1)
PERIOD = 1.0 / SETTINGS.rate_hz
PROTO = BaseProtocol(DriveKind.SYNCHRO)
LOGGER = "wmr_hil.drivers.base_driver"


class FlakyBus(VirtualBus):
    """A virtual bus whose sends fail as python-can's SocketCAN fails them while ``down`` says why."""

    down: str | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.down == "ENOBUFS":
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        if self.down == "ENETDOWN":
            raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
        super().send(msg, timeout)


@pytest.fixture
def link(clock: FakeClock):
    channel = f"link-{id(clock)}"
    host = FlakyBus(channel=channel)
    base = can.Bus(interface="virtual", channel=channel)
    driver = CanBase(host, SETTINGS, clock=clock)
    driver.configure()
    driver.activate()
    yield driver, host, base
    driver.close()
    base.shutdown()


def _frames(base: can.BusABC) -> list[tuple[float, float]]:
    out = []
    while (msg := base.recv(timeout=0)) is not None:
        cmd = PROTO.decode_command(msg)
        out.append((cmd.a, cmd.b) if cmd.enable else (0.0, 0.0))
    return out


def _drive(driver: CanBase, clock: FakeClock, periods: int, v: float = 0.3) -> list[Exception]:
    """``periods`` periods of a servo commanding ``v`` every period; the refusals it met."""
    refused = []
    for _ in range(periods):
        clock.advance(PERIOD)
        try:
            driver.command(v, 0.0)
        except CommandError as err:
            refused.append(err)
        driver.update()
    return refused


@pytest.mark.parametrize("why", ["ENETDOWN", "ENOBUFS"])
def test_a_lost_link_is_one_episode_and_comes_back_with_zero_first(link, clock, caplog, why) -> None:
    driver, host, base = link
    _drive(driver, clock, 50)  # 1 s: at 0.3 m/s
    assert _frames(base)[-1][0] == pytest.approx(0.3)
    with caplog.at_level(logging.INFO, logger=LOGGER):
        host.down = why
        refused = _drive(driver, clock, 100)  # 2 s down: a send tried every period, each failing
        assert driver.link_down and driver.stats.link_lost == 1
        assert (driver.output.v, driver.output.w) == (0.0, 0.0) and driver.timed_out
        assert len(refused) == 99 and all(str(e) == LINK_DOWN for e in refused)  # all but the first, which failed
        assert driver.stats.send_errors == 100  # one per period, not a spin
        assert _frames(base) == []
        host.down = None
        clock.advance(PERIOD)
        driver.update()  # the first frame that goes out: zero
        assert not driver.link_down
        assert _frames(base) == [(0.0, 0.0)]
        _drive(driver, clock, 1)  # the servo's next command: a ramp from zero, not 0.3 m/s
        after = _frames(base)
        assert 0.0 < after[0][0] <= SETTINGS.a_max * 2 * PERIOD + 1e-9
        _drive(driver, clock, 50)
        assert _frames(base)[-1][0] == pytest.approx(0.3)  # and it drives again
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(errors) == 1 and errors[0].startswith("wheel commands cannot be sent")
    assert why.replace("ENETDOWN", "Network is down").replace("ENOBUFS", "No buffer space") in errors[0]
    assert any(r.getMessage().startswith("the CAN link is back after") for r in caplog.records)


def test_a_second_loss_is_a_second_episode(link, clock) -> None:
    driver, host, _base = link
    for _ in range(2):
        _drive(driver, clock, 5)
        host.down = "ENOBUFS"
        _drive(driver, clock, 5)
        host.down = None
        _drive(driver, clock, 5)
    assert driver.stats.link_lost == 2 and not driver.link_down


def test_a_reopen_that_fails_keeps_the_old_bus_and_is_logged_once(clock, caplog) -> None:
    """The old bus shut down, every later send and receive would fail on it for good (python-can's
    SocketCAN: a closed socket); kept, it works again when its interface comes back up."""
    host = FlakyBus(channel="reopen-kept")
    tries = []

    def reopen() -> can.BusABC:
        tries.append(1)
        if host.down:
            raise can.CanOperationError("vcan0 is down")
        return can.Bus(interface="virtual", channel="reopen-kept")

    driver = CanBase(host, replace(SETTINGS, reopen_after=3), reopen=reopen, clock=clock)
    driver.configure()
    driver.activate()
    host.down = "ENETDOWN"
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        _drive(driver, clock, 30)
    assert driver.bus is host and not host._is_shutdown
    assert len(tries) == 10  # one every reopen_after failed sends, not one every period after the third
    warned = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert sum(m.startswith("reopening the CAN bus after") for m in warned) == 1
    assert sum(m.startswith("reopening the CAN bus failed") for m in warned) == 1
    host.down = None
    _drive(driver, clock, 3)
    assert not driver.link_down
    driver.close()


def test_a_receive_that_fails_is_logged_once_and_waits_out_its_timeout(clock, caplog, monkeypatch) -> None:
    class DeafBus(VirtualBus):
        fail = True

        def _recv_internal(self, timeout: float | None):
            if self.fail:
                raise can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN)
            return super()._recv_internal(timeout)

    slept: list[float] = []
    monkeypatch.setattr("wmr_hil.drivers.base_driver.time.sleep", slept.append)
    driver = CanBase(DeafBus(channel="deaf"), SETTINGS, clock=clock)
    driver.configure()
    driver.activate()
    with caplog.at_level(logging.INFO, logger=LOGGER):
        for _ in range(20):
            assert driver.spin_once(max_wait=0.02) is None
        assert len(slept) == 20 and all(s == pytest.approx(0.02) for s in slept)  # no spin
        driver.bus.fail = False
        driver.spin_once(max_wait=0.0)
    warned = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warned) == 1 and warned[0].startswith("CAN receive failed")
    driver.close()


def test_cut_sends_a_zero_frame_at_once_and_the_next_command_ramps_from_zero(link, clock) -> None:
    driver, _host, base = link
    _drive(driver, clock, 50)
    _frames(base)
    clock.advance(PERIOD / 10)  # mid-period: the periodic send is not due
    assert driver.cut()
    assert _frames(base) == [(0.0, 0.0)] and driver.timed_out and driver.stats.cuts == 1
    assert driver.stats.watchdog_trips == 0
    _drive(driver, clock, 1)
    assert 0.0 < _frames(base)[0][0] <= SETTINGS.a_max * 2 * PERIOD + 1e-9


def test_a_base_falling_silent_is_cut_the_same_period(link, clock) -> None:
    """Issue 17 item 2: no feedback for feedback_timeout while commanded -> a zero frame from the watch's
    own observation, not the watchdog's cmd_timeout later."""
    driver, _host, base = link
    watch = BaseWatch(SETTINGS.feedback_timeout)
    watch.observe(driver, clock())
    steps = 0
    while not watch.silent_now:
        clock.advance(PERIOD)
        driver.command(0.3, 0.0)
        driver.update()
        before = _frames(base)
        watch.observe(driver, clock())
        steps += 1
        assert steps < 100
    assert before[-1][0] > 0.0  # driving up to the period the watch saw it
    assert _frames(base) == [(0.0, 0.0)]  # and cut in that period
    assert driver.timed_out and (driver.output.v, driver.output.w) == (0.0, 0.0) and driver.stats.cuts == 1
    watch.observe(driver, clock())  # still silent: no second cut
    assert driver.stats.cuts == 1 and watch.silent == 1


def test_the_base_is_not_silent_for_what_could_not_be_heard_while_the_link_was_down(link, clock) -> None:
    """No feedback arrives while the link is down (nothing does, either way): when it is back and the
    servo commands before the base's first feedback, that is not a silent base (no cut, no episode)."""
    driver, host, base = link
    watch = BaseWatch(SETTINGS.feedback_timeout)
    base.send(PROTO.encode_feedback("a", 0.0, 0, 0))
    base.send(PROTO.encode_feedback("b", 0.0, 0, 0))
    driver.spin_once(max_wait=0.0)
    assert driver.odometry is not None
    host.down = "ENETDOWN"
    for _ in range(50):  # 1 s lost
        _drive(driver, clock, 1)
        watch.observe(driver, clock())
    host.down = None
    _drive(driver, clock, 2)  # back: a zero frame, then the servo's command, no feedback yet
    watch.observe(driver, clock())
    assert not driver.timed_out and not watch.silent_now and watch.silent == 0
    for _ in range(30):  # and still none 0.6 s on: now the base is silent
        _drive(driver, clock, 1)
        watch.observe(driver, clock())
    assert watch.silent == 1 and driver.stats.cuts == 1
