"""`wmr-hil bench --can`: the driver and the simulated base as processes, checked on the wire."""

from __future__ import annotations

import pytest

from bench.can_bench import parse_candump_log, run_can_bench

pytestmark = pytest.mark.slow


def test_bench_over_zenoh_passes_every_check(tmp_path) -> None:
    lines: list[str] = []
    status = run_can_bench("zenoh:can0", keep=str(tmp_path), printer=lines.append)
    assert status == 0, "\n".join(lines)
    assert lines[-1] == "bench: 7 of 7 checks passed"
    assert (tmp_path / "candump.log").stat().st_size > 1000


def test_candump_log_parsing(tmp_path) -> None:
    log = tmp_path / "c.log"
    log.write_text("(1700000000.123456) vcan0 100#0011223344556677\nnot a frame\n(1.5) vcan0 1F0#\n")
    frames = parse_candump_log(log)
    assert [(f.t, f.arbitration_id, f.data) for f in frames] == [
        (1700000000.123456, 0x100, bytes.fromhex("0011223344556677")),
        (1.5, 0x1F0, b""),
    ]


@pytest.mark.socketcan
def test_bench_on_vcan0_with_candump(tmp_path) -> None:
    import shutil

    from drivers.can_bus import socketcan_missing

    reason = socketcan_missing("vcan0")
    if reason:
        pytest.skip(f"{reason}; run in the VM: tests/vm/README.md")
    if not shutil.which("candump"):
        pytest.skip("candump (can-utils) is not installed")
    lines: list[str] = []
    status = run_can_bench("socketcan:vcan0", keep=str(tmp_path), printer=lines.append)
    print("\n".join(lines))
    assert status == 0, "\n".join(lines)
    assert "observer: candump" in lines[0]
