"""`wmr-hil bench --can`: the driver and the simulated base as processes, checked on the wire."""

from __future__ import annotations

import numpy as np
import pytest

from wmr_hil.nodes.can_bench import largest_slope, parse_candump_log, run_can_bench

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(("protocol", "checks"), [("wmr", 7), ("agilex", 10), ("cia402", 17)])
def test_bench_over_zenoh_passes_every_check(tmp_path, protocol: str, checks: int) -> None:
    lines: list[str] = []
    # cia402's timing is judged by the bench's own run (docs/drives.md): with the default CANopen times
    # (SYNC 10 ms, consumer 200 ms) a host loaded by 8 agents on 2 cores showed a SYNC jitter p99 of
    # 12-17 ms. Here its rows judge what the protocol guarantees, with the slow host's times.
    judge_timing = protocol != "cia402"
    status = run_can_bench(
        "zenoh:can0", keep=str(tmp_path), printer=lines.append, protocol=protocol, judge_timing=judge_timing
    )
    assert status == 0, "\n".join(lines)
    assert lines[-1] == f"bench: {checks} of {checks} checks passed"
    assert f"({protocol} protocol, simulated base)" in lines[0]
    assert (tmp_path / "candump.log").stat().st_size > 1000


def test_an_unknown_protocol_is_refused_before_anything_starts(tmp_path) -> None:
    from wmr_hil.errors import ConfigError

    with pytest.raises(ConfigError, match=r"\[base\] protocol 'ros' is unknown"):
        run_can_bench("zenoh:can0", keep=str(tmp_path / "run"), protocol="ros")
    assert not (tmp_path / "run").exists()


def test_ramp_check_sees_the_slope_through_jitter_and_catches_a_step() -> None:
    # The driver ramps 1 m/s^2 by the time it measured: 50 Hz with frames 0-15 ms late on the wire
    # (as in the CI VM) still shows 1 m/s^2 over 5 periods, give or take the window's ends.
    rng = np.random.default_rng(0)
    times = [k * 0.02 for k in range(100)]
    wire = [t + float(rng.uniform(0.0, 0.015)) for t in times]
    ramp = [(tw, min(1.0 * t, 1.0)) for t, tw in zip(times, wire, strict=True)]
    assert largest_slope(ramp, 0.1) <= 1.5 * 1.0 + 0.2
    step = [(t, 0.0 if t < 0.5 else 1.0) for t in times]  # no ramp at all
    assert largest_slope(step, 0.1) >= 8.0
    assert largest_slope(ramp[:3], 0.1) == 0.0  # too short to judge


def test_a_late_check_fails_only_when_timing_is_judged() -> None:
    from wmr_hil.nodes.can_bench import Check

    late = Check("rate", passed=True, detail="", on_time=False)
    assert late.result(judge_timing=True).startswith("FAIL")
    assert late.result(judge_timing=False).startswith("LATE")
    wrong = Check("content", passed=False, detail="", on_time=True)
    assert wrong.result(judge_timing=False) == "FAIL"  # content is judged on every host
    assert Check("ok", passed=True, detail="").result(judge_timing=True) == "PASS"


def test_candump_log_parsing(tmp_path) -> None:
    log = tmp_path / "c.log"
    log.write_text("(1700000000.123456) vcan0 100#0011223344556677\nnot a frame\n(1.5) vcan0 1F0#\n")
    frames = parse_candump_log(log)
    assert [(f.t, f.arbitration_id, f.data) for f in frames] == [
        (1700000000.123456, 0x100, bytes.fromhex("0011223344556677")),
        (1.5, 0x1F0, b""),
    ]


@pytest.mark.socketcan
@pytest.mark.parametrize("protocol", ["wmr", "agilex", "cia402"])
def test_bench_on_vcan0_with_candump(tmp_path, protocol: str) -> None:
    import shutil

    from wmr_hil.drivers.can_bus import socketcan_missing

    reason = socketcan_missing("vcan0")
    if reason:
        pytest.skip(f"{reason}; run in the VM: tests/vm/README.md")
    if not shutil.which("candump"):
        pytest.skip("candump (can-utils) is not installed")
    lines: list[str] = []
    # The VM is emulated and shares a loaded host: frame content, order and limits are judged, a missed
    # rate or latency is reported (LATE) but is not what this test is about.
    try:
        status = run_can_bench(
            "socketcan:vcan0", keep=str(tmp_path), printer=lines.append, protocol=protocol, judge_timing=False
        )
    finally:  # the VM's files vanish with it: the processes' logs go into the test's output
        for log in sorted(tmp_path.glob("*.log")):
            if log.name != "candump.log":
                print(f"--- {log.name}\n" + "\n".join(log.read_text(errors="replace").splitlines()[-15:]))
    print("\n".join(lines))
    assert status == 0, "\n".join(lines)
    assert "observer: candump" in lines[0]


