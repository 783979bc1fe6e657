"""Stable taught ids for detected dots, frame after frame: ``DotTracker``.

After identification (``dot_identification``), each frame predicts every track at constant velocity
and matches detections to tracks greedily by distance within a gate of at most ``gate_px`` and 0.45x
the smallest distance between two predicted tracks, so one detection can fall inside one gate only
and two ids never swap. Unmatched tracks are dropped; the model fitted to the matched tracks then
re-identifies missing ids among the unmatched detections and rejects a track that stopped fitting.
With fewer than 3 matched tracks everything is identified from scratch, and failing that the
remaining tracks are followed by their gates alone until identification succeeds again (retried when
the number of detections changes, else every ``retry_frames`` frames: an attempt costs ~1.5 ms for 4
taught points, ~30-50 ms for 9). ``update_near`` takes one measurement per track instead (from
``dots_near`` at ``predict()``'s positions): ids cannot change there, so it only checks each
against its gate and the planar-motion model of all of them (``tol_px``), and refuses the frame
(None) for ``update`` to handle when one fails.

The planar-motion model is the [mount]'s level camera's (``mount``; ``dot_identification``'s module
docstring); gates, tracks and tolerances stay in the mounted camera's pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.homography import TopRows
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount
from wmr_hil.vision.dot_identification import IdentifySettings, assign_nearest, identify_dots, predicted_points
from wmr_hil.vision.level_camera import level_m_from_pixels, pixels_from_level_m
from wmr_hil.vision.outliers import taught_targets


@dataclass(frozen=True)
class TrackerSettings:
    gate_px: float = 20.0  # largest frame-to-frame jump (after constant-velocity prediction)
    retry_frames: int = 10  # a failed identification is retried after this many frames (or new detections)
    identify: IdentifySettings = field(default_factory=IdentifySettings)

    def __post_init__(self) -> None:
        if self.gate_px <= 0 or self.retry_frames < 1:
            raise ConfigError(
                f"gate_px must be positive and retry_frames >= 1, got {self.gate_px}, {self.retry_frames}"
            )


@dataclass(frozen=True)
class Tracks:
    """Identified points of one frame, ids ascending: ``uv[j]`` is taught point ``ids[j]``."""

    ids: tuple[int, ...]
    uv: NDArray[np.float64]
    reidentified: bool = False  # True when ids came from (re)identification rather than tracking alone
    det_index: tuple[int, ...] = ()  # which detection each track is (``update``; empty from ``update_near``)


class Prediction(NamedTuple):
    """The tracks' ids (ascending) and where constant velocity puts them in the next frame (K, 2)."""

    ids: tuple[int, ...]
    uv: NDArray[np.float64]


class _FailedAttempt(NamedTuple):
    """The frame of the last failed identification, and how many detections it had."""

    frame: int
    detections: int


