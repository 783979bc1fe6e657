"""Camera intrinsics and distortion from views of a chessboard or a ChArUco board (pure: no I/O).

Corners: ``chessboard_corners`` (``cv2.findChessboardCornersSB``, which is subpixel by itself, falling
back to ``findChessboardCorners`` + ``cornerSubPix``) or ``charuco_corners`` (``CharucoDetector``:
markers identify the chessboard corners, so a partly visible board still counts). ``calibrate``
runs ``cv2.calibrateCameraExtended`` (pinhole, zero skew, OpenCV's k1 k2 p1 p2 k3; with each value's
standard deviation) and refuses a result with
too few views or an RMS reprojection error above ``max_rms_px``, or a principal point outside the
image, with a CalibrationError saying which.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import CalibrationError, ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.vision.aruco import dictionary_from_name


@dataclass(frozen=True)
class BoardSpec:
    """The calibration target. ``kind`` chessboard: ``cols`` x ``rows`` squares (inner corners
    (cols-1) x (rows-1)); charuco: the same squares with ``marker`` m markers of ``dictionary``."""

    kind: str = "chessboard"
    cols: int = 9
    rows: int = 6
    square: float = 0.025  # m
    marker: float = 0.018  # m, charuco only
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.kind not in ("chessboard", "charuco"):
            raise ConfigError(f"board kind must be chessboard or charuco, got {self.kind!r}")
        if self.cols < 3 or self.rows < 3:
            raise ConfigError("a calibration board needs at least 3 x 3 squares")
        if self.square <= 0 or (self.kind == "charuco" and not 0 < self.marker < self.square):
            raise ConfigError("square must be positive and a ChArUco marker smaller than its square")

    @property
    def inner_corners(self) -> tuple[int, int]:
        return self.cols - 1, self.rows - 1

    def object_points(self) -> NDArray[np.float64]:
        """All inner corners in board metres (N, 3), row-major from the top-left one, Z = 0.

        For a ChArUco board these are OpenCV's ChArUco corner ids' positions (id = row-major index).
        """
        nx, ny = self.inner_corners
        gx, gy = np.meshgrid(np.arange(1, nx + 1) * self.square, np.arange(1, ny + 1) * self.square)
        return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        return cv2.aruco.CharucoBoard(
            (self.cols, self.rows), self.square, self.marker, dictionary_from_name(self.dictionary)
        )


@dataclass(frozen=True)
class View:
    """One image's detected corners: their board points (N, 3) and pixels (N, 2)."""

    object_points: NDArray[np.float64]
    image_points: NDArray[np.float64]


def chessboard_corners(image: NDArray[np.uint8], board: BoardSpec) -> View | None:
    """The board's inner corners in a mono8 image, or None when the whole board is not found."""
    pattern = board.inner_corners
    found, corners = cv2.findChessboardCornersSB(image, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(image, pattern, flags=flags)
        if not found:
            return None
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-3)
        corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), criteria)
    return View(board.object_points(), np.asarray(corners, dtype=np.float64).reshape(-1, 2))


def charuco_corners(image: NDArray[np.uint8], board: BoardSpec, *, min_corners: int = 6) -> View | None:
    """The ChArUco corners seen in a mono8 image (a partial board is fine), or None below ``min_corners``."""
    detector = cv2.aruco.CharucoDetector(board.charuco_board())
    corners, ids, _, _ = detector.detectBoard(image)
    if ids is None or len(ids) < min_corners:
        return None
    points = np.asarray(board.charuco_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
    return View(points[ids.ravel()], np.asarray(corners, dtype=np.float64).reshape(-1, 2))


def find_corners(image: NDArray[np.uint8], board: BoardSpec) -> View | None:
    """``chessboard_corners`` or ``charuco_corners`` according to ``board.kind``."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return chessboard_corners(image, board) if board.kind == "chessboard" else charuco_corners(image, board)


def upright_view(view: View, board: BoardSpec) -> View:
    """``view`` with a chessboard's corners ordered from the board's top-left as the image shows it.

    OpenCV orders a chessboard's corners from either end (a 180-degree turn of the board looks the
    same when both square counts are odd or both even): calibration does not mind, but views compared
    with each other do (``wmr-hil calibrate --mount`` / ``--check-level``). For a board hanging
    upright before an upright camera the first corner is then the one nearer the image's top-left
    (smaller u + v than the last). ChArUco corners carry their ids and are returned as they are.
    """
    if board.kind != "chessboard":
        return view
    first, last = view.image_points[0], view.image_points[-1]
    if first.sum() <= last.sum():
        return view
    return View(view.object_points, view.image_points[::-1].copy())


class IntrinsicsStd(NamedTuple):
    """One standard deviation of each calibrated value (OpenCV's stdDeviationsIntrinsics: the
    Levenberg-Marquardt covariance scaled by the reprojection residuals): fx, fy, cx, cy in px, dist as
    ``Intrinsics.dist`` (k1, k2, p1, p2, k3; a fixed k3 has std 0)."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...]


