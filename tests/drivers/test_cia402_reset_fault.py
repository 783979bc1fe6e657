"""The operator's fault reset (wmr_hil/fault_reset.py, ``wmr-hil drive reset-fault``) against the simulated
drives with a fault injected: over Zenoh to the driver's own loop (``wmr_hil.nodes.base.run``), refused
while a non-zero command stands or the robot still moves, never done by itself."""

from __future__ import annotations

import threading
import time

import pytest
from wmr_hil.drivers.cia402 import Cia402Settings, State402

from tests.drivers.test_cia402 import FAST, eventually, rig
from wmr_hil.config import dump_toml
from wmr_hil.errors import CommandError, WmrError
from wmr_hil.fault_reset import FaultResetReply, request_reset
from wmr_hil.nodes import base as base_node
from wmr_hil.nodes.drive import main as drive_main
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, open_session


def test_reset_refused_while_the_robot_still_moves() -> None:
    with rig(**FAST) as r, r.driver:
        r.drive(0.3, 0.0, 0.4)
        with r._sim_lock:
            for drive in r.sim.drives:
                drive.put(0x6085, 100)  # a slow quick stop: 10 r/min per s, ~3 s from 0.3 m/s
            r.sim.left.inject_fault(0x2310)
        r.drive(0.0, 0.0, 0.2)
        assert r.driver.fault is not None and r.sim.left.speed != 0.0  # still ramping down
        with pytest.raises(CommandError, match="still moves"):
            r.driver.reset_fault()
        with r._sim_lock:
            for drive in r.sim.drives:
                drive.put(0x6085, 10000)
        assert eventually(lambda: all(d.speed == 0.0 for d in r.sim.drives), 5.0)
        r.drive(0.0, 0.0, 0.2)  # fresh feedback at rest
        r.driver.reset_fault()
        assert r.driver.fault is None
        assert all(d.state is State402.OPERATION_ENABLED for d in r.sim.drives)


def test_other_protocols_refuse_the_reset() -> None:
    from wmr_hil.drivers.base_driver import BaseSettings, LoopbackBase

    with LoopbackBase(BaseSettings()) as driver, pytest.raises(CommandError, match="wmr protocol's driver has no"):
        driver.reset_fault()


def test_reply_round_trip_and_garbage() -> None:
    reply = FaultResetReply("ab12", False, "refused: a non-zero command stands")
    assert FaultResetReply.decode(reply.encode()) == reply
    with pytest.raises(WmrError):
        FaultResetReply.decode(b"\x00not json")


def test_the_operator_resets_an_injected_fault_over_zenoh(zenoh_router, capsys, tmp_path) -> None:
    """The driver's loop serves the request; a refusal and a done reset, as ``wmr-hil drive`` prints them."""
    host = Cia402Settings(consumer_time=2.0, drive_timeout=2.0)  # a loaded host's late beat is no trip here
    with rig(host, **FAST) as r, r.driver, Node("base", "resetbot", zenoh_router, handle_signals=False) as node:
        loop = threading.Thread(target=base_node.run, args=(node, r.driver, 60.0, None), daemon=True)
        loop.start()
        try:
            assert eventually(lambda: r.driver.odometry is not None, 10.0)
            with r._sim_lock:
                r.sim.left.inject_fault(0x2310)
            assert eventually(lambda: r.driver.fault is not None, 10.0)
            assert r.sim.left.state in (State402.FAULT_REACTION_ACTIVE, State402.FAULT)
            time.sleep(0.5)  # nothing resets by itself
            assert r.driver.fault is not None and eventually(lambda: r.sim.left.state is State402.FAULT)
            with open_session(zenoh_router) as operator:
                servo_on = threading.Event()
                servo = threading.Thread(target=_command_until, args=(r.driver, servo_on), daemon=True)
                servo_on.set()
                servo.start()  # a non-zero command stands: sent faster than the watchdog's cmd_timeout
                try:
                    refused = request_reset(operator, "resetbot", 10.0)
                finally:
                    servo_on.clear()
                    servo.join()
                assert not refused.done and "non-zero command" in refused.detail, refused
                assert r.driver.fault is not None and r.sim.left.state is State402.FAULT
            assert eventually(lambda: r.driver.timed_out, 5.0)  # the watchdog zeroed the command
            args = ["reset-fault", "--config", str(_config(tmp_path, "resetbot", zenoh_router)), "--timeout", "10"]
            assert drive_main(args) == 0
            assert (
                "resetbot: fault reset done: drives enabled again (was: drive 1 EMCY 0x2310" in capsys.readouterr().out
            )
            assert r.driver.fault is None
            assert all(d.state is State402.OPERATION_ENABLED for d in r.sim.drives)
        finally:
            node.stopping.set()
            loop.join(10)


