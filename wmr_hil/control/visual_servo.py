"""One servo step: matched image points -> homography -> decomposition -> law -> saturated twist.

This is the whole method of Fang et al. 2002 for one image, plus what a robot needs around it: the
held n* (``geometry.estimate``), the depth-ratio consistency check (eq. 28 vs eq. 15), saturation and
the convergence stop. Every failure gives a zero twist and a mode that says why; nothing here does I/O
or reads a clock (time comes in with the measurement).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from wmr_hil.control.convergence import (
    ConvergenceCriterion,
    ConvergenceState,
    update_convergence,
)
from wmr_hil.control.fang2002 import scaled_translation_error
from wmr_hil.control.laws import ControlLaw, ServoMeasurement, make_law
from wmr_hil.control.saturation import saturate_twist
from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.depth_ratio import (
    depth_ratio_disagreement,
    depth_ratio_from_heights,
    depth_ratio_from_homography,
)
from wmr_hil.geometry.estimate import NormalBelief, NormalPolicy, estimate_planar_pose
from wmr_hil.geometry.homography import as_normalized_points


class ServoMode(StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    CONVERGED = "converged"
    LOST = "lost"
    DEGENERATE = "degenerate"
    INCONSISTENT = "inconsistent"


@dataclass(frozen=True)
class ServoConfig:
    """The servo's settings: the law and its gains, O_i, limits, convergence and n* policy."""

    law: str = "fang2002"
    law_params: Mapping[str, Any] = field(default_factory=dict)
    point: int = 0
    v_max: float = 1.0
    w_max: float = 2.0
    convergence: ConvergenceCriterion = field(default_factory=ConvergenceCriterion)
    normal: NormalPolicy = field(default_factory=NormalPolicy)
    max_depth_ratio_disagreement: float = 0.25

    def __post_init__(self) -> None:
        for name in ("v_max", "w_max", "max_depth_ratio_disagreement"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"controller.{name} must be positive, got {value}")


@dataclass(frozen=True)
class ServoOutput:
    """The twist to send and the state behind it (NaN where a quantity was not measured)."""

    v_c: float
    w_c: float
    mode: ServoMode
    reason: str
    t: float
    theta: float = math.nan
    e_tx: float = math.nan
    e_ty: float = math.nan
    n_star: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    depth_ratio: float = math.nan
    depth_ratio_eq15: float = math.nan
    disagreement: float = math.nan
    normal_source: str = ""
    n_points: int = 0
    point: int = -1
    v_raw: float = 0.0
    w_raw: float = 0.0


