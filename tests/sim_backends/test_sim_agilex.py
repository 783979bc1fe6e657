"""The simulated AgileX base: mode select, its own command timeout, faults, odometers, and the closed
loop with the driver on python-can's virtual bus (wheel commands in, odometry out)."""

from __future__ import annotations

import threading
import time

import can
import pytest
from wmr_hil.drivers.agilex import (
    AgilexBase,
    AgilexProtocol,
    AgilexSettings,
    ControlMode,
    VehicleState,
)
from wmr_hil.drivers.base_driver import BaseSettings
from wmr_hil.sim_backends.sim_agilex import SimAgilexBase, SimAgilexSettings
from wmr_hil.sim_backends.sim_base import EXACT_ENCODERS, SimBaseSettings, sim_base_class, sim_options

from wmr_hil.errors import ConfigError
from wmr_hil.kinematics.unicycle import Pose2D

PROTOCOL = AgilexProtocol()
DT = 0.002


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def _states(frames: list[can.Message]):
    return [PROTOCOL.decode_system_state(m) for m in frames if m.arbitration_id == 0x211]


def _run(sim: SimAgilexBase, seconds: float, host: can.BusABC | None = None, twist=None) -> None:
    """Step ``seconds``; with ``twist`` the host sends it as 0x111 every 20 ms."""
    for i in range(round(seconds / DT)):
        if host is not None and twist is not None and i % 10 == 0:
            host.send(PROTOCOL.encode_motion_command(*twist))
        sim.step(DT)


def test_it_powers_up_in_standby_and_drives_only_in_can_command_mode(bus_pair) -> None:
    host, base = bus_pair
    sim = SimAgilexBase(base, SimBaseSettings(cmd_timeout=0.5))
    _run(sim, 0.3, host, (0.5, 0.0))
    assert sim.mode is ControlMode.STANDBY and sim.stats.accepted == 0 and sim.stats.rejected == 15
    assert sim.pose == Pose2D(0.0, 0.0, 0.0)
    assert _states(_drain(host))[-1].control_mode == ControlMode.STANDBY
    host.send(PROTOCOL.encode_control_mode(ControlMode.CAN))
    _run(sim, 1.0, host, (0.5, 0.0))
    assert sim.mode is ControlMode.CAN and sim.stats.accepted == 50
    assert sim.twist.v == pytest.approx(0.5, abs=1e-3) and sim.pose.x == pytest.approx(0.5 - 0.5 * 0.05, abs=0.01)
    assert _states(_drain(host))[-1].control_mode == ControlMode.CAN


def test_the_remote_control_keeps_the_base(bus_pair) -> None:
    host, base = bus_pair
    sim = SimAgilexBase(base, SimBaseSettings(), SimAgilexSettings(start_mode="rc"))
    host.send(PROTOCOL.encode_control_mode(ControlMode.CAN))
    _run(sim, 0.2, host, (0.5, 0.0))
    assert sim.mode is ControlMode.RC and sim.pose.x == 0.0


def test_it_stops_on_its_own_timeout_when_the_motion_commands_stop(bus_pair) -> None:
    """The base's own timeout ([sim_base] cmd_timeout; 500 ms on a Scout per its manual): it stops and
    reports the high-level communication bit (0x0200) until the commands come back."""
    host, base = bus_pair
    sim = SimAgilexBase(base, SimBaseSettings(cmd_timeout=0.2, motor_tau=0.02), SimAgilexSettings(start_mode="can"))
    _run(sim, 0.5, host, (0.4, 0.3))
    assert not sim.timed_out and sim.twist.v == pytest.approx(0.4, abs=1e-3)
    _drain(host)
    _run(sim, 0.15)  # silent (the last 0x111 20 ms before), within the timeout: still driving
    assert not sim.timed_out and sim.twist.v == pytest.approx(0.4, abs=1e-3)
    _run(sim, 0.06)
    assert sim.timed_out and sim.stats.timeouts == 1
    _run(sim, 0.2)
    assert sim.twist.v == pytest.approx(0.0, abs=1e-4) and sim.twist.w == pytest.approx(0.0, abs=1e-4)
    assert _states(_drain(host))[-1].errors == ("HlCommError",)
    x = sim.pose.x
    _run(sim, 0.5)
    assert sim.pose.x == pytest.approx(x, abs=1e-5)  # it stays stopped
    _run(sim, 0.2, host, (0.4, 0.3))
    assert not sim.timed_out and sim.twist.v == pytest.approx(0.4, abs=1e-3)
    assert _states(_drain(host))[-1].errors == ()


def test_a_fault_stops_it_until_cleared(bus_pair) -> None:
    host, base = bus_pair
    sim = SimAgilexBase(base, SimBaseSettings(motor_tau=0.02), SimAgilexSettings(start_mode="can"))
    _run(sim, 0.3, host, (0.4, 0.0))
    sim.inject(error_code=0x0100)  # motor driver error
    _run(sim, 0.3, host, (0.4, 0.0))
    assert sim.twist.v == pytest.approx(0.0, abs=1e-4)
    assert _states(_drain(host))[-1].errors == ("MotorDriverError",)
    host.send(PROTOCOL.encode_error_clear(0))
    _run(sim, 0.3, host, (0.4, 0.0))
    assert sim.twist.v == pytest.approx(0.4, abs=1e-3)
    sim.inject(vehicle_state=VehicleState.ESTOP)
    _run(sim, 0.3, host, (0.4, 0.0))
    assert sim.twist.v == pytest.approx(0.0, abs=1e-4)
    assert _states(_drain(host))[-1].vehicle_state == VehicleState.ESTOP


