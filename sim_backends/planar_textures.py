"""Planar calibration and fiducial targets as textures, and their image under a known camera pose.

A ``PlanarTexture`` is a grey image of a flat target plus where its feature points are on it. Board
coordinates are metres in the target's plane, OpenCV's object convention: X right along the texture's
rows, Y down its columns, Z = 0 on the board (into the board is +Z). Texel (a, b) (integer pixel
indices, centre convention) covers the square whose centre is the board point

    P = ((a + 0.5) h, (b + 0.5) h, 0),      h = metres per texel,

so the texture's outer edge is at board X = 0, Y = 0, and a feature on a texel edge at index e lies at
e h. With the board in the camera at p_cam = R P + t (OpenCV camera frame), a board point images at
p ~ K [r1 r2 t] [X, Y, 1]^T, and a texel at

    p ~ K [r1 r2 t] A [a, b, 1]^T,     A = [[h, 0, h/2], [0, h, h/2], [0, 0, 1]].

``warp_texture`` applies that homography with ``cv2.warpPerspective`` (bilinear) into an image
``supersample`` times finer than the sensor (fine pixel X = s u + (s - 1)/2, so that the sensor pixel
edges coincide with fine pixel edges) and box-filters it down with INTER_AREA: each sensor pixel then
integrates the texture over its area. No lens distortion is rendered (the map is one homography).
Corner positions are exact in this model; the figures the tests measure are what the detectors add.

Used by the vision tests; the simulated camera can render every target kind through the same two
steps (texture once, ``warp_texture`` per frame).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError
from wmr_hil.vision.aruco import dictionary_from_name
from wmr_hil.vision.board import Board


@dataclass(frozen=True)
class PlanarTexture:
    """A flat target's image (uint8, white paper, black ink) and its feature points in board metres.

    ``ids`` name the points (for markers: marker_id * 4 + corner index, corners clockwise from the
    marker's top-left as OpenCV orders them; for a chessboard: row-major inner-corner index).
    """

    image: NDArray[np.uint8] = field(repr=False)
    texel_m: float  # metres per texel, h
    ids: tuple[int, ...]
    points: NDArray[np.float64] = field(repr=False)  # (N, 3) board coordinates, Z = 0

    @property
    def size_m(self) -> tuple[float, float]:
        """Board width and height in metres."""
        return self.image.shape[1] * self.texel_m, self.image.shape[0] * self.texel_m


def _blank(width_px: int, height_px: int) -> NDArray[np.uint8]:
    return np.full((height_px, width_px), 255, dtype=np.uint8)


def aruco_board_texture(
    dictionary: str,
    marker_ids: Sequence[Sequence[int]],
    *,
    marker_px: int = 120,
    gap_px: int = 60,
    texel_m: float = 0.001,
) -> PlanarTexture:
    """A grid of ArUco / AprilTag markers, ``marker_ids[row][col]``, with ``gap_px`` of white between
    markers and around the grid (the quiet zone detection needs). A marker's side is ``marker_px``
    texels including its one-bit black border; its 4 corners are the border's outer corners.
    """
    dic = dictionary_from_name(dictionary)
    rows = len(marker_ids)
    cols = max(len(r) for r in marker_ids) if rows else 0
    if rows == 0 or cols == 0:
        raise ConfigError("an ArUco board needs at least one marker")
    image = _blank(cols * marker_px + (cols + 1) * gap_px, rows * marker_px + (rows + 1) * gap_px)
    ids: list[int] = []
    points: list[tuple[float, float, float]] = []
    for r, row in enumerate(marker_ids):
        for c, marker_id in enumerate(row):
            x0 = gap_px + c * (marker_px + gap_px)
            y0 = gap_px + r * (marker_px + gap_px)
            image[y0 : y0 + marker_px, x0 : x0 + marker_px] = cv2.aruco.generateImageMarker(
                dic, int(marker_id), marker_px, borderBits=1
            )
            # Outer corners on texel edges: top-left, top-right, bottom-right, bottom-left (OpenCV order).
            for k, (ex, ey) in enumerate(
                ((x0, y0), (x0 + marker_px, y0), (x0 + marker_px, y0 + marker_px), (x0, y0 + marker_px))
            ):
                ids.append(int(marker_id) * 4 + k)
                points.append((ex * texel_m, ey * texel_m, 0.0))
    return PlanarTexture(image, texel_m, tuple(ids), np.asarray(points, dtype=float))


def chessboard_texture(
    squares_x: int, squares_y: int, *, square_px: int = 60, margin_px: int = 60, texel_m: float = 0.001
) -> PlanarTexture:
    """A chessboard of ``squares_x`` x ``squares_y`` squares (black top-left) in a white margin.

    Its (squares_x - 1) x (squares_y - 1) inner corners are the points, row-major (OpenCV's
    ``patternSize`` is that inner-corner count).
    """
    if squares_x < 3 or squares_y < 3:
        raise ConfigError("a chessboard needs at least 3 x 3 squares")
    image = _blank(squares_x * square_px + 2 * margin_px, squares_y * square_px + 2 * margin_px)
    for j in range(squares_y):
        for i in range(squares_x):
            if (i + j) % 2 == 0:
                y0, x0 = margin_px + j * square_px, margin_px + i * square_px
                image[y0 : y0 + square_px, x0 : x0 + square_px] = 0
    xs = (margin_px + square_px * np.arange(1, squares_x)) * texel_m
    ys = (margin_px + square_px * np.arange(1, squares_y)) * texel_m
    gx, gy = np.meshgrid(xs, ys)
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    return PlanarTexture(image, texel_m, tuple(range(points.shape[0])), points)


def charuco_board(
    squares_x: int, squares_y: int, square_m: float, marker_m: float, dictionary: str
) -> cv2.aruco.CharucoBoard:
    """The ``cv2.aruco.CharucoBoard`` (board coordinates in metres, origin top-left, Y down)."""
    return cv2.aruco.CharucoBoard((squares_x, squares_y), square_m, marker_m, dictionary_from_name(dictionary))


def charuco_board_texture(
    squares_x: int,
    squares_y: int,
    *,
    dictionary: str = "DICT_4X4_50",
    square_px: int = 80,
    marker_px: int = 60,
    margin_px: int = 40,
    texel_m: float = 0.001,
) -> PlanarTexture:
    """A ChArUco board (OpenCV's layout) in a white margin; its points are the chessboard corners,
    ids as OpenCV's ChArUco corner ids."""
    board = charuco_board(squares_x, squares_y, square_px * texel_m, marker_px * texel_m, dictionary)
    size = (squares_x * square_px + 2 * margin_px, squares_y * square_px + 2 * margin_px)
    image = board.generateImage(size, marginSize=margin_px, borderBits=1)
    corners = np.asarray(board.getChessboardCorners(), dtype=float).reshape(-1, 3)
    points = corners + np.array([margin_px * texel_m, margin_px * texel_m, 0.0])
    return PlanarTexture(image, texel_m, tuple(range(points.shape[0])), points)


def board_homography(K: ArrayLike, R: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
    """The homography K [r1 r2 t] from board metres (X, Y, 1) to pixels, for p_cam = R P + t."""
    K = np.asarray(K, dtype=float)
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float).reshape(3)
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def project_board_points(points: ArrayLike, K: ArrayLike, R: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
    """Pixels (N, 2) of board points (N, 3) (the exact ground truth a detector should find)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    cam = p @ np.asarray(R, dtype=float).T + np.asarray(t, dtype=float).reshape(1, 3)
    if (cam[:, 2] <= 0).any():
        raise ConfigError("a board point is behind the camera")
    uv = cam @ np.asarray(K, dtype=float).T
    return uv[:, :2] / uv[:, 2:3]


def warp_texture(
    texture: PlanarTexture,
    K: ArrayLike,
    R: ArrayLike,
    t: ArrayLike,
    size: tuple[int, int],
    *,
    supersample: int = 4,
    background: int = 128,
) -> NDArray[np.uint8]:
    """The camera image (uint8, ``size`` = (width, height)) of ``texture`` at pose (R, t).

    p_cam = R P + t maps board points to the OpenCV camera frame; the board must be in front of the
    camera. ``supersample`` fine samples per pixel side are box-filtered into each output pixel.
    """
    width, height = size
    s = int(supersample)
    if s < 1:
        raise ConfigError("supersample must be at least 1")
    h = texture.texel_m
    A = np.array([[h, 0.0, h / 2], [0.0, h, h / 2], [0.0, 0.0, 1.0]])
    S = np.array([[s, 0.0, (s - 1) / 2], [0.0, s, (s - 1) / 2], [0.0, 0.0, 1.0]])
    w_board, h_board = texture.size_m
    project_board_points([[0, 0, 0], [w_board, 0, 0], [0, h_board, 0], [w_board, h_board, 0]], K, R, t)
    H = S @ board_homography(K, R, t) @ A
    fine = cv2.warpPerspective(
        texture.image,
        H,
        (width * s, height * s),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=int(background),
    )
    if s == 1:
        return fine
    return cv2.resize(fine, (width, height), interpolation=cv2.INTER_AREA)


def look_at(
    camera: ArrayLike, target: ArrayLike, down: ArrayLike = (0.0, 1.0, 0.0)
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(R, t), p_cam = R P + t, of a camera at board point ``camera`` looking at board point ``target``.

    The camera's y axis (image down) is the component of ``down`` orthogonal to the viewing direction
    (board +Y by default: seen from the board's -Z side, the texture appears upright).
    """
    c = np.asarray(camera, dtype=float)
    z = np.asarray(target, dtype=float) - c
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(down, dtype=float), z)
    if np.linalg.norm(x) < 1e-9:
        raise ConfigError("look_at: the viewing direction is parallel to down")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: the camera's axes in board coordinates
    return R, -R @ c


def add_noise(
    image: ArrayLike, sigma: float, rng: np.random.Generator, *, blur_sigma: float = 0.0
) -> NDArray[np.uint8]:
    """``image`` blurred by a Gaussian of ``blur_sigma`` pixels (0: none) plus white noise of ``sigma``
    grey levels, rounded and clipped to uint8."""
    img = np.asarray(image, dtype=np.float64)
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    if sigma > 0:
        img = img + rng.normal(0.0, sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def board_texture(board: Board, texel_m: float = 0.0005) -> PlanarTexture:
    """The printed page of a board file (``wmr_hil.vision.board``): its ink and ``margin`` of white
    around it, board coordinates shifted so the texture's top-left corner is the page's.

    The points are ``board.object_points()`` (ids ``board.point_ids``) in texture metres: dots'
    centres, or markers' outer corners (TL, TR, BR, BL as printed). A dot's texels hold their exact
    disc coverage (4 x 4 samples each), so its centroid is the dot's centre to the texel's hundredth.
    """
    x0, y0, x1, y1 = board.ink_extent()
    left, top = x0 - board.margin, y0 - board.margin
    width = math.ceil((x1 + board.margin - left) / texel_m)
    height = math.ceil((y1 + board.margin - top) / texel_m)
    image = _blank(width, height)
    offset = np.array([-left, -top, 0.0])
    points = board.object_points() + offset
    if board.kind == "dots":
        k = 4
        fine = np.zeros((height * k, width * k), np.uint8)
        for x, y, _ in points:
            centre = ((x / texel_m) * k - 0.5, (y / texel_m) * k - 0.5)
            radius = board.dot_radius / texel_m * k
            shift = 8  # cv2.circle's fractional bits: the disc's centre and radius to 1/256 sample
            cv2.circle(
                fine,
                (round(centre[0] * 2**shift), round(centre[1] * 2**shift)),
                round(radius * 2**shift),
                255,
                -1,
                cv2.LINE_8,
                shift,
            )
        coverage = cv2.resize(fine.astype(np.float32) / 255.0, (width, height), interpolation=cv2.INTER_AREA)
        image = np.clip(np.rint(255.0 * (1.0 - coverage)), 0, 255).astype(np.uint8)
    else:
        dic = dictionary_from_name(board.marker_dictionary)
        side_px = round(board.marker_size / texel_m)
        for j, marker_id in enumerate(board.marker_ids):
            tl = points[4 * j, :2] / texel_m
            a, b = round(tl[0]), round(tl[1])
            image[b : b + side_px, a : a + side_px] = cv2.aruco.generateImageMarker(
                dic, marker_id, side_px, borderBits=1
            )
        # corners on the texel edges the markers were drawn on
        for j in range(len(board.marker_ids)):
            tl = np.round(points[4 * j, :2] / texel_m)
            corners = np.array([[0, 0], [side_px, 0], [side_px, side_px], [0, side_px]]) + tl
            points[4 * j : 4 * j + 4, :2] = corners * texel_m
    return PlanarTexture(image, texel_m, board.point_ids, points)
