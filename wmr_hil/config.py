"""Typed, validated configuration from TOML, with one order of precedence.

    dataclass defaults  <  the TOML file's section  <  command-line overrides

Each part of the stack declares its settings as a frozen dataclass of plain fields (float, int, str,
bool, tuple[...]) next to the code that uses it; ``section`` builds one from a TOML table, naming the
file, table and key in any error. One file configures every process of a robot (``deploy/wmr-hil.toml``)
and the same file format, plus [target]/[start]/[sim], is a scenario for ``wmr-hil sim`` and ``demo``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from wmr_hil.errors import ConfigError

T = TypeVar("T")


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; ConfigError (with the path) when unreadable or invalid."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as err:
        raise ConfigError(f"cannot read config {path}: {err.strerror}") from err
    except UnicodeDecodeError as err:  # tomllib reads UTF-8 only; a binary file fails here, not in the parser
        raise ConfigError(f"config {path} is not a text (UTF-8) file: byte {err.start} is not UTF-8") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"config {path} is not valid TOML: {err}") from err
    if isinstance(data.get("target"), dict) and "board" in data["target"]:
        from wmr_hil.vision.board import expand_target_board  # cv2: only a config placing a board needs it

        data = expand_target_board(data, Path(path).parent)
    return data


def _coerce(where: str, value: Any, kind: Any) -> Any:
    origin = typing.get_origin(kind)
    if origin is tuple:
        args = typing.get_args(kind)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{where}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where} must have {len(args)} items, got {len(value)}")
        return tuple(_coerce(f"{where}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(kind) if a is not type(None)]
        if value is None and len(options) < len(typing.get_args(kind)):
            return None
        errors = []
        for option in options:
            try:
                return _coerce(where, value, option)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError("; ".join(errors))
    if kind is float:
        if isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, float) or not math.isfinite(value):
            raise ConfigError(f"{where} must be a finite number, got {value!r}")
        return value
    if kind is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if kind is bool or kind is str:
        if not isinstance(value, kind):
            raise ConfigError(f"{where} must be {kind.__name__}, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported setting type {kind!r}")


def section(cls: type[T], data: Mapping[str, Any], name: str, overrides: Mapping[str, Any] | None = None) -> T:
    """Build settings ``cls`` (a dataclass) from table ``data[name]`` and non-None ``overrides``.

    Unknown keys and mistyped values raise ConfigError naming ``[name] key``. The dataclass's own
    ``__post_init__`` then checks ranges.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    raw = data.get(name, {})
    if not isinstance(raw, Mapping):
        raise ConfigError(f"[{name}] must be a table")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"[{name}] has unknown keys {unknown}; known: {sorted(known)}")
    values = {k: _coerce(f"[{name}] {k}", v, hints[k]) for k, v in raw.items()}
    for k, v in (overrides or {}).items():
        if v is not None:
            if k not in known:
                raise ConfigError(f"override {k!r} is not a setting of [{name}]")
            values[k] = _coerce(f"--{k.replace('_', '-')}", v, hints[k])
    try:
        return cls(**values)
    except (TypeError, ValueError) as err:
        if isinstance(err, ConfigError):
            raise
        raise ConfigError(f"[{name}]: {err}") from err


@dataclasses.dataclass(frozen=True)
class RobotSettings:
    """[robot]: the robot's name, the first chunk of every key expression after ``wmr/``."""

    name: str = "wmr1"


def intrinsics_from_config(data: Mapping[str, Any]) -> Any:
    """[camera] -> Intrinsics (fx fy cx cy width height skew dist), with the scenario's defaults."""
    from wmr_hil.geometry.camera import Intrinsics

    @dataclasses.dataclass(frozen=True)
    class _CameraTable:
        fx: float = 600.0
        fy: float = 600.0
        cx: float = 320.0
        cy: float = 240.0
        width: int = 640
        height: int = 480
        skew: float = 0.0
        dist: tuple[float, ...] = ()

    t = section(_CameraTable, data, "camera")
    return Intrinsics(t.fx, t.fy, t.cx, t.cy, t.width, t.height, t.skew, t.dist)


def mount_from_config(data: Mapping[str, Any]) -> Any:
    """[mount] -> geometry.mount.Mount: the camera's optical centre (forward, left, up in m) and its
    yaw, pitch, roll (deg in the file, radians in the Mount); all 0 by default (the paper's camera)."""
    from wmr_hil.geometry.mount import MountSettings

    return section(MountSettings, data, "mount").mount


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"cannot write non-finite {value!r} to TOML")
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ConfigError(f"cannot write {type(value).__name__} to TOML")


def dump_toml(data: Mapping[str, Mapping[str, Any]]) -> str:
    """TOML text for a document of tables (what the processes' configs are); a table within a table
    (a backend's [grabber.sim]) is written after its keys as [outer.inner]."""
    lines: list[str] = []
    for name, table in data.items():
        lines.append(f"[{name}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in table.items() if not isinstance(value, Mapping)]
        lines.append("")
        inner = {f"{name}.{key}": value for key, value in table.items() if isinstance(value, Mapping)}
        if inner:
            lines.append(dump_toml(inner))
    return "\n".join(lines)
