"""The ``zenoh`` python-can interface between sessions on loopback, and the closed loop over it.

A router session listens on tcp/127.0.0.1:<free port>; every bus is a client of it (multicast scouting
off, as wmr_hil.transport sets). No timing assertions: waits only bound how long a test may hang.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Iterator

import can
import pytest
from wmr_hil.drivers.base_driver import BaseSettings, CanBase
from wmr_hil.drivers.can_bus import open_bus
from wmr_hil.drivers.zenoh_can import ZenohCanBus
from wmr_hil.sim_backends.sim_base import EXACT_ENCODERS, SimBase, SimBaseSettings

from wmr_hil import topics
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import CanFrameMsg
from wmr_hil.transport import ZenohSettings, open_session

ROBOT = "zcan"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohSettings(mode="router", connect=(), listen=(ep,)))
    yield ep
    router.close()


def _bus(endpoint: str, channel: str = "can0", **kwargs: object) -> can.BusABC:
    return can.Bus(interface="zenoh", channel=channel, robot=ROBOT, zenoh_connect=[endpoint], **kwargs)


def _linked(tx: can.BusABC, rx: can.BusABC, deadline: float = 5.0) -> None:
    """Send probes until ``rx`` hears ``tx`` (declarations reach the router asynchronously), then drain."""
    end = time.monotonic() + deadline
    while time.monotonic() < end:
        tx.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        if rx.recv(timeout=0.05) is not None:
            break
    else:
        pytest.fail("the two Zenoh CAN buses never linked")
    while rx.recv(timeout=0.05) is not None:
        pass


@pytest.fixture
def pair(endpoint: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a, b = _bus(endpoint), _bus(endpoint)
    _linked(a, b)
    _linked(b, a)
    yield a, b
    a.shutdown()
    b.shutdown()


def test_entry_point_gives_a_zenoh_bus(pair) -> None:
    assert all(isinstance(bus, ZenohCanBus) for bus in pair)


def test_round_trip_and_not_own_frames(pair) -> None:
    a, b = pair
    a.send(can.Message(arbitration_id=0x123, data=bytes([0xDE, 0xAD, 0xBE, 0xEF]), is_extended_id=False))
    a.send(can.Message(arbitration_id=0x18FF50E5, data=b"\x07", is_extended_id=True))
    got = [b.recv(timeout=5), b.recv(timeout=5)]
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
        (0x123, False, b"\xde\xad\xbe\xef"),
        (0x18FF50E5, True, b"\x07"),
    ]
    assert got[0].channel == "can0" and got[0].timestamp > 0
    assert a.recv(timeout=0.2) is None


def test_two_buses_sharing_a_session_hear_each_other_but_not_themselves(endpoint: str) -> None:
    # On a shared session the sender id keeps a bus from its own frames; remote_only would hide the
    # other bus's frames too, so it is off unless asked for.
    session = open_session(ZenohSettings(connect=(endpoint,)))
    try:
        a = ZenohCanBus("shared", robot=ROBOT, session=session)
        b = ZenohCanBus("shared", robot=ROBOT, session=session)
        with a, b:
            a.send(can.Message(arbitration_id=0x55, data=b"\x01", is_extended_id=False))
            got = b.recv(timeout=5)
            assert got is not None and got.arbitration_id == 0x55
            assert a.recv(timeout=0.2) is None
    finally:
        session.close()


def test_a_bus_alone_on_its_session_is_not_handed_its_own_frames(endpoint: str) -> None:
    # Not even to drop them: no Python callback per frame it sends.
    seen: list[int] = []

    class Counting(ZenohCanBus):
        def _on_sample(self, sample) -> None:
            seen.append(1)
            super()._on_sample(sample)

    with Counting("alone", robot=ROBOT, zenoh_connect=[endpoint]) as a, _bus(endpoint, "alone") as b:
        _linked(a, b)
        seen.clear()
        a.send(can.Message(arbitration_id=0x66, data=b"", is_extended_id=False))
        assert b.recv(timeout=5) is not None
        assert a.recv(timeout=0.2) is None and seen == []


def test_filters_apply(pair) -> None:
    a, b = pair
    b.set_filters([{"can_id": 0x200, "can_mask": 0x7F0, "extended": False}])
    for arbitration_id in (0x100, 0x201, 0x300, 0x20F):
        a.send(can.Message(arbitration_id=arbitration_id, data=b"\x00", is_extended_id=False))
    got = [b.recv(timeout=5), b.recv(timeout=5)]
    assert [m.arbitration_id for m in got if m is not None] == [0x201, 0x20F]


def test_channels_are_separate(endpoint: str) -> None:
    with _bus(endpoint, "can0") as a, _bus(endpoint, "can1") as other, _bus(endpoint, "can0") as b:
        _linked(a, b)
        a.send(can.Message(arbitration_id=0x42, data=b"", is_extended_id=False))
        assert b.recv(timeout=5) is not None
        assert other.recv(timeout=0.2) is None


def test_receive_queue_is_bounded(endpoint: str) -> None:
    with _bus(endpoint) as a, _bus(endpoint, rx_queue_size=5) as b:
        _linked(a, b)
        for i in range(50):
            a.send(can.Message(arbitration_id=0x10, data=bytes([i]), is_extended_id=False))
        end = time.monotonic() + 5
        while b.dropped < 45 and time.monotonic() < end:
            time.sleep(0.01)
        got = [b.recv(timeout=0.5) for _ in range(5)]
        assert [m.data[0] for m in got if m is not None] == [45, 46, 47, 48, 49]  # the newest kept
        assert b.dropped == 45


def test_shutdown_is_idempotent_and_final(endpoint: str) -> None:
    bus = _bus(endpoint)
    bus.shutdown()
    bus.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False))


def test_unreachable_router_is_a_device_error() -> None:
    from wmr_hil.errors import DeviceError

    with pytest.raises(DeviceError, match="zenoh:can0"):
        open_bus("zenoh:can0", robot=ROBOT, zenoh_connect=[f"tcp/127.0.0.1:{_free_port()}"])


def test_driver_and_sim_base_over_zenoh(endpoint: str) -> None:
    """Two processes' worth of buses: the driver's odometry ends where the simulated base truly is."""
    start = Pose2D(-1.0, 0.3, 0.3)
    host = open_bus("zenoh:base-loop", robot=ROBOT, zenoh_connect=[endpoint])
    base = open_bus("zenoh:base-loop", robot=ROBOT, zenoh_connect=[endpoint])
    _linked(host, base)
    _linked(base, host)
    sim = SimBase(base, SimBaseSettings(cmd_timeout=0.3, **EXACT_ENCODERS), start)  # the bus, not the error model
    stop = threading.Event()

    def run_sim() -> None:
        last = time.monotonic()
        while not stop.wait(0.002):
            now = time.monotonic()
            sim.step(now - last)
            last = now

    thread = threading.Thread(target=run_sim, daemon=True)
    thread.start()
    try:
        with CanBase(host, BaseSettings(cmd_timeout=0.1), start=start) as driver:  # configured and active
            end = time.monotonic() + 1.5
            next_command = 0.0
            while time.monotonic() < end:
                if time.monotonic() >= next_command:
                    driver.command(0.4, 0.5, arrival_ns=time.time_ns())
                    next_command = time.monotonic() + 0.02
                driver.spin_once(max_wait=0.005)
            moving = driver.odometry
            assert moving is not None and moving.twist.v > 0.1  # it moved as commanded
            end = time.monotonic() + 1.0  # watchdog: zero command; the base stops, feedback goes on
            while time.monotonic() < end:
                driver.spin_once(max_wait=0.005)
            odom = driver.odometry
            assert odom is not None and abs(odom.twist.v) < 1e-3
            assert sim.stats.accepted > 0 and sim.stats.rejected == 0
            assert driver.stats.watchdog_trips == 1 and driver.stats.send_errors == 0
            travelled = abs(sim.pose.x - start.x) + abs(sim.pose.y - start.y)
            assert travelled > 0.2
            # the base rests: odometry equals the true pose up to encoder quantisation (0.2 mm, 0.2 mrad)
            assert (odom.pose.x, odom.pose.y) == pytest.approx((sim.pose.x, sim.pose.y), abs=5e-3)
            assert odom.pose.theta == pytest.approx(sim.pose.theta, abs=5e-3)
            assert driver.latency.summary()["samples"] > 10
    finally:
        stop.set()
        thread.join(timeout=5)
        base.shutdown()


def _forge(session, channel: str, msg: can.Message, sender: int) -> None:
    """Put ``msg`` on ``channel`` as the CAN-over-Zenoh wrapper would, with another sender and stamp."""
    frame = CanFrameMsg(time.time_ns(), msg.arbitration_id, msg.is_extended_id, False, False, bytes(msg.data), sender)
    session.put(topics.can_bus(ROBOT, channel), frame.encode())


def test_an_identifier_is_accepted_from_its_first_sender_only(endpoint: str) -> None:
    session = open_session(ZenohSettings(connect=(endpoint,)))
    try:
        with _bus(endpoint, "owned") as a, _bus(endpoint, "owned") as b:
            _linked(a, b)  # a owns 0x7FF on b now
            a.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
            assert b.recv(timeout=5).data == b"\x01"  # a owns 0x100 on b
            for k in range(20):
                _forge(session, "owned", can.Message(arbitration_id=0x100, data=bytes([k])), sender=12345)
            _forge(session, "owned", can.Message(arbitration_id=0x101, data=b"\x09"), sender=12345)
            got = b.recv(timeout=5)  # an id nobody owned yet: the forger's own, learnt
            assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x101, b"\x09")
            a.send(can.Message(arbitration_id=0x100, data=b"\x02", is_extended_id=False))
            got = b.recv(timeout=5)
            assert got is not None and bytes(got.data) == b"\x02"  # only the owner's frame came through
            end = time.monotonic() + 5  # two sessions' puts: the forged ones may come after
            while b.rejected_sender < 20 and time.monotonic() < end:
                time.sleep(0.01)
            assert b.recv(timeout=0.2) is None and b.rejected_sender == 20
    finally:
        session.close()


def test_configured_owners_and_a_stable_sender_id(endpoint: str) -> None:
    session = open_session(ZenohSettings(connect=(endpoint,)))
    try:
        with _bus(endpoint, "conf", sender_id=7) as driver, _bus(endpoint, "conf", owners={0x100: 7}) as base:
            _linked(driver, base)
            _forge(session, "conf", can.Message(arbitration_id=0x100, data=b"\x05"), sender=8)  # first, not owner
            driver.send(can.Message(arbitration_id=0x100, data=b"\x06", is_extended_id=False))
            got = base.recv(timeout=5)
            end = time.monotonic() + 5  # two sessions' puts: the forged one may come second
            while base.rejected_sender < 1 and time.monotonic() < end:
                time.sleep(0.01)
            assert got is not None and bytes(got.data) == b"\x06" and base.rejected_sender == 1
            assert base.recv(timeout=0.2) is None
    finally:
        session.close()


def test_a_learnt_owner_is_released_after_its_silence_only() -> None:
    bus = ZenohCanBus.__new__(ZenohCanBus)  # owner_accepts alone: no session
    bus.channel_info, bus.rejected_sender, bus._intruded = "test", 0, set()
    bus._configured_owners, bus._owners, bus._owner_timeout_ns = {}, {}, 1_000_000_000
    assert bus.owner_accepts(0x100, 1, 0)
    assert not bus.owner_accepts(0x100, 2, 500_000_000)  # the owner spoke 0.5 s ago
    assert bus.owner_accepts(0x100, 1, 900_000_000)
    assert not bus.owner_accepts(0x100, 2, 1_900_000_000)  # 1.0 s: not more than the timeout
    assert bus.owner_accepts(0x100, 2, 1_900_000_001)  # the owner silent for longer: a new one
    assert not bus.owner_accepts(0x100, 1, 1_900_000_002)
    assert bus.rejected_sender == 3


def test_forged_copies_of_real_frames_do_not_move_the_simulated_base(endpoint: str) -> None:
    """Issue 17: copies of the driver's frames with only the wrapper changed (sender, stamp) drove the
    simulated base 0.36-0.53 m while every genuine command was zero. Replayed now while the driver
    commands zero, then with the driver gone: the base stays where it is."""
    host = open_bus("zenoh:forge", robot=ROBOT, zenoh_connect=[endpoint])
    base = open_bus("zenoh:forge", robot=ROBOT, zenoh_connect=[endpoint])
    spy = open_bus("zenoh:forge", robot=ROBOT, zenoh_connect=[endpoint])
    session = open_session(ZenohSettings(connect=(endpoint,)))
    _linked(host, base)
    _linked(host, spy)
    _linked(base, host)
    sim = SimBase(base, SimBaseSettings(cmd_timeout=0.3, **EXACT_ENCODERS))
    proto = sim.protocol
    lock = threading.Lock()
    stop = threading.Event()

    def run_sim() -> None:
        last = time.monotonic()
        while not stop.wait(0.002):
            now = time.monotonic()
            with lock:
                sim.step(now - last)
            last = now

    thread = threading.Thread(target=run_sim, daemon=True)
    thread.start()

    def drive(driver: CanBase, v: float, seconds: float) -> None:
        end = time.monotonic() + seconds
        next_command = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_command:
                driver.command(v, 0.0, arrival_ns=time.time_ns())
                next_command = time.monotonic() + 0.02
            driver.spin_once(max_wait=0.005)

    try:
        with CanBase(host, BaseSettings(cmd_timeout=0.1)) as driver:
            drive(driver, 0.4, 0.5)
            recorded = []
            for _ in range(2000):  # the base's feedback goes on: read what the spy has, not until silence
                msg = spy.recv(timeout=0.05)
                if msg is None:
                    break
                if msg.arbitration_id == proto.command_id and proto.decode_command(msg).a > 0.1:
                    recorded.append(msg)
            assert len(recorded) > 5  # real, non-zero wheel commands to replay
            drive(driver, 0.0, 0.6)  # the base comes to rest
            with lock:
                rest = sim.pose
            forged = 0
            end = time.monotonic() + 1.0
            next_command = 0.0
            while time.monotonic() < end:  # the driver commands zero; the forger replays
                if time.monotonic() >= next_command:
                    driver.command(0.0, 0.0, arrival_ns=time.time_ns())
                    next_command = time.monotonic() + 0.02
                _forge(session, "forge", recorded[forged % len(recorded)], sender=forged % 3 + 1)
                forged += 1
                driver.spin_once(max_wait=0.005)
            with lock:
                assert math.hypot(sim.pose.x - rest.x, sim.pose.y - rest.y) < 1e-3
        # the driver gone: its id stays its own while the forger keeps replaying without a pause
        for k in range(100):
            _forge(session, "forge", recorded[k % len(recorded)], sender=99)
            time.sleep(0.005)
        with lock:
            assert math.hypot(sim.pose.x - rest.x, sim.pose.y - rest.y) < 1e-3
        assert base.rejected_sender >= forged  # every forged frame refused by its wrapper's sender
    finally:
        stop.set()
        thread.join(timeout=5)
        for bus in (base, spy):
            bus.shutdown()
        session.close()
