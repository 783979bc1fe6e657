"""The CiA 402 driver against the simulated drives on python-can's virtual bus, a third bus as the observer.

The observer plays candump: every assertion about what went on the wire reads its frames, decoded by
hand here (SDO expedited download: byte 0 0x2F/0x2B/0x23 for 1/2/4 bytes, index little-endian, sub,
value), not by the code under test. Timing claims are counted in simulated time (the simulator's
steps) or on a clock the test moves, never on the wall clock.
"""

from __future__ import annotations

import itertools
import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import can
import pytest
from wmr_hil.drivers.base_driver import BaseSettings, driver_from_settings
from wmr_hil.drivers.cia402 import (
    Cia402Base,
    Cia402Settings,
    Cia402Wheels,
    State402,
    state_from_statusword,
)
from wmr_hil.sim_backends.sim_base import SimBaseSettings
from wmr_hil.sim_backends.sim_cia402 import SimCia402Base, SimCia402Settings

from wmr_hil.errors import CommandError, DeviceError

_channels = itertools.count()
FAST = {"a_max": 1e6, "alpha_max": 1e6}  # no ramp: a command's wheel speeds are on the wire at once


class StepClock:
    """The wall's monotonic seconds plus an offset a test may add to, or (manual) only the test's steps."""

    def __init__(self) -> None:
        self.offset = 0.0
        self.manual: float | None = None

    def __call__(self) -> float:
        return self.manual if self.manual is not None else time.monotonic() + self.offset

    def freeze(self) -> None:
        self.manual = self()

    def advance(self, dt: float) -> None:
        if self.manual is not None:
            self.manual += dt
        else:
            self.offset += dt


@dataclass
class Frame:
    can_id: int
    data: bytes


class Observer(can.Listener):
    """candump on the virtual bus: every frame, in order."""

    def __init__(self) -> None:
        self.frames: list[Frame] = []
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append(Frame(msg.arbitration_id, bytes(msg.data)))

    def snapshot(self) -> list[Frame]:
        with self._lock:
            return list(self.frames)

    def sdo_writes(self, node: int) -> list[tuple[int, int, int]]:
        """(index, subindex, value) of every expedited SDO download to ``node``, in order."""
        sizes = {0x2F: "<B", 0x2B: "<H", 0x23: "<I"}
        out = []
        for f in self.snapshot():
            if f.can_id == 0x600 + node and f.data[0] in sizes:
                index, sub = struct.unpack_from("<HB", f.data, 1)
                (value,) = struct.unpack_from(sizes[f.data[0]], f.data, 4)
                out.append((index, sub, value))
        return out

    def rpdos(self, node: int) -> list[tuple[int, int]]:
        """(controlword, target velocity) of every RPDO1 to ``node`` (0x6040 U16 + 0x60FF I32)."""
        return [struct.unpack("<Hi", f.data) for f in self.snapshot() if f.can_id == 0x200 + node]

    def last_rpdo(self, node: int) -> tuple[int, int] | None:
        rpdos = self.rpdos(node)
        return rpdos[-1] if rpdos else None


