"""Frames -> the target's identified points, as the camera process publishes them.

    detector (every ``detect_every`` frames) --KLT in between--> outlier rejection --> ImagePoints

A ``TargetDetector`` finds the target's points with their ids in one frame: ``DotTargetDetector``
(``detect_dots`` + ``DotTracker``, whose ids are the taught points') or ``MarkerDetector`` (ArUco /
AprilTag corners, ids 4 * marker id + corner); once ``DotTargetDetector`` tracks 4 dots it measures them
in windows around their predictions (``dots_near``, ``DotWindows``) and detects over the whole frame
only when that fails or a taught dot is missing. ``TargetPipeline`` runs it through the KLT ``Tracker``
(``wmr_hil.vision.klt``) and hands what tracking produced back to the detector (``follow``), so the dot
tracker's gates start from where KLT left the points; then ``reject_outliers``
(``wmr_hil.vision.outliers``; an ``OutlierRejector`` prepares the taught side once) drops every point
without a taught counterpart or off the planar homography to the taught image. A rejected point is also
dropped from the KLT tracks, so the next frame is detected afresh. When no consensus is found at all,
nothing is published (empty points): the servo stops rather than act on points that disagree.

Everything is deterministic for a given sequence of frames and sequence numbers (RANSAC is seeded,
KLT's detection schedule follows the frame sequence numbers), which is what ``wmr-hil replay
--check`` relies on. A dot's centroid is the same in its window as in a full detection, from the
frame alone, so a replay started anywhere gives the live run's centroids (a dot coming back into
view may be picked up a few frames apart: up to ``DotWindows.full_every``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import ConfigError, TooFewPointsError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount
from wmr_hil.vision.dot_blobs import DotDetectorSettings
from wmr_hil.vision.dot_detection import detect_dots
from wmr_hil.vision.dot_measurement import dots_near
from wmr_hil.vision.dot_tracking import DotTracker, Tracks
from wmr_hil.vision.klt import KltSettings, Tracker
from wmr_hil.vision.outliers import OutlierRejector, OutlierSettings
from wmr_hil.vision.points import ImagePoints


class TargetDetector(Protocol):
    """One frame's identified target points; told where tracking took them in between."""

    def detect(self, image: NDArray[np.uint8]) -> ImagePoints: ...

    def follow(self, points: ImagePoints) -> None: ...


@dataclass(frozen=True)
class DotWindows:
    """Following known dots in small windows between full detections (``dots_near``).

    enabled: False runs ``detect_dots`` over the whole frame every time.
    margin_px: how far (px) a dot may land from its constant-velocity prediction and still be found
        in its window; further, or lost, or off the model, the frame is detected in full at once.
    full_every: while some taught dot is not tracked (out of view, occluded), every n-th frame is a
        full detection that looks for it (with all of them tracked a full pass finds nothing new).
    """

    enabled: bool = True
    margin_px: float = 4.0
    full_every: int = 8

    def __post_init__(self) -> None:
        if self.margin_px <= 0 or self.full_every < 1:
            raise ConfigError(
                f"dot windows: margin_px > 0 and full_every >= 1, got {self.margin_px}, {self.full_every}"
            )


class DotTargetDetector:
    """Dots: subpixel centroids (``detect_dots``) identified with the taught points (``DotTracker``).

    Once at least 4 dots are tracked, each frame measures them in windows around their predictions
    (``dots_near``: the same centroids as a full detection, ~5x cheaper) and the tracker checks them
    (``DotTracker.update_near``); a frame where that fails is detected in full at once, and so is the
    frame after ``follow`` (someone else moved the tracks).
    """

    def __init__(self, settings: DotDetectorSettings, tracker: DotTracker, windows: DotWindows | None = None) -> None:
        self.settings = settings
        self.tracker = tracker
        self.windows = windows or DotWindows()
        self.full_detections = 0  # frames detected over the whole image
        self.window_frames = 0  # frames measured in windows only
        self._side: dict[int, int] = {}  # each track's last bounding-box side: its next window's size
        self._windows_ok = False
        self._since_full = 0

    def detect(self, image: NDArray[np.uint8]) -> ImagePoints:
        tracks = self._in_windows(image) if self._windows_ok else None
        if tracks is None:
            tracks = self._in_full(image)
        return ImagePoints(tracks.ids, tracks.uv)

    def _in_windows(self, image: NDArray[np.uint8]) -> Tracks | None:
        w = self.windows
        ids, predicted = self.tracker.predict()
        if len(ids) < len(self.tracker.taught_ids) and self._since_full + 1 >= w.full_every:
            return None  # time to look for the missing dots
        near = dots_near(image, predicted, [self._side[i] for i in ids], self.settings, w.margin_px)
        tracks = self.tracker.update_near(ids, predicted, near.uv)
        if tracks is None:
            return None
        self._side = dict(zip(ids, near.side.tolist(), strict=True))
        self._since_full += 1
        self.window_frames += 1
        return tracks

    def _in_full(self, image: NDArray[np.uint8]) -> Tracks:
        dots = detect_dots(image, self.settings)
        tracks = self.tracker.update(dots.uv)
        sides = dots.side.tolist()
        self._side = {i: sides[j] for i, j in zip(tracks.ids, tracks.det_index, strict=True)}
        self._windows_ok = self.windows.enabled and len(tracks.ids) >= 4
        self._since_full = 0
        self.full_detections += 1
        return tracks

    def follow(self, points: ImagePoints) -> None:
        self.tracker.follow(points.ids, points.uv)
        self._windows_ok = False


@dataclass(frozen=True)
class PipelineOutput:
    """One frame's published points, whether the detector ran, and how many points were rejected."""

    points: ImagePoints
    detected: bool
    rejected: int


class TargetPipeline:
    """Detector + KLT + outlier rejection against the taught image. ``update`` once per frame, in order."""

    def __init__(
        self,
        detector: TargetDetector,
        klt: KltSettings,
        taught: ImagePoints,
        intrinsics: Intrinsics,
        outliers: OutlierSettings | None = None,
        mount: Mount = PAPER_MOUNT,  # the outlier check fits its level camera's homography
    ) -> None:
        self.detector = detector
        self.tracker = Tracker(detector.detect, klt)
        self.taught = taught
        self.intrinsics = intrinsics
        self.outliers = outliers
        self.rejected = 0  # points dropped by outlier rejection, in total
        self._taught_ids = frozenset(taught.ids)
        self._reject = OutlierRejector(taught, intrinsics, outliers, mount) if outliers is not None else None

    def update(self, image: NDArray[np.uint8], seq: int | None = None) -> PipelineOutput:
        out = self.tracker.update(image, seq)
        points = out.points
        if not out.detected:
            self.detector.follow(points)
        taught = [i in self._taught_ids for i in points.ids]
        kept = points if all(taught) else points.subset(taught)
        if self._reject is not None and len(kept) >= 3:
            try:
                kept = self._reject.kept(kept)
            except TooFewPointsError:
                kept = ImagePoints.empty()
        rejected = len(points) - len(kept)
        if rejected:
            self.rejected += rejected
            self.tracker.keep(kept)
            self.detector.follow(kept)
        return PipelineOutput(kept, out.detected, rejected)
