"""``wmr-hil sim-drive``: the simulated drives alone on a bus, a host driver enables them there; signals
fault one drive and silence the other (on zenoh: it runs too: tests/nodes/test_can_bench.py)."""

from __future__ import annotations

import itertools
import logging
import os
import signal
import threading
import time

import can
import pytest
from wmr_hil.drivers.base_driver import BaseSettings
from wmr_hil.drivers.cia402 import Cia402Base, Cia402Settings, State402

from wmr_hil.nodes.sim_drive import main

_channels = itertools.count()


def test_a_host_enables_the_drives_of_sim_drive(caplog: pytest.LogCaptureFixture) -> None:
    channel = f"simdrive-{next(_channels)}"
    settings = BaseSettings(protocol="cia402", kinematics="differential", can=f"virtual:{channel}")
    seen: dict[int, State402 | None] = {}
    errors: list[Exception] = []

    def host() -> None:
        try:
            driver = Cia402Base(can.Bus(interface="virtual", channel=channel), settings, Cia402Settings())
            with driver:
                for _ in range(20):
                    driver.spin_once(max_wait=0.02)
                seen.update(driver.drive_states())
        except Exception as err:  # handed to the test's thread
            errors.append(err)

    thread = threading.Thread(target=host)
    thread.start()
    caplog.set_level(logging.INFO, logger="wmr_hil.sim_drive")
    assert main(["--can", f"virtual:{channel}", "--duration", "3"]) == 0  # in the main thread: its signals
    thread.join()
    assert not errors, errors
    assert seen == {1: State402.OPERATION_ENABLED, 2: State402.OPERATION_ENABLED}
    assert "'operation enabled', 'operation enabled'" in caplog.text


def test_signals_fault_one_drive_and_silence_the_other(caplog: pytest.LogCaptureFixture) -> None:
    """SIGUSR1: the left drive faults (EMCY 0x2310); SIGUSR2: the right one falls off the bus. The host
    sees the EMCY and trips; the silent drive answers nothing from then on."""
    channel = f"simdrive-{next(_channels)}"
    settings = BaseSettings(protocol="cia402", kinematics="differential", can=f"virtual:{channel}")
    seen: dict[str, object] = {}
    errors: list[Exception] = []

    def host() -> None:
        try:
            driver = Cia402Base(can.Bus(interface="virtual", channel=channel), settings, Cia402Settings())
            with driver:
                os.kill(os.getpid(), signal.SIGUSR1)  # handled in the main thread, between two steps
                deadline = time.monotonic() + 10.0  # a liveness bound
                while driver.fault is None and time.monotonic() < deadline:
                    driver.spin_once(max_wait=0.02)
                seen["fault"] = driver.fault
                seen["emcy"] = [(node, e.code) for node, e in driver.emcy_log]
                os.kill(os.getpid(), signal.SIGUSR2)
                for _ in range(20):
                    driver.spin_once(max_wait=0.02)
        except Exception as err:  # handed to the test's thread
            errors.append(err)

    thread = threading.Thread(target=host)
    thread.start()
    caplog.set_level(logging.INFO, logger="wmr_hil.sim_drive")
    assert main(["--can", f"virtual:{channel}", "--duration", "4"]) == 0
    thread.join()
    assert not errors, errors
    assert "EMCY 0x2310" in str(seen["fault"]) and seen["emcy"] == [(1, 0x2310)]
    assert "SIGUSR1: drive 1 faults" in caplog.text and "SIGUSR2: drive 2 falls off the bus" in caplog.text
    assert "'fault', 'switch on disabled'" in caplog.text  # the left in FAULT, the right quick-stopped


def test_a_bad_bus_spec_is_refused_with_exit_2(caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--can", "nonsense"])
    assert exc.value.code == 2
