"""One source of defaults: deploy/wmr-hil.toml, the commented config, says what the built-ins are.

The file's promise (its header): a key left out takes the default shown in its comment. So, table by
table: a commented-out key (``# key = value``) shows the built-in default; a key set to another value
says ``built-in: VALUE`` in its comment; any other key set is set to its built-in default. Each is
compared with the default of the settings dataclass whose fields are that table's keys.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from wmr_hil.drivers.agilex import AgilexSettings
from wmr_hil.drivers.base_driver import BaseSettings
from wmr_hil.drivers.camera import GrabberSettings
from wmr_hil.drivers.opencv_camera import OpenCvSettings
from wmr_hil.sim_backends.replay import ReplaySettings
from wmr_hil.sim_backends.sim_base import SimBaseSettings
from wmr_hil.sim_backends.sim_camera import SimSettings

from wmr_hil.cli import VERBS
from wmr_hil.config import RobotSettings, intrinsics_from_config
from wmr_hil.nodes.process import DefaultsFormatter
from wmr_hil.nodes.servo import ServoSettings
from wmr_hil.pm_qos import HostSettings
from wmr_hil.transport import ZenohSettings

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "wmr-hil.toml"

#: table -> the dataclass whose fields are its keys
TABLES: dict[str, type] = {
    "robot": RobotSettings,
    "host": HostSettings,
    "zenoh": ZenohSettings,
    "grabber": GrabberSettings,
    "grabber.opencv": OpenCvSettings,
    "grabber.sim": SimSettings,
    "grabber.replay": ReplaySettings,
    "servo": ServoSettings,
    "base": BaseSettings,
    "base.agilex": AgilexSettings,
    "sim_base": SimBaseSettings,
}
#: tables every one of whose keys the file must show
COMPLETE = ("camera", "grabber", "grabber.opencv", "grabber.sim", "grabber.replay")

_HEADER = re.compile(r"^(?:# )?\[([a-z_.]+)\]\s*$")
_KEY = re.compile(r"^(#\s*)?([a-z_0-9]+)\s*=\s*(.*)$")
_BUILT_IN = re.compile(r"built-in:\s*(\"[^\"]*\"|\[[^\]]*\]|[^\s;,)]+)")


def _value(text: str) -> Any:
    return tomllib.loads(f"v = {text}")["v"]


def shown_defaults(path: Path = DEPLOY) -> dict[str, dict[str, Any]]:
    """table -> key -> the default the commented file shows for it."""
    shown: dict[str, dict[str, Any]] = {}
    table = ""
    last = ""  # the key set on the line before: an indented comment line goes on with its comment
    for line in path.read_text(encoding="utf-8").splitlines():
        header = _HEADER.match(line.strip())
        if header:
            table, last = header.group(1), ""
            continue
        if last and line.startswith(" ") and line.strip().startswith("#"):
            note = _BUILT_IN.search(line)
            if note:
                shown[table][last] = _value(note.group(1))
            continue
        last = ""
        key = _KEY.match(line.strip())
        if not key or not table:
            continue
        commented, name, rest = key.groups()
        try:
            doc = tomllib.loads(f"{name} = {rest}")  # the value and its trailing comment
        except tomllib.TOMLDecodeError:
            continue  # prose that happens to contain " = "
        value = doc[name]
        note = _BUILT_IN.search(rest.split("#", 1)[1]) if not commented and "#" in rest else None
        shown.setdefault(table, {})[name] = _value(note.group(1)) if note else value
        last = name if not commented else ""
    return shown


def built_in(table: str) -> dict[str, Any]:
    if table == "camera":
        k = intrinsics_from_config({})
        return {f.name: getattr(k, f.name) for f in dataclasses.fields(k)}
    cls = TABLES[table]
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return float(a) == float(b)
    return a == b


SHOWN = shown_defaults()


@pytest.mark.parametrize("table", sorted(set(SHOWN) & (set(TABLES) | {"camera"})))
def test_the_commented_config_shows_the_built_in_defaults(table: str) -> None:
    defaults = built_in(table)
    unknown = sorted(set(SHOWN[table]) - set(defaults))
    assert not unknown, f"[{table}] shows keys the settings do not have: {unknown}"
    wrong = {k: (v, defaults[k]) for k, v in SHOWN[table].items() if not _same(v, defaults[k])}
    assert not wrong, f"[{table}] shows (file, built-in): {wrong}"


@pytest.mark.parametrize("table", COMPLETE)
def test_the_camera_tables_show_every_key(table: str) -> None:
    missing = sorted(set(built_in(table)) - set(SHOWN.get(table, {})))
    assert not missing, f"[{table}] does not show {missing}"


def test_the_parser_reads_what_it_should() -> None:
    assert SHOWN["grabber"]["backend"] == "sim"  # set to "opencv", built-in noted
    assert SHOWN["grabber.sim"]["dot_radius"] == 0.03  # commented out
    assert SHOWN["camera"]["fx"] == 600.0


class _ParsedError(Exception):
    pass


#: verbs whose parser is not yet on the shared formatter (their files belong to other work in progress)
NOT_YET: set[str] = set()


@pytest.mark.parametrize("verb", sorted(set(VERBS) - NOT_YET))
def test_every_verbs_help_shows_its_defaults(verb: str, monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[argparse.ArgumentParser] = []

    def parse_args(self: argparse.ArgumentParser, *args: Any, **kwargs: Any) -> None:
        seen.append(self)
        raise _ParsedError

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_args)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", parse_args)
    module = importlib.import_module(VERBS[verb][0])
    with pytest.raises(_ParsedError):
        module.main([])
    parser = seen[0]
    assert parser.formatter_class is DefaultsFormatter
    formatter = parser._get_formatter()
    for action in parser._actions:
        if action.option_strings and action.default not in (None, False, argparse.SUPPRESS):
            assert "(default: " in formatter._get_help_string(action), f"{verb}: {action.option_strings[0]}"
    assert "(default:" in parser.format_help() or not any(a.default for a in parser._actions[1:])