@dataclass(frozen=True)
class CalibrationResult:
    """The intrinsics (zero skew, dist = (k1, k2, p1, p2, k3)), the RMS reprojection error (px) over
    all corners, each view's RMS error and the values' standard deviations (None when not known)."""

    intrinsics: Intrinsics
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    std: IntrinsicsStd | None = None

    @property
    def views(self) -> int:
        return len(self.per_view_rms_px)


def calibrate(
    views: Sequence[View],
    image_size: tuple[int, int],
    *,
    min_views: int = 8,
    max_rms_px: float = 1.0,
    fix_k3: bool = False,
) -> CalibrationResult:
    """Intrinsics from ``views`` of a planar board, ``image_size`` = (width, height).

    Raises CalibrationError with fewer than ``min_views`` views, RMS above ``max_rms_px``, or a
    principal point outside the image (a sign of views that do not constrain the camera).
    """
    if len(views) < min_views:
        raise CalibrationError(
            f"{len(views)} views with the board found, at least {min_views} are needed: take more images "
            "of the whole board, tilted, at several distances and positions across the image"
        )
    width, height = image_size
    obj = [v.object_points.astype(np.float32) for v in views]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in views]
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, dist, rvecs, tvecs, std_intrinsics, _, _ = cv2.calibrateCameraExtended(
        obj, img, (width, height), None, None, flags=flags, criteria=criteria
    )
    per_view = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - i).reshape(-1, 2) ** 2, axis=1)))))
    if not np.isfinite(rms) or rms > max_rms_px:
        worst = int(np.argmax(per_view))
        raise CalibrationError(
            f"RMS reprojection error {rms:.3f} px exceeds {max_rms_px} px (worst view {worst}: "
            f"{per_view[worst]:.3f} px): wrong board size, motion blur or a bent board"
        )
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if not (0 <= cx < width and 0 <= cy < height) or fx <= 0 or fy <= 0:
        raise CalibrationError(f"implausible fit: fx {fx:.1f} fy {fy:.1f} principal point ({cx:.1f}, {cy:.1f})")
    d = tuple(float(c) for c in np.asarray(dist).ravel()[:5])
    intrinsics = Intrinsics(fx, fy, cx, cy, width, height, 0.0, d)
    sd = [float(v) for v in np.asarray(std_intrinsics).ravel()]  # fx fy cx cy k1 k2 p1 p2 k3 ...
    std = IntrinsicsStd(sd[0], sd[1], sd[2], sd[3], tuple(sd[4 : 4 + len(d)]))
    return CalibrationResult(intrinsics, float(rms), tuple(per_view), std)


def camera_table(intrinsics: Intrinsics) -> dict[str, float | int | list[float]]:
    """The [camera] table of a config for ``intrinsics`` (what ``config.intrinsics_from_config`` reads)."""
    return {
        "fx": intrinsics.fx,
        "fy": intrinsics.fy,
        "cx": intrinsics.cx,
        "cy": intrinsics.cy,
        "width": intrinsics.width,
        "height": intrinsics.height,
        "skew": intrinsics.skew,
        "dist": list(intrinsics.dist),
    }
