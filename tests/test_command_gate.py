"""The command gate's acceptance rule, on scripted sequences: sender, staleness, sequence, and the
arbitration between the servo and teleop (issue 19 item 2)."""

from __future__ import annotations

import pytest

from wmr_hil.command_gate import (
    HOLD_NS,
    MAX_AHEAD_NS,
    MAX_FRAME_AGE_NS,
    TELEOP_ROLE,
    CommandGate,
    Verdict,
    seq_after,
)

NOW = 1_766_390_400_000_000_000  # 2025-12-22, CLOCK_REALTIME ns
YEAR_2200 = 7_258_118_400_000_000_000
U64_MAX = 2**64 - 1


def _check(gate: CommandGate, seq: int, sender: str | None = "servo-zid", *, age_ns: int = 10_000_000) -> Verdict:
    return gate.check(sender, seq, NOW - age_ns // 2, NOW - age_ns, NOW)


def test_a_steady_stream_from_the_holder_is_accepted_and_seq_gaps_are_allowed() -> None:
    gate = CommandGate(holder="servo-zid")
    assert [_check(gate, s) for s in (1, 2, 3, 7, 8)] == [Verdict.ACCEPTED] * 5
    assert gate.last_seq == 8


def test_nobody_holding_the_role_means_no_command_is_obeyed() -> None:
    gate = CommandGate()
    assert _check(gate, 1) is Verdict.NO_HOLDER
    gate.set_holder("servo-zid")
    assert _check(gate, 1) is Verdict.ACCEPTED
    gate.set_holder(None)  # the servo's token went (killed): its next command is refused too
    assert _check(gate, 2) is Verdict.NO_HOLDER


def test_a_second_sender_is_refused_and_does_not_move_the_holders_sequence() -> None:
    gate = CommandGate(holder="servo-zid")
    assert _check(gate, 5) is Verdict.ACCEPTED
    for seq in (6, 1000, 2**63, U64_MAX, 0):
        assert _check(gate, seq, sender="intruder") is Verdict.WRONG_SENDER
    assert _check(gate, 5, sender=None) is Verdict.WRONG_SENDER  # no source info at all
    assert gate.last_seq == 5
    assert _check(gate, 6) is Verdict.ACCEPTED  # the holder goes on as if nothing happened


def test_replays_duplicates_and_reordered_commands_are_refused_without_resynchronising() -> None:
    gate = CommandGate(holder="servo-zid")
    assert _check(gate, 10) is Verdict.ACCEPTED
    assert [_check(gate, s) for s in (10, 9, 1, 10)] == [Verdict.NOT_NEWER] * 4
    assert gate.last_seq == 10  # a refused seq never becomes the reference
    assert _check(gate, 11) is Verdict.ACCEPTED


def test_seq_wraps_from_u64_max_to_zero_and_a_half_range_jump_is_refused() -> None:
    gate = CommandGate(holder="servo-zid")
    assert _check(gate, U64_MAX - 1) is Verdict.ACCEPTED
    assert _check(gate, U64_MAX) is Verdict.ACCEPTED
    assert _check(gate, 0) is Verdict.ACCEPTED  # the servo's (seq + 1) & U64_MAX
    assert _check(gate, 1) is Verdict.ACCEPTED
    assert _check(gate, U64_MAX) is Verdict.NOT_NEWER  # before the wrap: older
    assert _check(gate, 1 + 2**63) is Verdict.NOT_NEWER  # half the circle: ambiguous, refused
    assert _check(gate, 2**63) is Verdict.ACCEPTED  # just under half: newer


def test_a_senders_first_command_may_not_be_seq_zero() -> None:
    gate = CommandGate(holder="servo-zid")
    assert _check(gate, 0) is Verdict.FIRST_SEQ_ZERO
    assert gate.last_seq is None
    assert _check(gate, U64_MAX) is Verdict.ACCEPTED  # any other first seq


def test_a_new_holder_starts_its_own_sequence() -> None:
    gate = CommandGate(holder="servo-a")
    assert _check(gate, 500, sender="servo-a") is Verdict.ACCEPTED
    gate.set_holder("servo-b")  # a restarted servo: a new session, counting from 1 again
    assert _check(gate, 1, sender="servo-b") is Verdict.ACCEPTED
    assert _check(gate, 501, sender="servo-a") is Verdict.WRONG_SENDER


@pytest.mark.parametrize(
    ("frame_stamp", "stamp", "verdict"),
    [
        (0, 0, Verdict.STALE),  # stamped 0: 1970
        (YEAR_2200, YEAR_2200, Verdict.AHEAD),
        (NOW - 10_000_000, YEAR_2200, Verdict.AHEAD),  # the command's own stamp in 2200
        (NOW - MAX_FRAME_AGE_NS, NOW, Verdict.ACCEPTED),  # exactly the bound
        (NOW - MAX_FRAME_AGE_NS - 1, NOW, Verdict.STALE),
        (NOW - 480_000_000, NOW, Verdict.STALE),  # a stalled servo's queued answer (issue 17: 470-500 ms)
        (NOW + MAX_AHEAD_NS, NOW + MAX_AHEAD_NS, Verdict.ACCEPTED),
        (NOW + MAX_AHEAD_NS + 1, NOW, Verdict.AHEAD),
    ],
)
def test_stamps_bound_the_frame_age_and_the_future(frame_stamp: int, stamp: int, verdict: Verdict) -> None:
    gate = CommandGate(holder="servo-zid")
    assert gate.check("servo-zid", 1, stamp, frame_stamp, NOW) is verdict
    assert gate.last_seq == (1 if verdict is Verdict.ACCEPTED else None)


def test_a_stale_command_does_not_move_the_sequence() -> None:
    gate = CommandGate(holder="servo-zid")
    assert _check(gate, 1) is Verdict.ACCEPTED
    assert _check(gate, 2, age_ns=400_000_000) is Verdict.STALE
    assert _check(gate, 2) is Verdict.ACCEPTED  # the fresh command with that seq is still welcome


def test_seq_after_is_serial_number_arithmetic() -> None:
    assert seq_after(1, 0) and seq_after(0, U64_MAX) and not seq_after(5, 5) and not seq_after(4, 5)
    assert seq_after(2**63 - 1, 0) and not seq_after(2**63, 0)


def test_bounds_must_be_sane() -> None:
    with pytest.raises(ValueError):
        CommandGate(max_age_ns=0)
    with pytest.raises(ValueError):
        CommandGate(max_ahead_ns=-1)
    with pytest.raises(ValueError):
        CommandGate(hold_ns=0)


# --- the arbitration: the servo while servoing, teleop when it is idle ----------------------------------


def _at(gate: CommandGate, sender: str, seq: int, now: int, idle: bool = False) -> Verdict:
    return gate.check(sender, seq, now, now - 10_000_000, now, idle)


def _both() -> CommandGate:
    gate = CommandGate(holder="servo-zid")
    gate.set_holder("bridge-zid", TELEOP_ROLE)
    return gate


def test_teleop_is_refused_while_the_servo_servos_and_drives_once_it_says_idle() -> None:
    gate = _both()
    assert _at(gate, "servo-zid", 1, NOW) is Verdict.ACCEPTED
    assert _at(gate, "bridge-zid", 1, NOW + 1) is Verdict.SERVO_ACTIVE
    assert _at(gate, "bridge-zid", 2, NOW + HOLD_NS - 1) is Verdict.SERVO_ACTIVE  # within the hold
    assert _at(gate, "servo-zid", 2, NOW + HOLD_NS, idle=True) is Verdict.ACCEPTED  # nobody else drives
    assert _at(gate, "bridge-zid", 3, NOW + HOLD_NS + 1) is Verdict.ACCEPTED  # idle: teleop at once
    # while teleop drives, the idle servo's zeros are set aside, not driven
    assert _at(gate, "servo-zid", 3, NOW + HOLD_NS + 2, idle=True) is Verdict.YIELDED
    assert _at(gate, "bridge-zid", 4, NOW + HOLD_NS + 3) is Verdict.ACCEPTED
    # the servo servoing again wins at once, and teleop waits
    assert _at(gate, "servo-zid", 4, NOW + HOLD_NS + 4) is Verdict.ACCEPTED
    assert _at(gate, "bridge-zid", 5, NOW + HOLD_NS + 5) is Verdict.SERVO_ACTIVE
    assert gate.last_seq_of(TELEOP_ROLE) == 5 and gate.last_seq == 4


def test_a_servo_that_falls_silent_or_leaves_lets_teleop_drive() -> None:
    gate = _both()
    assert _at(gate, "servo-zid", 1, NOW) is Verdict.ACCEPTED
    assert _at(gate, "bridge-zid", 1, NOW + HOLD_NS) is Verdict.ACCEPTED  # silent for the hold: a hung servo
    gate = _both()
    assert _at(gate, "servo-zid", 1, NOW) is Verdict.ACCEPTED
    gate.set_holder(None)  # its token went: not running
    assert _at(gate, "bridge-zid", 1, NOW + 1) is Verdict.ACCEPTED
    assert _at(gate, "servo-zid", 2, NOW + 2) is Verdict.WRONG_SENDER  # and its late command is nobody's


def test_teleop_alone_drives_and_the_idle_servo_drives_again_after_teleop_s_hold() -> None:
    gate = CommandGate()
    gate.set_holder("bridge-zid", TELEOP_ROLE)
    assert _at(gate, "bridge-zid", 1, NOW) is Verdict.ACCEPTED  # no servo running at all
    gate.set_holder("servo-zid")
    assert _at(gate, "servo-zid", 1, NOW + 1, idle=True) is Verdict.YIELDED
    assert _at(gate, "servo-zid", 2, NOW + HOLD_NS, idle=True) is Verdict.ACCEPTED  # teleop quiet for the hold


def test_each_role_keeps_every_defence_of_its_own() -> None:
    gate = _both()
    assert _at(gate, "bridge-zid", 5, NOW) is Verdict.ACCEPTED
    assert _at(gate, "bridge-zid", 5, NOW + 1) is Verdict.NOT_NEWER  # replayed
    assert _at(gate, "bridge-zid", 4, NOW + 2) is Verdict.NOT_NEWER  # reordered
    stale = gate.check("bridge-zid", 6, NOW, NOW - MAX_FRAME_AGE_NS - 1, NOW)
    ahead = gate.check("bridge-zid", 6, NOW + MAX_AHEAD_NS + 1, NOW, NOW)
    assert (stale, ahead) == (Verdict.STALE, Verdict.AHEAD)
    assert gate.last_seq_of(TELEOP_ROLE) == 5  # no refusal re-synchronised it
    assert _at(gate, "servo-zid", 0, NOW + 3) is Verdict.FIRST_SEQ_ZERO  # the servo's sequence is its own
    assert _at(gate, "servo-zid", 1, NOW + 4) is Verdict.ACCEPTED
    assert _at(gate, "intruder", 100, NOW + 5) is Verdict.WRONG_SENDER
    # a teleop command refused by the arbitration was authentic and in order: replayed later, it is refused
    assert _at(gate, "bridge-zid", 6, NOW + 6) is Verdict.SERVO_ACTIVE
    assert _at(gate, "bridge-zid", 6, NOW + HOLD_NS + 10) is Verdict.NOT_NEWER
    assert _at(gate, "bridge-zid", 7, NOW + HOLD_NS + 11) is Verdict.ACCEPTED
    gate.set_holder("bridge-2", TELEOP_ROLE)  # a new bridge: its sequence starts afresh
    assert gate.last_seq_of(TELEOP_ROLE) is None and gate.last_seq == 1