class Rig:
    """Host driver, simulated base and observer on one virtual channel; the simulator steps in a thread
    with the wall's dt until ``manual()``, then only when the test steps it."""

    def __init__(self, host: Cia402Settings, sim: SimCia402Settings, clock: StepClock, **base: Any) -> None:
        channel = f"cia402-{next(_channels)}"
        kinematics = base.pop("kinematics", "differential")
        self.bus_settings = BaseSettings(protocol="cia402", kinematics=kinematics, can=f"virtual:{channel}", **base)
        self.sim_bus = can.Bus(interface="virtual", channel=channel)
        self.observer_bus = can.Bus(interface="virtual", channel=channel)
        self.observer = Observer()
        self.notifier = can.Notifier(self.observer_bus, [self.observer], timeout=0.05)
        bs = self.bus_settings
        sim_settings = SimBaseSettings(
            kinematics=kinematics, motor_tau=0.02, wheel_radius=bs.wheel_radius, track_width=bs.track_width
        )
        self.sim = SimCia402Base(self.sim_bus, sim_settings, sim)
        self.clock = clock
        self.driver = driver_from_settings(
            self.bus_settings, can.Bus(interface="virtual", channel=channel), options=host, clock=clock
        )
        assert isinstance(self.driver, Cia402Base)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sim_lock = threading.Lock()

    def start(self) -> None:
        def run() -> None:
            last = time.monotonic()
            while not self._stop.is_set():
                now = time.monotonic()
                with self._sim_lock:
                    self.sim.step(now - last)
                last = now
                time.sleep(0.0005)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def manual(self) -> None:
        """Stop the simulator's thread: from here it moves only by ``step``."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def step(self, dt: float, *, host: bool = True) -> None:
        """One step of simulated time: the simulator, the host's clock and (``host``) one spin of the driver."""
        self.sim.step(dt)
        if host:
            self.clock.advance(dt)
            time.sleep(0.0003)  # let canopen's notifier thread hand over what the step sent
            self.driver.spin_once(max_wait=0.0)

    def drive(self, v: float, w: float, seconds: float) -> None:
        """Command (v, w) and spin the driver for ``seconds`` of wall time (the simulator's thread runs)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.driver.command(v, w)
            self.driver.spin_once(max_wait=0.01)

    def close(self) -> None:
        self.manual()
        self.driver.close()
        self.notifier.stop()
        self.observer_bus.shutdown()
        self.sim_bus.shutdown()


@contextmanager
def rig(host: Cia402Settings | None = None, sim: SimCia402Settings | None = None, **base: Any) -> Iterator[Rig]:
    r = Rig(host or Cia402Settings(), sim or SimCia402Settings(), StepClock(), **base)
    r.start()
    try:
        yield r
    finally:
        r.close()


def eventually(condition: Callable[[], bool], timeout: float = 2.0) -> bool:
    """Whether ``condition`` holds within ``timeout`` s: a frame crosses threads (the observer's, canopen's
    notifier) before a test can see it. A bound on delivery, not a timing claim."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


def sync_count(frames: list[Frame]) -> int:
    return sum(1 for f in frames if f.can_id == 0x80)


# --- units --------------------------------------------------------------------------------------------


def test_units_by_hand() -> None:
    w = Cia402Wheels(gear_ratio=2.0, counts_per_rev=1000.0, target_units_per_rpm=10.0, actual_units_per_rpm=1.0)
    # 2 rad/s at the wheel = 4 rad/s at the motor = 4 * 60 / (2 pi) = 38.197 r/min -> 381.97 -> 382 units
    assert w.target_raw(2.0, 1) == 382
    assert w.target_raw(2.0, -1) == -382
    # 0x606C 600 units = 600 r/min at the motor = 300 r/min at the wheel = 10 pi rad/s, mirrored: -10 pi
    assert w.wheel_speed(600, -1) == pytest.approx(-10 * math.pi)
    # one count = 2 pi / (1000 * 2) rad at the wheel
    assert w.wheel_rad_per_count == pytest.approx(math.pi / 1000)


def test_settings_refuse_what_would_stop_or_never_stop_the_wheels() -> None:
    with pytest.raises(ValueError, match="consumer_time"):
        Cia402Settings(heartbeat_period=0.1, consumer_time=0.15)
    with pytest.raises(ValueError, match="host_node_id"):
        Cia402Settings(host_node_id=2)
    with pytest.raises(ValueError, match="dual-channel"):
        Cia402Settings(layout="dual_channel")
    with pytest.raises(ValueError, match="polarity"):
        Cia402Wheels(right_polarity=0)


def test_statusword_patterns() -> None:
    # CiA 402's table; bit 4 (voltage enabled), 7 (warning) and 9 (remote) do not change the state
    assert state_from_statusword(0x0250) is State402.SWITCH_ON_DISABLED
    assert state_from_statusword(0x0231) is State402.READY_TO_SWITCH_ON
    assert state_from_statusword(0x02B3) is State402.SWITCHED_ON
    assert state_from_statusword(0x1637) is State402.OPERATION_ENABLED
    assert state_from_statusword(0x0017) is State402.QUICK_STOP_ACTIVE
    assert state_from_statusword(0x001F) is State402.FAULT_REACTION_ACTIVE
    assert state_from_statusword(0x0008) is State402.FAULT


# --- configuration ------------------------------------------------------------------------------------


