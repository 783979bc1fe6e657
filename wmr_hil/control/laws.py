"""The control laws by name (``controller.law`` in a scenario or config): each law's class and the
settings dataclasses whose fields are its [controller] keys.

The interface the laws implement is ``wmr_hil.control.law`` (``ServoMeasurement``, ``ControlLaw``).
A law's keys are never listed by hand: they are the fields of its settings (``law_parameters``), so a
field added to ``PolarFovGains`` is a scenario key at once, and the dataclasses' own ``__post_init__``
bounds are what refuses a bad value.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from wmr_hil.control.fang2002 import Fang2002Gains, fang2002_velocity_from_errors
from wmr_hil.control.law import ControlLaw, ServoMeasurement
from wmr_hil.control.polar_fov import FieldOfViewMargin, PolarFovGains, PolarFovLaw
from wmr_hil.control.polar_state_filter import TwistFilterSettings
from wmr_hil.errors import ConfigError


class Fang2002Law:
    """Eq. (27)-(28) exactly as written (see ``wmr_hil.control.fang2002``)."""

    name = "fang2002"
    converged = False  # the servo's ConvergenceCriterion stops this law

    def __init__(self, gains: Fang2002Gains) -> None:
        self.gains = gains

    def reset(self) -> None:
        """Stateless: t comes with the measurement."""

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
        # The servo measured eq. (27)'s brackets from the same theta, x_i/x_i* and m_iy, m_iy*.
        return fang2002_velocity_from_errors(meas.theta, meas.e_tx, meas.e_ty, meas.t, self.gains)


@dataclass(frozen=True)
class LawEntry:
    """How to build a law: ``build`` is called with one instance of each of ``settings``, in order.

    extra: settings dataclasses that belong to the law's [controller] keys but are read by whoever
    completes its parameters (``control.settings.law_params_for_camera``: the field-of-view margin),
    not passed to the law.
    """

    build: Callable[..., ControlLaw]
    settings: tuple[type, ...]
    extra: tuple[type, ...] = ()

    @property
    def parameters(self) -> tuple[str, ...]:
        return tuple(f.name for cls in (*self.settings, *self.extra) for f in dataclasses.fields(cls) if f.init)


#: The registered laws, in the order ``law_names`` reports them.
LAWS: Mapping[str, LawEntry] = {
    "fang2002": LawEntry(Fang2002Law, (Fang2002Gains,)),
    "polar_fov": LawEntry(PolarFovLaw, (PolarFovGains, TwistFilterSettings), (FieldOfViewMargin,)),
}


def law_names() -> tuple[str, ...]:
    return tuple(LAWS)


def law_parameters(name: str) -> tuple[str, ...]:
    """The [controller] keys law ``name`` accepts: the fields of its settings dataclasses."""
    return LAWS[name].parameters


def _value(key: str, value: Any, kind: Any, table: str) -> Any:
    """``value`` as field ``key`` of ``cls`` wants it: an int field takes an integral number, a float
    field any real number (inf included: a limit left out; the dataclass's bounds say where it is
    allowed)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"[{table}] {key} must be a number, got {value!r}")
    if kind is int:
        if not (isinstance(value, int) or (math.isfinite(value) and value == int(value))):
            raise ConfigError(f"[{table}] {key} must be an integer, got {value!r}")
        return int(value)
    return float(value)


def _field_types(name: str) -> dict[str, Any]:
    entry = LAWS[name]
    return {k: v for cls in (*entry.settings, *entry.extra) for k, v in typing.get_type_hints(cls).items()}


def law_parameter_values(name: str, params: Mapping[str, Any], table: str = "controller") -> dict[str, Any]:
    """``params`` (keys of law ``name``) with each value as its field's type: int or float."""
    kinds = _field_types(name)
    return {k: _value(k, v, kinds[k], table) for k, v in params.items()}


def settings_from_params(cls: type, params: Mapping[str, Any], table: str = "controller") -> Any:
    """Settings dataclass ``cls`` from those of ``params`` that are its fields (the others are ignored);
    a value its bounds refuse raises ConfigError naming ``[table]`` and the key."""
    hints = typing.get_type_hints(cls)
    values = {
        f.name: _value(f.name, params[f.name], hints[f.name], table)
        for f in dataclasses.fields(cls)
        if f.init and f.name in params
    }
    try:
        return cls(**values)
    except ConfigError as err:
        raise ConfigError(f"[{table}] {err}") from err


def make_law(name: str, params: Mapping[str, Any] | None = None) -> ControlLaw:
    """The law called ``name`` with its settings from ``params``; ConfigError for an unknown name, an
    unknown key or a value out of its bounds."""
    if name not in LAWS:
        raise ConfigError(f"unknown control law {name!r}; known: {', '.join(LAWS)}")
    entry = LAWS[name]
    params = params or {}
    unknown = sorted(set(params) - set(entry.parameters))
    if unknown:
        raise ConfigError(f"law {name!r} has no parameters {unknown}; known: {sorted(entry.parameters)}")
    return entry.build(*(settings_from_params(cls, params) for cls in entry.settings))