class VisualServo:
    """Regulates the robot to the pose where the desired points were taught.

    Args:
        ids_star: ids of the taught points; m_star: their normalized points (N, 3), same order.
        config: settings; law: an already built law (default: ``make_law(config.law, config.law_params)``).
    """

    def __init__(
        self,
        ids_star: Sequence[int],
        m_star: ArrayLike,
        config: ServoConfig = ServoConfig(),
        law: ControlLaw | None = None,
    ) -> None:
        m_star = as_normalized_points(m_star, "m_star")
        if len(ids_star) != m_star.shape[0] or len(set(ids_star)) != len(ids_star):
            raise ConfigError("taught point ids must be unique and match the taught points one to one")
        if config.point not in ids_star:
            raise ConfigError(f"controller.point {config.point} is not a taught point id {list(ids_star)}")
        self._star = {int(i): m_star[k] for k, i in enumerate(ids_star)}
        self.config = config
        self.law = law if law is not None else make_law(config.law, config.law_params)
        self._t0: float | None = None
        self._belief = NormalBelief()
        self._convergence = ConvergenceState()

    @property
    def belief(self) -> NormalBelief:
        return self._belief

    @property
    def converged(self) -> bool:
        return self._convergence.converged

    def start(self, t0: float) -> None:
        """Begin a task at time t0 (s): the law's t counts from here (eq. 27's sin(t))."""
        self._t0 = t0
        self._belief = NormalBelief()
        self._convergence = ConvergenceState()
        self.law.reset()

    def update(self, ids: Sequence[int], m: ArrayLike, t_now: float) -> ServoOutput:
        """One servo step for the points ``ids`` seen at normalized positions ``m`` (N, 3) at t_now (s)."""
        if self._t0 is None:
            self.start(t_now)
        assert self._t0 is not None
        t = t_now - self._t0
        if self._convergence.converged:
            return ServoOutput(0.0, 0.0, ServoMode.CONVERGED, "goal reached", t)
        known = [(k, int(i)) for k, i in enumerate(ids) if int(i) in self._star]
        if len(known) < 3:
            return ServoOutput(
                0.0, 0.0, ServoMode.LOST, f"{len(known)} taught points in view, 3 needed", t, n_points=len(known)
            )
        m = np.asarray(m, dtype=float).reshape(-1, 3)
        rows = [k for k, _ in known]
        point_ids = [i for _, i in known]
        m_cur = m[rows]
        m_des = np.array([self._star[i] for i in point_ids])
        try:
            m_cur = as_normalized_points(m_cur, "m")
            est = estimate_planar_pose(m_cur, m_des, self._belief, self.config.normal)
        except GeometryError as err:
            return ServoOutput(0.0, 0.0, ServoMode.DEGENERATE, str(err), t, n_points=len(rows))
        self._belief = est.belief
        dec = est.decomposition
        # O_i is the configured point when in view, else the lowest visible id (e_t/x_i* rescales).
        i_point = point_ids.index(self.config.point) if self.config.point in point_ids else int(np.argmin(point_ids))
        common = dict(
            t=t,
            theta=dec.theta,
            n_star=tuple(float(x) for x in dec.n_star),
            normal_source=est.source,
            n_points=len(rows),
            point=point_ids[i_point],
        )
        try:
            ratio = depth_ratio_from_homography(
                m_cur[i_point], m_des[i_point], dec.theta, dec.n_star, dec.q_over_d_star
            )
        except GeometryError as err:
            return ServoOutput(0.0, 0.0, ServoMode.DEGENERATE, str(err), **common)
        try:
            ratio15 = depth_ratio_from_heights(m_cur[i_point, 2], m_des[i_point, 2])
            disagreement = depth_ratio_disagreement(ratio, ratio15)
        except GeometryError:
            ratio15 = disagreement = math.nan  # O_i at camera height: eq. (15) says nothing
        e_tx, e_ty = scaled_translation_error(dec.theta, ratio, m_cur[i_point, 1], m_des[i_point, 1])
        common.update(e_tx=e_tx, e_ty=e_ty, depth_ratio=ratio, depth_ratio_eq15=ratio15, disagreement=disagreement)
        if disagreement > self.config.max_depth_ratio_disagreement:
            return ServoOutput(
                0.0,
                0.0,
                ServoMode.INCONSISTENT,
                f"depth ratios disagree by {disagreement:.1%} (eq. 28 {ratio:.4f}, eq. 15 {ratio15:.4f})",
                **common,
            )
        cc = self.config.convergence
        self._convergence = update_convergence(self._convergence, cc, cc.inside(e_tx, e_ty, dec.theta), t)
        if self._convergence.converged:
            return ServoOutput(0.0, 0.0, ServoMode.CONVERGED, "goal reached", **common)
        meas = ServoMeasurement(
            theta=dec.theta,
            q_over_d_star=dec.q_over_d_star,
            n_star=dec.n_star,
            depth_ratio=ratio,
            e_tx=e_tx,
            e_ty=e_ty,
            m=m_cur,
            m_star=m_des,
            point=i_point,
            t=t,
        )
        v_raw, w_raw = self.law(meas)
        if not (math.isfinite(v_raw) and math.isfinite(w_raw)):
            return ServoOutput(
                0.0, 0.0, ServoMode.DEGENERATE, f"law gave a non-finite twist ({v_raw}, {w_raw})", **common
            )
        v, w = saturate_twist(v_raw, w_raw, self.config.v_max, self.config.w_max)
        return ServoOutput(v, w, ServoMode.RUNNING, "", v_raw=v_raw, w_raw=w_raw, **common)
