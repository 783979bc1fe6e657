"""CiA 402 on a real SocketCAN interface (vcan0), every party its own process, candump the observer.

``wmr-hil sim-drive`` (the two simulated drives) and a host process (``Cia402Base`` commanding a
constant twist) on vcan0; ``candump -L vcan0`` records the wire. From the record alone: both drives
reach operation enabled (their TPDO1 statusword), SYNC period and jitter, TPDOs per SYNC, the watchdog
stop (RPDO velocity 0 once the host's commands stop, controlword still 0x0F), and SIGSTOP / SIGKILL of
the host -> EMCY 0x8130 from both drives (their heartbeat consumers). On SocketCAN the SYNC is python-can's
BCM task, which a frozen host does not stop: the test shows the drives stop all the same. The figures
are printed, not asserted (the VM runs Python 10-15x slower than the host); what is asserted is what
the code guarantees (states, orders, frames counted), and every wait is a liveness bound on what the
next step needs to see (a filtered socket beside candump), not a fixed sleep.

Needs vcan0 and candump: run in the VM (tests/vm/README.md); skipped elsewhere with the reason.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from wmr_hil.drivers.can_bus import socketcan_missing

pytestmark = pytest.mark.socketcan

CHANNEL = "vcan0"
# Generous times: under the VM's emulated CPU Python is 10-15x slower.
HOST = {
    "heartbeat_period": 0.2,
    "consumer_time": 3.0,
    "drive_heartbeat_period": 0.2,
    "drive_timeout": 3.0,
    "sync_period": 0.02,
    "sdo_timeout": 3.0,
    "mode_timeout": 6.0,
    "state_timeout": 6.0,
    "boot_timeout": 300.0,  # sim-drive's imports alone take tens of seconds in the VM
}
HOST_SCRIPT = """
import json, sys, time
import can
from wmr_hil.drivers.base_driver import BaseSettings
from wmr_hil.drivers.cia402 import Cia402Base, Cia402Settings
options = Cia402Settings(**json.loads(sys.argv[1]))
settings = BaseSettings(protocol="cia402", kinematics="differential", can="socketcan:vcan0", cmd_timeout=0.3)
with Cia402Base(can.Bus(interface="socketcan", channel="vcan0"), settings, options) as driver:
    print("enabled", flush=True)
    end = time.monotonic() + float(sys.argv[2])
    while time.monotonic() < end:
        driver.command(0.2, 0.0)
        driver.spin_once(max_wait=0.02)
    print("commands stopped", flush=True)
    while True:  # the watchdog zeroes the wheels; the loop (and its heartbeat) goes on until a signal
        driver.spin_once(max_wait=0.02)
"""


@dataclass(frozen=True)
class Frame:
    t: float
    can_id: int
    data: bytes


def read_candump(path: Path) -> list[Frame]:
    """``candump -L`` lines: ``(1703232000.123456) vcan0 181#3702000000000000``."""
    frames = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 3 or "#" not in parts[2]:
            continue
        can_id, _, data = parts[2].partition("#")
        frames.append(Frame(float(parts[0].strip("()")), int(can_id, 16), bytes.fromhex(data)))
    return frames


def wait_for(proc: subprocess.Popen, text: str, timeout: float) -> None:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if text in line:
            return
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"no {text!r} from the host within {timeout} s (status {proc.poll()})")


@pytest.fixture
def vcan0() -> str:
    reason = socketcan_missing(CHANNEL)
    if reason:
        pytest.skip(f"{reason}; run in the VM: tests/vm/README.md")
    if shutil.which("candump") is None:
        pytest.skip("no candump (apt-get install can-utils)")
    return CHANNEL


def _tail(path: Path) -> str:
    return path.read_text()[-2000:] if path.exists() else ""


def _emcy_after(frames: list[Frame], t0: float, t1: float) -> dict[int, float]:
    """Node -> the first EMCY 0x8130 (heartbeat error) of drives 1 and 2 in (t0, t1)."""
    out: dict[int, float] = {}
    for f in frames:
        if f.can_id in (0x81, 0x82) and f.data[:2] == b"\x30\x81" and t0 < f.t < t1:
            out.setdefault(f.can_id - 0x80, f.t)
    return out


