"""Known dots measured in small windows around their predictions: ``dots_near``.

Each dot is measured exactly as ``detect_dots`` measures it (``dot_blobs``: the same level, box,
board pixels and weights), without the passes over the whole image; a dot that is not where
predicted (moved further than the window's margin, merged with something, left the image) is
reported not found. ``dots_near_reference`` is the readable implementation, in numpy and OpenCV;
``dots_near`` runs the compiled kernel (``dots_kernel``, numba) where it is installed: the same
output, bit for bit, 4-6x cheaper, and the reference for the cases the kernel hands back.
"""

from __future__ import annotations

import bisect
import functools
import logging
import math
from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.jit import jit_allowed, numba_wanted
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

logger = logging.getLogger(__name__)


def box_at(boxes: list[Box], u: float, v: float) -> int:
    """Which box is the dot predicted at (u, v): the smallest one holding it (a dark background
    around the board can hold it too), else the one whose centre is nearest; the first of equals."""
    best, best_key = 0, None
    for i, (x, y, bw, bh) in enumerate(boxes):
        if x - 0.5 <= u <= x + bw - 0.5 and y - 0.5 <= v <= y + bh - 0.5:
            key = (False, float(bw * bh))
        else:
            key = (True, abs(x + 0.5 * (bw - 1) - u) + abs(y + 0.5 * (bh - 1) - v))
        if best_key is None or key < best_key:
            best, best_key = i, key
    return best


def dots_near(
    image: NDArray[np.uint8],
    predicted_uv: ArrayLike,
    side: ArrayLike,
    settings: DotDetectorSettings | None = None,
    margin_px: float = 4.0,
) -> Dots:
    """Each predicted dot (K, 2) measured in a window around it: the centroid ``detect_dots`` gives,
    at a fraction of its cost (no pass over the whole image); uv NaN (area, side 0) where not found.

    ``side`` (K,) is each dot's last bounding-box side (``Dots.side``). The window is that box around
    the prediction, padded by ``settings.pad`` and ``margin_px``; the blob taken is the smallest whose
    box holds the prediction, else the nearest. A dot is not found when no blob passes the gates, or
    when its padded box does not fit the window (it moved more than ``margin_px`` from the
    prediction, or grew): a full detection must then measure it. Inside the window the blob is
    measured as ``detect_dots`` measures it, with the frame's own ``dark_level``: the same centroid.

    Computed by the compiled kernel (``dots_kernel``: ~25 us instead of ~115 us for 4 dots at
    260x260, a third of it ``dark_level``) where numba imports and WMR_HIL_NUMBA is not 0 (read once
    per process), else, or for the cases the kernel hands back, by ``dots_near_reference``: the same
    output, bit for bit, either way. The first call builds the kernel (``warm_up``).
    """
    s = settings or DotDetectorSettings()
    img = as_mono8(image, "dots_near")
    pred = np.asarray(predicted_uv, dtype=float).reshape(-1, 2)
    sides = np.asarray(side, dtype=float).reshape(-1)
    if sides.shape[0] != pred.shape[0]:
        raise ValueError(f"dots_near: {pred.shape[0]} predictions but {sides.shape[0]} sides")
    measure = _dots_kernel()
    # a margin of another type (np.float32) would change the reference's rounding of the window
    if measure is not None and type(margin_px) in (float, int):
        h, w = img.shape
        level = dark_level(img, s)
        max_area = s.max_area_fraction * h * w
        uv, area, found_side, status = measure(
            img, pred, sides, level, s.min_area, max_area, s.max_aspect, s.min_fill, s.border, s.pad, margin_px
        )
        if status == 0:  # dots_kernel.DONE; else a case it hands to Python
            return Dots(uv, area, found_side, level)
    return dots_near_reference(img, pred, sides, s, margin_px)


@functools.cache
def _dots_kernel() -> Callable[..., tuple] | None:
    """The compiled ``dots_near`` kernel, or None: WMR_HIL_NUMBA=0, no JIT allowed, numba missing, or
    it failed to build."""
    if not numba_wanted():
        return None
    if not jit_allowed():
        logger.info("dots_near: this process may not make memory executable (no JIT); measuring in Python")
        return None
    try:
        from wmr_hil.vision import dots_kernel
    except (ImportError, OSError) as err:  # OSError: numba's own check for executable memory
        logger.info("dots_near: numba is not available (%s); measuring in Python", err)
        return None
    return dots_kernel.compiled()


def warm_up() -> bool:
    """Compile (or load from numba's cache) the ``dots_near`` kernel and run it once on a tiny image,
    so that the first frame does not pay for it: ~4 s uncached, ~0.3 s from the cache with numba's
    import (a process with a watchdog calls this before it reports ready). True if the kernel is in
    use; cheap once done."""
    img = np.full((24, 24), 220, np.uint8)
    img[9:14, 10:15] = 20
    dots_near(img, [(12.0, 11.0)], [5])
    return _dots_kernel() is not None


class _Window(NamedTuple):
    """One predicted dot's window: the dot's index, its prediction (u, v), the pixels [x0, x1) x [y0, y1)."""

    dot: int
    u: float
    v: float
    x0: int
    y0: int
    x1: int
    y1: int