@pytest.mark.parametrize("kind", ["synchro", "differential"])
def test_odometers_count_each_sides_travel_in_whole_mm(bus_pair, kind: str) -> None:
    host, base = bus_pair
    settings = SimBaseSettings(kinematics=kind, track_width=0.5, **EXACT_ENCODERS)  # the protocol's counting
    sim = SimAgilexBase(base, settings, SimAgilexSettings(start_mode="can"))
    _run(sim, 2.0, host, (0.3, 0.4))
    frames = _drain(host)
    odometers = [PROTOCOL.decode_odometry(m) for m in frames if m.arbitration_id == 0x311]
    motion = [PROTOCOL.decode_motion_state(m) for m in frames if m.arbitration_id == 0x221]
    assert len(odometers) == len(motion) == pytest.approx(200, abs=1)  # [sim_base] feedback_rate_hz
    left, right = odometers[-1]
    assert (left, right) == sim.odometers_mm()
    distance, turned = (left + right) / 2000.0, (right - left) / 1000.0 / 0.5
    assert distance == pytest.approx(sim.motion.distance, abs=1e-3)
    assert turned == pytest.approx(sim.pose.theta, abs=4e-3)
    assert motion[-1][:2] == pytest.approx((0.3, 0.4), abs=1e-3)
    assert len(_states(frames)) == pytest.approx(20, abs=1)  # status_rate_hz


def _configure_against(driver: AgilexBase, sim: SimAgilexBase) -> None:
    """Configure while the simulated base runs in real time (the mode select waits for its 0x211)."""
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            sim.step(DT)
            time.sleep(DT)

    thread = threading.Thread(target=run)
    thread.start()
    try:
        driver.configure()
    finally:
        stop.set()
        thread.join()


@pytest.mark.parametrize("kind", ["synchro", "differential"])
def test_driver_and_simulated_base_close_the_loop(bus_pair, kind: str) -> None:
    """Driver and simulated AgileX base on a virtual bus, in lock step after the mode select: the
    driver's wheel commands drive the base, its odometry follows the true pose."""
    host, base = bus_pair

    class Clock:
        t = 0.0

        def __call__(self) -> float:
            return self.t

    clock = Clock()
    start = Pose2D(-1.0, 0.3, 0.3)
    sim = SimAgilexBase(base, SimBaseSettings(kinematics=kind, **EXACT_ENCODERS), start=start)
    settings = BaseSettings(protocol="agilex", kinematics=kind, cmd_timeout=0.1)
    driver = AgilexBase(host, settings, AgilexSettings(mode_timeout=2.0), start=start, clock=clock)
    _configure_against(driver, sim)
    assert sim.mode is ControlMode.CAN
    driver.activate()
    for i in range(int(3.0 / DT)):
        clock.t += DT
        if i % 15 == 0:
            driver.command(0.4, -0.5)
        driver.spin_once(max_wait=0)
        sim.step(DT)
    odom = driver.odometry
    assert odom is not None
    assert odom.twist.v == pytest.approx(0.4, abs=0.01) and odom.twist.w == pytest.approx(-0.5, abs=0.01)
    # 1 mm odometers on a 0.5 m track: the heading is known to ~2 mrad a step, the position to mm
    assert (odom.pose.x, odom.pose.y) == pytest.approx((sim.pose.x, sim.pose.y), abs=0.01)
    assert odom.pose.theta == pytest.approx(sim.pose.theta, abs=0.01)
    assert sim.stats.rejected == 0 and driver.stats.feedback_rejected == 0 and driver.stats.feedback_lost == 0
    assert driver.status is not None and not driver.status.faults and not driver.status.cmd_timeout
    # the driver's watchdog stops the wheels before the base's own timeout would
    for _ in range(int(0.5 / DT)):
        clock.t += DT
        driver.spin_once(max_wait=0)
        sim.step(DT)
    assert driver.timed_out and not sim.timed_out and abs(sim.twist.v) < 1e-3
    driver.close()
    assert sim.mode is ControlMode.CAN  # close deactivated the driver: standby was sent ...
    sim.step(DT)
    assert sim.mode is ControlMode.STANDBY  # ... and heard


def test_sim_base_picks_it_from_the_protocol_key() -> None:
    assert sim_base_class("agilex") is SimAgilexBase
    assert sim_options("agilex", {"sim_base": {"agilex": {"start_mode": "can"}}}) == SimAgilexSettings("can")
    with pytest.raises(ConfigError, match=r"\[sim_base.agilex\] start_mode"):
        sim_options("agilex", {"sim_base": {"agilex": {"start_mode": "auto"}}})
