"""python-can over a real SocketCAN interface, vcan0: what the virtual bus used elsewhere cannot show.

Needs vcan0 (``modprobe vcan; ip link add dev vcan0 type vcan; ip link set vcan0 up``). This machine's
kernel has no AF_CAN, so these run in a VM: ``python tests/vm/run_in_vm.py -- .venv/bin/python -m pytest
-m socketcan`` (or ``.ci/vm-tests.sh``). Elsewhere they are skipped with the reason.
"""

from __future__ import annotations

from collections.abc import Iterator

import can
import pytest
from wmr_hil.drivers.can_bus import socketcan_missing

CHANNEL = "vcan0"

pytestmark = pytest.mark.socketcan


def vcan0_missing() -> str | None:
    """Why vcan0 cannot be used here, or None if it can."""
    reason = socketcan_missing(CHANNEL)
    return f"{reason}; run in the VM: tests/vm/README.md" if reason else None


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two independent sockets on vcan0: one sends, the other receives, as two processes would."""
    reason = vcan0_missing()
    if reason:
        pytest.skip(reason)
    with can.Bus(interface="socketcan", channel=CHANNEL) as tx, can.Bus(interface="socketcan", channel=CHANNEL) as rx:
        yield tx, rx


def test_round_trip_standard_frame(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = bus_pair
    tx.send(can.Message(arbitration_id=0x123, data=bytes([0xDE, 0xAD, 0xBE, 0xEF, 0, 1, 2, 3]), is_extended_id=False))
    got = rx.recv(timeout=5)
    assert got is not None
    assert got.arbitration_id == 0x123
    assert not got.is_extended_id
    assert bytes(got.data) == bytes([0xDE, 0xAD, 0xBE, 0xEF, 0, 1, 2, 3])
    assert got.channel == CHANNEL


def test_round_trip_extended_frame_and_short_payload(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = bus_pair
    tx.send(can.Message(arbitration_id=0x18FF50E5, data=b"\x07", is_extended_id=True))
    got = rx.recv(timeout=5)
    assert got is not None
    assert (got.arbitration_id, got.is_extended_id, got.dlc, bytes(got.data)) == (0x18FF50E5, True, 1, b"\x07")


def test_sender_does_not_receive_its_own_frames(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = bus_pair
    tx.send(can.Message(arbitration_id=0x10, data=b"", is_extended_id=False))
    assert rx.recv(timeout=5) is not None
    assert tx.recv(timeout=0.2) is None  # receive_own_messages defaults to False


def test_kernel_filters_drop_other_ids(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    tx, rx = bus_pair
    rx.set_filters([{"can_id": 0x200, "can_mask": 0x7F0, "extended": False}])  # 0x200-0x20F only
    for arbitration_id in (0x100, 0x201, 0x300, 0x20F):
        tx.send(can.Message(arbitration_id=arbitration_id, data=b"\x00", is_extended_id=False))
    received = [rx.recv(timeout=5), rx.recv(timeout=0.5)]
    assert [m.arbitration_id for m in received if m is not None] == [0x201, 0x20F]
    assert rx.recv(timeout=0.2) is None


def test_burst_arrives_complete_and_in_order(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    """500 frames in bursts of 50: none is lost or reordered, and send() never hits ENOBUFS (txqueuelen 1000).

    Bursts, not 500 at once: a reader that does not drain loses frames once its socket's receive buffer
    is full (measured in the VM: 278 of 500 arrived with the default SO_RCVBUF), which is the reader's
    problem, not the link's.
    """
    tx, rx = bus_pair
    counters = []
    for burst in range(10):
        for i in range(burst * 50, burst * 50 + 50):
            tx.send(can.Message(arbitration_id=0x300, data=i.to_bytes(2, "little"), is_extended_id=False), timeout=1)
        for _ in range(50):
            got = rx.recv(timeout=5)
            assert got is not None, f"only {len(counters)} of 500 frames arrived"
            counters.append(int.from_bytes(got.data, "little"))
    assert counters == list(range(500))
