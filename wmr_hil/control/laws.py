"""Control laws behind one interface, looked up by name (``controller.law`` in a scenario or config).

A law maps one ``ServoMeasurement`` (only what the homography gives: no depth, no external pose) to a
raw twist (v_c, w_c); the servo saturates it. Laws may keep state between calls and are reset when a
task starts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from wmr_hil.control.fang2002 import Fang2002Gains, fang2002_velocity_from_errors
from wmr_hil.control.polar_fov import PolarFovGains, PolarFovLaw
from wmr_hil.control.polar_state_filter import TwistFilterSettings
from wmr_hil.errors import ConfigError


@dataclass(frozen=True)
class ServoMeasurement:
    """Everything measurable at one image: the decomposition, eq. (28) and the image points.

    theta: rad; q_over_d_star: [q_x, q_y, 0]/d*, n_star: unit normal in F*, both three floats (no law
    here reads them, so the servo builds no array for them); depth_ratio: x_i/x_i* (eq. 28) for the
    law's point i; e_tx, e_ty: e_t/x_i* (eq. 27's brackets); m, m_star: matched normalized points
    (N, 3) in use; point: row of m that is O_i; t: seconds since the task started.
    """

    theta: float
    q_over_d_star: tuple[float, float, float]
    n_star: tuple[float, float, float]
    depth_ratio: float
    e_tx: float
    e_ty: float
    m: NDArray[np.float64]
    m_star: NDArray[np.float64]
    point: int
    t: float


class ControlLaw(Protocol):
    """A kinematic regulator computed from measurable signals only.

    converged: the law's own stop, True once its (filtered) estimate says the goal is held; the servo
    then stops as on its own criterion (a law without one keeps it False).
    """

    name: str
    converged: bool

    def reset(self) -> None: ...

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]: ...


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


def _fang2002(params: Mapping[str, Any]) -> ControlLaw:
    return Fang2002Law(Fang2002Gains(**{k: float(v) for k, v in params.items()}))


@dataclass(frozen=True)
class LawEntry:
    """How to build a law, and the parameter names it accepts (the scenario's [controller] keys)."""

    factory: Callable[[Mapping[str, Any]], ControlLaw]
    parameters: tuple[str, ...]


#: Consumed by the scenario, not the law: pixels kept free at the left and right image borders.
FOV_MARGIN_PARAMETER = "fov_margin"


#: polar_fov parameters that belong to its filter (``polar_state_filter.TwistFilterSettings``).
_TWIST_FILTER_PARAMETERS = tuple(f.name for f in dataclasses.fields(TwistFilterSettings))


def _polar_fov(params: Mapping[str, Any]) -> ControlLaw:
    gains = {k: float(v) for k, v in params.items() if k != FOV_MARGIN_PARAMETER}
    noise = {k: gains.pop(k) for k in list(gains) if k in _TWIST_FILTER_PARAMETERS}
    return PolarFovLaw(PolarFovGains(**gains), TwistFilterSettings(**noise))


def _registry() -> dict[str, LawEntry]:
    return {
        "fang2002": LawEntry(_fang2002, ("k_v", "k_w1", "k_w2")),
        "polar_fov": LawEntry(
            _polar_fov,
            (
                "k_u",
                "k_delta",
                FOV_MARGIN_PARAMETER,
                "fov_y_min",
                "fov_y_max",
                "fov_cushion",
                "z_align",
                "z_resume",
                "z_min",
                "align_gate",
                "z_latch",
                "v_limit",
                "w_limit",
                "a_limit",
                "alpha_limit",
                "done_angle",
                "done_hold",
                "settle_time",
                "still_w",
                "side_hysteresis",
                *_TWIST_FILTER_PARAMETERS,
            ),
        ),
    }


def law_names() -> tuple[str, ...]:
    return tuple(_registry())


def law_parameters(name: str) -> tuple[str, ...]:
    """The gain names law ``name`` accepts."""
    return _registry()[name].parameters


def make_law(name: str, params: Mapping[str, Any] | None = None) -> ControlLaw:
    """The law called ``name`` with its gains from ``params``; ConfigError for an unknown name or gain."""
    registry = _registry()
    if name not in registry:
        raise ConfigError(f"unknown control law {name!r}; known: {', '.join(registry)}")
    try:
        return registry[name].factory(params or {})
    except TypeError as err:
        raise ConfigError(f"bad parameters for law {name!r}: {err}") from err
