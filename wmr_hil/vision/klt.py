"""Pyramidal Lucas-Kanade tracking of identified points between full detections.

A detection (markers, dots) costs milliseconds to tens of milliseconds per frame; following the same
points with ``cv2.calcOpticalFlowPyrLK`` costs a fraction of that. ``Tracker`` runs the detector every
``detect_every`` frames, or at once when tracking lost points, and tracks in between, keeping the
detector's ids. A point is kept only if tracking it back from the new frame to the previous one lands
within ``fb_max_px`` of where it started (forward-backward check: catches points that slid along an
edge or onto an occluder).

KLT drifts slowly (each frame adds a small error to a point); the periodic detection resets it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import ConfigError
from wmr_hil.vision.points import ImagePoints

#: A detector: a mono8 frame -> identified points.
Detector = Callable[[NDArray[np.uint8]], ImagePoints]


@dataclass(frozen=True)
class KltSettings:
    """[klt]: when to detect and how to track.

    detect_every: run the detector on every n-th frame (1: every frame, no tracking).
    min_kept_fraction: after tracking, detect again in the same frame if fewer than this fraction of
        the last detection's points survive (1.0: any lost point triggers a detection).
    win_size, max_level: LK window side (px) and pyramid levels above the full image.
    fb_max_px: largest forward-backward error of a kept point.
    """

    detect_every: int = 10
    min_kept_fraction: float = 1.0
    win_size: int = 21
    max_level: int = 3
    max_iterations: int = 30
    epsilon: float = 0.01
    fb_max_px: float = 0.5

    def __post_init__(self) -> None:
        if self.detect_every < 1:
            raise ConfigError("[klt] detect_every must be at least 1")
        if not 0.0 <= self.min_kept_fraction <= 1.0:
            raise ConfigError("[klt] min_kept_fraction must be in [0, 1]")
        if self.win_size < 5 or self.win_size % 2 == 0:
            raise ConfigError("[klt] win_size must be odd and at least 5")
        if self.max_level < 0 or self.fb_max_px <= 0:
            raise ConfigError("[klt] max_level must be >= 0 and fb_max_px > 0")


def track_points(
    previous: NDArray[np.uint8], current: NDArray[np.uint8], points: ImagePoints, settings: KltSettings
) -> ImagePoints:
    """``points`` of frame ``previous`` followed into frame ``current`` (LK forward, then backward);
    the points that fail either pass, leave the image or miss the forward-backward check are dropped."""
    if len(points) == 0:
        return points
    p0 = points.uv.astype(np.float32).reshape(-1, 1, 2)
    params = {
        "winSize": (settings.win_size, settings.win_size),
        "maxLevel": settings.max_level,
        "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, settings.max_iterations, settings.epsilon),
    }
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(previous, current, p0, None, **params)
    p0b, st0, _ = cv2.calcOpticalFlowPyrLK(current, previous, p1, None, **params)
    fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
    uv = p1.reshape(-1, 2).astype(np.float64)
    h, w = current.shape[:2]
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] <= h - 1)
    keep = (st1.ravel() == 1) & (st0.ravel() == 1) & (fb <= settings.fb_max_px) & inside
    return ImagePoints(tuple(i for i, k in zip(points.ids, keep, strict=True) if k), uv[keep])


@dataclass(frozen=True)
class TrackerOutput:
    """One frame's points and how they were obtained (``detected``: by the detector, else by KLT)."""

    points: ImagePoints
    detected: bool


class Tracker:
    """Detect every N frames or when points are lost, KLT in between. Feed frames in capture order."""

    def __init__(self, detector: Detector, settings: KltSettings) -> None:
        self._detect = detector
        self.settings = settings
        self._previous: NDArray[np.uint8] | None = None
        self._points = ImagePoints.empty()
        self._detected_count = 0
        self._since_detection = 0
        self._last_seq: int | None = None
        self.detections = 0  # frames the detector ran on: the scheduled ones plus the redetections
        self.redetections = 0  # detections off the schedule: tracking lost points, or had none to track
        self.frames = 0

    def reset(self) -> None:
        """Forget the tracked points: the next frame is detected (after a gap in the frames)."""
        self._previous = None
        self._points = ImagePoints.empty()

    def keep(self, points: ImagePoints) -> None:
        """Track only ``points`` from now on (e.g. after outliers were removed): a lost point counts
        against ``min_kept_fraction`` and makes the next frame a detection."""
        self._points = points

    def _scheduled(self, seq: int | None) -> bool:
        """Is a detection due? Every ``detect_every`` frames; with sequence numbers, whenever ``seq``
        reaches or passes a multiple of ``detect_every`` (a replay started anywhere then detects on
        the same frames as the live run did)."""
        n = self.settings.detect_every
        if seq is None:
            return self._since_detection + 1 >= n
        last, self._last_seq = self._last_seq, seq
        return last is None or seq // n != last // n or seq <= last

    def update(self, image: NDArray[np.uint8], seq: int | None = None) -> TrackerOutput:
        """This frame's points; ``seq`` (the frame's sequence number) schedules the detections by it."""
        self.frames += 1
        s = self.settings
        scheduled = self._scheduled(seq)
        due = self._previous is None or len(self._points) == 0 or scheduled
        if not due:
            tracked = track_points(self._previous, image, self._points, s)
            if len(tracked) >= max(1, s.min_kept_fraction * self._detected_count):
                self._previous, self._points = image, tracked
                self._since_detection += 1
                return TrackerOutput(tracked, detected=False)
        points = self._detect(image)
        self.detections += 1
        if not scheduled and self.detections > 1:  # (the first frame's is the schedule's too)
            self.redetections += 1
        self._previous, self._points = image, points
        self._detected_count = len(points)
        self._since_detection = 0
        return TrackerOutput(points, detected=True)
