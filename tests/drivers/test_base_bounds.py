"""[base] settings that could disable safety are refused at start (exit 2) unless explicitly overridden."""

from __future__ import annotations

import logging
import math

import pytest
from wmr_hil.drivers.base_driver import SAFETY_BOUNDS, BaseSettings

from wmr_hil.nodes.base import main


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("cmd_timeout", 1e9),  # issue 17: the wheels held 0.32 m/s after a servo SIGKILL
        ("cmd_timeout", 1.001),
        ("rate_hz", 1e-9),
        ("rate_hz", 9.99),
        ("v_max", 1e9),
        ("w_max", 1e300),
        ("w_max", 50.001),
    ],
)
def test_beyond_the_safety_bounds_is_refused_without_the_override(key: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"\\[base\\] {key} = .* is outside .*unsafe_override"):
        BaseSettings(**{key: value})


@pytest.mark.parametrize("key", ["v_max", "w_max", "wheel_speed_max", "a_max", "alpha_max", "cmd_timeout", "rate_hz"])
@pytest.mark.parametrize("value", [math.inf, math.nan, 0.0, -1.0])
def test_limits_must_be_finite_and_positive_even_with_the_override(key: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"{key} must be finite and > 0"):
        BaseSettings(**{key: value, "unsafe_override": True})


def test_the_bounds_themselves_are_accepted_and_the_defaults_are_within() -> None:
    BaseSettings(cmd_timeout=1.0, rate_hz=10.0, v_max=20.0, w_max=50.0)
    defaults = BaseSettings()
    assert all(lo <= getattr(defaults, k) <= hi for k, (lo, hi) in SAFETY_BOUNDS.items())


def test_the_override_is_explicit_and_logged(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="wmr_hil.drivers.base_driver"):
        settings = BaseSettings(cmd_timeout=2.0, rate_hz=5.0, unsafe_override=True)
    assert settings.cmd_timeout == 2.0
    assert [r.getMessage() for r in caplog.records] == [
        "[base] unsafe_override: [base] cmd_timeout = 2 is outside [0, 1]",
        "[base] unsafe_override: [base] rate_hz = 5 is outside [10, inf]",
    ]


@pytest.mark.parametrize(
    "table", ["cmd_timeout = 1e9", "rate_hz = 1e-9", "w_max = 1e300", "v_max = 1e9", "cmd_timeout = nan"]
)
def test_the_base_process_exits_2_naming_the_key(tmp_path, caplog, table: str) -> None:
    config = tmp_path / "base.toml"
    config.write_text(f'[base]\ncan = "virtual:bounds"\n{table}\n')
    with caplog.at_level(logging.ERROR, logger="wmr_hil.base"), pytest.raises(SystemExit) as exit_:
        main(["--config", str(config)])
    assert exit_.value.code == 2
    assert table.split(" =")[0] in caplog.text and "Traceback" not in caplog.text


def test_a_command_line_override_is_bounded_too(caplog) -> None:
    with caplog.at_level(logging.ERROR, logger="wmr_hil.base"), pytest.raises(SystemExit) as exit_:
        main(["--can", "virtual:bounds", "--cmd-timeout", "5"])
    assert exit_.value.code == 2 and "cmd_timeout" in caplog.text
