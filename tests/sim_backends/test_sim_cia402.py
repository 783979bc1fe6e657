"""The simulated CiA 402 drives stepped by hand on python-can's virtual bus: frames written and read here
byte by byte (CiA 301 / 402 layouts), time the sum of the steps."""

from __future__ import annotations

import itertools
import math
import struct

import can
import pytest
from canopen.sdo.exceptions import SdoAbortedError
from wmr_hil.drivers.cia402 import State402
from wmr_hil.sim_backends.sim_base import SimBaseSettings, sim_base_class
from wmr_hil.sim_backends.sim_cia402 import SimCia402Base, SimCia402Settings, lag_step, ramp_step

from wmr_hil.kinematics.unicycle import Pose2D

_channels = itertools.count()
DT = 0.001


class Bench:
    """A simulated base and the test's own end of the bus (the host, by hand)."""

    def __init__(self, options: SimCia402Settings | None = None, **sim: float) -> None:
        channel = f"simcia402-{next(_channels)}"
        self.host = can.Bus(interface="virtual", channel=channel)
        settings = SimBaseSettings(kinematics="differential", **sim)
        self.sim = SimCia402Base(can.Bus(interface="virtual", channel=channel), settings, options)

    def send(self, can_id: int, data: bytes) -> None:
        self.host.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def received(self) -> list[can.Message]:
        out = []
        while (msg := self.host.recv(timeout=0)) is not None:
            out.append(msg)
        return out

    def step(self, seconds: float, dt: float = DT) -> None:
        for _ in range(round(seconds / dt)):
            self.sim.step(dt)

    def operational(self) -> None:
        self.send(0x000, bytes([0x01, 0]))  # NMT start, all nodes
        self.step(DT)

    def controlword(self, node: int, word: int, velocity: int = 0) -> None:
        self.send(0x200 + node, struct.pack("<Hi", word, velocity))  # RPDO1 as the EDS maps it
        self.step(DT)

    def close(self) -> None:
        self.host.shutdown()
        self.sim.bus.shutdown()


@pytest.fixture
def bench():
    b = Bench()
    yield b
    b.close()


def test_registered_as_the_cia402_simulated_base() -> None:
    assert sim_base_class("cia402") is SimCia402Base


def test_boots_pre_operational_and_obeys_nmt(bench: Bench) -> None:
    boot = bench.received()
    assert [(m.arbitration_id, bytes(m.data)) for m in boot] == [(0x701, b"\x00"), (0x702, b"\x00")]
    assert bench.sim.left.nmt_state == "PRE-OPERATIONAL"
    bench.controlword(1, 0x06)  # a PDO before NMT start is not processed
    assert bench.sim.left.state is State402.SWITCH_ON_DISABLED
    bench.operational()
    assert bench.sim.left.nmt_state == "OPERATIONAL" and bench.sim.right.nmt_state == "OPERATIONAL"


def test_state_machine(bench: Bench) -> None:
    bench.operational()
    drive, S = bench.sim.left, State402
    walk = [
        (0x06, S.READY_TO_SWITCH_ON),
        (0x07, S.SWITCHED_ON),
        (0x0F, S.OPERATION_ENABLED),
        (0x07, S.SWITCHED_ON),  # disable operation
        (0x0F, S.OPERATION_ENABLED),
        (0x06, S.READY_TO_SWITCH_ON),  # shutdown from operation enabled
        (0x0F, S.OPERATION_ENABLED),  # switch on + enable operation at once (transitions 3 and 4)
        (0x02, S.SWITCH_ON_DISABLED),  # quick stop; at rest it ends at once (0x605A = 2: switch on disabled)
        (0x02, S.SWITCH_ON_DISABLED),
        (0x06, S.READY_TO_SWITCH_ON),
        (0x00, S.SWITCH_ON_DISABLED),  # disable voltage
    ]
    for word, state in walk:
        bench.controlword(1, word)
        assert drive.state is state, f"0x{word:02X}"
        assert (
            drive.get(0x6041) & 0x6F
            in {
                S.SWITCH_ON_DISABLED: (0x40, 0x60),
                S.READY_TO_SWITCH_ON: (0x21,),
                S.SWITCHED_ON: (0x23,),
                S.OPERATION_ENABLED: (0x27,),
            }[state]
        )
    assert drive.quick_stopped_at is not None  # the 0x02 went through quick stop active
    assert bench.sim.right.state is S.SWITCH_ON_DISABLED  # node 2 heard none of it


