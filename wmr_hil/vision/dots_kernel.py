"""``dots_near`` compiled with numba: the same dots, bit for bit, without Python's per-call overhead.

``dots_near`` in Python spends ~110 us on 4 windows of a 260x260 frame, nearly all of it in the
overhead of numpy and OpenCV calls on patches of a few hundred pixels; ``measure`` does the same
arithmetic in one compiled call. It reproduces, window by window:

- the window: ``half = 0.5 * side + keep + margin``, truncated by ``int()`` and clipped to the image;
- the blobs: ``cv2.findContours(RETR_CCOMP)``'s outer contours of the thresholded window are its
  8-connected components of dark pixels (I <= level), with their bounding boxes; here they are found
  by joining runs of dark pixels row by row (union-find);
- ``dot_measurement.box_at``, the "cut by the window" check, ``dot_blobs.box_passes`` and
  ``dot_blobs.blob_area``: a blob's pixels are those inside its filled outer contour, i.e. its own
  and those of blobs lying in its holes (``_claim_holes``); other blobs' pixels in the padded box
  are dark but weigh nothing;
- ``dot_blobs.weighted_centroids``: median and MAD-sigma of the patch's board pixels (from a
  histogram: the values are integers and half-integers, so the same numbers as sorting them), the
  cut rounded to float32, weights max(0, cut - I), and the moments m00, m10, m01: every weight is a
  multiple of the cut's float32 ulp, so the sums are exact in any order (the reference's BLAS
  product gives them too).

What it does not reproduce it hands back (a status in ``NEEDS_PYTHON``): the caller then runs the
Python implementation for the whole call, so the output is still identical.

- ``TIE``: two blobs rank equal for a prediction. ``box_at`` takes the first of equals in the order
  findContours lists them, which this kernel does not reproduce. A prediction inside a blob's box
  (the tracker's) ties only with a box of the same area holding it too; outside every box, boxes
  whose centres differ diagonally tie over a whole quadrant (L1 distances). None in rendered frames.
- ``OUT_OF_RANGE``: a prediction or side so large (or a side not finite) that ``int()`` of the
  window's edges would not fit 64 bits: the reference's Python integers (or its error) decide.
- ``INEXACT_MOMENTS``: a patch so large that its moments might not be exact (never for dots).

``compiled`` builds the kernel on first use with ``cache=True``, so that a later process loads the
machine code instead of compiling it; where numba can write no cache (a read-only install run by an
unprivileged user) it is compiled without one. ``fastmath`` stays off: the output must be bit-identical.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable

import numpy as np
from numba import njit, types
from numba.extending import register_jitable
from numpy.typing import NDArray

logger = logging.getLogger(__name__)

#: ``measure``'s status: the dots are in its output.
DONE = 0
#: Statuses for which the caller must run the Python implementation instead (see the module docstring).
OUT_OF_RANGE, TIE, INEXACT_MOMENTS = 1, 2, 3
NEEDS_PYTHON = (OUT_OF_RANGE, TIE, INEXACT_MOMENTS)

#: |prediction| and |half window| under which int() of the window's edges is exact in 64 bits.
_MAX_COORD = 1e15
#: Moments are sums of weights (integers below 2^24 in units of the cut's float32 ulp) times pixel
#: coordinates: exact in float64 while (patch pixels) x (longest patch side) stays under 2^29.
_MAX_MOMENT_TERMS = 1 << 29


@register_jitable
def _window(u, v, half, h, w):
    """A window's pixels [x0, x1) x [y0, y1) in the image, as ``dots_near`` computes them."""
    x0, y0 = max(int(u - half), 0), max(int(v - half), 0)
    x1, y1 = min(int(u + half) + 2, w), min(int(v + half) + 2, h)
    return x0, y0, x1, y1


