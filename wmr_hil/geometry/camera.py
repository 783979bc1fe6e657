"""Pinhole camera with OpenCV's distortion model: pixels <-> OpenCV normalized coordinates.

Pixels follow OpenCV's convention (u right, v down, origin at the top-left pixel's centre). The
intrinsic matrix is A of Fang et al. 2002, eq. (4), written in OpenCV's frame:

    K = [[fx, skew, cx],
         [0,  fy,   cy],
         [0,  0,    1 ]]

Conversion to the paper's m = [1, y/x, z/x] lives in ``wmr_hil.geometry.frames``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError


@dataclass(frozen=True)
class Intrinsics:
    """Calibrated camera: focal lengths and principal point in pixels, skew, image size, distortion.

    ``dist`` holds OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]); empty means none.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    skew: float = 0.0
    dist: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, self.skew, *self.dist)
        if not all(np.isfinite(values)):
            raise ConfigError(f"camera intrinsics must be finite, got {self}")
        if self.fx <= 0 or self.fy <= 0:
            raise ConfigError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"image size must be positive, got {self.width}x{self.height}")
        if len(self.dist) not in (0, 4, 5, 8):
            raise ConfigError(f"distortion needs 0, 4, 5 or 8 coefficients, got {len(self.dist)}")

    @property
    def K(self) -> NDArray[np.float64]:
        """The 3x3 intrinsic matrix (eq. 4's A, OpenCV frame)."""
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.dist)

    def scaled(self, factor: float) -> Intrinsics:
        """The same camera with focal lengths scaled by ``factor`` (used to model calibration error)."""
        return Intrinsics(
            self.fx * factor, self.fy * factor, self.cx, self.cy, self.width, self.height, self.skew, self.dist
        )


#: Iteration limit and tolerance (normalized units) of the iterative undistortion. OpenCV's default is a
#: fixed 5 iterations, which leaves ~0.1 px errors towards the corners of a strongly distorted image.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def normalized_from_pixels(uv: ArrayLike, intrinsics: Intrinsics) -> NDArray[np.float64]:
    """OpenCV normalized coordinates (x/z, y/z), shape (N, 2), from pixels (N, 2); undistorts if needed.

    First the exact inverse of K: y_d = (v - cy)/fy, x_d = (u - cx - skew*y_d)/fx. With distortion,
    (x_d, y_d) is then undistorted by ``cv2.undistortPoints`` with an identity camera matrix (OpenCV
    ignores K's skew entry, so K is applied here) iterated to convergence (``UNDISTORT_CRITERIA``).
    """
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    y = (uv[:, 1] - intrinsics.cy) / intrinsics.fy
    x = (uv[:, 0] - intrinsics.cx - intrinsics.skew * y) / intrinsics.fx
    xy = np.stack([x, y], axis=-1)
    if intrinsics.has_distortion:
        out = cv2.undistortPoints(
            xy.reshape(-1, 1, 2), np.eye(3), np.asarray(intrinsics.dist, float), criteria=UNDISTORT_CRITERIA
        )
        return out.reshape(-1, 2)
    return xy


def pixels_from_normalized(xy: ArrayLike, intrinsics: Intrinsics) -> NDArray[np.float64]:
    """Pixels (N, 2) from OpenCV normalized coordinates (N, 2), applying distortion if any.

    Distortion acts on normalized coordinates (``cv2.projectPoints`` with an identity camera matrix);
    K, skew included, is applied after it: u = fx x_d + skew y_d + cx, v = fy y_d + cy.
    """
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if intrinsics.has_distortion:
        pts = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        xy_d, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.eye(3), np.asarray(intrinsics.dist, float))
        xy = xy_d.reshape(-1, 2)
    u = intrinsics.fx * xy[:, 0] + intrinsics.skew * xy[:, 1] + intrinsics.cx
    v = intrinsics.fy * xy[:, 1] + intrinsics.cy
    return np.stack([u, v], axis=-1)


def inside_image(uv: ArrayLike, intrinsics: Intrinsics, margin: float = 0.0) -> NDArray[np.bool_]:
    """Which pixels lie inside the image, ``margin`` pixels away from every border (the field of view)."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    # Pixel centres run from 0 to width-1; a point is on the sensor within half a pixel of them.
    lo = -0.5 + margin
    return (
        np.isfinite(uv).all(axis=1)
        & (uv[:, 0] >= lo)
        & (uv[:, 0] <= intrinsics.width - 0.5 - margin)
        & (uv[:, 1] >= lo)
        & (uv[:, 1] <= intrinsics.height - 0.5 - margin)
    )


#: Up to this many points ``m_from_pixels`` works in plain floats (faster than numpy there).
FEW_POINTS = 32


def m_from_pixels(uv: ArrayLike, intrinsics: Intrinsics) -> NDArray[np.float64]:
    """Paper normalized points m = [1, y/x, z/x] (N, 3) from pixels (N, 2): eq. (4), m = A^-1 p.

    Undistortion and K^-1 happen in OpenCV's frame; the frame change is ``frames``'s alone.
    """
    from wmr_hil.geometry.frames import m_from_opencv_normalized, m_rows_from_opencv_normalized

    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    if uv.shape[0] <= FEW_POINTS and not intrinsics.has_distortion:
        # A frame's few points in plain floats (numpy's per-call overhead is most of the array path's
        # cost): the same operations in the same order as normalized_from_pixels, so the same floats.
        fx, fy, cx, cy, skew = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, intrinsics.skew
        xy = []
        for u, v in uv.tolist():
            y = (v - cy) / fy
            xy.append(((u - cx - skew * y) / fx, y))
        return np.array(m_rows_from_opencv_normalized(xy), dtype=float).reshape(-1, 3)
    return m_from_opencv_normalized(normalized_from_pixels(uv, intrinsics))


def pixels_from_m(m: ArrayLike, intrinsics: Intrinsics) -> NDArray[np.float64]:
    """Pixels (N, 2) of paper normalized points m (N, 3): the inverse of ``m_from_pixels``."""
    from wmr_hil.geometry.frames import opencv_normalized_from_m

    return pixels_from_normalized(opencv_normalized_from_m(m), intrinsics)
