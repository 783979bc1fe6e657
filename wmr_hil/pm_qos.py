"""Keep the CPUs out of deep idle states while a frame loop runs: a PM QoS request on /dev/cpu_dma_latency.

Between two frames at 955 frames/s a CPU idles for about half a millisecond; an idle CPU that halts (a
deep C-state on a robot's computer, or a VM's vCPU handing its core back to the host) takes tens to
hundreds of microseconds to come back, and the frame that wakes it pays for that. Writing a latency
bound in microseconds to /dev/cpu_dma_latency asks the kernel to use only idle states that wake
faster than that (0: poll, never halt), as cyclictest and tuned's latency-performance profile do.
Measured on this project's 2-core VM: `wmr-hil robot` frame -> CAN 360 -> 310 and 375 -> 318 us p50
with the bound at 0 (README, Speed). The price is power: idle CPUs spin.

The kernel keeps the request while the file stays open and drops it when it is closed, so it lasts
exactly as long as the process that holds it, a crash included (see the kernel's
Documentation/power/pm_qos_interface.rst). ``[host] cpu_dma_latency_us`` (default -1: leave the host
as it is) makes the camera process, or ``wmr-hil robot``, hold it: the bound is one for the whole
host, so the process that starts every frame is enough (the kernel applies the smallest request of
all). A request that cannot be made (no such device, no permission) is logged and the process runs
without it: it is a tuning, not a condition of driving.
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from wmr_hil.errors import ConfigError

log = logging.getLogger(__name__)

DEVICE = "/dev/cpu_dma_latency"
#: The largest bound the kernel accepts (a signed 32-bit value, in microseconds).
MAX_US = 2**31 - 1


@dataclass(frozen=True)
class HostSettings:
    """[host]: settings of the computer the processes run on."""

    cpu_dma_latency_us: int = -1  # the CPUs' wake-up latency bound while a frame loop runs; -1: no request

    def __post_init__(self) -> None:
        value = self.cpu_dma_latency_us
        if type(value) is not int or not -1 <= value <= MAX_US:
            raise ConfigError(f"[host] cpu_dma_latency_us must be -1 (none) or 0..{MAX_US} us, got {value!r}")


class CpuLatencyRequest:
    """``with CpuLatencyRequest(max_us):`` holds the bound for the block (nothing for ``max_us`` < 0)."""

    def __init__(self, max_us: int, device: str = DEVICE) -> None:
        HostSettings(max_us)  # the same range check as the config's
        self.max_us = max_us
        self.device = device
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> Self:
        if self.max_us < 0 or self._fd is not None:
            return self
        try:
            fd = os.open(self.device, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as err:
            log.warning("cannot hold the CPUs' wake-up latency at %d us (%s): running without", self.max_us, err)
            return self
        try:
            os.write(fd, struct.pack("=i", self.max_us))  # the kernel takes a binary s32 (or hex text)
        except OSError as err:
            os.close(fd)
            log.warning("%s refused %d us (%s): running without", self.device, self.max_us, err)
            return self
        self._fd = fd
        log.info("holding the CPUs' wake-up latency at <= %d us (%s) while running", self.max_us, self.device)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Drop the request (closing the file is what drops it); safe to call twice."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
