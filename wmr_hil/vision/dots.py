"""Dark dots on a bright board: subpixel centroids, and ids that stay those of the taught points.

Detection (``detect_dots``): threshold (``dark_level``: Otsu's of a grid of the frame, or a fixed grey
level), 8-connected blobs (their outer contours: ~0.1 ms on 640x480 where
``connectedComponentsWithStats`` takes ~2.5 ms), gates on area, bounding-box aspect, fill (area over
box) and distance to the image border (a clipped dot has a biased centroid, so it is dropped); then,
over each blob's box padded by a few pixels, the intensity-weighted centroid with weights max(0, b - 3 s
- I) where b and s are the median and MAD-sigma of the box's board (below-threshold) pixels. Pixels of
other blobs are excluded. A symmetric blurred dot keeps its centroid under any monotonic weight, so the
threshold only decides which pixels count, not where the centre is.

Following (``dots_near``): known dots measured in small windows around their predicted positions,
exactly as ``detect_dots`` measures them (the same level, box, board pixels and weights), without
the passes over the whole image; a dot that is not where predicted (moved further than the window's
margin, merged with something, left the image) is reported not found. Compiled with numba
(``dots_kernel``) where it is installed: the same output, bit for bit, 4-6x cheaper.

Identification (``identify_dots``): which detection is which taught point. The robot moves in a plane
and the camera only yaws, so the Euclidean homography has H's Z row = [0, 0, 1] (Fang et al. 2002,
eq. (11)): with m = [1, m_y, m_z] (eq. 2) of the current image and m* of the taught image,

    m_y (H_X . m*) - H_Y . m* = 0,        m_z (H_X . m*) = m_z*          (x_i / x_i* = H_X . m*)

are linear in the six unknowns H_X, H_Y (3 each): three correspondences fix them. Every ordered
triple of detections is tried against the triples of taught points, largest triangles first (pairs
that break the sign of m_z or a triangle's orientation, both kept by planar motion in front of the
board, are skipped; the rest solved at once as a batch of 6x6 systems); each candidate predicts every
taught point and scores those landing within ``tol_px`` of a detection, then their rms residual.
Candidates must be physical: every taught point in front (x_i/x_i* > 0) and det H > 0 (det H = d/d*:
the camera stays on the board's front side; a mirrored assignment has det H < 0). The best candidate
is refitted to all its inliers.

Limits: it needs calibrated intrinsics (the model lives in normalized coordinates) and at least 4
visible points (3 always fit exactly). With only 4 points the fourth is the only check, so clutter
near the board can, rarely, fit a wrong assignment within ``tol_px``: more dots make it robust. The
six-parameter model is looser than a planar motion (it does not force H - R to rank one), so a
pattern with a symmetry (a grid seen with one column out of view: a sideways shift by one spacing
explains it as well) is ambiguous: when a second, different assignment explains as many points
about as well (rms within max(3x the best's, 0.3 px)), identification refuses (returns None)
instead of guessing, and the tracker retries on the next frame. Targets with every point at camera
height (m_z* = 0) leave the scale of H unfixed and are refused too.

Tracking (``DotTracker``): after identification, each frame predicts every track at constant velocity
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
"""

from __future__ import annotations

import bisect
import functools
import itertools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels, pixels_from_m
from wmr_hil.geometry.homography import TopRows
from wmr_hil.jit import jit_allowed, numba_wanted
from wmr_hil.vision.outliers import taught_targets

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DotDetectorSettings:
    """Thresholding and gates of ``detect_dots``. Areas in pixels, the threshold in grey levels."""

    threshold: int = 0  # 0: Otsu per frame; else dots are the pixels darker than this
    min_area: int = 5
    max_area_fraction: float = 0.02  # of the image
    max_aspect: float = 4.0  # longer over shorter bounding-box side
    min_fill: float = 0.4  # area over bounding-box area (a disc: pi/4)
    border: int = 1  # blobs whose box comes this close to the image border are dropped
    pad: int = 2  # pixels around a blob's box for its weighted centroid

    def __post_init__(self) -> None:
        if not 0 <= self.threshold <= 255:
            raise ConfigError(f"threshold must be 0 (Otsu) or a grey level 1..255, got {self.threshold}")
        if self.min_area < 1 or not 0 < self.max_area_fraction <= 1:
            raise ConfigError("min_area must be >= 1 and max_area_fraction in (0, 1]")
        if self.max_aspect < 1 or not 0 <= self.min_fill <= 1 or self.border < 0 or self.pad < 0:
            raise ConfigError("max_aspect >= 1, min_fill in [0, 1], border >= 0 and pad >= 0 are required")


