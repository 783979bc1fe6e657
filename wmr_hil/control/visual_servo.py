"""One servo step: matched image points -> homography -> decomposition -> law -> saturated twist.

This is the whole method of Fang et al. 2002 for one image, plus what a robot needs around it: the
held n* (``geometry.estimate``), the depth-ratio consistency check (eq. 28 vs eq. 15), saturation, the
convergence stop and the safety envelope (``control.envelope``, for every law). Every failure gives a
zero twist and a mode that says why; nothing here does I/O or reads a clock (time comes in with the
measurement).

Two ends besides the goal latch until the next task: STOPPED (the envelope tripped: reason
"envelope: ...") and NOT_CONVERGED (a law stopped, the servo looked at the goal for
``ConvergenceCriterion.look_time`` and the mean of the views could not be told inside the tolerance:
"not converged: sensor limit: <estimate +- standard error>", or was outside it: "not converged: the
law stopped off the goal: ..."). A law's own stop is accepted only when the mean of the views taken
standing since it is inside the tolerance by ``confidence`` standard errors (issue 16, item 5), or when
the law's own fused estimate is (below).

A law that fuses its views into one estimate of the goal (polar_fov: every view of the approach,
related by the odometry, ``law_goal_estimate``) is also taken at its word while it stands: CONVERGED
once that estimate is inside the tolerance by ``confidence`` of its standard deviation, inflated by
``convergence.FUSED_STD_INFLATION`` (the law's own figure is too confident, measured), for hold_time
("goal reached (law's estimate ...)"); at the law's own stop (its ``converged``, after its own
``done_hold``) one such check suffices. A law without one (fang2002) converges as before.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.control.convergence import (
    ConvergenceCriterion,
    ConvergenceState,
    ErrorStats,
    GoalEstimate,
    goal_estimate_from_log_polar,
    range_over_depth_bound,
    update_convergence,
    update_fused_convergence,
)
from wmr_hil.control.envelope import EnvelopeSettings, EnvelopeState, EnvelopeView, envelope_step
from wmr_hil.control.fang2002 import scaled_translation_error
from wmr_hil.control.law import ControlLaw, ServoMeasurement
from wmr_hil.control.laws import make_law
from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.baseline_normal import TaughtNormal
from wmr_hil.geometry.depth_ratio import (
    depth_ratio_disagreement,
    depth_ratio_from_heights,
    depth_ratio_from_homography,
)
from wmr_hil.geometry.estimate import (
    NOT_IN_FRONT,
    NormalBelief,
    NormalPolicy,
    belief_from_taught,
    candidate_with_held_normal,
    choose_decomposition,
    in_front_of_target,
)
from wmr_hil.geometry.homography import PlanarTarget, as_normalized_points, planar_homography_top_rows, planar_target
from wmr_hil.kinematics.limits import saturate_twist
from wmr_hil.kinematics.odometry import NO_MOTION, OdometryIncrement, increment_sum


class ServoMode(StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    CONVERGED = "converged"
    LOST = "lost"
    DEGENERATE = "degenerate"
    INCONSISTENT = "inconsistent"
    STOPPED = "stopped"
    NOT_CONVERGED = "not converged"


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
    envelope: EnvelopeSettings = field(default_factory=EnvelopeSettings)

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


#: A step's measured fields, in ServoOutput's order: (t, theta, e_tx, e_ty, n_star, depth_ratio,
#: depth_ratio_eq15, disagreement, normal_source, n_points, point).
Measured = tuple[float, float, float, float, tuple[float, float, float], float, float, float, str, int, int]


def running_output_reference(v_c: float, w_c: float, measured: Measured, v_raw: float, w_raw: float) -> ServoOutput:
    """The RUNNING step's output, plainly: ``_running_output`` builds the same value faster (tested equal)."""
    return ServoOutput(v_c, w_c, ServoMode.RUNNING, "", *measured, v_raw, w_raw)


