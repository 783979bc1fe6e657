"""The simulated base on python-can's virtual bus: it checks every frame, lags, quantises and times out."""

from __future__ import annotations

import math

import can
import pytest
from wmr_hil.drivers.base_driver import BaseSettings, CanBase
from wmr_hil.drivers.can_protocol import BaseProtocol, DriveState
from wmr_hil.sim_backends.sim_base import EXACT_ENCODERS, SimBase, SimBaseSettings

from wmr_hil.kinematics.drive import DriveKind
from wmr_hil.kinematics.unicycle import Pose2D

DT = 0.002


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def test_accepts_a_good_sequence_and_drives(bus_pair) -> None:
    host, base = bus_pair
    proto = BaseProtocol(DriveKind.SYNCHRO)
    sim = SimBase(base, SimBaseSettings(motor_tau=0.05, cmd_timeout=0.2))
    for i in range(100):  # 0.2 s, a frame every 2 ms
        host.send(proto.encode_command(0.5, 0.0, enable=True, counter=i))
        sim.step(DT)
    assert sim.stats.accepted == 100 and sim.stats.rejected == 0
    assert sim.state is DriveState.ENABLED
    # first-order lag: after 4 time constants the speed is within exp(-4) of the command.
    assert sim.axis_speeds[0] == pytest.approx(0.5 * (1 - math.exp(-0.2 / 0.05)), rel=1e-6)
    # exact position of the lag: u (t - tau (1 - exp(-t/tau)))
    expected = 0.5 * (0.2 - 0.05 * (1 - math.exp(-4)))
    assert sim.pose.x == pytest.approx(expected, rel=1e-9)


def test_rejects_bad_checksum_and_counters(bus_pair) -> None:
    host, base = bus_pair
    proto = BaseProtocol(DriveKind.SYNCHRO)
    sim = SimBase(base, SimBaseSettings())
    host.send(proto.encode_command(0.1, 0.0, enable=True, counter=5))  # first: accepted, syncs
    bad = bytearray(proto.encode_command(0.1, 0.0, enable=True, counter=6).data)
    bad[7] ^= 0xFF
    host.send(can.Message(arbitration_id=0x100, data=bytes(bad), is_extended_id=False))
    host.send(proto.encode_command(0.1, 0.0, enable=True, counter=5))  # repeated: a frozen host
    host.send(proto.encode_command(0.1, 0.0, enable=True, counter=6))  # in sequence again
    host.send(proto.encode_command(0.1, 0.0, enable=True, counter=11))  # jump of 5: rejected
    host.send(proto.encode_command(0.1, 0.0, enable=True, counter=12))  # follows the rejected one: rejected
    host.send(proto.encode_command(0.1, 0.0, enable=True, counter=8))  # a jump of 2 from 6: rejected
    host.send(proto.encode_command(0.1, 0.0, enable=True, counter=7))  # +1 from the last accepted
    sim.step(DT)
    assert sim.stats.accepted == 3
    assert (sim.stats.rejected_checksum, sim.stats.rejected_counter) == (1, 4)
    status = [proto.decode_status(m) for m in _drain(host) if m.arbitration_id == proto.status_id]
    assert status[-1].rejected_cmds == 5


def test_times_out_when_the_host_goes_silent(bus_pair) -> None:
    host, base = bus_pair
    proto = BaseProtocol(DriveKind.DIFFERENTIAL)
    sim = SimBase(base, SimBaseSettings(kinematics="differential", cmd_timeout=0.1, motor_tau=0.02))
    for i in range(50):
        host.send(proto.encode_command(5.0, 5.0, enable=True, counter=i))
        sim.step(DT)
    assert sim.axis_speeds[0] > 4.0
    for _ in range(int(0.099 / DT)):
        sim.step(DT)
    assert not sim.timed_out
    for _ in range(int(0.3 / DT)):
        sim.step(DT)
    assert sim.timed_out and sim.state is DriveState.TIMEOUT and sim.stats.timeouts == 1
    assert max(abs(s) for s in sim.axis_speeds) < 0.01
    status = [proto.decode_status(m) for m in _drain(host) if m.arbitration_id == proto.status_id]
    assert status[-1].cmd_timeout and status[-1].state is DriveState.TIMEOUT
    # the host comes back with any counter: a new sequence
    host.send(proto.encode_command(1.0, 1.0, enable=True, counter=9))
    sim.step(DT)
    assert not sim.timed_out and sim.state is DriveState.ENABLED


