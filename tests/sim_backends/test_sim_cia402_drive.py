"""``wmr-hil sim-drive``: the simulated drives alone on a bus, a host driver enables them there."""

from __future__ import annotations

import itertools
import logging
import threading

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


def test_zenoh_is_refused_with_exit_2(caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--can", "zenoh:can0"])
    assert exc.value.code == 2
    assert "use wmr-hil sim-base --protocol cia402" in caplog.text