@dataclass(frozen=True)
class Dots:
    """Detected dots of one frame: subpixel centroids (K, 2) in pixels (u right, v down) and areas."""

    uv: NDArray[np.float64]
    area: NDArray[np.int64]
    side: NDArray[np.int64]  # the longer side of each blob's bounding box (px): the next window's size
    level: int  # grey level at or below which a pixel counted as dark (Otsu's, or the fixed threshold)

    def __len__(self) -> int:
        return int(self.uv.shape[0])


def _mono8(image: NDArray[np.uint8], who: str) -> NDArray[np.uint8]:
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"{who} needs a mono8 (H, W) uint8 image, got {img.dtype} {img.shape}")
    return img


#: Pixels (about) that Otsu's threshold is computed from: a regular grid of the image.
OTSU_SAMPLES = 4096


def dark_level(image: NDArray[np.uint8], settings: DotDetectorSettings | None = None) -> int:
    """The grey level at or below which a pixel is dark: the fixed threshold's, or Otsu's of a grid.

    Otsu's threshold is taken from every k-th row and column (about ``OTSU_SAMPLES`` pixels): the
    histogram of the whole image costs 30-120 us, this 5-15 us, and the level decides only which
    pixels count, not where a centre is. Computed from the frame alone, so a frame's dots do not
    depend on the frames before it (``dots_near`` and ``detect_dots`` agree; a replay started
    anywhere reproduces the live run)."""
    s = settings or DotDetectorSettings()
    if s.threshold:
        return s.threshold - 1
    img = _mono8(image, "dark_level")
    k = max(1, math.isqrt(img.size // OTSU_SAMPLES))
    grid = np.ascontiguousarray(img[::k, ::k]) if k > 1 else img
    level, _ = cv2.threshold(grid, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    return int(level)


def _box_passes(x: int, y: int, bw: int, bh: int, h: int, w: int, s: DotDetectorSettings, max_area: float) -> bool:
    """The bounding-box gates: size, aspect, and distance to the image border (a clipped dot is biased)."""
    b = s.border
    return not (
        bw * bh < s.min_area
        or bw * bh * s.min_fill > max_area
        or max(bw, bh) > s.max_aspect * min(bw, bh)
        or x < b
        or y < b
        or x + bw > w - b
        or y + bh > h - b
    )


def _blob_area(
    binary: NDArray[np.uint8],
    origin: tuple[int, int],
    contour: NDArray[np.int32] | None,
    box: tuple[int, int, int, int],
    s: DotDetectorSettings,
    max_area: float,
    shape: tuple[int, int],
) -> tuple[int, _Patch] | None:
    """One blob's area and the patch its centroid is weighed over (``_Patch``); None if the blob
    fails the area or fill gate.

    ``box`` (x, y, w, h) is the blob's bounding box in image pixels; ``binary`` the dark mask of the
    image or of a window of it whose top-left pixel is ``origin`` (x, y) and which holds the padded
    box. ``contour`` (in ``binary``'s coordinates) tells the blob from others inside the padded box;
    None when the window holds no other blob (then the whole mask is the blob's: no drawing needed).
    """
    h, w = shape
    x, y, bw, bh = box
    x0, y0 = max(x - s.pad, 0), max(y - s.pad, 0)
    x1, y1 = min(x + bw + s.pad, w), min(y + bh + s.pad, h)
    ox, oy = origin
    dark = binary[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
    n_dark = cv2.countNonZero(dark)
    others = None
    if contour is None:
        area = n_dark
    else:
        mine = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.drawContours(mine, [contour], 0, 255, thickness=cv2.FILLED, offset=(ox - x0, oy - y0))
        area = cv2.countNonZero(mine & dark)
        if area != n_dark:
            others = dark > mine  # dark, not this blob's (255 > 0)
    if area < s.min_area or area > max_area or area < s.min_fill * bw * bh:
        return None
    return area, ((x0, y0, x1, y1), (x1 - x0) * (y1 - y0) - n_dark, others)


#: A blob's padded box (x0, y0, x1, y1), how many board (not dark) pixels it holds, and the pixels
#: of other blobs there (a mask of the box; None: there are none).
_Patch = tuple[tuple[int, int, int, int], int, "NDArray[np.bool_] | None"]


@functools.lru_cache(maxsize=64)
def _moment_grid(h: int, w: int) -> NDArray[np.float64]:
    """Rows [1, x, y] of an (h, w) patch's pixels, row-major (h * w, 3): weights @ it = m00, m10, m01."""
    y, x = np.divmod(np.arange(h * w, dtype=float), w)
    grid = np.stack([np.ones(h * w), x, y], axis=1)
    grid.flags.writeable = False
    return grid


def _weighted_centroids(img: NDArray[np.uint8], level: int, patches: list[_Patch]) -> list[tuple[float, float] | None]:
    """The intensity-weighted centroid (u, v) of each blob over its patch (``_Patch``), the pixels of
    other blobs excluded; None where every weight is 0.

    Weights max(0, b - 3 s - I) in float32 (b - 3 s rounded to float32, then exact) where b and s are
    the median and MAD-sigma (1.4826 x the median absolute deviation from b) of the patch's board
    pixels (I > ``level``), or b = the patch's brightest pixel and s = 0 with fewer than 8 of them.
    All patches at once, each in a row of one inf-padded stack (numpy's per-call overhead costs more
    than the arithmetic on patches this small). The weights of a patch are multiples of one power of
    two, so their moments m00, m10, m01 are exact in any order of summation (cv2.moments' values).
    """
    n = len(patches)
    if n == 0:
        return []
    hm = max(y1 - y0 for (_, y0, _, y1), _, _ in patches)
    wm = max(x1 - x0 for (x0, _, x1, _), _, _ in patches)
    stack = np.empty((n, hm, wm))
    stack.fill(np.inf)  # inf: outside a patch, or another blob's pixel
    for j, ((x0, y0, x1, y1), _, others) in enumerate(patches):
        view = stack[j, : y1 - y0, : x1 - x0]
        view[...] = img[y0:y1, x0:x1]
        if others is not None:
            view[others] = np.inf
    flat = stack.reshape(n, hm * wm)
    board = np.where(flat > level, flat, np.inf)  # each row: its board pixels, then inf
    board.sort(axis=1)
    middle = [((count - 1) // 2, count // 2) for _, count, _ in patches]  # the middle one or two
    median = [(board.item(j, lo) + board.item(j, hi)) * 0.5 for j, (lo, hi) in enumerate(middle)]
    few = [j for j, (_, count, _) in enumerate(patches) if count < 8]
    for j in few:  # no board pixels around: weigh by the blob's own brightest pixel
        x0, y0, x1, y1 = patches[j][0]
        median[j] = float(img[y0:y1, x0:x1].max())
    np.abs(np.subtract(board, np.array(median)[:, None], out=board), out=board)  # inf stays last
    board.sort(axis=1)
    sigma = [1.4826 * ((board.item(j, lo) + board.item(j, hi)) * 0.5) for j, (lo, hi) in enumerate(middle)]
    for j in few:
        sigma[j] = 0.0
    cut = np.array([b - 3.0 * sg for b, sg in zip(median, sigma, strict=True)], np.float32).astype(float)
    weights = np.subtract(cut[:, None], flat, out=flat)  # inf -> -inf -> 0
    np.maximum(weights, 0.0, out=weights)
    moments = (weights @ _moment_grid(hm, wm)).tolist()
    return [
        (x0 + m10 / m00, y0 + m01 / m00) if m00 > 0.0 else None
        for ((x0, y0, _, _), _, _), (m00, m10, m01) in zip(patches, moments, strict=True)
    ]


def detect_dots(image: NDArray[np.uint8], settings: DotDetectorSettings | None = None) -> Dots:
    """Subpixel centroids of the dark, dot-shaped blobs of a mono8 image (see the module docstring)."""
    s = settings or DotDetectorSettings()
    img = _mono8(image, "detect_dots")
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
        box = cv2.boundingRect(contour)
        if not _box_passes(*box, h, w, s, max_area):
            continue
        found = _blob_area(binary, (0, 0), contour, box, s, max_area, (h, w))
        if found is not None:
            patches.append(found[1])
            area.append(found[0])
            side.append(max(box[2], box[3]))
    kept = [(j, c) for j, c in enumerate(_weighted_centroids(img, level, patches)) if c is not None]
    return Dots(
        np.array([c for _, c in kept], float).reshape(-1, 2),
        np.array([area[j] for j, _ in kept], np.int64),
        np.array([side[j] for j, _ in kept], np.int64),
        level,
    )


def _box_at(boxes: list[tuple[int, int, int, int]], u: float, v: float) -> int:
    """Which box (x, y, w, h) is the dot predicted at (u, v): the smallest one holding it (a dark
    background around the board can hold it too), else the one whose centre is nearest; the first
    of equals."""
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
    img = _mono8(image, "dots_near")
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


def dots_near_reference(
    image: NDArray[np.uint8],
    predicted_uv: ArrayLike,
    side: ArrayLike,
    settings: DotDetectorSettings | None = None,
    margin_px: float = 4.0,
) -> Dots:
    """``dots_near`` in Python, numpy and OpenCV: the reference of the compiled kernel, and its fallback."""
    s = settings or DotDetectorSettings()
    img = _mono8(image, "dots_near")
    h, w = img.shape
    pred = np.asarray(predicted_uv, dtype=float).reshape(-1, 2)
    sides = np.asarray(side, dtype=float).reshape(-1)
    n = pred.shape[0]
    if sides.shape[0] != n:
        raise ValueError(f"dots_near: {n} predictions but {sides.shape[0]} sides")
    level = dark_level(img, s)
    max_area = s.max_area_fraction * h * w
    keep = max(s.pad, 1)  # the padded box (and at least one pixel of board) inside the window
    windows = []  # (dot, u, v, window x0, y0, x1, y1)
    for k, ((u, v), sd) in enumerate(zip(pred.tolist(), sides.tolist(), strict=True)):
        if not (math.isfinite(u) and math.isfinite(v)):
            continue
        half = 0.5 * sd + keep + margin_px
        wx0, wy0 = max(int(u - half), 0), max(int(v - half), 0)
        wx1, wy1 = min(int(u + half) + 2, w), min(int(v + half) + 2, h)
        if wx1 - wx0 >= 3 and wy1 - wy0 >= 3:
            windows.append((k, u, v, wx0, wy0, wx1, wy1))
    nan = math.nan
    uv = [(nan, nan)] * n
    area = [0] * n
    found_side = [0] * n
    if not windows:
        return Dots(np.array(uv, float).reshape(-1, 2), np.zeros(n, np.int64), np.zeros(n, np.int64), level)
    # The windows side by side on one canvas, one never-dark column apart (255: a level is at most
    # 254), thresholded and traced at once: each window's blobs are those it shows alone.
    starts, x = [], 0
    for _, _, _, wx0, _, wx1, _ in windows:
        starts.append(x)
        x += wx1 - wx0 + 1
    canvas = np.full((max(wy1 - wy0 for *_, wy0, _, wy1 in windows), x - 1), 255, np.uint8)
    for cx, (_, _, _, wx0, wy0, wx1, wy1) in zip(starts, windows, strict=True):
        canvas[: wy1 - wy0, cx : cx + wx1 - wx0] = img[wy0:wy1, wx0:wx1]
    _, binary = cv2.threshold(canvas, level, 255, cv2.THRESH_BINARY_INV)
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    outer: list[list[tuple[tuple[int, int, int, int], NDArray[np.int32]]]] = [[] for _ in windows]
    for contour, parent in zip(contours, hierarchy[0, :, 3].tolist() if contours else (), strict=True):
        if parent < 0:  # an outer boundary: a blob (in its window's coordinates below)
            box = cv2.boundingRect(contour)
            outer[bisect.bisect_right(starts, box[0]) - 1].append((box, contour))
    patches, which = [], []  # the dots that passed the gates, measured together at the end
    for (k, u, v, wx0, wy0, wx1, wy1), cx, blobs in zip(windows, starts, outer, strict=True):
        if not blobs:
            continue
        boxes = [(x - cx, y, bw, bh) for (x, y, bw, bh), _ in blobs]
        j = _box_at(boxes, u - wx0, v - wy0) if len(boxes) > 1 else 0
        bx, by, bw, bh = boxes[j]
        if (
            (bx < keep and wx0 > 0)
            or (by < keep and wy0 > 0)
            or (bx + bw > wx1 - wx0 - keep and wx1 < w)
            or (by + bh > wy1 - wy0 - keep and wy1 < h)
        ):
            continue  # cut by the window: not where predicted, or larger than before
        box = (bx + wx0, by + wy0, bw, bh)
        if not _box_passes(*box, h, w, s, max_area):
            continue
        # another blob's box reaching into the padded box needs this blob's own mask (drawn); else
        # every dark pixel there is this blob's
        px0, py0, px1, py1 = bx - s.pad, by - s.pad, bx + bw + s.pad, by + bh + s.pad
        apart = all(
            x >= px1 or y >= py1 or x + xw <= px0 or y + yh <= py0 for i, (x, y, xw, yh) in enumerate(boxes) if i != j
        )
        # the canvas seen from the image: its pixel (wx0 - cx, wy0) there is this window's first
        found = _blob_area(binary, (wx0 - cx, wy0), None if apart else blobs[j][1], box, s, max_area, (h, w))
        if found is not None:
            patches.append(found[1])
            which.append(k)
            area[k] = found[0]
            found_side[k] = max(bw, bh)
    for k, centroid in zip(which, _weighted_centroids(img, level, patches), strict=True):
        if centroid is None:
            area[k] = found_side[k] = 0
        else:
            uv[k] = centroid
    return Dots(np.array(uv, float).reshape(-1, 2), np.array(area, np.int64), np.array(found_side, np.int64), level)


# --- the planar-motion model ---------------------------------------------------------------------


def _model_rows(m_star: NDArray[np.float64], m: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """The two linear equations per correspondence in h = [H_X, H_Y]: A (..., 2P, 6), b (..., 2P)."""
    batch, p = m_star.shape[:-2], m_star.shape[-2]
    A = np.zeros((*batch, p, 2, 6))
    A[..., 0, :3] = m[..., 1:2] * m_star
    A[..., 0, 3:] = -m_star
    A[..., 1, :3] = m[..., 2:3] * m_star
    b = np.zeros((*batch, p, 2))
    b[..., 1] = m_star[..., 2]
    return A.reshape(*batch, 2 * p, 6), b.reshape(*batch, 2 * p)


def _predict(h: NDArray[np.float64], m_star: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Predicted m (..., N, 3) of the taught m* (N, 3) under models h (..., 6); and x_i/x_i* (..., N)."""
    ratio = np.einsum("...j,nj->...n", h[..., :3], m_star)  # H_X . m* = x_i / x_i*
    y = np.einsum("...j,nj->...n", h[..., 3:], m_star)
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.stack([np.ones_like(ratio), y / ratio, m_star[:, 2] / ratio], axis=-1)
    return m, ratio


def _physical(h: NDArray[np.float64], ratio: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Every taught point in front, and det H = H_XX H_YY - H_XY H_YX > 0 (camera on the front side)."""
    det = h[..., 0] * h[..., 4] - h[..., 1] * h[..., 3]
    return (ratio > 1e-6).all(axis=-1) & (det > 1e-9)


def fit_planar_motion_model(m_star: ArrayLike, m: ArrayLike) -> NDArray[np.float64] | None:
    """Least-squares h = [H_X, H_Y] from >= 3 correspondences (rows of m*, m); None if degenerate."""
    m_star = np.asarray(m_star, float).reshape(-1, 3)
    m = np.asarray(m, float).reshape(-1, 3)
    if m_star.shape[0] < 3:
        return None
    A, b = _model_rows(m_star, m)
    h, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    return h if rank == 6 else None


#: Candidate (basis triple, detection triple) pairs solved at most, the largest taught triangles first.
MAX_CANDIDATES = 8000
#: |m_z| (normalized) under which a point counts as at camera height, either side of the horizon.
HORIZON_BAND = 0.02
#: A rival fitting its points within max(3x the best's rms, this) pixels rms is as good as the best.
AMBIGUOUS_RMS_PX = 0.3


@dataclass(frozen=True)
class Identification:
    """Taught ids of some detections: ``det_index[j]`` is the detection showing taught id ``ids[j]``."""

    ids: tuple[int, ...]
    det_index: tuple[int, ...]
    rms_px: float


@dataclass(frozen=True)
class IdentifySettings:
    tol_px: float = 3.0  # a predicted taught point this close to a detection explains it
    min_points: int = 4  # identified points needed (3 always fit exactly)
    max_detections: int = 16  # only the first this many detections are tried
    basis_triples: int = 84  # taught triples (largest triangles first) tried as minimal sets: all of 9

    def __post_init__(self) -> None:
        if self.tol_px <= 0 or self.min_points < 4 or self.max_detections < 4 or self.basis_triples < 1:
            raise ConfigError("identify: tol_px > 0, min_points >= 4, max_detections >= 4, basis_triples >= 1")


def _turn(tri: NDArray[np.float64]) -> NDArray[np.float64]:
    """Twice the signed area of triangles (..., 3, >=2) in their last two coordinates (m_y, m_z)."""
    y, z = tri[..., -2], tri[..., -1]
    return (y[..., 1] - y[..., 0]) * (z[..., 2] - z[..., 0]) - (z[..., 1] - z[..., 0]) * (y[..., 2] - y[..., 0])


def _basis_triples(m_star: NDArray[np.float64], count: int) -> list[tuple[int, int, int]]:
    """Taught point triples with the largest triangles in (m_y*, m_z*) (well-conditioned minimal sets)."""
    triples = list(itertools.combinations(range(m_star.shape[0]), 3))
    areas = np.abs(_turn(m_star[np.array(triples)]))
    order = np.argsort(-areas, kind="stable")[:count]
    return [triples[k] for k in order if areas[k] > 1e-9]


def _assign(pred_uv: NDArray[np.float64], det_uv: NDArray[np.float64], tol: float) -> NDArray[np.int64]:
    """For each predicted point (N, 2) the detection within ``tol``, nearest first, one each; -1 if none."""
    dist = np.linalg.norm(pred_uv[:, None, :] - det_uv[None, :, :], axis=-1)
    dist[~np.isfinite(dist)] = np.inf
    out = np.full(pred_uv.shape[0], -1, dtype=np.int64)
    used = np.zeros(det_uv.shape[0], dtype=bool)
    for flat in np.argsort(dist, axis=None):
        i, j = divmod(int(flat), det_uv.shape[0])
        if dist[i, j] > tol:
            break
        if out[i] < 0 and not used[j]:
            out[i], used[j] = j, True
    return out


def identify_dots(
    det_uv: ArrayLike,
    taught_ids: tuple[int, ...],
    taught_uv: ArrayLike,
    intrinsics: Intrinsics,
    settings: IdentifySettings | None = None,
) -> Identification | None:
    """Which detections (K, 2) are which taught points (N, 2); None when too few or ambiguous."""
    s = settings or IdentifySettings()
    det_uv = np.asarray(det_uv, float).reshape(-1, 2)
    taught_uv = np.asarray(taught_uv, float).reshape(-1, 2)
    k_det = min(det_uv.shape[0], s.max_detections)
    if k_det < s.min_points or taught_uv.shape[0] < s.min_points:
        return None
    det_uv = det_uv[:k_det]
    m_star = m_from_pixels(taught_uv, intrinsics)
    m_det = m_from_pixels(det_uv, intrinsics)
    bases = _basis_triples(m_star, s.basis_triples)
    perms = np.array(list(itertools.permutations(range(k_det), 3)), dtype=np.int64)  # (P, 3)
    if not bases or perms.size == 0:
        return None
    basis = np.array(bases, dtype=np.int64)  # (B, 3), largest triangles first
    # Cheap necessary conditions before solving: z_i = z_i* with x_i/x_i* > 0 keeps the sign of m_z
    # (a band around the horizon may go either way), and det H > 0 keeps a triangle's orientation.
    band = HORIZON_BAND
    sz_t = np.where(np.abs(m_star[:, 2]) < band, 0.0, np.sign(m_star[:, 2]))
    sz_d = np.where(np.abs(m_det[:, 2]) < band, 0.0, np.sign(m_det[:, 2]))
    heights_agree = (sz_t[basis][:, None, :] * sz_d[perms][None, :, :] >= 0).all(axis=-1)
    same_turn = _turn(m_star[basis])[:, None] * _turn(m_det[perms])[None, :] > 0
    b_sel, p_sel = np.nonzero(heights_agree & same_turn)
    b_sel, p_sel = b_sel[:MAX_CANDIDATES], p_sel[:MAX_CANDIDATES]  # row-major: the largest bases first
    A, b = _model_rows(m_star[basis[b_sel]], m_det[perms[p_sel]])  # (C, 6, 6), (C, 6)
    ok = np.abs(np.linalg.det(A)) > 1e-12
    if not ok.any():
        return None
    h = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    m_pred, ratio = _predict(h, m_star)
    phys = _physical(h, ratio)
    if not phys.any():
        return None
    m_pred = m_pred[phys]
    c, n = m_pred.shape[:2]
    pred_uv = pixels_from_m(m_pred.reshape(-1, 3), intrinsics).reshape(c, n, 2)
    dist = np.linalg.norm(pred_uv[:, :, None, :] - det_uv[None, None, :, :], axis=-1)  # (C, N, K)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    nearest = dist.min(axis=2)
    hit = nearest <= s.tol_px
    nearest_det = np.where(hit, dist.argmin(axis=2), -1)  # (C, N)
    # inliers: detections explained, each once (a squashed model may pile taught points onto one)
    ranked = np.sort(nearest_det, axis=1)
    inliers = (ranked[:, :1] >= 0).sum(axis=1) + ((ranked[:, 1:] != ranked[:, :-1]) & (ranked[:, 1:] >= 0)).sum(axis=1)
    rms = np.sqrt(np.where(hit, nearest**2, 0.0).sum(axis=1) / np.maximum(inliers, 1))
    score = inliers - np.minimum(rms / s.tol_px, 1.0)  # inliers first, then residuals
    best = int(np.argmax(score))
    if inliers[best] < s.min_points:
        return None
    # ambiguity: another candidate explaining as many points, about as well, with a different assignment
    rivals = (inliers == inliers[best]) & (rms <= max(3.0 * rms[best], AMBIGUOUS_RMS_PX))
    if (rivals & (nearest_det != nearest_det[best]).any(axis=1)).any():
        return None
    assignment = _assign(pred_uv[best], det_uv, s.tol_px)
    return _refine(assignment, taught_ids, m_star, m_det, det_uv, intrinsics, s)


def _refine(
    assignment: NDArray[np.int64],
    taught_ids: tuple[int, ...],
    m_star: NDArray[np.float64],
    m_det: NDArray[np.float64],
    det_uv: NDArray[np.float64],
    intrinsics: Intrinsics,
    s: IdentifySettings,
) -> Identification | None:
    """Refit the model to every matched pair, reassign once, and report the pixel rms."""
    for _ in range(2):
        sel = np.flatnonzero(assignment >= 0)
        h = fit_planar_motion_model(m_star[sel], m_det[assignment[sel]])
        if h is None:
            return None
        m_pred, ratio = _predict(h, m_star)
        if not _physical(h, ratio):
            return None
        pred_uv = pixels_from_m(m_pred, intrinsics)
        assignment = _assign(pred_uv, det_uv, s.tol_px)
    sel = np.flatnonzero(assignment >= 0)
    if sel.size < s.min_points:
        return None
    rms = float(np.sqrt(np.mean(np.sum((pred_uv[sel] - det_uv[assignment[sel]]) ** 2, axis=1))))
    return Identification(tuple(taught_ids[i] for i in sel), tuple(int(j) for j in assignment[sel]), rms)


# --- tracking ------------------------------------------------------------------------------------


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


class DotTracker:
    """Stable taught ids for detections, frame after frame. ``update(dots.uv)`` once per frame."""

    def __init__(
        self,
        taught_ids: tuple[int, ...] | list[int],
        taught_uv: ArrayLike,
        intrinsics: Intrinsics,
        settings: TrackerSettings | None = None,
    ) -> None:
        self.taught_ids = tuple(int(i) for i in taught_ids)
        self.taught_uv = np.asarray(taught_uv, float).reshape(-1, 2)
        if len(self.taught_ids) != self.taught_uv.shape[0]:
            raise ConfigError("tracker: taught ids and pixels differ in number")
        self.intrinsics = intrinsics
        self.settings = settings or TrackerSettings()
        self._m_star = m_from_pixels(self.taught_uv, intrinsics)
        self._m_star_rows = self._m_star.tolist()
        self._index = {i: k for k, i in enumerate(self.taught_ids)}
        # each track's pixel and last frame-to-frame motion, (u, v) in plain floats: for 4-16 tracks
        # numpy's per-call overhead costs more than the arithmetic
        self._uv: dict[int, tuple[float, float]] = {}
        self._vel: dict[int, tuple[float, float]] = {}
        self.identifications = 0  # full (re)identifications that succeeded
        self._frame = 0
        self._failed: tuple[int, int] | None = None  # (frame, detection count) of the last failed attempt
        # m* prepared per set of tracked ids, shared with an outlier rejector of the same taught image
        self._targets = taught_targets(self.taught_ids, self.taught_uv, intrinsics)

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

    def predict(self) -> tuple[tuple[int, ...], NDArray[np.float64]]:
        """The tracks' ids (ascending) and where constant velocity puts them in the next frame (K, 2)."""
        ids = tuple(sorted(self._uv))
        return ids, self._predicted(ids)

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
        if fit is None or max(fit[1]) > self.settings.identify.tol_px:
            return None
        self._frame += 1
        old = self._uv
        self._vel = {i: (u - old[i][0], v - old[i][1]) for i, (u, v) in zip(ids, meas, strict=True)}
        self._uv = {i: (u, v) for i, (u, v) in zip(ids, meas, strict=True)}
        return Tracks(ids, uv)

    def _may_retry(self, n_det: int) -> bool:
        """After a failed identification, retry when the detection count changes or every few frames."""
        if self._failed is None:
            return True
        frame, count = self._failed
        return n_det != count or self._frame - frame >= self.settings.retry_frames

    def _identify(self, det_uv: NDArray[np.float64]) -> dict[int, int]:
        found = identify_dots(det_uv, self.taught_ids, self.taught_uv, self.intrinsics, self.settings.identify)
        if found is None:
            self._failed = (self._frame, det_uv.shape[0])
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
        assignment = _assign(pred, det_uv, gate) if det_uv.size else np.full(len(ids), -1)
        return {ids[k]: int(j) for k, j in enumerate(assignment) if j >= 0}

    def _complete(self, matched: dict[int, int], det_uv: NDArray[np.float64]) -> tuple[dict[int, int], bool]:
        """Reject tracks that left the model, and re-identify missing ids among unmatched detections."""
        tol = self.settings.identify.tol_px
        matched = dict(matched)
        m_det = m_from_pixels(det_uv, self.intrinsics)
        while True:
            ids = tuple(matched)
            fit = self._targets.fit(ids, m_det[list(matched.values())])
            if fit is None or not self._in_front(fit[0]):
                return matched, False
            h, errors = fit
            worst = max(range(len(errors)), key=errors.__getitem__)
            if errors[worst] <= tol or len(matched) <= 4:
                break
            del matched[ids[worst]]
        missing = [k for k, i in enumerate(self.taught_ids) if i not in matched]
        if not missing or len(matched) == det_uv.shape[0]:
            return matched, False
        m_pred, _ = _predict(np.array(h), self._m_star[missing])
        pred_uv = pixels_from_m(m_pred, self.intrinsics)
        unmatched = np.ones(det_uv.shape[0], dtype=bool)
        unmatched[list(matched.values())] = False
        free = np.flatnonzero(unmatched)
        extra = _assign(pred_uv, det_uv[free], tol)
        added = False
        for k, j in zip(missing, extra, strict=True):
            if j >= 0:
                matched[self.taught_ids[k]] = int(free[j])
                added = True
        return matched, added

    def _in_front(self, h: TopRows) -> bool:
        """``_physical`` of one model in plain floats: every taught point in front, det H > 0."""
        h00, h01, h02, h10, h11, _ = h
        if not h00 * h11 - h01 * h10 > 1e-9:
            return False
        return all(h00 + h01 * y + h02 * z > 1e-6 for _, y, z in self._m_star_rows)