def test_fault_reset_only_on_the_rising_edge(bench: Bench) -> None:
    bench.operational()
    drive = bench.sim.left
    for word in (0x06, 0x07, 0x0F):
        bench.controlword(1, word)
    drive.inject_fault(0x2310)
    bench.step(0.2)
    assert drive.state is State402.FAULT and drive.get(0x603F) == 0x2310
    emcy = [m for m in bench.received() if m.arbitration_id == 0x81]
    assert struct.unpack_from("<HB", emcy[0].data) == (0x2310, 0x03)
    bench.controlword(1, 0x0F)  # no command leaves FAULT
    assert drive.state is State402.FAULT
    bench.controlword(1, 0x8F)  # the edge
    assert drive.state is State402.SWITCH_ON_DISABLED and drive.get(0x603F) == 0
    assert [bytes(m.data[:2]) for m in bench.received() if m.arbitration_id == 0x81] == [b"\x00\x00"]  # reset


def test_rpdo_into_the_object_dictionary_and_tpdos_on_sync_from_it(bench: Bench) -> None:
    bench.operational()
    for word in (0x06, 0x07):
        bench.controlword(1, word)
    bench.sim.left.put(0x6060, 3)
    bench.step(DT)
    bench.controlword(1, 0x0F, 600)  # 60 r/min in 0.1 r/min units
    drive = bench.sim.left
    assert drive.get(0x60FF) == 600 and drive.get(0x6040) == 0x0F
    bench.step(0.3)
    bench.received()
    at_sync = (drive.get(0x6041), drive.get(0x6064), drive.get(0x606C))  # the next step reads the SYNC first
    bench.send(0x80, b"")
    bench.step(DT)
    tpdos = {m.arbitration_id: bytes(m.data) for m in bench.received()}
    statusword, position = struct.unpack("<Hi", tpdos[0x181])
    (velocity,) = struct.unpack("<i", tpdos[0x281])
    assert (statusword, position, velocity) == at_sync
    assert statusword & 0x6F == 0x27 and velocity == pytest.approx(600, abs=1) and position > 0
    assert 0x182 in tpdos  # the other drive answers the SYNC too (switch on disabled)
    # a mapping changed in the object dictionary changes the frame: TPDO2 = 0x6041 alone, every 2nd SYNC
    drive.put(0x1A01, 0, 0)
    drive.put(0x1A01, 0x60410010, 1)
    drive.put(0x1A01, 1, 0)
    drive.put(0x1801, 2, 2)
    seen = []
    for _ in range(4):
        bench.send(0x80, b"")
        bench.step(DT)
        seen.append([bytes(m.data) for m in bench.received() if m.arbitration_id == 0x281])
    assert [len(s) for s in seen] in ([0, 1, 0, 1], [1, 0, 1, 0])
    assert all(d == struct.pack("<H", drive.get(0x6041)) for s in seen for d in s)


def test_heartbeat_producer_on_simulated_time(bench: Bench) -> None:
    bench.sim.left.put(0x1017, 100)
    bench.received()
    bench.step(1.0)
    beats = [m for m in bench.received() if m.arbitration_id == 0x701]
    assert len(beats) in (10, 11) and all(bytes(m.data) == b"\x7f" for m in beats)  # pre-operational


@pytest.mark.parametrize(
    ("option", "state"),
    [(1, State402.FAULT), (2, State402.SWITCH_ON_DISABLED), (3, State402.QUICK_STOP_ACTIVE)],
)
def test_heartbeat_consumer_applies_6007(bench: Bench, option: int, state: State402) -> None:
    drive = bench.sim.left
    drive.put(0x1016, 0x7F << 16 | 100, 1)  # node 127, 100 ms
    drive.put(0x6007, option)
    drive.put(0x6060, 3)
    bench.operational()
    for word in (0x06, 0x07):
        bench.controlword(1, word)
    bench.controlword(1, 0x0F, 3000)
    for _ in range(10):  # heartbeats every 50 ms, the wheel turning
        bench.send(0x77F, b"\x05")
        bench.step(0.05)
    assert drive.state is State402.OPERATION_ENABLED and not drive.consumer_expired and drive.speed > 0
    heard = drive.last_heartbeat_heard
    for _ in range(150):
        drive_state = drive.state
        bench.step(DT)
        if drive.state is not drive_state:
            break
    # in the step after 100 ms of silence
    assert drive.t - heard == pytest.approx(0.101, abs=DT / 2)
    assert drive.state in (state, State402.FAULT_REACTION_ACTIVE)
    assert drive.consumer_expired and bench.sim.timed_out
    codes = [struct.unpack_from("<H", m.data)[0] for m in bench.received() if m.arbitration_id == 0x81]
    assert codes[0] == 0x8130