def test_configure_by_nmt_and_sdo() -> None:
    with rig() as r:
        r.driver.configure()
        assert eventually(lambda: any(f.can_id == 0x000 and f.data == b"\x01\x02" for f in r.observer.snapshot()))
        frames = r.observer.snapshot()
        for node in (1, 2):
            writes = r.observer.sdo_writes(node)
            assert (0x1017, 0, 50) in writes  # the drive's heartbeat, ms
            assert (0x1016, 1, 127 << 16 | 200) in writes  # it consumes node 127's heartbeat, 200 ms
            assert (0x6007, 0, 3) in writes  # abort connection: quick stop
            assert (0x6060, 0, 3) in writes  # profile velocity
            assert writes.index((0x60FF, 0, 0)) < writes.index((0x6060, 0, 3))
            # NMT: reset communication (0x82), the drive's boot-up, then the first SDO; operational
            # (0x01) after the last
            ids = [(f.can_id, f.data) for f in frames]
            first_sdo = next(i for i, f in enumerate(frames) if f.can_id == 0x600 + node)
            last_sdo = max(i for i, f in enumerate(frames) if f.can_id == 0x600 + node)
            reset = ids.index((0x000, bytes([0x82, node])))
            assert reset < ids.index((0x700 + node, b"\x00"), reset) < first_sdo
            assert ids.index((0x000, bytes([0x01, node]))) > last_sdo
            drive = r.sim.drives[node - 1]
            assert drive.nmt_state == "OPERATIONAL"
            assert drive.get(0x6061) == 3
            # the PDO mapping, as the drive's object dictionary holds it after the host's SDO writes
            assert [drive.get(0x1600, s) for s in range(3)] == [2, 0x60400010, 0x60FF0020]
            assert [drive.get(0x1A00, s) for s in range(3)] == [2, 0x60410010, 0x60640020]
            assert [drive.get(0x1A01, s) for s in range(2)] == [1, 0x606C0020]
            assert drive.get(0x1800, 2) == 1 and drive.get(0x1801, 2) == 1  # on every SYNC
        assert r.observer.snapshot().count(Frame(0x77F, b"\x05")) >= 1  # the host's heartbeat
        time.sleep(0.05)
        assert sync_count(r.observer.snapshot()) > sync_count(frames)  # SYNC goes on from the host


def test_a_mode_the_drive_does_not_confirm_is_an_error() -> None:
    # canopen's BaseNode402.op_mode would log a warning here and go on
    host, sim = Cia402Settings(mode_timeout=0.2), SimCia402Settings(mode_delay=30.0)
    with rig(host, sim) as r, pytest.raises(DeviceError, match="0x6061 shows mode 0"):
        r.driver.configure()


def test_a_drive_that_does_not_answer_is_an_error() -> None:
    with (
        rig(Cia402Settings(left_node=5, sdo_timeout=0.05, boot_timeout=0.2)) as r,
        pytest.raises(DeviceError, match=r"drives \[5\]: no boot-up within 0\.2 s"),
    ):
        r.driver.configure()


# --- the state machine --------------------------------------------------------------------------------


def test_walks_to_operation_enabled_with_zero_velocity_first() -> None:
    with rig() as r:
        r.sim.left.put(0x60FF, 5000)  # a leftover target velocity (ros_canopen issue 111)
        r.driver.configure()
        r.sim.left.put(0x60FF, 5000)  # ... even one written after the configuration
        r.driver.activate()
        assert eventually(lambda: (0x6040, 0, 0x0F) in r.observer.sdo_writes(2))
        for node, drive in ((1, r.sim.left), (2, r.sim.right)):
            writes = r.observer.sdo_writes(node)
            controlwords = [v for i, _, v in writes if i == 0x6040]
            assert controlwords == [0x06, 0x07, 0x0F]
            enable = writes.index((0x6040, 0, 0x0F))
            zeros = [k for k, w in enumerate(writes) if w == (0x60FF, 0, 0)]
            assert zeros and max(k for k in zeros if k < enable) > writes.index((0x6060, 0, 3))
            assert drive.state is State402.OPERATION_ENABLED
        assert r.driver.drive_states() in ({}, {1: State402.OPERATION_ENABLED, 2: State402.OPERATION_ENABLED})
        time.sleep(0.1)  # the simulator steps: nothing moves without a command
        assert r.sim.left.speed == 0.0 and r.sim.right.speed == 0.0
        assert all(rpdo == (0x0F, 0) for rpdo in r.observer.rpdos(1) + r.observer.rpdos(2))
        r.driver.deactivate()
        assert eventually(lambda: r.observer.last_rpdo(1) == (0x07, 0))  # disable operation
        assert eventually(lambda: r.sim.left.state is State402.SWITCHED_ON)
        # re-activation walks again, 0x60FF = 0 before 0x0F
        r.sim.left.put(0x60FF, 5000)
        before = len(r.observer.sdo_writes(1))
        r.driver.activate()
        assert eventually(lambda: (0x6040, 0, 0x0F) in r.observer.sdo_writes(1)[before:])
        again = r.observer.sdo_writes(1)[before:]
        assert again.index((0x60FF, 0, 0)) < again.index((0x6040, 0, 0x0F))
        assert r.sim.left.speed == 0.0


