"""ArUco and AprilTag fiducials as target points: each marker's four corners, with ids.

A marker of id k gives the points 4k + c, c = 0..3 its corners in OpenCV's order (clockwise from the
marker's top-left as printed: top-left, top-right, bottom-right, bottom-left). Any number of markers
on the target plane gives 4 coplanar points each, which is what the planar homography (Fang et al.
2002, eqs. 16-17) needs (>= 3 points, not collinear: one marker already suffices).

Detection is ``cv2.aruco.ArucoDetector`` (OpenCV >= 4.7 API). Corner refinement (``refine``):

- ``"edges"`` (default): OpenCV's CORNER_REFINE_SUBPIX first, then each side of the marker's black
  border is located to subpixel precision at ``edge_samples`` places (where the grey level crosses
  halfway between the black inside and the white outside, along the side's normal), a line is fitted
  through them and adjacent lines are intersected. ``cornerSubPix`` alone is biased towards the
  marker's inside at an L-shaped corner (0.1-0.25 px measured on rendered markers); the halfway
  crossing of a symmetrically blurred step is not. The sides must be straight: with strong lens
  distortion this assumes the marker is small in the image.
- ``"subpix"``, ``"contour"``, ``"apriltag"``, ``"none"``: OpenCV's own refiners only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import ConfigError
from wmr_hil.vision.points import ImagePoints

_REFINE = {
    "edges": cv2.aruco.CORNER_REFINE_SUBPIX,
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


@dataclass(frozen=True)
class ArucoSettings:
    """[aruco]-style settings of the marker detector.

    dictionary: a cv2.aruco predefined dictionary name (DICT_4X4_50, DICT_APRILTAG_36h11, ...).
    marker_ids: the target's markers; others seen in the image are ignored. Empty: keep every marker.
    refine: corner refinement, one of edges, subpix, contour, apriltag, none.
    edge_samples: places per side where "edges" locates the border (spread over its middle 70 %).
    subpix_window: half-size (px) of cornerSubPix's search window, and max_iterations / min_accuracy
        its stopping rule (OpenCV's defaults are 5 px, 30 iterations, 0.1 px: too loose here).
    """

    dictionary: str = "DICT_4X4_50"
    marker_ids: tuple[int, ...] = ()
    refine: str = "edges"
    subpix_window: int = 5
    subpix_max_iterations: int = 100
    subpix_min_accuracy: float = 0.001
    edge_samples: int = 12

    def __post_init__(self) -> None:
        if self.refine not in _REFINE:
            raise ConfigError(f"[aruco] refine must be one of {sorted(_REFINE)}, got {self.refine!r}")
        if self.edge_samples < 2:
            raise ConfigError("[aruco] edge_samples must be at least 2")
        if self.subpix_window < 1:
            raise ConfigError("[aruco] subpix_window must be at least 1")
        if len(set(self.marker_ids)) != len(self.marker_ids):
            raise ConfigError("[aruco] marker_ids are not unique")
        dictionary_from_name(self.dictionary)


def dictionary_from_name(name: str) -> cv2.aruco.Dictionary:
    """A predefined ``cv2.aruco`` dictionary by its constant's name; ConfigError if there is none."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        raise ConfigError(f"unknown ArUco dictionary {name!r}: use a cv2.aruco DICT_* name, e.g. DICT_4X4_50")
    return cv2.aruco.getPredefinedDictionary(code)


def corner_point_ids(marker_ids: NDArray[np.integer]) -> NDArray[np.int64]:
    """Point ids of the markers' corners, (4M,): 4 * marker_id + corner index."""
    return (4 * np.asarray(marker_ids, dtype=np.int64).reshape(-1, 1) + np.arange(4)).ravel()


class MarkerDetector:
    """Finds the target's markers in a mono8 frame and returns their corners as ``ImagePoints``."""

    def __init__(self, settings: ArucoSettings) -> None:
        self.settings = settings
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = _REFINE[settings.refine]
        params.cornerRefinementWinSize = settings.subpix_window
        params.relativeCornerRefinmentWinSize = 0.3
        params.cornerRefinementMaxIterations = settings.subpix_max_iterations
        params.cornerRefinementMinAccuracy = settings.subpix_min_accuracy
        self._detector = cv2.aruco.ArucoDetector(dictionary_from_name(settings.dictionary), params)
        self._wanted = frozenset(settings.marker_ids)

    def follow(self, points: ImagePoints) -> None:
        """Nothing to keep: every marker carries its id (the ``TargetDetector`` interface)."""

    def detect(self, image: NDArray[np.uint8]) -> ImagePoints:
        """Corners of the wanted markers seen in ``image``, sorted by point id.

        A marker id seen twice (a reflection, a second copy) is ambiguous and dropped entirely.
        """
        corners, ids, _rejected = self._detector.detectMarkers(image)
        if ids is None or len(ids) == 0:
            return ImagePoints.empty()
        ids = ids.ravel().astype(np.int64)
        uv = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
        unique, counts = np.unique(ids, return_counts=True)
        keep = np.isin(ids, unique[counts == 1])
        if self._wanted:
            keep &= np.isin(ids, list(self._wanted))
        ids, uv = ids[keep], uv[keep]
        if self.settings.refine == "edges":
            uv = refine_corners_by_edges(image, uv, samples=self.settings.edge_samples)
        order = np.argsort(ids)
        point_ids = corner_point_ids(ids[order])
        return ImagePoints(tuple(int(i) for i in point_ids), uv[order].reshape(-1, 2))


def _edge_offsets(
    image: NDArray[np.uint8], start: NDArray[np.float64], normal: NDArray[np.float64], reach: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Signed distance along ``normal`` (outwards, dark to light) from each ``start`` (K, 2) to the
    border's edge, from the grey-level profile over +-``reach`` (K,) px; NaN where there is no step.

    The edge is where the light area begins: with the profile normalised to f = 0 (dark) .. 1
    (light), the light length inside the window is the integral of f, so e = reach - integral(f).
    This area estimate is exact for a pixel-integrated step (a half-level crossing is off by up to
    ~0.1 px depending on the edge's subpixel phase). Run twice, the window recentred on the first
    estimate, so that a blur wider than the window truncates both ends alike.
    """
    steps = np.linspace(-1.0, 1.0, 41)
    centre = np.zeros(start.shape[0])
    image_f = image.astype(np.float32)
    result = np.full(start.shape[0], np.nan)
    for _ in range(2):
        offsets = centre[:, None] + steps[None, :] * reach[:, None]  # (K, P)
        pts = start[:, None, :] + offsets[..., None] * normal[:, None, :]
        prof = cv2.remap(
            image_f,
            pts[..., 0].astype(np.float32),
            pts[..., 1].astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        ).astype(np.float64)
        lo = prof[:, :3].mean(axis=1)
        hi = prof[:, -3:].mean(axis=1)
        ok = hi - lo > 20.0
        f = (prof - lo[:, None]) / np.where(ok, hi - lo, 1.0)[:, None]
        light = np.trapezoid(f, offsets, axis=1)
        result = np.where(ok, offsets[:, -1] - light, np.nan)
        centre = np.clip(np.nan_to_num(result), -reach, reach)
    return result


def refine_corners_by_edges(
    image: NDArray[np.uint8], corners: NDArray[np.float64], *, samples: int = 12
) -> NDArray[np.float64]:
    """Markers' outer corners (M, 4, 2) refined by fitting lines to their border's four sides.

    Each side is located at ``samples`` places over its middle 70 %, along the side's normal within
    +-min(3 px, 0.35 of a bit) (a bit is 1/6 of the side or less, so the profile stays inside the
    black border and the white quiet zone around it). Lines are least-squares fits (total least
    squares); corner c is the intersection of the sides c-1 -> c and c -> c+1. A marker with a side
    that fails (too few steps found, parallel lines, a corner moving more than 1.5 px or a tenth of
    its shortest side) keeps its input corners.
    """
    out = np.array(corners, dtype=np.float64, copy=True).reshape(-1, 4, 2)
    ts = np.linspace(0.15, 0.85, samples)
    for m, quad in enumerate(out):
        centre = quad.mean(axis=0)
        lines = []
        for c in range(4):
            a, b = quad[c], quad[(c + 1) % 4]
            side = b - a
            length = float(np.linalg.norm(side))
            if length < 8.0:
                break
            direction = side / length
            normal = np.array([direction[1], -direction[0]])
            if np.dot(normal, (a + b) / 2 - centre) < 0:
                normal = -normal  # outwards
            start = a[None, :] + ts[:, None] * side[None, :]
            reach = np.full(samples, min(3.0, 0.35 * length / 6.0))
            d = _edge_offsets(image, start, np.repeat(normal[None, :], samples, axis=0), reach)
            good = np.isfinite(d)
            if good.sum() < max(3, samples // 2):
                break
            pts = start[good] + d[good, None] * normal[None, :]
            mean = pts.mean(axis=0)
            _, _, vt = np.linalg.svd(pts - mean)
            n = vt[1]  # line: n . x = n . mean
            lines.append((n, float(n @ mean)))
        if len(lines) < 4:
            continue
        refined = np.empty((4, 2))
        for c in range(4):
            (n1, d1), (n2, d2) = lines[(c - 1) % 4], lines[c]
            A = np.stack([n1, n2])
            if abs(np.linalg.det(A)) < 1e-6:
                break
            refined[c] = np.linalg.solve(A, [d1, d2])
        else:
            # OpenCV's own corner can be a whole pixel or two off on a small marker (seen: 1.7 px on a
            # 29 px marker, where its subpixel step had left it on the pixel grid)
            side_px = float(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1).min())
            if np.linalg.norm(refined - quad, axis=1).max() <= max(1.5, 0.1 * side_px):
                out[m] = refined
    return out
