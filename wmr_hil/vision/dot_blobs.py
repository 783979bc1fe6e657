"""One dark blob measured as a dot: what counts as one, and where its centre is.

Shared by ``detect_dots`` (``dot_detection``: every blob of a frame) and ``dots_near``
(``dot_measurement``: known dots in small windows), so that both give the same centroid, bit for bit.

- ``dark_level``: a pixel is dark at or below Otsu's threshold of a grid of the frame, or a fixed
  grey level (``DotDetectorSettings.threshold``), computed from the frame alone;
- ``box_passes`` and ``blob_area``: gates on area, bounding-box aspect, fill (area over box) and
  distance to the image border (a clipped dot has a biased centroid, so it is dropped);
- ``weighted_centroids``: over each blob's box padded by a few pixels (a ``Patch``), the
  intensity-weighted centroid with weights max(0, b - 3 s - I) where b and s are the median and
  MAD-sigma of the box's board (below-threshold) pixels. Pixels of other blobs are excluded. A
  symmetric blurred dot keeps its centroid under any monotonic weight, so the threshold only decides
  which pixels count, not where the centre is.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import ConfigError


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


class Box(NamedTuple):
    """A blob's bounding box in image pixels (``cv2.boundingRect``'s x, y, w, h)."""

    x: int
    y: int
    w: int
    h: int


class Patch(NamedTuple):
    """The pixels a blob's centroid is weighed over: its padded box [x0, x1) x [y0, y1), how many
    board (not dark) pixels that holds, and the pixels of other blobs there (a mask of the box; None:
    there are none)."""

    x0: int
    y0: int
    x1: int
    y1: int
    board_count: int
    others: NDArray[np.bool_] | None


class Blob(NamedTuple):
    """A blob that passed the gates: its area (dark pixels) and the patch its centroid is weighed over."""

    area: int
    patch: Patch


def as_mono8(image: NDArray[np.uint8], who: str) -> NDArray[np.uint8]:
    """``image`` as an array, checked to be mono8 (H, W) uint8; ``who`` names the caller in the error."""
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
    img = as_mono8(image, "dark_level")
    k = max(1, math.isqrt(img.size // OTSU_SAMPLES))
    grid = np.ascontiguousarray(img[::k, ::k]) if k > 1 else img
    level, _ = cv2.threshold(grid, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    return int(level)


def box_passes(box: Box, h: int, w: int, s: DotDetectorSettings, max_area: float) -> bool:
    """The bounding-box gates: size, aspect, and distance to the (h, w) image's border (a clipped dot
    is biased)."""
    x, y, bw, bh = box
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


def blob_area(
    binary: NDArray[np.uint8],
    origin: tuple[int, int],
    contour: NDArray[np.int32] | None,
    box: Box,
    s: DotDetectorSettings,
    max_area: float,
    shape: tuple[int, int],
) -> Blob | None:
    """One blob's area and the patch its centroid is weighed over; None if the blob fails the area or
    fill gate.

    ``box`` is the blob's bounding box in image pixels; ``binary`` the dark mask of the image (of
    ``shape``) or of a window of it whose top-left pixel is ``origin`` (x, y) and which holds the
    padded box. ``contour`` (in ``binary``'s coordinates) tells the blob from others inside the
    padded box; None when the window holds no other blob (then the whole mask is the blob's: no
    drawing needed).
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
    return Blob(area, Patch(x0, y0, x1, y1, (x1 - x0) * (y1 - y0) - n_dark, others))


@functools.lru_cache(maxsize=64)
def _moment_grid(h: int, w: int) -> NDArray[np.float64]:
    """Rows [1, x, y] of an (h, w) patch's pixels, row-major (h * w, 3): weights @ it = m00, m10, m01."""
    y, x = np.divmod(np.arange(h * w, dtype=float), w)
    grid = np.stack([np.ones(h * w), x, y], axis=1)
    grid.flags.writeable = False
    return grid


def weighted_centroids(img: NDArray[np.uint8], level: int, patches: list[Patch]) -> list[tuple[float, float] | None]:
    """The intensity-weighted centroid (u, v) of each blob over its patch, the pixels of other blobs
    excluded; None where every weight is 0.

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
    hm = max(p.y1 - p.y0 for p in patches)
    wm = max(p.x1 - p.x0 for p in patches)
    stack = np.empty((n, hm, wm))
    stack.fill(np.inf)  # inf: outside a patch, or another blob's pixel
    for j, p in enumerate(patches):
        view = stack[j, : p.y1 - p.y0, : p.x1 - p.x0]
        view[...] = img[p.y0 : p.y1, p.x0 : p.x1]
        if p.others is not None:
            view[p.others] = np.inf
    flat = stack.reshape(n, hm * wm)
    board = np.where(flat > level, flat, np.inf)  # each row: its board pixels, then inf
    board.sort(axis=1)
    middle = [((p.board_count - 1) // 2, p.board_count // 2) for p in patches]  # the middle one or two
    median = [(board.item(j, lo) + board.item(j, hi)) * 0.5 for j, (lo, hi) in enumerate(middle)]
    few = [j for j, p in enumerate(patches) if p.board_count < 8]
    for j in few:  # no board pixels around: weigh by the blob's own brightest pixel
        p = patches[j]
        median[j] = float(img[p.y0 : p.y1, p.x0 : p.x1].max())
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
        (p.x0 + m10 / m00, p.y0 + m01 / m00) if m00 > 0.0 else None
        for p, (m00, m10, m01) in zip(patches, moments, strict=True)
    ]
