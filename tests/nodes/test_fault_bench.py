"""``wmr-hil bench faults``: the judging of a trial (pure), and the CI subset on the running stack.

The live test asserts what the code guarantees, counted in frames on the wire: after the servo is
killed, frozen or its camera killed, at most cmd_timeout x rate_hz (+ the commands in flight) non-zero
wheel command frames reach the bus, then zero ones only; a flood of bad payloads at a standing robot
moves nothing and crashes nothing. Never a wall-clock bound.
"""

from __future__ import annotations

import math

import pytest
from wmr_hil.drivers.base_driver import BaseSettings

from wmr_hil.nodes import fault_bench
from wmr_hil.nodes.fault_bench import Fault, Trial, WireFrame, judge, summarize, table

T0 = 1_000_000_000_000
#: Non-zero frames the driver may still send after its last command: the watchdog's cmd_timeout at
#: rate_hz, plus one frame per command still in flight (the ring of two) and the one being sent.
WATCHDOG_FRAMES = math.ceil(BaseSettings().cmd_timeout * BaseSettings().rate_hz) + 3


class _Wire:
    def __init__(self, frames: list[WireFrame]) -> None:
        self.frames = frames

    def snapshot(self, kind: str, since_ns: int, until_ns: int | None = None) -> list[WireFrame]:
        return [f for f in self.frames if f.kind == kind and since_ns <= f.stamp_ns < (until_ns or 2**63)]


def _cmds(zeros: list[bool]) -> list[WireFrame]:
    return [WireFrame(T0 + 20_000_000 * (k + 1), "cmd", z, 1) for k, z in enumerate(zeros)]


def _fault(judge_as: str = "cmd") -> Fault:
    return Fault("x", lambda run: None, judge=judge_as)


def test_a_cut_is_timed_and_counted_from_the_injection() -> None:
    trial = judge(_fault(), _Wire(_cmds([False] * 4 + [True] * 10)), T0, T0 + 10**9, None, {}, True)  # type: ignore[arg-type]
    assert (trial.ms_to_zero, trial.frames_to_zero, trial.stays_zero) == (100.0, 4, True)


def test_a_non_zero_frame_after_the_first_zero_one_is_not_staying_zero() -> None:
    trial = judge(_fault(), _Wire(_cmds([False, True, True, False, True])), T0, T0 + 10**9, None, {}, True)  # type: ignore[arg-type]
    assert trial.stays_zero is False and trial.frames_to_zero == 1


def test_never_zero_and_the_load_gap() -> None:
    assert judge(_fault(), _Wire(_cmds([False] * 5)), T0, T0 + 10**9, None, {}, True).ms_to_zero is None  # type: ignore[arg-type]
    frames = [*_cmds([False] * 3), WireFrame(T0 + 160_000_000, "cmd", False, 1)]  # a 100 ms hole: 5 periods
    trial = judge(_fault("load"), _Wire(frames), T0, T0 + 10**9, None, {}, True)  # type: ignore[arg-type]
    assert trial.max_gap_periods == 5.0


def test_the_table_has_one_row_per_fault() -> None:
    trials = [Trial("SIGKILL servo", ms, 3, True, None, None, {"base": "no valid command"}) for ms in (80, 90, 100)]
    rows = summarize(trials)
    assert rows[0]["ms_to_zero"] == [80, 90, 100] and rows[0]["frames_to_zero_max"] == 3
    assert "| SIGKILL servo | 80/90/100 | <= 3 | yes | — | base: no valid command |" in table(rows)


def test_payload_generators_give_bounded_bytes() -> None:
    import random

    rng = random.Random(1)
    assert all(len(p) < 300 for p in fault_bench.random_payloads(200, rng))
    assert len(fault_bench.mutated([b"\x01" * 50], 100, rng)) == 100


@pytest.mark.slow
def test_the_ci_subset_cuts_within_the_watchdog_in_frames_and_stays_zero(tmp_path) -> None:
    chosen = [f for f in fault_bench.faults(quick=True) if f.quick]
    assert {f.name for f in chosen} >= {"SIGKILL servo", "SIGSTOP/SIGCONT servo", "SIGKILL camera"}
    for fault in chosen:
        trial = fault_bench.run_trial(tmp_path, fault, 0)
        assert trial.ms_to_zero is not None, trial
        assert trial.stays_zero, trial
        assert trial.frames_to_zero is not None and trial.frames_to_zero <= WATCHDOG_FRAMES, trial
        assert trial.note == "", trial  # no process but the one at fault exited
        if fault.recover is not None:
            assert trial.recovered, trial
        assert "base" in trial.logged, trial  # the driver said why the wheels stopped