@register_jitable
def _root(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@register_jitable
def _blobs(img, level, x0, y0, x1, y1, runs, parent, boxes):
    """The 8-connected blobs of dark pixels (<= level) of the window [x0, x1) x [y0, y1): their
    bounding boxes (x, y, w, h) in window coordinates in ``boxes[:n]``; returns n and the number of
    runs, ``runs[i]`` = (row, c0, c1, blob) in window coordinates (pixels [c0, c1) of the row).

    Runs of dark pixels, row by row, joined (union-find, ``parent``: scratch) to the runs of the row
    above that touch them, also diagonally (columns [c0 - 1, c1])."""
    n_runs, above, width = 0, 0, x1 - x0
    for r in range(y1 - y0):
        row_start = n_runs
        c = 0
        while c < width:
            if img[y0 + r, x0 + c] > level:
                c += 1
                continue
            c0 = c
            while c < width and img[y0 + r, x0 + c] <= level:
                c += 1
            runs[n_runs, 0], runs[n_runs, 1], runs[n_runs, 2] = r, c0, c
            parent[n_runs] = n_runs
            for p in range(above, row_start):
                if runs[p, 1] <= c and runs[p, 2] >= c0:
                    a, b = _root(parent, p), _root(parent, n_runs)
                    parent[max(a, b)] = min(a, b)  # a set's root is its first run
            n_runs += 1
        above = row_start
    n = 0
    for i in range(n_runs):
        r, c0, c1 = runs[i, 0], runs[i, 1], runs[i, 2]
        root = _root(parent, i)
        if root == i:  # a new blob (its first run comes first): (x0, y0, x1, y1) inclusive for now
            runs[i, 3] = n
            boxes[n, 0], boxes[n, 1], boxes[n, 2], boxes[n, 3] = c0, r, c1 - 1, r
            n += 1
        else:
            j = runs[i, 3] = runs[root, 3]
            boxes[j, 0], boxes[j, 2] = min(boxes[j, 0], c0), max(boxes[j, 2], c1 - 1)
            boxes[j, 3] = r
    for j in range(n):
        boxes[j, 2] -= boxes[j, 0] - 1
        boxes[j, 3] -= boxes[j, 1] - 1
    return n, n_runs


#: A padded box's pixels in ``_patch_mask``: board (above the level), the blob's, another blob's.
BOARD, MINE, OTHER = 0, 1, 2
_REACHED = 4  # ``_claim_holes``: reached from outside the blob's box


@register_jitable
def _patch_mask(img, level, runs, n_runs, j, wx0, wy0, x0, y0, x1, y1, mask):
    """Each pixel of the padded box [x0, x1) x [y0, y1) (image) in ``mask[:y1 - y0, :x1 - x0]``:
    BOARD, MINE (blob j's runs, window (wx0, wy0)) or OTHER; returns how many are OTHER."""
    others = 0
    for r in range(y1 - y0):
        for c in range(x1 - x0):
            dark = img[y0 + r, x0 + c] <= level
            mask[r, c] = OTHER if dark else BOARD
            others += dark
    for i in range(n_runs):
        if runs[i, 3] == j:
            r = wy0 + runs[i, 0] - y0
            for c in range(wx0 + runs[i, 1] - x0, wx0 + runs[i, 2] - x0):
                mask[r, c] = MINE
                others -= 1
    return others


@register_jitable
def _claim_holes(mask, bx0, by0, bx1, by1, stack):
    """Make MINE the OTHER pixels in the blob's holes (its box: [bx0, bx1) x [by0, by1) in ``mask``).

    The reference takes the blob's pixels from its filled outer contour (``blob_area``), which
    holds its holes and whatever lies in them. A hole is what cannot be reached from outside the box
    through 4-connected pixels that are not the blob's (the background of 8-connected blobs is
    4-connected); another blob's pixel is at least 2 px from the contour, so the polygon's
    rasterisation cannot go either way for it."""
    top = 0
    for r in range(by0, by1):
        for c in range(bx0, bx1):
            if (r == by0 or r == by1 - 1 or c == bx0 or c == bx1 - 1) and mask[r, c] != MINE:
                mask[r, c] |= _REACHED
                stack[top, 0], stack[top, 1] = r, c
                top += 1
    while top > 0:
        top -= 1
        r, c = stack[top, 0], stack[top, 1]
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            rr, cc = r + dr, c + dc
            if by0 <= rr < by1 and bx0 <= cc < bx1 and mask[rr, cc] != MINE and not mask[rr, cc] & _REACHED:
                mask[rr, cc] |= _REACHED
                stack[top, 0], stack[top, 1] = rr, cc
                top += 1
    for r in range(by0, by1):
        for c in range(bx0, bx1):
            if mask[r, c] == OTHER:  # not reached: in a hole
                mask[r, c] = MINE
            else:
                mask[r, c] &= BOARD | MINE | OTHER  # _REACHED cleared


@register_jitable
def _box_at(boxes, n, u, v):
    """``dot_measurement.box_at``: the smallest box holding (u, v), else the nearest centre; -1 for a tie."""
    best, ties = 0, 0
    best_outside, best_key = True, np.inf
    for i in range(n):
        x, y, bw, bh = boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3]
        if x - 0.5 <= u <= x + bw - 0.5 and y - 0.5 <= v <= y + bh - 0.5:
            outside, key = False, float(bw * bh)
        else:
            outside, key = True, abs(x + 0.5 * (bw - 1) - u) + abs(y + 0.5 * (bh - 1) - v)
        if i == 0 or (best_outside and not outside) or (outside == best_outside and key < best_key):
            best, ties, best_outside, best_key = i, 1, outside, key
        elif outside == best_outside and key == best_key:
            ties += 1
    return best if ties == 1 else -1


