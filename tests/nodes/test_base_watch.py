"""The driver's watch on its base (issue 17): a silent base (no feedback while commanded) is logged
once per episode, counted and its commands refused, so the watchdog cuts the wheels; a frozen one
(odometry unchanged while the wheels are commanded) is logged once per episode and counted. Times
are given (the driver's clock), so nothing here depends on the machine's timing."""

from __future__ import annotations

import logging
from types import SimpleNamespace

from wmr_hil.drivers.base_driver import BaseSettings, LoopbackBase

from tests.drivers.conftest import FakeClock
from wmr_hil.command_gate import CommandGate, Verdict
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import Health, VelocityCommand
from wmr_hil.nodes.base import BASE_SILENT, FROZEN_AFTER, BaseWatch, CommandInput, _status
from wmr_hil.runtime import Counters

TIMEOUT = 0.5
A = Pose2D(0.0, 0.0, 0.0)
B = Pose2D(0.01, 0.0, 0.0)


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_a_base_silent_while_commanded_is_one_episode_until_it_answers(caplog) -> None:
    watch = BaseWatch(TIMEOUT)
    with caplog.at_level(logging.INFO, logger="wmr_hil.base"):
        for k in range(10):  # feedback every 20 ms while driving
            watch.update(k * 0.02, True, k * 0.02, True, Pose2D(k * 0.01, 0.0, 0.0))
        assert not watch.silent_now
        last = 9 * 0.02
        watch.update(last + TIMEOUT, True, last, True, B)  # exactly the timeout: not yet
        assert not watch.silent_now
        for t in (last + TIMEOUT + 0.01, last + 1.0, last + 5.0):  # then silent, once
            watch.update(t, True, last, True, B)
            assert watch.silent_now
        watch.update(last + 6.0, False, last, False, B)  # the watchdog has cut: still silent, no new episode
        assert watch.silent_now and watch.silent == 1
        watch.update(last + 7.0, False, last + 7.0, False, B)  # feedback again
        assert not watch.silent_now
        watch.update(last + 9.0, True, last + 7.0, True, B)  # and silent again: a second episode
    assert watch.silent == 2
    assert [w.split(":")[0] for w in _warnings(caplog)] == ["the base is silent"] * 2
    assert any("the base answers again" in r.getMessage() for r in caplog.records)


def test_a_base_that_never_answered_is_silent_once_commanded_past_the_timeout(caplog) -> None:
    watch = BaseWatch(TIMEOUT)
    with caplog.at_level(logging.WARNING, logger="wmr_hil.base"):
        watch.update(0.0, False, None, False, None)  # the loop starts: nobody on the bus yet
        watch.update(2.0, False, None, False, None)  # standing: nothing to say
        assert not watch.silent_now and watch.silent == 0
        watch.update(2.1, True, None, True, None)  # the first command, no feedback ever
    assert watch.silent_now and watch.silent == 1
    assert "nobody on the bus?" in _warnings(caplog)[0]


def test_a_frozen_odometry_under_a_moving_command_is_one_episode(caplog) -> None:
    watch = BaseWatch(TIMEOUT)
    with caplog.at_level(logging.WARNING, logger="wmr_hil.base"):
        t = 0.0
        while t < 3.0:  # fresh feedback, the same pose, the wheels commanded
            watch.update(t, True, t, True, A)
            t += 0.02
    assert watch.frozen == 1 and watch.frozen_now and watch.silent == 0
    assert len(_warnings(caplog)) == 1 and "frozen" in _warnings(caplog)[0]
    watch.update(3.0, True, 3.0, True, B)  # the wheels turn: over
    assert not watch.frozen_now


def test_a_standing_robot_or_a_moving_one_is_never_frozen() -> None:
    watch = BaseWatch(TIMEOUT)
    for k in range(200):  # 4 s standing (the command zero): the pose may not change
        watch.update(k * 0.02, True, k * 0.02, False, A)
    # the command starts to move: the time counts from then, and the pose follows within FROZEN_AFTER
    start = 4.0
    watch.update(start, True, start, True, A)
    watch.update(start + FROZEN_AFTER * 0.9, True, start + FROZEN_AFTER * 0.9, True, A)
    for k in range(100):
        t = start + FROZEN_AFTER + k * 0.02
        watch.update(t, True, t, True, Pose2D(0.001 * (k + 1), 0.0, 0.0))
    assert watch.frozen == 0


def _input() -> tuple[CommandInput, LoopbackBase, SimpleNamespace]:
    driver = LoopbackBase(BaseSettings(can="virtual:test"), clock=FakeClock())
    driver.configure()
    driver.activate()
    node = SimpleNamespace(robot="wmr1", counters=Counters())
    gate = CommandGate(max_age_ns=2**63, holder="servo-zid")
    return CommandInput(node, driver, None, gate), driver, node  # type: ignore[arg-type]


def _command(seq: int) -> VelocityCommand:
    return VelocityCommand(10**9 + seq, seq, 0.3, 0.1, 10**9 + seq, seq)


def test_commands_are_refused_while_the_base_is_silent_and_counted() -> None:
    commands, driver, node = _input()
    commands.watch = watch = BaseWatch(TIMEOUT)
    commands.apply(_command(1), 2 * 10**9, "servo-zid")
    assert driver.stats.commands == 1
    watch.update(0.0, True, None, True, None)
    watch.update(1.0, True, None, True, None)  # silent
    for seq in range(2, 12):
        commands.apply(_command(seq), 2 * 10**9, "servo-zid")
    assert driver.stats.commands == 1 and node.counters.rejected == 10
    assert commands.rejects.by_reason[BASE_SILENT] == 10
    assert commands.gate.last_seq == 11  # genuine commands: the sequence went on, nothing was replayed
    watch.update(1.1, False, 1.1, False, None)  # feedback again
    commands.apply(_command(12), 2 * 10**9, "servo-zid")
    assert driver.stats.commands == 2


def test_the_driver_health_carries_rejected_sender_silent_and_frozen() -> None:
    commands, driver, _node = _input()
    for seq in range(1, 4):
        commands.apply(_command(seq), 2 * 10**9, "intruder")  # another session
    commands.gate.set_holder(None)
    commands.apply(_command(4), 2 * 10**9, "servo-zid")  # nobody holds the role
    commands.gate.set_holder("servo-zid")
    commands.apply(_command(5), 2 * 10**9, "servo-zid")
    assert commands.rejects.by_reason[Verdict.WRONG_SENDER.value] == 3
    assert commands.rejected_sender == 4
    watch = BaseWatch(TIMEOUT)
    watch.silent, watch.frozen = 2, 1
    health = Health.decode(_status(driver, 1, 50.0, commands.rejects.total, commands.rejected_sender, watch).encode())
    assert (health.rejected_sender, health.silent, health.frozen) == (4, 2, 1)
    assert health.rejected == 4  # rejected_sender is part of rejected


def test_can_frames_from_a_non_owner_count_as_rejected_sender_too() -> None:
    from wmr_hil.nodes.base import _frames_rejected_sender

    _commands, driver, _node = _input()
    assert _frames_rejected_sender(driver) == 0  # no bus with senders
    assert _frames_rejected_sender(SimpleNamespace(bus=SimpleNamespace(rejected_sender=7))) == 7  # type: ignore[arg-type]