class LiveWatch:
    """The frames the test waits on, as they come: a kernel-filtered socket of its own (only these ids
    reach it), beside candump's record, which is read at the end and is what the asserts judge."""

    def __init__(self, channel: str, ids: tuple[int, ...]) -> None:
        import threading

        import can

        self.frames: list[Frame] = []
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
        self._bus = can.Bus(interface="socketcan", channel=channel, can_filters=filters)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            msg = self._bus.recv(0.1)
            if msg is not None:
                self.frames.append(Frame(msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def until(
        self, what: str, condition: Callable[[list[Frame]], bool], timeout: float, logs: Callable[[], str]
    ) -> None:
        """Wait until ``condition(frames so far)``: a liveness bound, never a timing claim."""
        deadline = time.monotonic() + timeout
        while not condition(list(self.frames)):
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout:g} s (a liveness bound)\n{logs()}")
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self._bus.shutdown()


#: Every wait's bound: generous, as the VM shares a loaded 2-core host and runs Python 10-15x slower.
LIVENESS = 300.0


def test_host_and_simulated_drives_on_vcan0(tmp_path: Path, vcan0: str) -> None:
    """One run: enable, drive, watchdog; SIGSTOP (frozen host, SYNC still running in the kernel);
    SIGCONT (the thawed host finds its drives quick-stopped and trips: it does not drive on); SIGKILL.
    Each step waits for what it is about to show (liveness bounds); the asserts then judge candump's
    record: states, orders and frames counted, never how long anything took."""
    dump = tmp_path / "candump.log"
    config = tmp_path / "sim.toml"
    config.write_text("[sim_base]\nstep_hz = 250.0\n")
    procs: list[subprocess.Popen] = []
    host = None
    watch = None
    marks: dict[str, float] = {}

    def logs() -> str:
        return f"host.log:\n{_tail(tmp_path / 'host.log')}\nsim-drive.log:\n{_tail(tmp_path / 'sim-drive.log')}"

    def emcy_from_both_after(t0: float) -> Callable[[list[Frame]], bool]:
        return lambda frames: set(_emcy_after(frames, t0, math.inf)) == {1, 2}

    try:
        with dump.open("w") as out:
            procs.append(subprocess.Popen(["candump", "-L", vcan0], stdout=out))
        watch = LiveWatch(vcan0, (0x81, 0x82, 0x201))
        sim_cmd = [sys.executable, "-m", "wmr_hil.cli", "sim-drive", "--can", f"socketcan:{vcan0}", "--config"]
        quiet_log = {**os.environ, "WMR_HIL_LOG": "WARNING"}  # canopen's INFO per SDO costs the slow VM
        sim_log = (tmp_path / "sim-drive.log").open("w")
        procs.append(subprocess.Popen([*sim_cmd, str(config)], stderr=sim_log, env=quiet_log))
        host = subprocess.Popen(
            [sys.executable, "-c", HOST_SCRIPT, json.dumps(HOST), "2.0"],
            stdout=subprocess.PIPE,
            stderr=(tmp_path / "host.log").open("w"),
            text=True,
        )
        procs.append(host)
        try:
            wait_for(host, "enabled", LIVENESS)
            wait_for(host, "commands stopped", LIVENESS)
        except AssertionError as err:
            raise AssertionError(f"{err}\n{logs()}") from err
        stopped_at = time.time()
        # the watchdog's zeros: five RPDO1 to drive 1 with velocity 0 after the commands stopped
        watch.until(
            "watchdog zeros",
            lambda frames: sum(f.can_id == 0x201 and f.t > stopped_at and f.data[2:] == bytes(4) for f in frames) >= 5,
            LIVENESS,
            logs,
        )
        marks["SIGSTOP"] = time.time()
        host.send_signal(signal.SIGSTOP)
        watch.until(
            "EMCY 0x8130 from both drives (host frozen)", emcy_from_both_after(marks["SIGSTOP"]), LIVENESS, logs
        )
        marks["SIGCONT"] = time.time()
        host.send_signal(signal.SIGCONT)
        # thawed, the host finds its drives out of operation enabled: five quick stops (0x02, 0) to drive 1
        watch.until(
            "the thawed host's quick stops",
            lambda frames: (
                sum(f.can_id == 0x201 and f.t > marks["SIGCONT"] and f.data[:2] == b"\x02\x00" for f in frames) >= 5
            ),
            LIVENESS,
            logs,
        )
        marks["SIGKILL"] = time.time()
        host.send_signal(signal.SIGKILL)
        watch.until(
            "EMCY 0x8130 from both drives (host killed)", emcy_from_both_after(marks["SIGKILL"]), LIVENESS, logs
        )
        time.sleep(0.5)  # candump's last frames
        marks["end"] = time.time()
    finally:
        if watch is not None:
            watch.close()
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    frames = read_candump(dump)
    assert frames, "candump recorded nothing"
    running = marks["SIGSTOP"]
    host_log = (tmp_path / "host.log").read_text()

    # both drives reach operation enabled: their TPDO1 statusword & 0x6F == 0x27
    for node in (1, 2):
        words = [int.from_bytes(f.data[:2], "little") for f in frames if f.can_id == 0x180 + node]
        assert any(w & 0x6F == 0x27 for w in words), f"drive {node} never showed operation enabled"
    # SYNC: the kernel's BCM task, one frame per period while the host ran (its figures printed below)
    syncs = [f.t for f in frames if f.can_id == 0x80 and f.t < running]
    gaps = [b - a for a, b in itertools.pairwise(syncs)]
    assert len(gaps) > 20
    jitter = sorted(abs(g - HOST["sync_period"]) for g in gaps)
    tpdos = sum(1 for f in frames if f.can_id in (0x181, 0x182, 0x281, 0x282) and f.t < running)
    # the watchdog: after the last non-zero command, RPDO1 velocity 0 with the controlword still 0x0F;
    # 0x02 (quick stop) only if the host tripped meanwhile (a loaded VM's late heartbeat, say so in its log)
    rpdo = [
        (f.t, int.from_bytes(f.data[:2], "little"), int.from_bytes(f.data[2:], "little", signed=True))
        for f in frames
        if f.can_id == 0x201 and f.t < running
    ]
    assert any(v != 0 for _, _, v in rpdo), "the drives never received a non-zero command"
    last_moving = max(t for t, _, v in rpdo if v != 0)
    after = [(cw, v) for t, cw, v in rpdo if t > last_moving]
    assert len(after) >= 5 and all(v == 0 for _, v in after), f"after the last non-zero command: {sorted(set(after))}"
    tripped_early = any(cw == 0x02 for cw, _ in after)
    assert all(cw in (0x0F, 0x02) for cw, _ in after), sorted(set(after))
    assert not tripped_early or "stopping every wheel" in host_log, logs()
    if not tripped_early:
        assert after[0][0] == 0x0F

    figures = []
    for sig, t0, t1 in (("SIGSTOP", running, marks["SIGCONT"]), ("SIGKILL", marks["SIGKILL"], marks["end"])):
        beats = [f.t for f in frames if f.can_id == 0x77F and f.t < t1]
        last_beat = max(beats)
        emcy = _emcy_after(frames, max(t0, last_beat), t1)  # the waits saw them before t1
        assert set(emcy) == {1, 2}, f"{sig}: a drive's heartbeat consumer did not run out"
        figures.append(f"{sig}: EMCY 0x8130 {sorted(round(1e3 * (t - last_beat)) for t in emcy.values())} ms")
        if sig == "SIGSTOP":  # the kernel's BCM task kept the SYNC going for the frozen host
            assert any(f.can_id == 0x80 and last_beat < f.t < t1 for f in frames)
    # thawed, the host found its drives out of operation enabled and holds them stopped (quick stop):
    # from its first quick stop after SIGCONT, every RPDO1 to drive 1 is 0x02 with velocity 0
    thawed = [f for f in frames if f.can_id == 0x201 and marks["SIGCONT"] < f.t < marks["SIGKILL"]]
    first = next(i for i, f in enumerate(thawed) if f.data[:2] == b"\x02\x00")
    assert all(f.data == b"\x02\x00" + bytes(4) for f in thawed[first:]), [f.data.hex() for f in thawed[first:]]
    assert len(thawed[first:]) >= 5
    assert "stopping every wheel" in host_log
    print(
        f"\nSYNC {len(syncs)} frames, period median {1e3 * statistics.median(gaps):.2f} ms "
        f"(set {1e3 * HOST['sync_period']:.0f}), |jitter| p50 {1e3 * jitter[len(jitter) // 2]:.3f} ms "
        f"p99 {1e3 * jitter[int(0.99 * (len(jitter) - 1))]:.3f} ms; TPDOs per SYNC {tpdos / len(syncs):.2f}; "
        f"after the host's last heartbeat: {'; '.join(figures)} (consumer {1e3 * HOST['consumer_time']:.0f} ms)"
        + ("; the host tripped before SIGSTOP (a late heartbeat in the loaded VM)" if tripped_early else "")
    )
