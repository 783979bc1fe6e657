"""Dark dots on a bright board, found over the whole frame: ``detect_dots``.

Threshold (``dark_level``), 8-connected blobs (their outer contours: ~0.1 ms on 640x480 where
``connectedComponentsWithStats`` takes ~2.5 ms), the gates and the intensity-weighted centroid of
``dot_blobs`` over each blob's padded box. Known dots are measured more cheaply in windows around
their predictions (``dot_measurement.dots_near``: the same centroids).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr_hil.vision.dot_blobs import (
    Box,
    DotDetectorSettings,
    Dots,
    as_mono8,
    blob_area,
    box_passes,
    dark_level,
    weighted_centroids,
)


def detect_dots(image: NDArray[np.uint8], settings: DotDetectorSettings | None = None) -> Dots:
    """Subpixel centroids of the dark, dot-shaped blobs of a mono8 image (see ``dot_blobs``)."""
    s = settings or DotDetectorSettings()
    img = as_mono8(image, "detect_dots")
    h, w = img.shape
    level = dark_level(img, s)
    _, binary = cv2.threshold(img, level, 255, cv2.THRESH_BINARY_INV)
    # Outer contours (8-connected blobs) cost ~0.1 ms on 640x480 where connectedComponentsWithStats
    # takes ~2.5 ms: the blobs are then measured on their boxes only.
    # RETR_CCOMP puts every blob's outer boundary at the top level, also a dot inside a hole of a
    # larger blob (the board is a hole in the dark surroundings when the threshold falls between them).
    # CHAIN_APPROX_SIMPLE keeps the corners of straight runs only: the same boxes and filled contours
    # as every boundary pixel (CHAIN_APPROX_NONE) gives, ~20% faster on 640x480.
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    max_area = s.max_area_fraction * h * w
    patches, area, side = [], [], []
    for contour, parent in zip(contours, hierarchy[0, :, 3].tolist() if contours else (), strict=True):
        if parent >= 0:  # the boundary of a hole
            continue
        box = Box(*cv2.boundingRect(contour))
        if not box_passes(box, h, w, s, max_area):
            continue
        blob = blob_area(binary, (0, 0), contour, box, s, max_area, (h, w))
        if blob is not None:
            patches.append(blob.patch)
            area.append(blob.area)
            side.append(max(box.w, box.h))
    kept = [(j, c) for j, c in enumerate(weighted_centroids(img, level, patches)) if c is not None]
    return Dots(
        np.array([c for _, c in kept], float).reshape(-1, 2),
        np.array([area[j] for j, _ in kept], np.int64),
        np.array([side[j] for j, _ in kept], np.int64),
        level,
    )