def test_enable_zero_disables(bus_pair) -> None:
    host, base = bus_pair
    proto = BaseProtocol(DriveKind.SYNCHRO)
    sim = SimBase(base, SimBaseSettings())
    host.send(proto.encode_command(0.5, 0.0, enable=False, counter=0))
    sim.step(0.1)
    assert sim.state is DriveState.DISABLED and sim.pose.x == 0.0


def test_feedback_frames_and_encoder_quantisation(bus_pair) -> None:
    host, base = bus_pair
    proto = BaseProtocol(DriveKind.SYNCHRO)
    sim = SimBase(base, SimBaseSettings(encoder_counts_per_unit=100.0, feedback_rate_hz=100.0, motor_tau=0.01))
    for i in range(250):  # 0.5 s
        host.send(proto.encode_command(0.3, 0.0, enable=True, counter=i))
        sim.step(DT)
    frames = [m for m in _drain(host) if proto.feedback_axis(m.arbitration_id) == "a"]
    assert len(frames) == pytest.approx(50, abs=1)
    fb = proto.decode_feedback(frames[-1])
    distance = fb.position_raw * fb.position_scale
    assert distance * 100 == pytest.approx(round(distance * 100), abs=1e-9)  # whole 1 cm counts
    assert distance == pytest.approx(sim.encoder_counts()[0] / 100.0, abs=0.011)


@pytest.mark.parametrize("kind", ["synchro", "differential"])
def test_driver_and_sim_base_agree(bus_pair, kind: str) -> None:
    """Driver and simulated base in lock step on a virtual bus: odometry follows the true pose."""
    host, base = bus_pair

    class Clock:
        t = 0.0

        def __call__(self) -> float:
            return self.t

    clock = Clock()
    start = Pose2D(-1.0, 0.3, 0.3)
    sim = SimBase(base, SimBaseSettings(kinematics=kind, **EXACT_ENCODERS), start)  # the protocol, not the error model
    driver = CanBase(host, BaseSettings(kinematics=kind, cmd_timeout=0.1), start=start, clock=clock)
    with driver:  # configured and active
        for i in range(int(3.0 / DT)):
            clock.t += DT
            if i % 15 == 0:
                driver.command(0.4, -0.5)
            driver.spin_once(max_wait=0)
            sim.step(DT)
        odom = driver.odometry
        assert odom is not None
        assert odom.twist.v == pytest.approx(0.4, abs=0.01) and odom.twist.w == pytest.approx(-0.5, abs=0.01)
        assert (odom.pose.x, odom.pose.y) == pytest.approx((sim.pose.x, sim.pose.y), abs=0.01)
        assert odom.pose.theta == pytest.approx(sim.pose.theta, abs=0.01)
        assert sim.stats.rejected == 0 and driver.stats.feedback_rejected == 0 and driver.stats.feedback_lost == 0
        assert driver.status is not None and driver.status.state is DriveState.ENABLED


def test_the_simulated_base_of_each_protocol_is_registered() -> None:
    """sim-base picks its base from [base] protocol, the driver's key: the same names on both sides."""
    from wmr_hil.drivers.base_driver import PROTOCOLS
    from wmr_hil.sim_backends.sim_base import SIM_BASES, sim_base_class

    assert set(SIM_BASES) == set(PROTOCOLS)
    assert sim_base_class("wmr") is SimBase


def test_sim_base_with_an_unknown_protocol_exits_2(tmp_path, caplog) -> None:
    import logging

    import pytest

    from wmr_hil.nodes.sim_base import main

    config = tmp_path / "sim.toml"
    config.write_text('[base]\nprotocol = "ros"\n')
    with caplog.at_level(logging.ERROR, logger="wmr_hil.sim_base"), pytest.raises(SystemExit) as exit_:
        main(["--config", str(config)])
    assert exit_.value.code == 2
    assert "[base] protocol 'ros' is unknown; known: ['agilex', 'cia402', 'wmr']" in caplog.text