def dots_near_reference(
    image: NDArray[np.uint8],
    predicted_uv: ArrayLike,
    side: ArrayLike,
    settings: DotDetectorSettings | None = None,
    margin_px: float = 4.0,
) -> Dots:
    """``dots_near`` in Python, numpy and OpenCV: the reference of the compiled kernel, and its fallback."""
    s = settings or DotDetectorSettings()
    img = as_mono8(image, "dots_near")
    h, w = img.shape
    pred = np.asarray(predicted_uv, dtype=float).reshape(-1, 2)
    sides = np.asarray(side, dtype=float).reshape(-1)
    n = pred.shape[0]
    if sides.shape[0] != n:
        raise ValueError(f"dots_near: {n} predictions but {sides.shape[0]} sides")
    level = dark_level(img, s)
    max_area = s.max_area_fraction * h * w
    keep = max(s.pad, 1)  # the padded box (and at least one pixel of board) inside the window
    windows: list[_Window] = []
    for k, ((u, v), sd) in enumerate(zip(pred.tolist(), sides.tolist(), strict=True)):
        if not (math.isfinite(u) and math.isfinite(v)):
            continue
        half = 0.5 * sd + keep + margin_px
        wx0, wy0 = max(int(u - half), 0), max(int(v - half), 0)
        wx1, wy1 = min(int(u + half) + 2, w), min(int(v + half) + 2, h)
        if wx1 - wx0 >= 3 and wy1 - wy0 >= 3:
            windows.append(_Window(k, u, v, wx0, wy0, wx1, wy1))
    nan = math.nan
    uv = [(nan, nan)] * n
    area = [0] * n
    found_side = [0] * n
    if not windows:
        return Dots(np.array(uv, float).reshape(-1, 2), np.zeros(n, np.int64), np.zeros(n, np.int64), level)
    # The windows side by side on one canvas, one never-dark column apart (255: a level is at most
    # 254), thresholded and traced at once: each window's blobs are those it shows alone.
    starts, x = [], 0
    for win in windows:
        starts.append(x)
        x += win.x1 - win.x0 + 1
    canvas = np.full((max(win.y1 - win.y0 for win in windows), x - 1), 255, np.uint8)
    for cx, win in zip(starts, windows, strict=True):
        canvas[: win.y1 - win.y0, cx : cx + win.x1 - win.x0] = img[win.y0 : win.y1, win.x0 : win.x1]
    _, binary = cv2.threshold(canvas, level, 255, cv2.THRESH_BINARY_INV)
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    outer: list[list[tuple[Box, NDArray[np.int32]]]] = [[] for _ in windows]
    for contour, parent in zip(contours, hierarchy[0, :, 3].tolist() if contours else (), strict=True):
        if parent < 0:  # an outer boundary: a blob (in its window's coordinates below)
            box = Box(*cv2.boundingRect(contour))
            outer[bisect.bisect_right(starts, box.x) - 1].append((box, contour))
    patches, which = [], []  # the dots that passed the gates, measured together at the end
    for win, cx, blobs in zip(windows, starts, outer, strict=True):
        if not blobs:
            continue
        wx0, wy0, wx1, wy1 = win.x0, win.y0, win.x1, win.y1
        boxes = [Box(x - cx, y, bw, bh) for (x, y, bw, bh), _ in blobs]
        j = box_at(boxes, win.u - wx0, win.v - wy0) if len(boxes) > 1 else 0
        bx, by, bw, bh = boxes[j]
        if (
            (bx < keep and wx0 > 0)
            or (by < keep and wy0 > 0)
            or (bx + bw > wx1 - wx0 - keep and wx1 < w)
            or (by + bh > wy1 - wy0 - keep and wy1 < h)
        ):
            continue  # cut by the window: not where predicted, or larger than before
        box = Box(bx + wx0, by + wy0, bw, bh)
        if not box_passes(box, h, w, s, max_area):
            continue
        # another blob's box reaching into the padded box needs this blob's own mask (drawn); else
        # every dark pixel there is this blob's
        px0, py0, px1, py1 = bx - s.pad, by - s.pad, bx + bw + s.pad, by + bh + s.pad
        apart = all(
            x >= px1 or y >= py1 or x + xw <= px0 or y + yh <= py0 for i, (x, y, xw, yh) in enumerate(boxes) if i != j
        )
        # the canvas seen from the image: its pixel (wx0 - cx, wy0) there is this window's first
        _, contour = blobs[j]
        blob = blob_area(binary, (wx0 - cx, wy0), None if apart else contour, box, s, max_area, (h, w))
        if blob is not None:
            patches.append(blob.patch)
            which.append(win.dot)
            area[win.dot] = blob.area
            found_side[win.dot] = max(bw, bh)
    for k, centroid in zip(which, weighted_centroids(img, level, patches), strict=True):
        if centroid is None:
            area[k] = found_side[k] = 0
        else:
            uv[k] = centroid
    return Dots(np.array(uv, float).reshape(-1, 2), np.array(area, np.int64), np.array(found_side, np.int64), level)
