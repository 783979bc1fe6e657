"""PM QoS: [host] cpu_dma_latency_us checked, the request written as the kernel reads it, held for the
block only, and a request that cannot be made leaves the process running."""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

import pytest

from wmr_hil.config import section
from wmr_hil.errors import ConfigError
from wmr_hil.pm_qos import DEVICE, MAX_US, CpuLatencyRequest, HostSettings


def test_host_settings_default_to_no_request_and_check_the_range() -> None:
    assert section(HostSettings, {}, "host").cpu_dma_latency_us == -1
    assert section(HostSettings, {"host": {"cpu_dma_latency_us": 0}}, "host").cpu_dma_latency_us == 0
    for bad in (-2, MAX_US + 1):
        with pytest.raises(ConfigError, match="cpu_dma_latency_us"):
            section(HostSettings, {"host": {"cpu_dma_latency_us": bad}}, "host")
    with pytest.raises(ConfigError):
        section(HostSettings, {"host": {"cpu_dma_latency_us": 0.5}}, "host")
    with pytest.raises(ConfigError):
        section(HostSettings, {"host": {"cpu_dma_latncy_us": 0}}, "host")


def test_the_request_is_a_binary_s32_held_for_the_block(tmp_path: Path) -> None:
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    request = CpuLatencyRequest(25, device=str(device))
    with request:
        assert request.held
        assert device.read_bytes() == struct.pack("=i", 25)
        fd = request._fd
    assert not request.held
    with pytest.raises(OSError):
        os.fstat(fd)  # closed: the kernel drops the request with the file
    request.close()  # twice is fine


def test_no_request_opens_nothing(tmp_path: Path) -> None:
    with CpuLatencyRequest(-1, device=str(tmp_path / "absent")) as request:
        assert not request.held


def test_a_request_that_cannot_be_made_is_logged_and_the_process_goes_on(tmp_path: Path, caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="wmr_hil.pm_qos"), CpuLatencyRequest(0, str(tmp_path / "no")) as r:
        assert not r.held
    assert "running without" in caplog.text


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason=f"{DEVICE} is not writable here (not root)")
def test_the_kernel_applies_the_request_while_it_is_held() -> None:
    """Reading the device gives the bound in force: at most ours while we hold it."""

    def in_force() -> int:
        with open(DEVICE, "rb") as dev:
            return struct.unpack("=i", dev.read(4))[0]

    with CpuLatencyRequest(7) as request:
        assert request.held
        assert in_force() <= 7