def test_activation_never_resets_a_fault() -> None:
    with rig() as r:
        r.driver.configure()
        r.sim.left.inject_fault()
        assert eventually(lambda: r.sim.left.state is State402.FAULT)
        r.driver.activate()  # runs, holding the wheels, so the operator's reset can reach it
        assert r.driver.fault is not None and "FAULT at start-up" in r.driver.fault
        time.sleep(0.2)
        assert r.sim.left.state is State402.FAULT
        assert all(v & 0x80 == 0 for i, _, v in r.observer.sdo_writes(1) if i == 0x6040)


# --- commands and feedback ----------------------------------------------------------------------------


def test_velocity_to_wheel_units_and_polarity() -> None:
    host = Cia402Settings(gear_ratio=2.0, target_units_per_rpm=10.0)
    with rig(host, SimCia402Settings(gear_ratio=2.0), wheel_radius=0.1, track_width=0.5, **FAST) as r:
        r.driver.configure()
        r.driver.activate()
        r.clock.advance(0.02)
        r.driver.command(0.2, 0.0)
        assert eventually(lambda: (r.observer.last_rpdo(1) or (0, 0))[1] > 0)
        # v 0.2 m/s, r 0.1 m: 2 rad/s per wheel, gear 2: 38.197 r/min at the motor, 0.1 r/min units: 382;
        # the right motor is mirrored (polarity -1)
        assert r.observer.rpdos(1)[-1] == (0x0F, 382)
        assert r.observer.rpdos(2)[-1] == (0x0F, -382)
        r.clock.advance(0.02)
        r.driver.command(0.0, 1.0)
        assert eventually(lambda: (r.observer.last_rpdo(1) or (0, 0))[1] < 0)
        # w 1 rad/s, b 0.5 m: wheels -+ 2.5 rad/s; x 2 x 60 / (2 pi) x 10 = 477.46 -> 477
        assert r.observer.rpdos(1)[-1] == (0x0F, -477)
        assert r.observer.rpdos(2)[-1] == (0x0F, -477)


def test_synchro_axes_are_the_drive_and_the_steer_motor() -> None:
    with rig(kinematics="synchro", wheel_radius=0.1, **FAST) as r:
        r.driver.configure()
        r.driver.activate()
        r.clock.advance(0.02)
        r.driver.command(0.2, 0.5)
        assert eventually(lambda: (r.observer.last_rpdo(2) or (0, 0))[1] != 0)
        # drive: 0.2 m/s on r 0.1 m = 2 rad/s = 19.099 r/min -> 191; steer: 0.5 rad/s = 4.775 r/min, mirrored: -48
        assert r.observer.last_rpdo(1) == (0x0F, 191)
        assert r.observer.last_rpdo(2) == (0x0F, -48)


@pytest.mark.parametrize("kinematics", ["differential", "synchro"])
def test_tpdo_feedback_integrates_to_the_true_pose(kinematics: str) -> None:
    with rig(kinematics=kinematics, **FAST) as r, r.driver:
        r.drive(0.3, 0.4, 1.0)
        r.drive(0.0, 0.0, 0.3)  # at rest: the odometry's last SYNC is the true pose's now
        odom = r.driver.odometry
        assert odom is not None
        true = r.sim.pose
        assert true.x > 0.2 and true.theta > 0.25  # it went somewhere
        assert odom.pose.x == pytest.approx(true.x, abs=1e-3)
        assert odom.pose.y == pytest.approx(true.y, abs=1e-3)
        assert odom.pose.theta == pytest.approx(true.theta, abs=2e-3)
        assert r.driver.stats.feedback > 50 and r.driver.stats.feedback_lost == 0


