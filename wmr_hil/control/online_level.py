"""The camera's residual tilt measured while the servo runs, and the correction for it (issue 20 item 3).

docs/mount.md, "The online estimate". The servo's points are the believed [mount]'s level camera's
(eq. M3). What the calibration got wrong (a pitch or roll of the mount, a vertical principal-point
error, a focal error of a pitched camera: E4, M10) leaves that camera tilted by a residual C^-1, and
its views then break the planar-motion structure (E2). ``OnlineLevel`` keeps distinct views of the
whole target as the robot drives (``views_with``), fits the residual tilt to them every ``period`` s
of the frames' time (``level_tilt_from_views``, eq. E5, the taught view as the reference), and once
it is resolved (``tilt_resolved``: both stds under RESOLVED_PX at f_y) levels the points once more,

    m' = C m / (C m)_x,   C = level_correction(pitch, roll)  (E1)

the taught and the measured points alike (the same camera took both). Until then the servo holds no
n* decided by its views (the vote of ``geometry.estimate``, where the issue's flip came from: a tilted
view's two candidates are both wrong, and the vote held the wronger): ``VisualServo.normal_hold_allowed``.
A taught n* (measured from known motion, ``geometry.baseline_normal``) is held as before: it involves
no choice between two candidates, and a residual pitch p tilts it by p at most (docs/mount.md).

The fit is the expensive part (a median 0.48 s for 20 views of 16 points): it runs on an executor.
The servo process gives it a worker thread; the simulator and ``replay --check`` give none, and the fit
runs inline. Either way its result is applied at the first frame APPLY_AFTER s of frame time after the
fit started (or, a fit that took longer, when it is done): one code path, and the frames a correction
starts at are the same in the simulator, the servo process and its replay.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.config import section
from wmr_hil.control.visual_servo import VisualServo
from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.mount import Mount
from wmr_hil.geometry.mount_estimate import (
    MIN_VIEW_MOTION,
    RESOLVED_PX,
    LevelTilt,
    level_correction,
    level_tilt_from_views,
    pitch_resolved,
    tilt_resolved,
)

log = logging.getLogger("wmr_hil.online_level")

#: s of frame time between two fits (the fit of 20 views of 16 points takes about 0.5 s of a core).
DEFAULT_PERIOD = 3.0
#: Views kept for the fit (``views_with``'s max_views): the bundle of E5 grows with them.
DEFAULT_VIEWS = 20
#: Views of the whole target, beside the taught one, before the first fit.
MIN_VIEWS = 4
#: s of frame time from a fit's start to the frame its result is applied at: a fit done by then (in the
#: servo process a worker thread makes one of 20 views in about 0.5 s) is applied at the same frame as
#: the simulator and ``replay --check`` apply it, so a recording replays exactly; a later one at the
#: first frame after it is done (logged).
APPLY_AFTER = 1.5
#: s of frame time between two frames looked at for a view (a frame is nearly the previous one at
#: 30 fps, and at the composed robot's 955 fps the comparison would cost the frame loop for nothing).
VIEW_INTERVAL = 0.1


LEVEL_MODES = ("auto", "on", "off")


@dataclass(frozen=True)
class LevelSettings:
    """[servo]'s keys of the online estimate (``ServoSettings`` has them; a scenario's [servo] too).

    level_estimate: "on", "off" or "auto" (default): on for a [mount] that is pitched or rolled, off for
    a level one. A pitched camera is where the calibration's errors become a tilt the planar-motion
    structure sees (a focal error of 5 % is 0.7 deg of pitch at 15 deg, M10) and where the sweep loses
    half its cases to a 1 deg error (docs/mount.md); a level camera keeps the paper's path bit for bit
    (its cy error is a pitch too, E4: turn it on). level_period: s of frame time between fits;
    level_views: views kept for a fit (the fit's cost grows with them, its std falls as 1/sqrt).
    """

    level_estimate: str = "auto"
    level_period: float = DEFAULT_PERIOD
    level_views: int = DEFAULT_VIEWS

    def __post_init__(self) -> None:
        if self.level_estimate not in LEVEL_MODES:
            raise ConfigError(f"[servo] level_estimate must be one of {list(LEVEL_MODES)}, got {self.level_estimate!r}")
        if isinstance(self.level_period, bool) or not 0.5 <= self.level_period <= 60.0:
            raise ConfigError(f"[servo] level_period must be within [0.5, 60] s, got {self.level_period!r}")
        views = self.level_views
        if isinstance(views, bool) or not isinstance(views, int) or not MIN_VIEWS + 1 <= views <= 60:
            raise ConfigError(f"[servo] level_views must be an integer within [{MIN_VIEWS + 1}, 60], got {views!r}")

    def enabled(self, mount: Mount) -> bool:
        """Whether the estimate runs with this [mount] (``level_estimate``)."""
        if self.level_estimate == "auto":
            return mount.pitch != 0.0 or mount.roll != 0.0
        return self.level_estimate == "on"


def level_settings_from_table(table: Mapping[str, Any]) -> LevelSettings:
    """The ``LevelSettings`` of a [servo] table's level_* keys (the others are the servo process's),
    typed as ``config.section`` types them."""
    keys = {f.name for f in fields(LevelSettings)}
    return section(LevelSettings, {"servo": {k: v for k, v in table.items() if k in keys}}, "servo")


class LevelEstimate(NamedTuple):
    """What the servo reports of its residual tilt.

    pitch, roll: rad, the correction in use (0 before one); pitch_std, roll_std: their stds (NaN:
    not estimated, e.g. the teach's roll held); resolved: the views' tilt passed ``tilt_resolved``
    (the servo may hold an n* of its views); source: "none", "teach" (the teach baseline's pitch,
    ``LevelTilt`` stored in the teach file) or "views"; views: the views kept; fits: fits made;
    last_pitch_std_px, last_roll_std_px: the last fit's stds times f_y (px; NaN before one).
    """

    pitch: float
    roll: float
    pitch_std: float
    roll_std: float
    resolved: bool
    source: str
    views: int
    fits: int
    last_pitch_std_px: float
    last_roll_std_px: float


def fit_tilt(
    views: Sequence[NDArray[np.float64]], m_star: NDArray[np.float64], reference_frames: int
) -> LevelTilt | None:
    """``level_tilt_from_views`` of the kept views, None when they do not determine the tilt (too
    little motion, a straight line: the roll is not determined, GeometryError)."""
    try:
        return level_tilt_from_views(list(views), m_star, reference_frames=reference_frames)
    except GeometryError as err:
        log.debug("level: no tilt from %d views: %s", len(views), err)
        return None


def corrected(m: ArrayLike, C: NDArray[np.float64] | None) -> NDArray[np.float64]:
    """Eq. (E1) applied: m' = C m / (C m)_x for normalized points m (N, 3); m itself when C is None."""
    a = np.asarray(m, dtype=float).reshape(-1, 3)
    if C is None or a.shape[0] == 0:
        return a
    rays = a @ C.T
    return rays / rays[:, :1]


class OnlineLevel:
    """The online estimate of the residual tilt of the servo's level camera (module docstring).

    A fit resolved after the first replaces the correction only when it moves its pitch or roll by more
    than RESOLVED_PX at fy: each change of the taught points is a step in what the law sees (polar_fov
    finds its pole by its taught m*, and loses it when m* moves: measured, an ideal sweep case that
    converged in 6 s with the teach's correction wandered to NOT_CONVERGED when every fit replaced it).

    ids_star, m_star: the taught points as the believed [mount]'s level camera sees them (the servo's
    own); fy: px, the believed focal length (stds are judged in px); reference_frames: frames the
    taught image averages (E5's weight); period: s of frame time between fits; max_views: views kept;
    executor: where the fit runs (None: inline, the simulator); initial: the teach baseline's tilt
    (pitch alone, its roll held), the correction from the start when its pitch std is within
    RESOLVED_PX at fy (it does not resolve the roll: the servo's views must, for its own n*).
    """

    def __init__(
        self,
        ids_star: Sequence[int],
        m_star: ArrayLike,
        fy: float,
        *,
        reference_frames: int = 1,
        period: float = DEFAULT_PERIOD,
        max_views: int = DEFAULT_VIEWS,
        executor: Executor | None = None,
        initial: LevelTilt | None = None,
    ) -> None:
        self.ids_star = tuple(int(i) for i in ids_star)
        self.m_star = np.asarray(m_star, dtype=float).reshape(-1, 3)
        self.fy = fy
        self.reference_frames = max(int(reference_frames), 1)
        self.period = period
        self.max_views = max_views
        self.executor = executor
        self._kept = np.zeros((0, len(self.ids_star), 2))  # (K, N, 2): the kept views' m_y, m_z
        self._kept_since_fit = 0
        self._next_view_t = -math.inf
        self._next_fit_t: float | None = None
        self._pending: Future[LevelTilt | None] | None = None
        self._apply_t = math.inf  # frame time from which the pending fit is applied
        self._late_logged = False
        self._last: LevelTilt | None = None
        self._fits = 0
        self.tilt: LevelTilt | None = None  # the correction in use
        self.source = "none"
        self.resolved = False
        if initial is not None and pitch_resolved(initial, fy):
            self.tilt = initial._replace(roll=0.0 if math.isnan(initial.roll) else initial.roll)
            self.source = "teach"

    @property
    def correction(self) -> NDArray[np.float64] | None:
        """C of eq. (E1) in use, None before a correction."""
        if self.tilt is None:
            return None
        return level_correction(self.tilt.pitch, self.tilt.roll)

    def taught_points(self) -> NDArray[np.float64]:
        """The taught points through the correction in use."""
        return corrected(self.m_star, self.correction)

    def estimate(self) -> LevelEstimate:
        """The state to report (``LevelEstimate``)."""
        tilt, last = self.tilt, self._last
        return LevelEstimate(
            pitch=tilt.pitch if tilt else 0.0,
            roll=tilt.roll if tilt else 0.0,
            pitch_std=tilt.pitch_std if tilt else math.nan,
            roll_std=tilt.roll_std if tilt else math.nan,
            resolved=self.resolved,
            source=self.source,
            views=self._kept.shape[0],
            fits=self._fits,
            last_pitch_std_px=last.pitch_std * self.fy if last else math.nan,
            last_roll_std_px=last.roll_std * self.fy if last else math.nan,
        )

    def observe(self, ids: Sequence[int], m: ArrayLike, t: float) -> bool:
        """One frame's level points (ids, m (N, 3)) at frame time t (s): take a finished fit, keep the
        view when it is a new one, start a fit when one is due. True when the correction changed at
        this frame (the caller levels the taught points anew: ``step``)."""
        changed = self._take_fit(t)
        if t >= self._next_view_t:
            self._next_view_t = t + VIEW_INTERVAL
            self._keep(ids, m)
        if self._next_fit_t is None:
            self._next_fit_t = t + self.period
        if (
            self._pending is None
            and t >= self._next_fit_t
            and self._kept.shape[0] >= MIN_VIEWS
            and self._kept_since_fit > 0
        ):
            self._next_fit_t = t + self.period
            self._kept_since_fit = 0
            views = [np.concatenate([np.ones((k.shape[0], 1)), k], axis=1) for k in self._kept]
            if self.executor is None:
                future: Future[LevelTilt | None] = Future()
                future.set_result(fit_tilt(views, self.m_star, self.reference_frames))
            else:
                future = self.executor.submit(fit_tilt, views, self.m_star, self.reference_frames)
            self._pending, self._apply_t = future, t + APPLY_AFTER
        return changed

    def step(self, servo: VisualServo, ids: Sequence[int], m: ArrayLike, t: float) -> NDArray[np.float64]:
        """``observe`` a frame and keep ``servo`` in step with it: its taught points through the
        correction in use (anew when it changed), its own n* refused while the tilt is unresolved;
        the frame's points through the correction, for ``servo.update``."""
        if self.observe(ids, m, t):
            servo.set_taught_points(self.ids_star, self.taught_points())
        servo.normal_hold_allowed = self.resolved
        return corrected(m, self.correction)

    def close(self) -> None:
        """Forget a fit still running (its result is never applied)."""
        if self._pending is not None:
            self._pending.cancel()
            self._pending = None

    def _take_fit(self, t: float) -> bool:
        future = self._pending
        if future is None or t < self._apply_t:
            return False
        if not future.done():
            if not self._late_logged:
                log.warning("level: a tilt fit took over %g s of frames: applied when done (a replay will differ)",
                            APPLY_AFTER)  # fmt: skip
                self._late_logged = True
            return False
        self._pending = None
        try:
            tilt = future.result()
        except Exception:  # a bug in the fit must not stop the servo: logged, no correction from it
            log.exception("level: the tilt fit failed")
            return False
        self._fits += 1
        if tilt is None:
            return False
        self._last = tilt
        if not tilt_resolved(tilt, self.fy):
            if not self.resolved:
                log.debug(
                    "level: pitch %.3f +- %.3f px, roll %.3f +- %.3f px of f_y, %d views: not resolved",
                    tilt.pitch * self.fy, tilt.pitch_std * self.fy, tilt.roll * self.fy, tilt.roll_std * self.fy,
                    tilt.views,
                )  # fmt: skip
            return False
        in_use = self.tilt
        if in_use is not None and self._moved_px(in_use, tilt) <= RESOLVED_PX:
            # the correction in use (the teach's, or an earlier fit's) agrees with this fit to the
            # resolution: kept as it is, with this fit's stds; the views have resolved the tilt
            if not self.resolved:
                log.info("level: resolved from %d views, within %g px of the correction in use: the servo may "
                         "hold n*", tilt.views, RESOLVED_PX)  # fmt: skip
            self.tilt = in_use._replace(pitch_std=tilt.pitch_std, roll_std=tilt.roll_std, views=tilt.views)
            self.resolved, self.source = True, "views"
            return False
        if not self.resolved:
            log.info(
                "level: resolved from %d views: pitch %+.4f +- %.4f deg, roll %+.4f +- %.4f deg (of [mount]): "
                "the points are levelled by it and the servo may hold n*",
                tilt.views, math.degrees(tilt.pitch), math.degrees(tilt.pitch_std), math.degrees(tilt.roll),
                math.degrees(tilt.roll_std),
            )  # fmt: skip
        elif in_use is not None:
            log.info("level: pitch %+.4f, roll %+.4f deg (of [mount]) from %d views: the correction moved",
                     math.degrees(tilt.pitch), math.degrees(tilt.roll), tilt.views)  # fmt: skip
        self.resolved = True
        changed = in_use is None or self._moved_px(in_use, tilt) > 0.0
        self.tilt = tilt
        self.source = "views"
        return changed

    def _moved_px(self, a: LevelTilt, b: LevelTilt) -> float:
        """How far apart two tilts' corrections are: the larger of their pitch and roll differences (px at fy)."""
        return max(abs(a.pitch - b.pitch), abs(a.roll - b.roll)) * self.fy

    def _keep(self, ids: Sequence[int], m: ArrayLike) -> None:
        """``views_with`` over the kept array: the frame when every taught point is in it and it moved
        MIN_VIEW_MOTION (RMS) from each kept view, the oldest dropped beyond max_views."""
        if tuple(ids) == self.ids_star:
            a = np.asarray(m, dtype=float).reshape(-1, 3)
        else:
            where = {int(i): k for k, i in enumerate(ids)}
            if not all(i in where for i in self.ids_star):
                return
            a = np.asarray(m, dtype=float).reshape(-1, 3)[[where[i] for i in self.ids_star]]
        yz = a[:, 1:] / a[:, :1]
        if not np.isfinite(yz).all():
            return
        kept = self._kept
        if kept.shape[0] and float(np.sqrt(np.mean((kept - yz) ** 2, axis=(1, 2))).min()) < MIN_VIEW_MOTION:
            return
        self._kept = np.concatenate([kept, yz[None]])[-self.max_views :]
        self._kept_since_fit += 1


__all__ = ["DEFAULT_PERIOD", "DEFAULT_VIEWS", "RESOLVED_PX", "LevelEstimate", "OnlineLevel", "corrected", "fit_tilt"]
