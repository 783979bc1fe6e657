"""Open a python-can bus from a one-string spec, so that real or simulated is a config value.

    socketcan:can0              SocketCAN (Linux); the bitrate is the link's (ip link set can0 type can bitrate ...)
    slcan:/dev/ttyUSB0@500000   serial-line CAN adapter (pyserial); @ the CAN bitrate in bit/s (default 500000)
    virtual:NAME                python-can's in-process virtual bus (tests)
    zenoh:NAME                  CAN frames over Zenoh between processes (wmr_hil.drivers.zenoh_can), channel NAME

A missing device raises DeviceError naming it; a malformed spec raises ConfigError.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import can

from wmr_hil.errors import ConfigError, DeviceError

INTERFACES = ("socketcan", "slcan", "virtual", "zenoh")
DEFAULT_SLCAN_BITRATE = 500_000


def parse_bus_spec(spec: str) -> tuple[str, str, dict[str, Any]]:
    """(interface, channel, extra kwargs) of ``spec``; ConfigError if malformed."""
    interface, sep, channel = spec.partition(":")
    if not sep or not channel or interface not in INTERFACES:
        raise ConfigError(f"CAN bus {spec!r} must be one of {[i + ':...' for i in INTERFACES]}")
    if interface == "slcan":
        port, at, rate = channel.rpartition("@")
        if at:
            try:
                bitrate = int(rate)
            except ValueError:
                raise ConfigError(f"CAN bus {spec!r}: bitrate {rate!r} is not an integer") from None
            return interface, port, {"bitrate": bitrate}
        return interface, channel, {"bitrate": DEFAULT_SLCAN_BITRATE}
    return interface, channel, {}


def socketcan_missing(channel: str) -> str | None:
    """Why SocketCAN interface ``channel`` cannot be used here, or None if it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as err:
        return f"the kernel has no SocketCAN ({err})"
    if not Path(f"/sys/class/net/{channel}").exists():
        return f"no network interface {channel} (ip link add dev {channel} type vcan; ip link set {channel} up)"
    if Path(f"/sys/class/net/{channel}/operstate").read_text().strip() == "down":
        return f"{channel} is down (ip link set {channel} up)"
    return None


def open_bus(spec: str, **kwargs: Any) -> can.BusABC:
    """Open the bus ``spec``. Extra ``kwargs`` go to the interface (``robot=``, ``session=`` for zenoh).

    Config files and environment variables of python-can are ignored: the spec is the whole truth.
    """
    interface, channel, extra = parse_bus_spec(spec)
    if interface == "socketcan":
        reason = socketcan_missing(channel)
        if reason:
            raise DeviceError(f"CAN bus {spec}: {reason}")
    if interface == "slcan" and "://" not in channel and not Path(channel).exists():
        raise DeviceError(f"CAN bus {spec}: no serial device {channel}")
    try:
        if interface == "zenoh":
            from wmr_hil.drivers.zenoh_can import ZenohCanBus  # lazy: only this backend needs zenoh

            return ZenohCanBus(channel, **extra, **kwargs)
        return can.Bus(channel=channel, interface=interface, ignore_config=True, **extra, **kwargs)
    except (can.CanError, OSError) as err:
        if isinstance(err, DeviceError):
            raise
        raise DeviceError(f"cannot open CAN bus {spec}: {err}") from err