@register_jitable
def _box_passes(x, y, bw, bh, h, w, min_area, max_area, max_aspect, min_fill, border):
    """``dot_blobs.box_passes``, with its arithmetic in the same order."""
    return not (
        bw * bh < min_area
        or bw * bh * min_fill > max_area
        or max(bw, bh) > max_aspect * min(bw, bh)
        or x < border
        or y < border
        or x + bw > w - border
        or y + bh > h - border
    )


@register_jitable
def _rank(hist, k, first):
    """The k-th smallest (0-based) of the values counted in ``hist``, none below ``first``."""
    seen = 0
    for value in range(first, hist.shape[0]):
        seen += hist[value]
        if seen > k:
            return value
    return hist.shape[0] - 1


@register_jitable
def _cut(hist, count, lowest, highest, brightest, deviations):
    """``weighted_centroids``'s cut b - 3 s in float32 from the histogram of the patch's ``count``
    board pixels (values ``lowest`` to ``highest``): b, s their median and MAD-sigma; b the patch's
    brightest pixel and s 0 with fewer than 8."""
    if count < 8:
        return float(np.float32(float(brightest)))
    lo, hi = (count - 1) // 2, count // 2
    v_lo, v_hi = _rank(hist, lo, lowest), _rank(hist, hi, lowest)
    b = (float(v_lo) + float(v_hi)) * 0.5
    # |I - b| is a multiple of 1/2: counted at 2 |I - b| = |2 I - (v_lo + v_hi)|
    deviations[: 2 * (highest - lowest) + 1] = 0
    for value in range(lowest, highest + 1):
        deviations[abs(2 * value - v_lo - v_hi)] += hist[value]
    d_lo, d_hi = _rank(deviations, lo, 0) * 0.5, _rank(deviations, hi, 0) * 0.5
    sigma = 1.4826 * ((d_lo + d_hi) * 0.5)
    return float(np.float32(b - 3.0 * sigma))


