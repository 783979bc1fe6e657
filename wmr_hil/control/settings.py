"""The [controller] table of a config or scenario -> ServoConfig (law, gains, limits, stop, n* prior)."""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from wmr_hil.config import section
from wmr_hil.control.convergence import ConvergenceCriterion
from wmr_hil.control.envelope import EnvelopeSettings
from wmr_hil.control.laws import law_names, law_parameter_values, law_parameters, make_law, settings_from_params
from wmr_hil.control.polar_fov import FieldOfViewMargin, normalized_y_bounds
from wmr_hil.control.visual_servo import ServoConfig
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.estimate import NormalPolicy

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _ControllerTable:
    """The law-independent keys of [controller]; None means "not given", so ServoConfig's default holds."""

    law: str | None = None
    point: int | None = None
    v_max: float | None = None
    w_max: float | None = None
    stop_translation: float | None = None
    stop_angle: float | None = None
    stop_hold: float | None = None
    stop_confidence: float | None = None
    stop_look_time: float | None = None
    max_depth_ratio_disagreement: float | None = None

    def __post_init__(self) -> None:
        # The bounds of the settings these fill (ServoConfig, ConvergenceCriterion), checked here so the
        # message names the key as the file spells it.
        for name in ("v_max", "w_max", "stop_translation", "stop_angle", "max_depth_ratio_disagreement"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ConfigError(f"[controller] {name} must be > 0, got {value}")
        if self.stop_hold is not None and not self.stop_hold >= 0:
            raise ConfigError(f"[controller] stop_hold must be >= 0 s, got {self.stop_hold}")
        if self.stop_confidence is not None and not 0 <= self.stop_confidence <= 10:
            raise ConfigError(f"[controller] stop_confidence must be within [0, 10], got {self.stop_confidence}")
        if self.stop_look_time is not None and not 0 <= self.stop_look_time <= 600:
            raise ConfigError(f"[controller] stop_look_time must be within [0, 600] s, got {self.stop_look_time}")
        if self.point is not None and self.point < 0:
            raise ConfigError(f"[controller] point must be a point's id (>= 0), got {self.point}")


#: The safety envelope's keys: ``envelope_`` and a field of ``EnvelopeSettings`` (its bounds apply).
ENVELOPE_PREFIX = "envelope_"
_ENVELOPE_KEYS = tuple(ENVELOPE_PREFIX + f.name for f in dataclasses.fields(EnvelopeSettings))

#: [controller] keys that are neither a field of ``_ControllerTable`` nor of a law's settings.
_OTHER_KEYS = ("n_star_prior", *_ENVELOPE_KEYS)


def controller_keys(law: str) -> tuple[str, ...]:
    """Every key a [controller] table choosing ``law`` accepts: the law-independent ones and the law's
    own (the fields of its settings dataclasses, ``laws.law_parameters``)."""
    common = tuple(f.name for f in dataclasses.fields(_ControllerTable))
    return (*common, *_OTHER_KEYS, *law_parameters(law))


@dataclass(frozen=True)
class ActuatorModel:
    """What a law that predicts with its own twist should know of the robot's: a_max, alpha_max
    (m/s^2, rad/s^2, inf for no ramp) and lag, s from an image to its twist being realised (command
    latency plus the motors' time constant; None keeps the law's default)."""

    a_max: float = math.inf
    alpha_max: float = math.inf
    lag: float | None = 0.0


def law_params_for_camera(
    law: str,
    params: Mapping[str, Any],
    intrinsics: Intrinsics,
    v_max: float,
    w_max: float,
    actuator: ActuatorModel | None = None,
) -> dict[str, Any]:
    """``params`` completed from the camera and the servo's limits, for the parameters ``law`` declares.

    fov_y_min/fov_y_max: the normalized m_y of points ``fov_margin`` pixels inside the left and right
    borders, through ``intrinsics`` (those the estimator believes: the law sees only those).
    v_limit/w_limit: the servo's saturation, so a law that predicts with its own output predicts what
    the robot is sent. a_limit/alpha_limit and actuator_lag: from ``actuator`` when given (inf: no
    ramp), else the law's defaults (those of ``wmr_hil.drivers.base_driver`` and the simulated base).
    Values given explicitly are kept.
    """
    out = dict(params)
    declared = set(law_parameters(law))
    if "fov_y_min" in declared and not ("fov_y_min" in out and "fov_y_max" in out):
        margin = settings_from_params(FieldOfViewMargin, out).fov_margin
        y_min, y_max = normalized_y_bounds(intrinsics, margin)
        out.setdefault("fov_y_min", y_min)
        out.setdefault("fov_y_max", y_max)
    if "v_limit" in declared:
        out.setdefault("v_limit", v_max)
    if "w_limit" in declared:
        out.setdefault("w_limit", w_max)
    if actuator is not None:
        for name, value in (("a_limit", actuator.a_max), ("alpha_limit", actuator.alpha_max)):
            if name in declared:
                out.setdefault(name, value)
        if "actuator_lag" in declared and actuator.lag is not None:
            out.setdefault("actuator_lag", actuator.lag)
    return out


def servo_config_from_table(
    table: Mapping[str, Any], intrinsics: Intrinsics | None = None, actuator: ActuatorModel | None = None
) -> ServoConfig:
    """Validate a [controller] table. Its keys are ``controller_keys(law)``; a key of another registered
    law is accepted with a warning (switching law keeps the file valid). The chosen law gets its own,
    completed from ``intrinsics`` and the limits (``law_params_for_camera``), and is built once here so
    that a value out of its settings' bounds is refused now, naming the key. ``n_star_prior = []``
    means no prior."""
    raw = dict(table)
    law = raw.get("law", "fang2002")
    if not isinstance(law, str):
        raise ConfigError(f"[controller] law must be str, got {law!r}")
    if law not in law_names():
        raise ConfigError(f"[controller] law {law!r} is unknown; known: {list(law_names())}")
    own = set(law_parameters(law))
    others = {p for name in law_names() for p in law_parameters(name)} - own
    known = set(controller_keys(law))
    unknown = sorted(set(raw) - known - others)
    if unknown:
        common = [k for k in controller_keys(law) if k not in own]
        raise ConfigError(
            f"[controller] has unknown keys {unknown}; known: {sorted(common)} and law {law!r}'s {sorted(own)}"
        )
    gains = {k: raw.pop(k) for k in list(raw) if k in own or k in others}
    prior_raw = raw.pop("n_star_prior", [1.0, 0.0, 0.0])
    envelope_raw = {k[len(ENVELOPE_PREFIX) :]: raw.pop(k) for k in list(raw) if k in _ENVELOPE_KEYS}
    try:
        envelope = section(EnvelopeSettings, {"controller": envelope_raw}, "controller")
    except ConfigError as err:  # a bound names the key as the file spells it; a type error the bare field
        text = str(err)
        fixed = text.replace("[controller] ", f"[controller] {ENVELOPE_PREFIX}", 1)
        raise ConfigError(fixed if fixed != text else f"[controller] {text}") from err
    c = section(_ControllerTable, {"controller": raw}, "controller")
    params: dict[str, Any] = {}
    for k, v in gains.items():
        if k in own:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"[controller] {k} must be a finite number, got {v!r}")
            params[k] = v
    params = law_parameter_values(law, params)
    unused = sorted(set(gains) - own)
    if unused:
        # A typo of a law's name would otherwise run the default law's gains unnoticed.
        log.warning("[controller] %s belong to other laws than %r and are not used", ", ".join(unused), law)
    if not isinstance(prior_raw, list) or len(prior_raw) not in (0, 3):
        raise ConfigError(f"[controller] n_star_prior must be [x, y, z] or [], got {prior_raw!r}")
    prior = None
    if prior_raw:
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in prior_raw):
            raise ConfigError(f"[controller] n_star_prior must be numbers, got {prior_raw!r}")
        prior = tuple(float(v) for v in prior_raw)
        if math.hypot(*prior) < 1e-9:
            raise ConfigError("[controller] n_star_prior must be non-zero (or [] for none)")
    d = ConvergenceCriterion()
    v_max = c.v_max if c.v_max is not None else 1.0
    w_max = c.w_max if c.w_max is not None else 2.0
    if intrinsics is not None:
        params = law_params_for_camera(law, params, intrinsics, v_max, w_max, actuator)
    make_law(law, params)  # its settings' bounds, checked at start
    return ServoConfig(
        law=law,
        law_params=params,
        point=c.point if c.point is not None else 0,
        v_max=v_max,
        w_max=w_max,
        convergence=ConvergenceCriterion(
            translation=c.stop_translation if c.stop_translation is not None else d.translation,
            angle=c.stop_angle if c.stop_angle is not None else d.angle,
            hold_time=c.stop_hold if c.stop_hold is not None else d.hold_time,
            confidence=c.stop_confidence if c.stop_confidence is not None else d.confidence,
            look_time=c.stop_look_time if c.stop_look_time is not None else d.look_time,
        ),
        envelope=envelope,
        normal=NormalPolicy(prior=prior),  # type: ignore[arg-type]
        max_depth_ratio_disagreement=(
            c.max_depth_ratio_disagreement if c.max_depth_ratio_disagreement is not None else 0.25
        ),
    )