def test_quick_stop_ramps_at_6085(bench: Bench) -> None:
    drive = bench.sim.left
    drive.put(0x6060, 3)
    drive.put(0x6085, 6000)  # 600 r/min per s in 0.1 r/min units
    bench.operational()
    for word in (0x06, 0x07):
        bench.controlword(1, word)
    bench.controlword(1, 0x0F, 3000)  # 300 r/min
    bench.step(0.5)  # motor_tau 0.05: at speed
    assert drive.speed * 60 / (2 * math.pi) == pytest.approx(300, rel=1e-3)
    bench.controlword(1, 0x02)
    t0 = drive.t
    while drive.state is State402.QUICK_STOP_ACTIVE:
        bench.step(DT)
    # 300 r/min at 600 r/min/s: 0.5 s
    assert drive.t - t0 == pytest.approx(0.5, abs=2 * DT)
    assert drive.state is State402.SWITCH_ON_DISABLED and drive.speed == 0.0


def test_unsupported_mode_is_refused() -> None:
    b = Bench()
    try:
        with pytest.raises(SdoAbortedError):
            b.sim.left.node.set_data(0x6060, 0, struct.pack("<b", 1))  # profile position: not in 0x6502
        assert b.sim.left.get(0x6060) == 0
    finally:
        b.close()


def test_two_drives_make_a_differential_base() -> None:
    # wheel radius 0.1, track 0.5; right motor mirrored: +- the same motor speed drives straight
    b = Bench(SimCia402Settings(gear_ratio=2.0), motor_tau=0.05, wheel_radius=0.1, track_width=0.5)
    try:
        b.operational()
        for node in (1, 2):
            b.sim.drives[node - 1].put(0x6060, 3)
            for word in (0x06, 0x07):
                b.controlword(node, word)
        rpm = 2.0 * 2.0 * 60 / (2 * math.pi)  # wheel 2 rad/s, gear 2
        b.send(0x201, struct.pack("<Hi", 0x0F, round(10 * rpm)))
        b.send(0x202, struct.pack("<Hi", 0x0F, -round(10 * rpm)))  # both in the same step
        start = b.sim.t
        b.step(1.0)
        t = b.sim.t - start
        # each wheel's first-order lag from rest: r * w (t - tau (1 - exp(-t/tau))); w quantised to 0.1 r/min
        w = round(10 * rpm) / 10 / 2.0 * 2 * math.pi / 60
        expected = 0.1 * w * (t - 0.05 * (1 - math.exp(-t / 0.05)))
        assert b.sim.pose.x == pytest.approx(expected, rel=1e-3)
        assert b.sim.pose.y == pytest.approx(0.0, abs=1e-9) and b.sim.pose.theta == pytest.approx(0.0, abs=1e-9)
        assert b.sim.twist.v == pytest.approx(0.1 * w, rel=1e-3)
        counts = b.sim.left.get(0x6064)
        assert counts == math.floor(b.sim.left.position / (2 * math.pi) * 4096)
        assert b.sim.right.get(0x6064) < 0  # the mirrored motor turns backward
    finally:
        b.close()


def test_lag_and_ramp_steps() -> None:
    speed, travelled = lag_step(0.0, 1.0, 0.1, 0.1)
    assert speed == pytest.approx(1 - math.exp(-1)) and travelled == pytest.approx(0.1 - 0.1 * (1 - math.exp(-1)))
    assert ramp_step(1.0, 2.0, 0.25) == pytest.approx((0.5, 0.1875))
    assert ramp_step(-1.0, 2.0, 1.0) == pytest.approx((0.0, -0.25))  # stops after 0.5 s, then rests


def test_start_pose() -> None:
    b = Bench()
    try:
        sim = SimCia402Base.from_settings(b.sim.bus, SimBaseSettings(kinematics="differential"), None, Pose2D(1, 2, 3))
        assert sim.pose == Pose2D(1, 2, 3)
    finally:
        b.close()


def test_nmt_resets(bench: Bench) -> None:
    drive = bench.sim.left
    bench.operational()
    drive.put(0x1017, 100)
    drive.put(0x6060, 3)
    bench.controlword(1, 0x06)
    bench.received()
    bench.send(0x000, bytes([0x82, 1]))  # reset communication: 0x1000-0x1FFF to their defaults
    bench.step(2 * DT)
    assert [(m.arbitration_id, bytes(m.data)) for m in bench.received()] == [(0x701, b"\x00")]
    assert drive.nmt_state == "PRE-OPERATIONAL" and drive.get(0x1017) == 0
    assert drive.get(0x6060) == 3 and drive.state is State402.READY_TO_SWITCH_ON
    bench.send(0x000, bytes([0x81, 0]))  # reset node, all nodes: everything
    bench.step(2 * DT)
    assert drive.get(0x6060) == 0 and drive.state is State402.SWITCH_ON_DISABLED
    assert bench.sim.right.nmt_state == "PRE-OPERATIONAL"
