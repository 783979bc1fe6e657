"""Bus specs: parsing, and the virtual bus opened from a spec."""

from __future__ import annotations

import pytest
from wmr_hil.drivers.can_bus import open_bus, parse_bus_spec

from wmr_hil.errors import ConfigError


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("socketcan:vcan0", ("socketcan", "vcan0", {})),
        ("slcan:/dev/ttyUSB0@250000", ("slcan", "/dev/ttyUSB0", {"bitrate": 250000})),
        ("slcan:/dev/ttyACM0", ("slcan", "/dev/ttyACM0", {"bitrate": 500000})),
        ("virtual:bench", ("virtual", "bench", {})),
        ("zenoh:can0", ("zenoh", "can0", {})),
    ],
)
def test_parse(spec: str, expected: tuple) -> None:
    assert parse_bus_spec(spec) == expected


@pytest.mark.parametrize("spec", ["can0", "pcan:PCAN_USBBUS1", "socketcan:", "slcan:/dev/ttyUSB0@fast"])
def test_bad_specs(spec: str) -> None:
    with pytest.raises(ConfigError):
        parse_bus_spec(spec)


def test_virtual_from_spec() -> None:
    with open_bus("virtual:spec-test") as a, open_bus("virtual:spec-test") as b:
        import can

        a.send(can.Message(arbitration_id=0x1, data=b"\x02", is_extended_id=False))
        got = b.recv(timeout=1)
        assert got is not None and bytes(got.data) == b"\x02"