def _running_output(v_c: float, w_c: float, measured: Measured, v_raw: float, w_raw: float) -> ServoOutput:
    """``running_output_reference``, built without ServoOutput's ``__init__``.

    That frozen ``__init__`` sets each of the 17 fields through ``object.__setattr__``; filling the new
    instance's ``__dict__`` gives the same frozen value (``__eq__``, ``__repr__`` and ``__hash__`` read the
    fields; tested, with every field present). Measured with bench/servo_math.py, 10 interleaved rounds:
    the plain constructor costs 9-13 % of a servo update (3-16 points), the one trick here kept for it.
    """
    t, theta, e_tx, e_ty, n_star, depth_ratio, depth_ratio_eq15, disagreement, normal_source, n_points, point = measured
    out = object.__new__(ServoOutput)
    out.__dict__.update(
        v_c=v_c, w_c=w_c, mode=ServoMode.RUNNING, reason="", t=t, theta=theta, e_tx=e_tx, e_ty=e_ty, n_star=n_star,
        depth_ratio=depth_ratio, depth_ratio_eq15=depth_ratio_eq15, disagreement=disagreement,
        normal_source=normal_source, n_points=n_points, point=point, v_raw=v_raw, w_raw=w_raw,
    )  # fmt: skip
    return out


@dataclass(frozen=True)
class _View:
    """What one set of visible ids fixes, prepared the first time it is seen (it rarely changes).

    rows: rows of m holding taught points, None when they are all taught and in order; point_ids: their
    ids; i_point: row of O_i; target: their desired points prepared for eqs. (15)-(17) (None when fewer
    than 3 are in view); m_star: those desired points (read-only), m_star_rows: the same as lists.
    """

    n_ids: int
    rows: list[int] | None
    point_ids: tuple[int, ...]
    i_point: int
    target: PlanarTarget | None
    m_star: NDArray[np.float64] | None
    m_star_rows: list[list[float]]


#: Visible-id sets remembered per servo; past this many the memory starts afresh.
MAX_VIEWS = 64

#: Views a law's stop is looked at, at least, before the servo accepts it (a standard error of fewer
#: views says little about the spread).
MIN_LOOK_VIEWS = 10


def law_estimate_std(law: ControlLaw) -> float:
    """The law's own standard deviation of its goal estimate (``ControlLaw.estimate_std``), NaN when it
    reports none."""
    value = getattr(law, "estimate_std", None)
    return float(value) if value is not None else math.nan


#: m/s: the law's fused estimate decides only while the law's speed is at most this (standing or
#: turning on the spot): a robot told it is done while driving would coast on past the estimate.
STILL_V = 1e-3


def law_goal_estimate(
    law: ControlLaw, m_star: Sequence[Sequence[float]], n_star: tuple[float, float, float], point: int
) -> GoalEstimate | None:
    """The law's fused goal estimate in the convergence criterion's units, None when it has none.

    Read where a law has them (getattr: a law without, or a wrapper that does not pass them on, gives
    None): ``estimate_std`` and a log-polar ``last_state`` (s, eps, delta, delta_star: polar_fov's
    filtered coordinates), turned into e_t/x_i* and theta by ``goal_estimate_from_log_polar`` with
    the bound r*/x_i* of the taught points m_star, the view's n* and the servo's point (row).
    """
    std = getattr(law, "estimate_std", None)
    st = getattr(law, "last_state", None)
    if std is None or st is None or not math.isfinite(std):
        return None
    try:
        s, eps, delta, delta_star = float(st.s), float(st.eps), float(st.delta), float(st.delta_star)
    except (AttributeError, TypeError, ValueError):
        return None
    scale = range_over_depth_bound(m_star, n_star, point)
    if not all(math.isfinite(x) for x in (s, eps, delta, delta_star, scale)):
        return None
    return goal_estimate_from_log_polar(s, eps, delta, delta_star, float(std), scale)