class DotTracker:
    """Stable taught ids for detections, frame after frame. ``update(dots.uv)`` once per frame."""

    def __init__(
        self,
        taught_ids: tuple[int, ...] | list[int],
        taught_uv: ArrayLike,
        intrinsics: Intrinsics,
        settings: TrackerSettings | None = None,
        mount: Mount = PAPER_MOUNT,
    ) -> None:
        self.taught_ids = tuple(int(i) for i in taught_ids)
        self.taught_uv = np.asarray(taught_uv, float).reshape(-1, 2)
        if len(self.taught_ids) != self.taught_uv.shape[0]:
            raise ConfigError("tracker: taught ids and pixels differ in number")
        self.intrinsics = intrinsics
        self.settings = settings or TrackerSettings()
        self.mount = mount  # the model is its level camera's (module docstring)
        self._m_star = level_m_from_pixels(self.taught_uv, intrinsics, mount)
        if not np.isfinite(self._m_star).all():
            raise ConfigError("tracker: a taught point has no image point in the [mount]'s level camera")
        self._m_star_rows = self._m_star.tolist()
        self._index = {i: k for k, i in enumerate(self.taught_ids)}
        # each track's pixel and last frame-to-frame motion, (u, v) in plain floats: for 4-16 tracks
        # numpy's per-call overhead costs more than the arithmetic
        self._uv: dict[int, tuple[float, float]] = {}
        self._vel: dict[int, tuple[float, float]] = {}
        self.identifications = 0  # full (re)identifications that succeeded
        self._frame = 0
        self._failed: _FailedAttempt | None = None
        # m* prepared per set of tracked ids, shared with an outlier rejector of the same taught image
        self._targets = taught_targets(self.taught_ids, self.taught_uv, intrinsics, mount)

    def reset(self) -> None:
        self._uv.clear()
        self._vel.clear()

    def follow(self, ids: tuple[int, ...], uv: ArrayLike) -> None:
        """Set the tracks to where another tracker (KLT) followed them, at rest; unknown ids are ignored."""
        rows = np.asarray(uv, float).reshape(-1, 2).tolist()
        self._uv = {int(i): (rows[k][0], rows[k][1]) for k, i in enumerate(ids) if int(i) in self._index}
        self._vel = dict.fromkeys(self._uv, (0.0, 0.0))

    def update(self, det_uv: ArrayLike) -> Tracks:
        det_uv = np.asarray(det_uv, float).reshape(-1, 2)
        matched = self._match(det_uv) if self._uv else {}
        reidentified = False
        self._frame += 1
        if len(matched) < 3:  # no model: identify afresh, else keep following what is left
            found = self._identify(det_uv) if self._may_retry(det_uv.shape[0]) else {}
            reidentified = bool(found)
            matched = found or matched
        else:
            matched, reidentified = self._complete(matched, det_uv)
        rows = det_uv.tolist()
        new_uv = {i: (rows[j][0], rows[j][1]) for i, j in matched.items()}
        old = {} if reidentified else self._uv
        self._vel = {i: (u - old[i][0], v - old[i][1]) if i in old else (0.0, 0.0) for i, (u, v) in new_uv.items()}
        self._uv = new_uv
        ids = tuple(sorted(new_uv))
        uv = np.array([new_uv[i] for i in ids], dtype=float).reshape(-1, 2)
        return Tracks(ids, uv, reidentified, tuple(matched[i] for i in ids))

    def predict(self) -> Prediction:
        """The tracks' ids (ascending) and where constant velocity puts them in the next frame."""
        ids = tuple(sorted(self._uv))
        return Prediction(ids, self._predicted(ids))

    def _predicted(self, ids: tuple[int, ...] | list[int]) -> NDArray[np.float64]:
        uv, vel = self._uv, self._vel  # (the same keys)
        return np.array([(uv[i][0] + vel[i][0], uv[i][1] + vel[i][1]) for i in ids], float).reshape(-1, 2)

    def update_near(self, ids: tuple[int, ...], predicted: ArrayLike, uv: ArrayLike) -> Tracks | None:
        """This frame's tracks from each track's own measurement near its prediction (``dots_near``).

        ``ids`` and ``predicted`` are ``predict()``'s, ``uv`` (K, 2) the measurements (NaN: not
        found). None, with the tracks left as they were, when the frame needs a full detection
        (``update``): a track was not found, landed outside its gate (the same gate as ``update``'s:
        at most ``gate_px`` and 0.45x the smallest distance between two predictions, so two ids
        never swap), or is off the planar-motion model of the others by more than ``tol_px``
        (transfer error in undistorted pixels); also with fewer than 4 tracks (3 always fit).
        """
        uv = np.array(uv, float).reshape(-1, 2)  # a copy: Tracks.uv is not the caller's array
        n = len(ids)
        if n < 4 or uv.shape[0] != n or ids != tuple(sorted(self._uv)):
            return None
        # plain floats: for 4-16 tracks numpy's per-call overhead costs more than the arithmetic
        pred = np.asarray(predicted, float).reshape(-1, 2).tolist()
        meas = uv.tolist()
        if len(pred) != n:
            return None
        gap2 = min((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 for k, a in enumerate(pred) for b in pred[k + 1 :])
        gate = min(self.settings.gate_px, 0.45 * math.sqrt(gap2))
        for (pu, pv), (u, v) in zip(pred, meas, strict=True):
            if not (u - pu) ** 2 + (v - pv) ** 2 <= gate * gate:  # also False for NaN: not found
                return None
        fit = self._targets.fit_pixels(ids, uv)  # the outlier rejector fits these same points next
        if fit is None or max(fit.errors_px) > self.settings.identify.tol_px:
            return None
        self._frame += 1
        old = self._uv
        self._vel = {i: (u - old[i][0], v - old[i][1]) for i, (u, v) in zip(ids, meas, strict=True)}
        self._uv = {i: (u, v) for i, (u, v) in zip(ids, meas, strict=True)}
        return Tracks(ids, uv)

    def _may_retry(self, n_det: int) -> bool:
        """After a failed identification, retry when the detection count changes or every few frames."""
        failed = self._failed
        if failed is None:
            return True
        return n_det != failed.detections or self._frame - failed.frame >= self.settings.retry_frames

    def _identify(self, det_uv: NDArray[np.float64]) -> dict[int, int]:
        found = identify_dots(
            det_uv, self.taught_ids, self.taught_uv, self.intrinsics, self.settings.identify, self.mount
        )
        if found is None:
            self._failed = _FailedAttempt(self._frame, det_uv.shape[0])
            return {}
        self._failed = None
        self.identifications += 1
        return dict(zip(found.ids, found.det_index, strict=True))

    def _match(self, det_uv: NDArray[np.float64]) -> dict[int, int]:
        """Greedy nearest matches of predicted tracks to detections inside non-overlapping gates."""
        ids = list(self._uv)
        pred = self._predicted(ids)
        gate = self.settings.gate_px
        if len(ids) > 1:
            gaps = np.linalg.norm(pred[:, None] - pred[None, :], axis=-1)
            gaps[np.diag_indices(len(ids))] = np.inf
            gate = min(gate, 0.45 * float(gaps.min()))
        assignment = assign_nearest(pred, det_uv, gate) if det_uv.size else np.full(len(ids), -1)
        return {ids[k]: int(j) for k, j in enumerate(assignment) if j >= 0}

    def _complete(self, matched: dict[int, int], det_uv: NDArray[np.float64]) -> tuple[dict[int, int], bool]:
        """Reject tracks that left the model, and re-identify missing ids among unmatched detections."""
        tol = self.settings.identify.tol_px
        matched = dict(matched)
        m_det = level_m_from_pixels(det_uv, self.intrinsics, self.mount)
        while True:
            ids = tuple(matched)
            fit = self._targets.fit(ids, m_det[list(matched.values())])
            if fit is None or not self._in_front(fit.h):
                return matched, False
            errors = fit.errors_px
            worst = max(range(len(errors)), key=errors.__getitem__)
            if errors[worst] <= tol or len(matched) <= 4:
                break
            del matched[ids[worst]]
        missing = [k for k, i in enumerate(self.taught_ids) if i not in matched]
        if not missing or len(matched) == det_uv.shape[0]:
            return matched, False
        m_pred, _ = predicted_points(np.array(fit.h), self._m_star[missing])
        pred_uv = pixels_from_level_m(m_pred, self.intrinsics, self.mount)
        unmatched = np.ones(det_uv.shape[0], dtype=bool)
        unmatched[list(matched.values())] = False
        free = np.flatnonzero(unmatched)
        extra = assign_nearest(pred_uv, det_uv[free], tol)
        added = False
        for k, j in zip(missing, extra, strict=True):
            if j >= 0:
                matched[self.taught_ids[k]] = int(free[j])
                added = True
        return matched, added

    def _in_front(self, h: TopRows) -> bool:
        """``physical`` of one model in plain floats: every taught point in front, det H > 0."""
        h00, h01, h02, h10, h11, _ = h
        if not h00 * h11 - h01 * h10 > 1e-9:
            return False
        return all(h00 + h01 * y + h02 * z > 1e-6 for _, y, z in self._m_star_rows)