# --- safety -------------------------------------------------------------------------------------------


def test_host_falls_silent_the_drives_quick_stop_within_their_consumer_time() -> None:
    host = Cia402Settings(consumer_time=0.2)
    with rig(host, **FAST) as r, r.driver:
        r.drive(0.3, 0.0, 0.3)
        # The host freezes (SIGSTOP): no update(), so no heartbeat; canopen's SYNC task goes on.
        r.manual()
        dt = 0.001
        for _ in range(600):
            r.step(dt, host=False)
        for drive in r.sim.drives:
            assert drive.quick_stopped_at is not None
            silent_for = drive.quick_stopped_at - drive.last_heartbeat_heard
            assert 0.2 < silent_for <= 0.2 + dt + 1e-9  # counted in simulated time
            assert drive.speed == 0.0 and drive.state is State402.SWITCH_ON_DISABLED
        emcys = [f for f in r.observer.snapshot() if f.can_id in (0x81, 0x82)]
        assert {struct.unpack_from("<H", f.data)[0] for f in emcys} == {0x8130}  # heartbeat error
        assert sync_count(r.observer.snapshot()) > 0


def test_one_drive_silent_the_host_stops_the_other() -> None:
    host = Cia402Settings(consumer_time=5.0, drive_timeout=0.2)
    with rig(host, **FAST) as r, r.driver:
        r.drive(0.3, 0.0, 0.2)
        r.clock.freeze()
        r.manual()
        dt = 0.005
        r.sim.right.silence()
        trip_at = None
        for _ in range(200):  # 1 s
            r.driver.command(0.3, 0.0)
            r.step(dt)
            if r.driver.fault is not None and trip_at is None:
                trip_at, heard = r.clock(), r.driver._heard[2]  # as the host had it when it tripped
        assert r.driver.fault is not None and "drive 2 silent" in r.driver.fault
        silent_for = trip_at - heard
        assert 0.2 < silent_for <= 0.2 + 2 * dt  # drive_timeout, plus the step that found it
        left = r.sim.left
        assert left.quick_stopped_at is not None and left.speed == 0.0
        assert left.state is State402.SWITCH_ON_DISABLED
        assert eventually(lambda: r.observer.last_rpdo(1) == (0x02, 0))  # quick stop, whatever is commanded
        assert r.driver.status is not None and r.driver.status.faults


def test_emcy_is_reported_and_stops_every_wheel_until_the_operator_resets() -> None:
    with rig(**FAST) as r, r.driver:
        r.drive(0.2, 0.0, 0.3)
        with r._sim_lock:
            r.sim.left.inject_fault(0x2310)  # over-current
        r.drive(0.2, 0.0, 0.5)  # the non-zero command stands
        assert r.driver.fault is not None and "EMCY 0x2310" in r.driver.fault
        assert [(node, e.code) for node, e in r.driver.emcy_log] == [(1, 0x2310)]
        assert r.driver.status is not None and "EMCY 0x2310" in r.driver.status.faults[0]
        assert r.sim.left.state is State402.FAULT
        assert r.sim.right.state is State402.SWITCH_ON_DISABLED and r.sim.right.speed == 0.0
        # never reset while a non-zero command stands, neither by itself nor by the operator
        assert all(v & 0x80 == 0 for i, _, v in r.observer.sdo_writes(1) if i == 0x6040)
        with pytest.raises(CommandError, match="non-zero command"):
            r.driver.reset_fault()
        r.drive(0.0, 0.0, 0.1)
        before = len(r.observer.sdo_writes(1))
        r.driver.reset_fault()
        assert eventually(lambda: (0x6040, 0, 0x0F) in r.observer.sdo_writes(1)[before:])
        after = r.observer.sdo_writes(1)[before:]
        assert (0x6040, 0, 0x80) in after  # the fault reset edge
        assert after.index((0x60FF, 0, 0)) < after.index((0x6040, 0, 0x0F))
        assert r.driver.fault is None
        assert r.sim.left.state is State402.OPERATION_ENABLED and r.sim.right.state is State402.OPERATION_ENABLED
        r.drive(0.2, 0.0, 0.3)
        assert r.sim.left.speed > 0 and r.driver.fault is None