def _command_until(driver, on: threading.Event) -> None:
    while on.is_set():
        driver.command(0.2, 0.0)
        time.sleep(0.02)


def _config(tmp_path, robot: str, zenoh: ZenohSettings):
    path = tmp_path / "operator.toml"
    path.write_text(dump_toml({"robot": {"name": robot}, "zenoh": {"mode": "client", "connect": list(zenoh.connect)}}))
    return path


def test_no_driver_listening_is_exit_1(zenoh_router, tmp_path) -> None:
    with pytest.raises(SystemExit) as exc:
        drive_main(["reset-fault", "--config", str(_config(tmp_path, "nobody", zenoh_router)), "--timeout", "0.5"])
    assert exc.value.code == 1


def test_a_drive_in_fault_at_start_up_holds_the_wheels_and_waits_for_the_reset() -> None:
    """A drive left in FAULT before the driver starts: the driver runs (its loop is what the operator's
    reset reaches), holds every wheel in quick stop whatever is commanded, and drives after the reset."""
    with rig(**FAST) as r:
        with r._sim_lock:
            r.sim.left.inject_fault(0x2310)
        assert eventually(lambda: r.sim.left.state is State402.FAULT, 5.0)
        with r.driver:
            assert r.driver.fault is not None and "FAULT at start-up" in r.driver.fault
            r.drive(0.3, 0.0, 0.3)  # every RPDO is a quick stop at velocity 0, whatever is commanded
            assert all(d.speed == 0.0 for d in r.sim.drives)
            assert all(d.state is not State402.OPERATION_ENABLED for d in r.sim.drives)
            r.drive(0.0, 0.0, 0.2)
            r.driver.reset_fault()
            assert r.driver.fault is None
            assert all(d.state is State402.OPERATION_ENABLED for d in r.sim.drives)
            r.drive(0.2, 0.0, 0.5)
            assert eventually(lambda: r.sim.left.speed != 0.0, 2.0)


def test_the_reset_enables_the_drives_at_zero_not_at_what_was_commanded_while_held() -> None:
    """Commands that come while the driver is tripped do not ramp its output (the wheels are held in
    quick stop): a zero command and a reset at once enable the drives at rest. Before, the output had
    ramped to 0.3 m/s meanwhile and the reset enabled both drives at +-2.46 rad/s (found in review)."""
    with rig(a_max=0.5, alpha_max=1.0) as r, r.driver:
        r.drive(0.0, 0.0, 0.3)
        with r._sim_lock:
            r.sim.left.inject_fault(0x2310)
        assert eventually(lambda: (r.driver.spin_once(max_wait=0.01) or True) and r.driver.fault is not None, 3.0)
        r.drive(0.3, 0.0, 0.8)  # the servo goes on commanding while the wheels are held
        assert (r.driver.output.v, r.driver.output.w) == (0.0, 0.0)
        with pytest.raises(CommandError, match="non-zero command stands"):
            r.driver.reset_fault()
        r.driver.command(0.0, 0.0)
        r.driver.reset_fault()
        assert r.driver.fault is None
        r.drive(0.0, 0.0, 0.1)
        assert all(d.state is State402.OPERATION_ENABLED for d in r.sim.drives)
        assert all(abs(d.speed) < 1e-9 for d in r.sim.drives)
