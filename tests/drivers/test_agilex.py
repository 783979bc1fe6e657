"""The AgileX driver: the mode select at configure, the command frames, the feedback into status,
health and odometry. Byte layouts are tests/drivers/test_agilex_protocol.py's."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import can
import pytest
from wmr_hil.drivers.agilex import (
    AgilexBase,
    AgilexProtocol,
    AgilexSettings,
    ControlMode,
    VehicleState,
)
from wmr_hil.drivers.base_driver import BaseSettings, base_config, driver_from_settings
from wmr_hil.drivers.can_protocol import DriveState

from tests.drivers.conftest import FakeClock
from wmr_hil.errors import CommandError, ConfigError, DeviceError
from wmr_hil.messages import HealthLevel
from wmr_hil.nodes.base import _health_level

PROTOCOL = AgilexProtocol()
SETTINGS = BaseSettings(protocol="agilex", can="virtual:test", a_max=100.0, alpha_max=100.0, cmd_timeout=0.1)
FAST = AgilexSettings(mode_timeout=0.3, mode_resend=0.05)


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def _state(mode: ControlMode = ControlMode.CAN, vehicle: VehicleState = VehicleState.NORMAL, errors: int = 0,
           count: int = 0) -> can.Message:  # fmt: skip
    return PROTOCOL.encode_system_state(int(vehicle), int(mode), 24.5, errors, count)


def _configured(pair, settings: BaseSettings = SETTINGS, clock: FakeClock | None = None) -> AgilexBase:
    """A driver configured against a base that reports CAN command mode (the 0x211 already queued)."""
    host, base = pair
    base.send(_state())
    driver = AgilexBase(host, settings, FAST, clock=clock or FakeClock())
    driver.configure()
    return driver


def test_configure_selects_can_command_mode_and_waits_for_the_base_to_report_it(bus_pair) -> None:
    _host, base = bus_pair
    driver = _configured(bus_pair)
    sent = _drain(base)
    assert [(m.arbitration_id, bytes(m.data)) for m in sent] == [(0x421, bytes.fromhex("0100000000000000"))]
    assert driver.system_state is not None and driver.system_state.control_mode == ControlMode.CAN
    driver.close()


def test_configure_fails_naming_the_mode_the_base_stays_in(bus_pair) -> None:
    host, base = bus_pair
    for count in range(3):
        base.send(_state(ControlMode.RC, count=count))  # the remote control holds the base
    driver = AgilexBase(host, SETTINGS, FAST, clock=FakeClock())
    with pytest.raises(DeviceError, match="stays in control mode RC"):
        driver.configure()
    assert len([m for m in _drain(base) if m.arbitration_id == 0x421]) >= 2  # asked again while it waited
    driver.close()


def test_configure_fails_when_the_base_is_silent(bus_pair) -> None:
    host, _ = bus_pair
    driver = AgilexBase(host, SETTINGS, FAST, clock=FakeClock())
    with pytest.raises(DeviceError, match=r"no SYSTEM_STATE \(0x211\).*500 kbit/s"):
        driver.configure()
    driver.close()


def test_commands_are_twist_frames_and_deactivate_selects_standby(bus_pair) -> None:
    _host, base = bus_pair
    clock = FakeClock()
    driver = _configured(bus_pair, clock=clock)
    _drain(base)
    driver.activate()
    first = _drain(base)
    assert [m.arbitration_id for m in first] == [0x421, 0x111]  # CAN mode again, then the zero command
    assert PROTOCOL.decode_control_mode(first[0]) == ControlMode.CAN
    assert tuple(PROTOCOL.decode_motion_command(first[1])) == (0.0, 0.0, 0.0, 0.0)
    clock.advance(0.02)
    driver.command(0.3, -0.4)
    (msg,) = _drain(base)
    assert msg.arbitration_id == 0x111
    assert tuple(PROTOCOL.decode_motion_command(msg)) == pytest.approx((0.3, -0.4, 0.0, 0.0))
    driver.deactivate()
    stop, standby = _drain(base)
    assert tuple(PROTOCOL.decode_motion_command(stop)) == (0.0, 0.0, 0.0, 0.0)
    assert standby.arbitration_id == 0x421 and PROTOCOL.decode_control_mode(standby) == ControlMode.STANDBY
    driver.close()


def test_a_command_beyond_the_frames_range_is_refused(bus_pair) -> None:
    driver = _configured(bus_pair)
    driver.activate()
    with pytest.raises(CommandError, match="beyond the protocol's range"):
        driver.command(40.0, 0.0)
    assert driver.stats.rejected == 1
    driver.close()


@pytest.mark.parametrize("kind", ["synchro", "differential"])
def test_odometers_and_motion_state_become_odometry(bus_pair, kind: str) -> None:
    """1 m on both odometers is 1 m ahead; +-157 mm on a 0.5 m track is a turn of 0.628 rad."""
    _host, base = bus_pair
    settings = replace(SETTINGS, kinematics=kind, track_width=0.5, wheel_radius=0.1)
    driver = _configured(bus_pair, settings)
    driver.activate()
    for left, right in ((5000, 5000), (6000, 6000), (6000 - 157, 6000 + 157)):
        base.send(PROTOCOL.encode_motion_state(0.25, -0.5))
        base.send(PROTOCOL.encode_odometry(left, right))
        driver.spin_once(max_wait=0.05)
        if (left, right) == (6000, 6000):
            assert driver.odometry is not None
            assert driver.odometry.pose.x == pytest.approx(1.0) and driver.odometry.pose.y == pytest.approx(0.0)
    odom = driver.odometry
    assert odom is not None
    assert odom.pose.theta == pytest.approx(0.628)
    assert (odom.twist.v, odom.twist.w) == pytest.approx((0.25, -0.5))
    driver.close()


def test_the_odometers_wrap_without_a_jump(bus_pair) -> None:
    _host, base = bus_pair
    driver = _configured(bus_pair)
    driver.activate()
    for mm in (2**31 - 400, 2**31 + 600):  # past int32's end: the frame carries it wrapped
        base.send(PROTOCOL.encode_odometry(mm, mm))
        driver.spin_once(max_wait=0.05)
    assert driver.odometry is not None and driver.odometry.pose.x == pytest.approx(1.0)
    driver.close()


def test_faults_reach_the_status_and_the_health(bus_pair, caplog) -> None:
    _host, base = bus_pair
    driver = _configured(bus_pair)
    driver.activate()
    base.send(_state(count=1))
    driver.spin_once(max_wait=0.05)
    assert driver.status is not None and driver.status.state is DriveState.ENABLED and not driver.status.faults
    with caplog.at_level(logging.WARNING, logger="wmr_hil.drivers.agilex"):
        base.send(_state(errors=0x0004, count=2))  # RC signal loss: a warning, logged
        driver.spin_once(max_wait=0.05)
    assert not driver.status.faults and "RcSignalLoss" in caplog.text
    base.send(_state(vehicle=VehicleState.ESTOP, errors=0x0100, count=3))
    driver.spin_once(max_wait=0.05)
    assert driver.status.state is DriveState.FAULT
    assert driver.status.faults == ("EStop", "MotorDriverError")
    assert _health_level(driver) is HealthLevel.ERROR
    _drain(base)
    base.send(_state(ControlMode.RC, count=4))  # the remote control took the base
    driver.spin_once(max_wait=0.05)
    assert driver.status.faults == ("ControlModeRC",) and _health_level(driver) is HealthLevel.ERROR
    assert not [m for m in _drain(base) if m.arbitration_id == 0x421]  # the driver does not take it back
    driver.close()


def test_lost_status_frames_are_counted_and_bad_frames_rejected(bus_pair) -> None:
    _host, base = bus_pair
    driver = _configured(bus_pair)
    driver.activate()
    for count in (1, 2, 5):
        base.send(_state(count=count))
    base.send(can.Message(arbitration_id=0x311, is_extended_id=False, data=b"\x00\x01"))
    base.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)))  # another node's
    driver.spin_once(max_wait=0.05)
    assert driver.stats.feedback_lost == 2 and driver.stats.feedback_rejected == 1
    driver.close()


def test_the_factory_builds_it_from_the_config(bus_pair) -> None:
    host, _ = bus_pair
    settings, options = base_config({"base": {"protocol": "agilex", "agilex": {"mode_timeout": 0.5}}})
    assert options == AgilexSettings(mode_timeout=0.5)
    driver = driver_from_settings(settings, host, options=options)
    assert isinstance(driver, AgilexBase) and driver.options.mode_timeout == 0.5
    driver.close()
    with pytest.raises(ConfigError, match=r"\[base.agilex\] has unknown keys \['bitrate'\]"):
        base_config({"base": {"protocol": "agilex", "agilex": {"bitrate": 500}}})
    with pytest.raises(ConfigError, match=r"\[base.agilex\] mode_timeout"):
        base_config({"base": {"protocol": "agilex", "agilex": {"mode_timeout": -1.0}}})
    assert math.isfinite(AgilexSettings().mode_timeout)


def test_the_deployed_config_documents_every_agilex_key_with_its_default() -> None:
    """deploy/wmr-hil.toml's commented [base.agilex] is AgilexSettings' fields, each at its default."""
    import dataclasses
    import tomllib
    from pathlib import Path

    text = (Path(__file__).parents[2] / "deploy" / "wmr-hil.toml").read_text()
    block = text.split("# [base.agilex]\n", 1)[1].split("\n\n", 1)[0]
    table = tomllib.loads("\n".join(line.removeprefix("# ") for line in block.splitlines()))
    defaults = {f.name: f.default for f in dataclasses.fields(AgilexSettings)}
    assert table == defaults
    assert tomllib.loads(text)["base"]["protocol"] == "wmr"


def test_the_operators_fault_reset_sends_0x441_only_at_rest(bus_pair) -> None:
    """``wmr-hil drive reset-fault`` on an AgileX base: 0x441 (clear all), refused while a command stands."""
    _host, base = bus_pair
    driver = _configured(bus_pair)
    driver.activate()
    base.send(_state(errors=0x0100, count=1))  # a motor driver error
    driver.spin_once(max_wait=0.05)
    assert driver.status is not None and driver.status.faults == ("MotorDriverError",)
    driver.command(0.2, 0.0)
    _drain(base)
    with pytest.raises(CommandError, match="non-zero command stands"):
        driver.reset_fault()
    assert not [m for m in _drain(base) if m.arbitration_id == 0x441]
    driver.command(0.0, 0.0)
    driver.reset_fault()
    cleared = [m for m in _drain(base) if m.arbitration_id == 0x441]
    assert [bytes(m.data) for m in cleared] == [bytes(PROTOCOL.encode_error_clear(0).data)]
    base.send(_state(count=2))
    driver.spin_once(max_wait=0.05)
    assert driver.status.state is DriveState.ENABLED and not driver.status.faults
    driver.close()
