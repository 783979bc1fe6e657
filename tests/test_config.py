"""Typed config sections: precedence, unknown keys, types."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from wmr_hil.config import intrinsics_from_config, load_toml, section
from wmr_hil.control.settings import servo_config_from_table
from wmr_hil.errors import ConfigError


@dataclass(frozen=True)
class Demo:
    rate: float = 50.0
    name: str = "a"
    endpoints: tuple[str, ...] = ("x",)
    limit: float | None = None


def test_precedence_defaults_file_overrides() -> None:
    assert section(Demo, {}, "demo") == Demo()
    assert section(Demo, {"demo": {"rate": 10}}, "demo").rate == 10.0
    got = section(Demo, {"demo": {"rate": 10, "name": "b"}}, "demo", {"rate": 20.0, "name": None})
    assert (got.rate, got.name) == (20.0, "b")


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"rat": 1.0}, r"unknown keys \['rat'\]"),
        ({"rate": "fast"}, r"\[demo\] rate must be a finite number"),
        ({"rate": float("nan")}, "finite"),
        ({"endpoints": "x"}, "must be a list"),
        ({"name": 3}, "must be str"),
    ],
)
def test_bad_values_name_the_key(table: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        section(Demo, {"demo": table}, "demo")


def test_optional_field_takes_none_or_number() -> None:
    assert section(Demo, {"demo": {"limit": 2}}, "demo").limit == 2.0


def test_load_toml_errors(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\nname=1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(bad)


def test_intrinsics_and_controller_tables() -> None:
    k = intrinsics_from_config({"camera": {"fx": 500, "width": 260, "height": 260, "cx": 130, "cy": 130}})
    assert (k.fx, k.fy, k.width) == (500.0, 600.0, 260)
    cfg = servo_config_from_table({"law": "fang2002", "k_v": 2, "v_max": 0.4, "n_star_prior": []})
    assert cfg.law_params == {"k_v": 2.0} and cfg.v_max == 0.4 and cfg.normal.prior is None
    with pytest.raises(ConfigError, match="unknown"):
        servo_config_from_table({"law": "nope"})
    with pytest.raises(ConfigError, match="n_star_prior"):
        servo_config_from_table({"n_star_prior": [0, 0, 0]})
