"""The motor driver on a real vcan0 when the link fails (issue 17 item 1): the interface taken down and
up again (``ip link``), and a full tx queue (a ``pfifo`` qdisc of limit 0: every frame dropped at
enqueue, so each send fails with ENOBUFS, "No buffer space available", as on a bus nobody acks).

The driver, the simulated base and an observer each on a socket of their own, a thread commanding
0.3 m/s as the servo would. What the code guarantees, with liveness bounds only (the VM is emulated):
the driver's loop never raises; the loss is one episode, logged once and counted; no non-zero wheel
command reaches the wire while the link is lost and the first one after it is zero; the simulated
base stops on its own command timeout meanwhile; the driver drives again on its own.

Needs vcan0 and root (``ip link``, ``tc``): run in the VM (tests/vm/README.md); skipped elsewhere.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import NamedTuple

import can
import pytest
from wmr_hil.drivers.base_driver import BaseSettings, CommandError, driver_from_settings
from wmr_hil.drivers.can_bus import open_bus, socketcan_missing
from wmr_hil.drivers.can_protocol import BaseProtocol
from wmr_hil.sim_backends.sim_base import SimBase, SimBaseSettings

from wmr_hil.kinematics.drive import DriveKind

CHANNEL = "vcan0"
SPEC = f"socketcan:{CHANNEL}"
PROTO = BaseProtocol(DriveKind.SYNCHRO)
#: s: liveness bounds (a software-emulated VM runs Python 10-15x slower than the host)
LIVENESS = 60.0
#: s the link stays lost: past the simulated base's cmd_timeout (0.2 s) and the driver's feedback_timeout
LOST_FOR = 1.0

pytestmark = pytest.mark.socketcan


def _missing() -> str | None:
    reason = socketcan_missing(CHANNEL)
    if reason:
        return f"{reason}; run in the VM: tests/vm/README.md"
    if os.geteuid() != 0:
        return "not root: ip link and tc need CAP_NET_ADMIN (the VM's command runs as root)"
    for tool in ("ip", "tc"):
        if _tool(tool) is None:
            return f"no {tool} (iproute2)"
    return None


def _tool(name: str) -> str | None:
    return shutil.which(name) or next((p for p in (f"/usr/sbin/{name}", f"/sbin/{name}") if os.path.exists(p)), None)


def _run(*argv: str) -> None:
    tool = _tool(argv[0])
    assert tool is not None
    subprocess.run([tool, *argv[1:]], check=True, capture_output=True, timeout=30)


class Seen(NamedTuple):
    t: float  # the kernel's receive stamp, s (CLOCK_REALTIME)
    arbitration_id: int
    zero: bool  # a command frame: both wheel values 0 or the drive disabled


class Rig:
    """The driver and the simulated base on vcan0, each its own socket and thread; a servo thread
    commanding; an observer recording every command and status frame."""

    def __init__(self) -> None:
        self.settings = BaseSettings(can=SPEC)
        self.driver = driver_from_settings(self.settings, open_bus(SPEC), reopen=lambda: open_bus(SPEC))
        self.sim = SimBase(open_bus(SPEC), SimBaseSettings(can=SPEC))
        self.observer = can.Bus(
            interface="socketcan",
            channel=CHANNEL,
            can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (PROTO.command_id,)],
        )
        self.seen: list[Seen] = []
        self.loop_errors: list[BaseException] = []
        self.refused = 0
        self.sim_stopped_at: list[float] = []  # when the simulated base's own timeout stopped it
        self.stop = threading.Event()
        self.threads = [
            threading.Thread(target=f, daemon=True) for f in (self._loop, self._servo, self._base, self._watch)
        ]

    def start(self) -> None:
        self.driver.configure()
        self.driver.activate()
        for t in self.threads:
            t.start()

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(10)
        self.driver.close()
        self.sim.bus.shutdown()
        self.observer.shutdown()

    def _loop(self) -> None:
        try:
            while not self.stop.is_set():
                self.driver.spin_once(max_wait=0.05)
        except BaseException as err:  # what the test asserts never happens
            self.loop_errors.append(err)

    def _servo(self) -> None:
        while not self.stop.is_set():
            try:
                self.driver.command(0.3, 0.0)
            except CommandError:
                self.refused += 1
            time.sleep(0.05)

    def _base(self) -> None:
        last = time.monotonic()
        was = self.sim.timed_out
        while not self.stop.is_set():
            time.sleep(0.01)
            now = time.monotonic()
            self.sim.step(min(now - last, 0.05))
            last = now
            if self.sim.timed_out and not was:
                self.sim_stopped_at.append(time.time())
            was = self.sim.timed_out

    def _watch(self) -> None:
        while not self.stop.is_set():
            try:
                msg = self.observer.recv(0.1)
            except can.CanError:  # the interface went down under it: once, then it blocks again
                continue
            if msg is not None and msg.arbitration_id == PROTO.command_id:
                cmd = PROTO.decode_command(msg)
                self.seen.append(Seen(msg.timestamp, msg.arbitration_id, not cmd.enable or cmd.a == cmd.b == 0))

    def wait(self, what: str, until: object) -> None:
        deadline = time.monotonic() + LIVENESS
        while not until():  # type: ignore[operator]
            assert not self.loop_errors, f"the driver's loop raised: {self.loop_errors[0]!r}"
            assert time.monotonic() < deadline, f"no {what} within {LIVENESS} s"
            time.sleep(0.05)

    def driving_since(self, t: float) -> bool:
        return sum(1 for s in self.seen if s.t >= t and not s.zero) >= 10


@pytest.fixture
def rig() -> Iterator[Rig]:
    reason = _missing()
    if reason:
        pytest.skip(reason)
    r = Rig()
    r.start()
    try:
        yield r
    finally:
        r.close()
        _run("ip", "link", "set", CHANNEL, "up")  # whatever the test left: the next test's vcan0
        subprocess.run([_tool("tc") or "tc", "qdisc", "del", "dev", CHANNEL, "root"], capture_output=True)


FAULTS = {
    "down-up": (("ip", "link", "set", CHANNEL, "down"), ("ip", "link", "set", CHANNEL, "up"), "Network is down"),
    "enobufs": (
        ("tc", "qdisc", "replace", "dev", CHANNEL, "root", "pfifo", "limit", "0"),
        ("tc", "qdisc", "del", "dev", CHANNEL, "root"),
        "No buffer space available",
    ),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_lost_link_is_survived_counted_and_comes_back_with_zero_first(rig: Rig, caplog, fault: str) -> None:
    inject, recover, errno_text = FAULTS[fault]
    caplog.set_level(logging.INFO, logger="wmr_hil.drivers.base_driver")
    rig.wait("driving on vcan0", lambda: rig.driving_since(0.0))
    assert rig.driver.stats.link_lost == 0

    _run(*inject)
    t_lost = time.time()
    rig.wait("link-lost episode", lambda: rig.driver.link_down)
    rig.wait("stop of the simulated base on its own timeout", lambda: rig.sim.timed_out)
    time.sleep(LOST_FOR)
    assert rig.driver.link_down and rig.driver.stats.link_lost == 1
    refused_while_lost = rig.refused
    assert refused_while_lost > 0  # the servo's commands refused, not queued
    t_back = time.time()
    _run(*recover)

    rig.wait("the link back", lambda: not rig.driver.link_down)
    rig.wait("driving again", lambda: rig.driving_since(t_back))
    assert not rig.loop_errors
    assert rig.driver.stats.link_lost == 1  # one episode, however many frames failed
    assert rig.driver.stats.send_errors > 1
    during = [s for s in rig.seen if t_lost < s.t < t_back]
    assert all(s.zero for s in during), "a non-zero wheel command reached the wire while the link was lost"
    after = [s for s in rig.seen if s.t >= t_back]
    assert after and after[0].zero, "the first wheel command after the link came back was not zero"
    assert any(t_lost < t < t_back + LIVENESS for t in rig.sim_stopped_at)  # the base stopped on its own
    lost_lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("wheel commands cannot be sent")]
    assert len(lost_lines) == 1 and errno_text in lost_lines[0]
    assert sum(r.getMessage().startswith("the CAN link is back") for r in caplog.records) == 1
