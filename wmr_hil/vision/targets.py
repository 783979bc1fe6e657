"""Frames -> the target's identified points, as the camera process publishes them.

    detector (every ``detect_every`` frames) --KLT in between--> outlier rejection --> ImagePoints

A ``TargetDetector`` finds the target's points with their ids in one frame: ``DotTargetDetector``
(``detect_dots`` + ``DotTracker``, whose ids are the taught points') or ``MarkerDetector`` (ArUco /
AprilTag corners, ids 4 * marker id + corner). ``TargetPipeline`` runs it through the KLT ``Tracker``
(``wmr_hil.vision.klt``) and hands what tracking produced back to the detector (``follow``), so the
dot tracker's gates start from where KLT left the points; then ``reject_outliers``
(``wmr_hil.vision.outliers``) drops every point without a taught counterpart or off the planar
homography to the taught image. A rejected point is also dropped from the KLT tracks, so the next
frame is detected afresh. When no consensus is found at all, nothing is published (empty points):
the servo stops rather than act on points that disagree.

Everything is deterministic for a given sequence of frames and sequence numbers (RANSAC is seeded,
KLT's detection schedule follows the frame sequence numbers), which is what ``wmr-hil replay
--check`` relies on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import TooFewPointsError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.vision.dots import DotDetectorSettings, DotTracker, detect_dots
from wmr_hil.vision.klt import KltSettings, Tracker
from wmr_hil.vision.outliers import OutlierSettings, reject_outliers
from wmr_hil.vision.points import ImagePoints


class TargetDetector(Protocol):
    """One frame's identified target points; told where tracking took them in between."""

    def detect(self, image: NDArray[np.uint8]) -> ImagePoints: ...

    def follow(self, points: ImagePoints) -> None: ...


class DotTargetDetector:
    """Dots: subpixel centroids (``detect_dots``) identified with the taught points (``DotTracker``)."""

    def __init__(self, settings: DotDetectorSettings, tracker: DotTracker) -> None:
        self.settings = settings
        self.tracker = tracker

    def detect(self, image: NDArray[np.uint8]) -> ImagePoints:
        tracks = self.tracker.update(detect_dots(image, self.settings).uv)
        return ImagePoints(tracks.ids, tracks.uv)

    def follow(self, points: ImagePoints) -> None:
        self.tracker.follow(points.ids, points.uv)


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
    ) -> None:
        self.detector = detector
        self.tracker = Tracker(detector.detect, klt)
        self.taught = taught
        self.intrinsics = intrinsics
        self.outliers = outliers
        self.rejected = 0  # points dropped by outlier rejection, in total
        self._taught_ids = frozenset(taught.ids)

    def update(self, image: NDArray[np.uint8], seq: int | None = None) -> PipelineOutput:
        out = self.tracker.update(image, seq)
        points = out.points
        if not out.detected:
            self.detector.follow(points)
        kept = points.subset([i in self._taught_ids for i in points.ids])
        if self.outliers is not None and len(kept) >= 3:
            try:
                kept, _ = reject_outliers(kept, self.taught, self.intrinsics, self.outliers)
            except TooFewPointsError:
                kept = ImagePoints.empty()
        rejected = len(points) - len(kept)
        if rejected:
            self.rejected += rejected
            self.tracker.keep(kept)
            self.detector.follow(kept)
        return PipelineOutput(kept, out.detected, rejected)