def test_cia402_rows_catch_what_a_wrong_driver_would_put_on_the_wire() -> None:
    """The CANopen rows on a hand-made record: a walk without 0x60FF = 0 first, a 0x6061 that stays 1,
    a watchdog that drops 0x0F, each fails its row; the right record passes."""
    import struct

    from wmr_hil.nodes.can_bench import WireFrame
    from wmr_hil.nodes.can_bench_cia402 import _enable_check, _mode_check, _watchdog_controlword_check

    def sdo_write(t: float, index: int, value: int, size: int) -> WireFrame:
        command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        return WireFrame(t, 0x601, struct.pack("<BHB", command, index, 0) + value.to_bytes(4, "little"))

    def sdo_answer(t: float, index: int, value: int) -> WireFrame:
        return WireFrame(t, 0x581, struct.pack("<BHB", 0x4F, index, 0) + value.to_bytes(4, "little"))

    def walk(t: float, zero_first: bool) -> list[WireFrame]:
        frames = [sdo_write(t, 0x60FF, 0, 4)] if zero_first else []
        frames += [sdo_write(t + 0.01 * k, 0x6040, cw, 2) for k, cw in enumerate((0x06, 0x07, 0x0F), 1)]
        return [*frames, WireFrame(t + 0.1, 0x181, struct.pack("<Hi", 0x0237, 0))]

    nodes = (1,)
    mode = [sdo_write(0.0, 0x6060, 3, 1), sdo_answer(0.01, 0x6061, 3)]
    assert _mode_check(mode, nodes).passed
    assert not _mode_check([mode[0], sdo_answer(0.01, 0x6061, 1)], nodes).passed
    assert _enable_check(walk(1.0, True) + walk(2.0, True), nodes).passed
    assert not _enable_check(walk(1.0, True) + walk(2.0, False), nodes).passed  # the reset's walk: no zero
    phases = {"silence": (3.0, 4.0)}

    def rpdo(t: float, cw: int, v: int) -> WireFrame:
        return WireFrame(t, 0x201, struct.pack("<Hi", cw, v))

    moving_then_zero = [rpdo(3.05, 0x0F, 500), rpdo(3.2, 0x0F, 0), rpdo(3.3, 0x0F, 0)]
    assert _watchdog_controlword_check(moving_then_zero, phases, nodes).passed
    assert not _watchdog_controlword_check([*moving_then_zero[:2], rpdo(3.3, 0x07, 0)], phases, nodes).passed


def test_the_acceleration_row_allows_the_watchdogs_cut_as_late_and_fails_a_step() -> None:
    """A command delivered past cmd_timeout (the emulated VM under load) gets the watchdog's cut to zero
    while driving, then a ramp from zero: within the guarantee (the cut is category 0), only LATE. A
    non-zero step beyond a_max x its interval is a FAIL on every host."""
    from wmr_hil.nodes.can_bench import CommandSample, acceleration_check

    period, a_max = 0.02, 1.0
    ramp = [CommandSample(k * period, min(a_max * k * period, 0.3), 0.0, None) for k in range(40)]
    cut = [*ramp[:20], CommandSample(20 * period, 0.0, 0.0, None)]
    cut += [CommandSample((21 + k) * period, min(a_max * k * period, 0.3), 0.0, None) for k in range(20)]
    assert acceleration_check(ramp, a_max, period).result(judge_timing=True) == "PASS"
    cut_row = acceleration_check(cut, a_max, period)
    assert cut_row.passed and not cut_row.on_time and "1 watchdog cuts" in cut_row.detail
    assert cut_row.result(judge_timing=False).startswith("LATE")
    step = [*ramp[:5], CommandSample(5 * period, 0.3, 0.0, None)]  # 0.08 -> 0.3 m/s in one 20 ms frame
    assert not acceleration_check(step, a_max, period).passed
