"""The law registry: each law's [controller] keys are its settings' fields, every one settable from a
scenario (and every one docs/regulator.md documents), and a value out of its bounds refused, naming it."""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from pathlib import Path

import pytest

from wmr_hil.closed_loop.scenario import default_scenario_dict, scenario_from_dict
from wmr_hil.control.fang2002 import Fang2002Gains
from wmr_hil.control.laws import LAWS, law_names, law_parameters, make_law
from wmr_hil.control.polar_fov import FieldOfViewMargin, PolarFovGains
from wmr_hil.control.polar_state_filter import TwistFilterSettings
from wmr_hil.control.settings import controller_keys
from wmr_hil.errors import ConfigError

REGULATOR_MD = Path(__file__).resolve().parents[2] / "docs" / "regulator.md"


def _scenario(law: str, **controller: object):
    data = default_scenario_dict()
    data["controller"] = {"law": law, **controller}
    return scenario_from_dict(data)


def _other_valid_value(cls: type, name: str) -> float | int:
    """A value of field ``name`` other than its default that its bounds accept."""
    default = next(f.default for f in dataclasses.fields(cls) if f.name == name)
    if typing.get_type_hints(cls)[name] is int:
        return default + 7
    if name == "fov_y_min":
        return -0.3
    if name == "fov_y_max":
        return 0.3
    if name == "z_resume":
        return 0.02
    return default * 0.8 if default > 0 else 0.01


def _settings_of(law: object) -> list[object]:
    """The settings instances a built law holds (its gains, and polar_fov's filter settings)."""
    out = [law.gains]  # type: ignore[attr-defined]
    if hasattr(law, "filter"):
        out.append(law.filter.settings)  # type: ignore[attr-defined]
    return out


def test_keys_are_the_settings_fields() -> None:
    assert law_parameters("fang2002") == ("k_v", "k_w1", "k_w2")
    fields = [f.name for c in (PolarFovGains, TwistFilterSettings, FieldOfViewMargin) for f in dataclasses.fields(c)]
    assert law_parameters("polar_fov") == tuple(fields)
    for name in ("survey_z", "survey_std", "survey_max", "survey_views", "leg_gain"):  # once refused as unknown
        assert name in law_parameters("polar_fov")


@pytest.mark.parametrize("law", law_names())
def test_every_key_is_settable_from_a_scenario(law: str) -> None:
    entry = LAWS[law]
    for cls in entry.settings:
        for f in dataclasses.fields(cls):
            value = _other_valid_value(cls, f.name)
            sc = _scenario(law, **{f.name: value})
            built = make_law(sc.servo.law, sc.servo.law_params)
            got = [getattr(s, f.name) for s in _settings_of(built) if isinstance(s, cls)]
            assert got == [value], f.name
    for cls in entry.extra:  # read while completing the law's parameters, not by the law
        for f in dataclasses.fields(cls):
            sc = _scenario(law, **{f.name: _other_valid_value(cls, f.name)})
            assert sc.servo.law_params[f.name] == _other_valid_value(cls, f.name)


def _documented_polar_fov_keys() -> dict[str, str]:
    """key -> default of docs/regulator.md's settings table."""
    text = REGULATOR_MD.read_text()
    table = text[text.index("## Settings: every `[controller]` key of `polar_fov`") :]
    table = table[: table.index("\n\n", table.index("| key |"))]
    return dict(re.findall(r"^\| `(\w+)` \| ([^|]+?) \|", table, flags=re.MULTILINE))


def test_docs_list_every_polar_fov_key_with_its_default_and_each_is_settable() -> None:
    documented = _documented_polar_fov_keys()
    assert sorted(documented) == sorted(law_parameters("polar_fov"))
    classes = (PolarFovGains, TwistFilterSettings, FieldOfViewMargin)
    defaults = {f.name: (c, f.default) for c in classes for f in dataclasses.fields(c)}
    for key, default in documented.items():
        cls, value = defaults[key]
        assert float(default) == value, key
        sc = _scenario("polar_fov", **{key: _other_valid_value(cls, key)})
        assert sc.servo.law_params[key] == _other_valid_value(cls, key)
    # fang2002's keys and the law-independent ones are named in the text beside the table.
    text = REGULATOR_MD.read_text()
    for key in (*law_parameters("fang2002"), *controller_keys("fang2002")):
        assert f"`{key}`" in text, key


def test_unknown_key_names_the_table_and_the_laws_keys() -> None:
    with pytest.raises(ConfigError) as err:
        _scenario("polar_fov", survey_zz=0.1)
    message = str(err.value)
    assert message.startswith("[controller] has unknown keys ['survey_zz']")
    for key in (*law_parameters("polar_fov"), "v_max", "stop_hold", "n_star_prior", "law"):
        assert f"'{key}'" in message
    with pytest.raises(ConfigError) as err:
        _scenario("fang2002", k_vv=1.0)
    assert "law 'fang2002''s ['k_v', 'k_w1', 'k_w2']" in str(err.value)
    assert "survey_z" not in str(err.value)  # another law's keys are not offered


def test_another_laws_key_is_accepted_and_not_used(caplog: pytest.LogCaptureFixture) -> None:
    sc = _scenario("fang2002", k_u=1.0)
    assert sc.servo.law_params == {}
    assert "belong to other laws" in caplog.text


@pytest.mark.parametrize(
    "law, key, value, message",
    [
        ("fang2002", "k_v", -1.0, r"\[controller\] k_v must be a positive finite gain, got -1.0"),
        ("fang2002", "k_w2", 0.0, r"\[controller\] k_w2 must be a positive"),
        ("polar_fov", "k_u", -2.0, r"\[controller\] k_u must be a positive"),
        ("polar_fov", "survey_views", 2, r"\[controller\] survey_views must be at least 3"),
        ("polar_fov", "survey_views", 30.5, r"\[controller\] survey_views must be an integer"),
        ("polar_fov", "survey_max", -1.0, r"\[controller\] survey_max must be >= 0"),
        ("polar_fov", "theta_noise", 0.0, r"\[controller\] theta_noise must be a positive"),
        ("polar_fov", "actuator_lag", -0.1, r"\[controller\] actuator_lag must be >= 0"),
        ("polar_fov", "fov_margin", -1.0, r"\[controller\] fov_margin must be >= 0"),
        ("polar_fov", "a_limit", math.inf, r"\[controller\] a_limit must be a finite number"),
        ("polar_fov", "z_resume", 0.001, r"z_resume must exceed z_align"),
        ("fang2002", "stop_hold", -1.0, r"\[controller\] stop_hold must be >= 0"),
        ("fang2002", "v_max", 0.0, r"\[controller\] v_max must be > 0"),
    ],
)
def test_values_out_of_bounds_are_config_errors(law: str, key: str, value: float, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _scenario(law, **{key: value})


def test_make_law_refuses_unknown_parameters_and_names() -> None:
    with pytest.raises(ConfigError, match=r"law 'fang2002' has no parameters \['k_u'\]"):
        make_law("fang2002", {"k_u": 1.0})
    with pytest.raises(ConfigError, match="unknown control law 'pid'"):
        make_law("pid")
    # Built from the completed parameters, inf is a limit left out (an ideal actuator).
    law = make_law("polar_fov", {"a_limit": math.inf})
    assert law.gains.a_limit == math.inf  # type: ignore[attr-defined]
    assert make_law("fang2002", {"k_v": 2}).gains == Fang2002Gains(k_v=2.0)  # type: ignore[attr-defined]