class VisualServo:
    """Regulates the robot to the pose where the desired points were taught.

    Args:
        ids_star: ids of the taught points; m_star: their normalized points (N, 3), same order.
        config: settings; law: an already built law (default: ``make_law(config.law, config.law_params)``).
        taught_normal: n* measured at teach time (the teach file's ``n_star``): the prior on n* in place
            of ``config.normal.prior`` when its standard error is within ``NormalPolicy.prior_std_deg``,
            and held from the start when within ``hold_std_deg`` (the views then refine it, or release
            it when they contradict it: ``geometry.estimate``). Ignored when the policy never estimates
            n* (``min_translation`` infinite: the prior is taken as n* itself).
    """

    def __init__(
        self,
        ids_star: Sequence[int],
        m_star: ArrayLike,
        config: ServoConfig = ServoConfig(),
        law: ControlLaw | None = None,
        taught_normal: TaughtNormal | None = None,
    ) -> None:
        m_star = as_normalized_points(m_star, "m_star")
        if len(ids_star) != m_star.shape[0] or len(set(ids_star)) != len(ids_star):
            raise ConfigError("taught point ids must be unique and match the taught points one to one")
        if config.point not in ids_star:
            raise ConfigError(f"controller.point {config.point} is not a taught point id {list(ids_star)}")
        self._star = {int(i): m_star[k] for k, i in enumerate(ids_star)}
        self._views: dict[tuple[int, ...], _View] = {}
        if not math.isfinite(config.normal.min_translation):
            taught_normal = None  # a policy that never estimates n* takes the configured prior as n*
        if taught_normal is not None and taught_normal.std_deg <= config.normal.prior_std_deg:
            config = dataclasses.replace(config, normal=dataclasses.replace(config.normal, prior=taught_normal.n_star))
        self.taught_normal = taught_normal
        self.config = config
        self.law = law if law is not None else make_law(config.law, config.law_params)
        self._t0: float | None = None
        self._held_steps = 0  # steps with n* held: every refine_every-th refines it
        self._belief = self._initial_belief()
        self._convergence = ConvergenceState()
        self._odometry: OdometryIncrement | None = None  # motion since the law's last measurement
        self._envelope = EnvelopeState()
        self._end: tuple[ServoMode, str] | None = None  # STOPPED / NOT_CONVERGED, latched for the task
        self._law_stop: tuple[float, ErrorStats] | None = None  # since when the law stopped, the views since
        self._law_fused: GoalEstimate | None = None  # the law's fused estimate at its stop (``_look``)
        #: False while the camera's residual tilt is unresolved (control.online_level): no n* of the views held
        self.normal_hold_allowed = True

    def _initial_belief(self) -> NormalBelief:
        taught = self.taught_normal
        if taught is None:
            return NormalBelief()
        return belief_from_taught(taught.n_star, taught.std_deg, self.config.normal)

    @property
    def belief(self) -> NormalBelief:
        return self._belief

    def set_taught_points(self, ids_star: Sequence[int], m_star: ArrayLike) -> None:
        """The taught points seen anew (the same ids, a corrected level camera: control.online_level):
        the views prepared from the old ones are forgotten, and so are the votes for n* cast on views
        through the old camera (a held n* is kept)."""
        m_star = as_normalized_points(m_star, "m_star")
        if [int(i) for i in ids_star] != list(self._star) or m_star.shape[0] != len(self._star):
            raise ConfigError("set_taught_points: the same taught ids, in the same order, are needed")
        self._star = {int(i): m_star[k] for k, i in enumerate(ids_star)}
        self._views.clear()
        if self._belief.n_star is None:
            self._belief = NormalBelief()

    @property
    def converged(self) -> bool:
        return self._convergence.converged

    def start(self, t0: float) -> None:
        """Begin a task at time t0 (s): the law's t counts from here (eq. 27's sin(t))."""
        self._t0 = t0
        self._belief = self._initial_belief()
        self._convergence = ConvergenceState()
        self._held_steps = 0
        self._odometry = None  # the law's first measurement has no previous one
        self._envelope = EnvelopeState()
        self._end = None
        self._law_stop = None
        self._law_fused = None
        self.law.reset()

    @property
    def ended(self) -> tuple[ServoMode, str] | None:
        """(mode, reason) once the task ended other than at the goal (STOPPED, NOT_CONVERGED), else None."""
        return self._end

    def _stop(self, mode: ServoMode, reason: str, measured: Measured) -> ServoOutput:
        self._end = (mode, reason)
        return ServoOutput(0.0, 0.0, mode, reason, *measured)

    def _view(self, ids: tuple[int, ...]) -> _View:
        known = [(k, int(i)) for k, i in enumerate(ids) if int(i) in self._star]
        rows = [k for k, _ in known]
        point_ids = tuple(i for _, i in known)
        if len(known) < 3:
            view = _View(len(ids), rows, point_ids, -1, None, None, [])
        else:
            m_star = np.array([self._star[i] for i in point_ids])
            m_star.setflags(write=False)
            # O_i is the configured point when in view, else the lowest visible id (e_t/x_i* rescales).
            point = self.config.point if self.config.point in point_ids else min(point_ids)
            in_order = rows == list(range(len(ids)))
            view = _View(
                len(ids),
                None if in_order else rows,
                point_ids,
                point_ids.index(point),
                planar_target(m_star),
                m_star,
                m_star.tolist(),
            )
        if len(self._views) >= MAX_VIEWS:
            self._views.clear()
        self._views[ids] = view
        return view

    def update(
        self, ids: Sequence[int], m: ArrayLike, t_now: float, odometry: OdometryIncrement | None = None
    ) -> ServoOutput:
        """One servo step for the points ``ids`` seen at normalized positions ``m`` (N, 3) at t_now (s).

        odometry: the base's measured motion since the previous update (None: not measured). Steps that
        do not reach the law add theirs up, so the law gets the motion since its own last measurement.
        """
        if self._t0 is None:
            self.start(t_now)
        assert self._t0 is not None
        self._odometry = increment_sum(self._odometry, odometry)
        t = t_now - self._t0
        if self._convergence.converged:
            return ServoOutput(0.0, 0.0, ServoMode.CONVERGED, "goal reached", t)
        if self._end is not None:
            return ServoOutput(0.0, 0.0, self._end[0], self._end[1], t)
        key = tuple(ids)
        view = self._views.get(key) or self._view(key)
        n = len(view.point_ids)
        if view.target is None:
            return ServoOutput(0.0, 0.0, ServoMode.LOST, f"{n} taught points in view, 3 needed", t, n_points=n)
        a = np.asarray(m, dtype=float)  # m itself when it already is float64
        if a.ndim != 2 or a.shape[1] != 3:
            a = a.reshape(-1, 3)
        if view.rows is not None:
            a = a[view.rows]
        elif a.shape[0] > view.n_ids:
            a = a[: view.n_ids]
        config = self.config
        policy = config.normal
        belief = self._belief
        try:
            h, m_iy, m_iz, a = planar_homography_top_rows(view.target, a)
            if belief.n_star is not None and self._held_steps % policy.refine_every:
                self._held_steps += 1
                chosen, source = candidate_with_held_normal(h, view.target, m_iy, m_iz, belief, policy), "held"
            else:
                self._held_steps += belief.n_star is not None
                choice = choose_decomposition(h, view.target, m_iy, m_iz, belief, policy, self.normal_hold_allowed)
                self._belief, chosen, source = choice.belief, choice.chosen, choice.source
        except GeometryError as err:
            if str(err) == NOT_IN_FRONT:  # the envelope's fourth check: seen from behind, if it lasts
                tripped = envelope_step(
                    self._envelope, config.envelope, EnvelopeView(t, math.nan, math.nan, math.nan, in_front=False)
                )
                if tripped:
                    self._end = (ServoMode.STOPPED, tripped)
                    return ServoOutput(0.0, 0.0, ServoMode.STOPPED, tripped, t, n_points=n)
            return ServoOutput(0.0, 0.0, ServoMode.DEGENERATE, str(err), t, n_points=n)
        theta = chosen.theta
        n_star, q_over_d_star = (chosen.n_x, chosen.n_y, chosen.n_z), (chosen.t_x, chosen.t_y, 0.0)
        i = view.i_point
        point = view.point_ids[i]
        # O_i's current point: from the columns the homography already listed when every point entered it.
        m_i = [1.0, m_iy[i], m_iz[i]] if view.target.all_used else a[i].tolist()
        m_i_star = view.m_star_rows[i]
        try:
            ratio = depth_ratio_from_homography(m_i, m_i_star, theta, n_star, q_over_d_star)
        except GeometryError as err:
            return ServoOutput(
                0.0, 0.0, ServoMode.DEGENERATE, str(err), t, theta, n_star=n_star, normal_source=source,
                n_points=n, point=point,
            )  # fmt: skip
        try:
            ratio15 = depth_ratio_from_heights(m_i[2], m_i_star[2])
            disagreement = depth_ratio_disagreement(ratio, ratio15)
        except GeometryError:
            ratio15 = disagreement = math.nan  # O_i at camera height: eq. (15) says nothing
        e_tx, e_ty = scaled_translation_error(theta, ratio, m_i[1], m_i_star[1])
        measured = (t, theta, e_tx, e_ty, n_star, ratio, ratio15, disagreement, source, n, point)
        if disagreement > config.max_depth_ratio_disagreement:
            reason = f"depth ratios disagree by {disagreement:.1%} (eq. 28 {ratio:.4f}, eq. 15 {ratio15:.4f})"
            return ServoOutput(0.0, 0.0, ServoMode.INCONSISTENT, reason, *measured)
        law = self.law
        tripped = envelope_step(
            self._envelope,
            config.envelope,
            EnvelopeView(
                t,
                math.hypot(chosen.t_x, chosen.t_y),
                theta,
                math.hypot(e_tx, e_ty) + abs(theta),
                in_front_of_target(chosen, view.target, m_iy, m_iz),
                str(getattr(law, "mode", "")),  # a law's modes (polar_fov's), "" for one without
                law_estimate_std(law),
            ),
        )
        if tripped:
            return self._stop(ServoMode.STOPPED, tripped, measured)
        cc = config.convergence
        inside = cc.inside(e_tx, e_ty, theta)
        if inside or self._convergence.inside_since is not None:  # else update_convergence changes nothing
            self._convergence = update_convergence(self._convergence, cc, inside, t, (e_tx, e_ty, theta))
        if self._convergence.converged:
            return ServoOutput(0.0, 0.0, ServoMode.CONVERGED, "goal reached", *measured)
        if self._law_stop is not None:
            return self._look(cc, t, (e_tx, e_ty, theta), measured)
        odometry, self._odometry = self._odometry, NO_MOTION
        v_raw, w_raw = self.law(
            ServoMeasurement(theta, q_over_d_star, n_star, ratio, e_tx, e_ty, a, view.m_star, i, t, odometry)
        )
        # The law's fused estimate, after it took this view in; only while it stands (STILL_V).
        fused = law_goal_estimate(law, view.m_star_rows, n_star, i) if abs(v_raw) <= STILL_V else None
        if fused is not None or self._convergence.fused_since is not None:
            self._convergence = update_fused_convergence(self._convergence, cc, fused, t)
            if fused is not None and self._convergence.converged:
                return ServoOutput(0.0, 0.0, ServoMode.CONVERGED, f"goal reached ({fused.describe()})", *measured)
        if law.converged:  # the law's own stop, on its filtered estimate (polar_fov): look before accepting
            self._law_stop = (t, ErrorStats())
            return self._look(cc, t, (e_tx, e_ty, theta), measured, fused)
        try:
            v, w = saturate_twist(v_raw, w_raw, config.v_max, config.w_max)
        except ValueError:  # its one error: a non-finite twist
            reason = f"law gave a non-finite twist ({v_raw}, {w_raw})"
            return ServoOutput(0.0, 0.0, ServoMode.DEGENERATE, reason, *measured)
        return _running_output(v, w, measured, v_raw, w_raw)

    def _look(
        self,
        cc: ConvergenceCriterion,
        t: float,
        errors: tuple[float, float, float],
        measured: Measured,
        fused: GoalEstimate | None = None,
    ) -> ServoOutput:
        """One view after the law stopped: the robot stands (zero twist) while the views' mean and its
        standard error are gathered; CONVERGED once the mean is inside the tolerance by ``confidence``
        standard errors (after MIN_LOOK_VIEWS views), or at the stop itself when the law's fused estimate
        (``fused``, kept from then: the law takes no views while the servo looks) is inside by its
        inflated standard deviations; NOT_CONVERGED after look_time, with both estimates."""
        assert self._law_stop is not None
        since, stats = self._law_stop
        if fused is not None:
            self._law_fused = fused
        fused = self._law_fused
        if fused is not None and fused.verdict(cc) == "inside":
            self._convergence = dataclasses.replace(self._convergence, converged=True)
            return ServoOutput(0.0, 0.0, ServoMode.CONVERGED, f"goal reached (law; {fused.describe()})", *measured)
        stats = stats.add(*errors)
        self._law_stop = (since, stats)
        verdict = stats.verdict(cc)
        looked = t - since
        if verdict == "inside" and stats.n >= MIN_LOOK_VIEWS:
            self._convergence = ConvergenceState(inside_since=since, converged=True, stats=stats)
            return ServoOutput(0.0, 0.0, ServoMode.CONVERGED, "goal reached (law)", *measured)
        if looked >= cc.look_time:
            why = "the law stopped off the goal" if verdict == "outside" else "sensor limit"
            estimate = stats.estimate().describe() + (f"; {fused.describe()}" if fused is not None else "")
            return self._stop(ServoMode.NOT_CONVERGED, f"not converged: {why}: {estimate}", measured)
        return ServoOutput(0.0, 0.0, ServoMode.RUNNING, f"the law stopped; looking ({stats.n} views)", *measured)