def measure(
    img: NDArray[np.uint8],
    pred: NDArray[np.float64],
    sides: NDArray[np.float64],
    level: int,
    min_area: int,
    max_area: float,
    max_aspect: float,
    min_fill: float,
    border: int,
    pad: int,
    margin: float,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64], int]:
    """``dots_near``'s dots (uv (K, 2), area (K,), side (K,)) and ``DONE``, or a status in
    ``NEEDS_PYTHON`` (the output then is to be thrown away). ``pred`` (K, 2) and ``sides`` (K,) as
    ``dots_near`` takes them, ``level`` ``dark_level``'s, ``max_area`` the settings' fraction times
    h times w; the rest are the settings' fields and ``margin_px``."""
    h, w = img.shape
    n = pred.shape[0]
    uv = np.full((n, 2), np.nan)
    area = np.zeros(n, np.int64)
    side = np.zeros(n, np.int64)
    keep = max(pad, 1)
    windows = np.zeros((n, 4), np.int64)  # x0, y0, x1, y1; x1 = 0: no window
    rows = cols = 1
    for k in range(n):
        u, v = pred[k, 0], pred[k, 1]
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        half = 0.5 * sides[k] + keep + margin
        if not (abs(u) < _MAX_COORD and abs(v) < _MAX_COORD and abs(half) < _MAX_COORD):
            return uv, area, side, OUT_OF_RANGE
        x0, y0, x1, y1 = _window(u, v, half, h, w)
        if x1 - x0 >= 3 and y1 - y0 >= 3:
            windows[k, 0], windows[k, 1], windows[k, 2], windows[k, 3] = x0, y0, x1, y1
            rows, cols = max(rows, y1 - y0), max(cols, x1 - x0)
    runs = np.empty((rows * cols, 4), np.int64)  # scratch for the largest window
    parent = np.empty(rows * cols, np.int64)
    boxes = np.empty((rows * cols, 4), np.int64)
    stack = np.empty((rows * cols, 2), np.int64)
    mask = np.empty((rows, cols), np.uint8)
    hist = np.empty(256, np.int64)
    deviations = np.empty(511, np.int64)
    for k in range(n):
        wx0, wy0, wx1, wy1 = windows[k, 0], windows[k, 1], windows[k, 2], windows[k, 3]
        if wx1 == 0:
            continue
        n_blobs, n_runs = _blobs(img, level, wx0, wy0, wx1, wy1, runs, parent, boxes)
        if n_blobs == 0:
            continue
        j = _box_at(boxes, n_blobs, pred[k, 0] - wx0, pred[k, 1] - wy0) if n_blobs > 1 else 0
        if j < 0:
            return uv, area, side, TIE
        bx, by, bw, bh = boxes[j, 0], boxes[j, 1], boxes[j, 2], boxes[j, 3]
        if (
            (bx < keep and wx0 > 0)
            or (by < keep and wy0 > 0)
            or (bx + bw > wx1 - wx0 - keep and wx1 < w)
            or (by + bh > wy1 - wy0 - keep and wy1 < h)
        ):
            continue  # cut by the window
        if not _box_passes(bx + wx0, by + wy0, bw, bh, h, w, min_area, max_area, max_aspect, min_fill, border):
            continue
        # the padded box in the image; it lies in the window (the cut check above)
        x0, y0 = max(bx + wx0 - pad, 0), max(by + wy0 - pad, 0)
        x1, y1 = min(bx + wx0 + bw + pad, w), min(by + wy0 + bh + pad, h)
        if (x1 - x0) * (y1 - y0) * max(x1 - x0, y1 - y0) >= _MAX_MOMENT_TERMS:
            return uv, area, side, INEXACT_MOMENTS
        if _patch_mask(img, level, runs, n_runs, j, wx0, wy0, x0, y0, x1, y1, mask):
            ox, oy = bx + wx0 - x0, by + wy0 - y0  # the blob's box in the mask
            _claim_holes(mask, ox, oy, ox + bw, oy + bh, stack)
        hist[:] = 0
        n_dark = n_mine = brightest = highest = 0
        lowest = 255
        for r in range(y1 - y0):
            for c in range(x1 - x0):
                value = img[y0 + r, x0 + c]
                brightest = max(brightest, value)
                if mask[r, c] == BOARD:
                    hist[value] += 1
                    lowest, highest = min(lowest, value), max(highest, value)
                else:
                    n_dark += 1
                    n_mine += mask[r, c] == MINE
        if n_mine < min_area or n_mine > max_area or n_mine < min_fill * bw * bh:
            continue
        cut = _cut(hist, (x1 - x0) * (y1 - y0) - n_dark, lowest, highest, brightest, deviations)
        m00 = m10 = m01 = 0.0
        for r in range(y1 - y0):
            for c in range(x1 - x0):
                weight = cut - float(img[y0 + r, x0 + c])
                if weight > 0.0 and mask[r, c] != OTHER:
                    m00 += weight
                    m10 += weight * c
                    m01 += weight * r
        if m00 > 0.0:
            uv[k, 0], uv[k, 1] = x0 + m10 / m00, y0 + m01 / m00
            area[k], side[k] = n_mine, max(bw, bh)
    return uv, area, side, DONE


_IMAGE = types.Array(types.uint8, 2, "A", readonly=True)  # mutable, contiguous or not: all convert
_SIGNATURE = types.Tuple((types.float64[:, ::1], types.int64[::1], types.int64[::1], types.int64))(
    _IMAGE,
    types.Array(types.float64, 2, "A", readonly=True),
    types.Array(types.float64, 1, "A", readonly=True),
    types.int64,
    types.int64,
    types.float64,
    types.float64,
    types.float64,
    types.int64,
    types.int64,
    types.float64,
)


@functools.cache
def compiled() -> Callable[..., tuple] | None:
    """``measure`` compiled now (~4 s), or loaded from numba's cache (~0.2 s): once per process.

    Caching must never stop the process: numba refuses ``cache=True`` when it finds no writable
    directory (NUMBA_CACHE_DIR, __pycache__ beside this file, ~/.cache/numba), and writing or reading
    the cache can fail too; then the kernel is compiled uncached. None (``dots_near`` stays in
    Python, which gives the same dots) if it cannot be compiled at all."""
    for cache in (True, False):
        try:
            # The explicit signature compiles (or loads) here, not on the first frame. The GIL stays
            # held for the few microseconds of a call: released, another thread could take it and the
            # frame would wait for it to come back.
            return njit(_SIGNATURE, cache=cache, fastmath=False, nogil=False)(measure)
        except Exception as err:  # numba's errors are many; a missing accelerator must not stop the process
            if cache:
                logger.warning("dots kernel: numba cannot cache it (%s); compiling it uncached", err)
            else:
                logger.warning("dots kernel: numba cannot compile it (%s); dots_near stays in Python", err)
    return None
