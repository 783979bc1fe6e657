"""Exact-as-a-warp rendering of a planar board (dark dots, or ArUco / AprilTag markers) from a robot pose.

The board is a plane in F* (paper frame, X forward, Y left, Z up) through the target's points, with
unit normal n* and distance d* (``plane_from_points``). It carries a texture: dark discs of radius
``radius`` metres centred on the target points (``DotBoardRenderer``), or square markers whose outer
corners are the target points (``MarkerBoardRenderer``), on a white rectangle extending ``margin``
metres past the outermost points. The texture is built once, at ``TEXELS_PER_RADIUS`` texels per dot radius, with
each texel holding the disc's exact area coverage (supersampled), and prefiltered into a pyramid of
halvings (``cv2.resize`` INTER_AREA, box filters).

A texel (a, b) of level 0 is the plane point P* = M [a, b, 1]^T with M = [h e1, h e2, o] (h metres
per texel, e1/e2 in-plane axes, o the texel (0, 0)). With the robot at (x, y, theta), eq. (10)'s
H = R + (q/d*) n*^T maps every plane point to the current frame: m_bar = H m_bar* (Fang et al. 2002,
eqs. (5), (8), (10)). So a texel's pixel is

    p ~ K C^T H M [a, b, 1]^T

(C^T: paper -> OpenCV, ``frames.opencv_from_paper``), i.e. the plane-induced homography
K C^T H C K^-1 composed with the goal image of the texture, K C^T M. Each frame picks the pyramid
level whose texels are closest to one output sample, warps it (``cv2.warpPerspective``, bilinear,
inverse map) into an image ``supersample`` times finer than the sensor over the board's bounding box
only, and box-filters it down (INTER_AREA): every sensor pixel integrates the texture over its area.

Accuracy: a disc's image is an ellipse whose intensity centroid is not exactly the projection of the
disc's centre (projective bias, ~ (r/Z)^2 times the in-image tilt, tiny for small dots); sampling and
the 8-bit output add a few hundredths of a pixel. ``tests/sim_backends/test_sim_camera.py`` measures
both. Lens distortion is not rendered (the warp is a pure homography): a distorted [camera] raises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.frames import opencv_from_paper
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount, rotation_robot_from_camera
from wmr_hil.geometry.planar import plane_from_points
from wmr_hil.kinematics.unicycle import Pose2D

#: Texels per dot radius at the finest pyramid level (a dot is ~128 texels across).
TEXELS_PER_RADIUS = 64
#: Largest side of the finest texture level; a board much larger than its dots is coarser per radius.
MAX_TEXTURE_SIDE = 4096
#: Texels per marker cell (bit) at the finest level.
TEXELS_PER_CELL = 24
#: Subsamples per texel side when computing a texel's disc coverage.
COVERAGE_SUBSAMPLES = 4
#: Depth (m) under which a board corner counts as behind the camera.
NEAR = 1e-3


@dataclass(frozen=True)
class BoardLook:
    """Grey levels (0-255) of the dots, the board, and everything off the board."""

    dot: float = 20.0
    board: float = 220.0
    background: float = 110.0

    def __post_init__(self) -> None:
        for name in ("dot", "board", "background"):
            if not 0.0 <= getattr(self, name) <= 255.0:
                raise ConfigError(f"grey level {name} must be in [0, 255], got {getattr(self, name)}")
        if self.dot >= self.board:
            raise ConfigError("dots must be darker than the board")


def _in_plane_axes(n: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """In-plane unit axes e1 (image-right at the goal for a wall: -Y) and e2 (image-down: -Z when vertical)."""
    up = np.array([0.0, 0.0, 1.0])
    e1 = np.cross(n, up)
    if np.linalg.norm(e1) < 1e-6:  # a floor or ceiling board: use -Y as "right"
        e1 = np.array([0.0, -1.0, 0.0]) - n * (-n[1])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return e1, e2 / np.linalg.norm(e2)


class PlanarBoardRenderer:
    """Renders mono8 images of a textured planar board from planar robot poses (build once, ``render``
    per frame). A subclass draws the texture (``_master_texture``, level 0 in float32 grey levels).

    ``points_star`` (N, 3) are the target's points in F* (paper frame, metres), coplanar: they fix the
    plane and, with ``margin`` metres of white board past the outermost ones, its extent. ``texel`` is
    the finest texel wanted (m); a board too large for ``MAX_TEXTURE_SIDE`` texels gets coarser ones.
    """

    def __init__(
        self,
        intrinsics: Intrinsics,
        points_star: ArrayLike,
        margin: float,
        texel: float,
        look: BoardLook | None = None,
        supersample: int = 2,
    ) -> None:
        if intrinsics.has_distortion:
            raise ConfigError("the simulated camera renders no lens distortion: set [camera] dist = []")
        if not 1 <= supersample <= 8:
            raise ConfigError(f"supersample must be 1..8, got {supersample}")
        if margin < 0 or not texel > 0:
            raise ConfigError(f"board margin must be >= 0 and texel > 0, got {margin}, {texel}")
        self.intrinsics = intrinsics
        self.points_star = np.asarray(points_star, dtype=float).reshape(-1, 3)
        self.margin = float(margin)
        self.look = look or BoardLook()
        self.supersample = int(supersample)
        self.n_star, self.d_star = plane_from_points(self.points_star)
        e1, e2 = _in_plane_axes(self.n_star)
        centroid = self.points_star.mean(axis=0)
        rel = self.points_star - centroid
        s, t = rel @ e1, rel @ e2
        s0, t0 = s.min() - self.margin, t.min() - self.margin
        extent = max(s.max() + self.margin - s0, t.max() + self.margin - t0)
        self.texel = max(float(texel), extent / MAX_TEXTURE_SIDE)
        n_levels = max(1, int(math.log2(max(extent / self.texel, 2.0) / 8.0)))
        block = 2 ** (n_levels - 1)
        width = math.ceil((s.max() + self.margin - s0) / self.texel / block) * block
        height = math.ceil((t.max() + self.margin - t0) / self.texel / block) * block
        self.texture_size = (width, height)
        # M: texel (a, b) of level 0 -> plane point in F*, P* = M [a, b, 1]^T.
        self.M = np.column_stack([self.texel * e1, self.texel * e2, centroid + s0 * e1 + t0 * e2])
        #: the target points' level-0 texel coordinates (centre convention)
        self.point_texels = np.stack([(s - s0) / self.texel, (t - t0) / self.texel], axis=1)
        master = self._master_texture()
        self.levels: list[NDArray[np.uint8]] = []
        level = master
        for k in range(n_levels):
            if k:
                level = cv2.resize(level, (level.shape[1] // 2, level.shape[0] // 2), interpolation=cv2.INTER_AREA)
            self.levels.append(np.clip(np.rint(level), 0, 255).astype(np.uint8))
        h, w = self.intrinsics.height, self.intrinsics.width
        self._background = round(self.look.background)
        self.mount = PAPER_MOUNT
        self._G_basis = self._texture_basis()
        #: the board's outer corners, level-0 texels
        self._corners = ((-0.5, -0.5), (width - 0.5, -0.5), (width - 0.5, height - 0.5), (-0.5, height - 0.5))
        self._super = np.empty((h * self.supersample, w * self.supersample), np.uint8)

    def _texture_basis(self) -> NDArray[np.float64]:
        """G = K C^T H M (``homography_texture_to_image``) is linear in (cos theta, sin theta, 1, q_x, q_y):
        H = cos theta Rc + sin theta Rs + e3 e3^T + (q_x e1 + q_y e2) n*^T / d* (eqs. 6, 7, 10, q_z = 0).
        On a mount (``set_mount``) the camera sees R_m^T (H - o n*^T / d*) of it, o its optical centre
        in the robot frame (``geometry.mount.camera_points_from_robot``, on the plane n*^T P* = d*)."""
        KC = self.intrinsics.K @ opencv_from_paper(np.eye(3)).T  # K C^T, paper -> OpenCV -> pixels
        n_over_d = self.n_star / self.d_star
        parts = [np.diag([1.0, 1.0, 0.0]), np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])]
        parts += [np.diag([0.0, 0.0, 1.0]), np.outer([1.0, 0.0, 0.0], n_over_d), np.outer([0.0, 1.0, 0.0], n_over_d)]
        if not self.mount.is_paper:
            KC = KC @ rotation_robot_from_camera(self.mount).T
            parts[2] = parts[2] - np.outer(self.mount.offset, n_over_d)
        return np.stack([(KC @ part @ self.M).ravel() for part in parts], axis=1)  # (9, 5)

    def set_mount(self, mount: Mount) -> None:
        """Render from the camera on ``mount`` (the poses are then the robot's: ``geometry.mount``)."""
        self.mount = mount
        self._G_basis = self._texture_basis()

    def _master_texture(self) -> NDArray[np.float32]:
        raise NotImplementedError

    def homography_texture_to_image(self, pose: Pose2D) -> NDArray[np.float64]:
        """G (3x3): level-0 texel [a, b, 1] -> sensor pixel, G = K C^T H(pose) M, with H of eq. (10),
        H = R + (q/d*) n*^T, R of eq. (6) and q = -R [x, y, 0]^T of eq. (7).

        G [a, b, 1]^T is the texel's pixel times its depth (K's last row is [0, 0, 1], C^T's is
        [1, 0, 0]: G's last row is H's first times M, the X of the texel's point in F)."""
        return np.array(self._texture_to_image(pose)).reshape(3, 3)

    def _texture_to_image(self, pose: Pose2D) -> list[float]:
        """G row-major as 9 floats (the rest of a frame's geometry is scalar arithmetic)."""
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        q_x, q_y = -(c * pose.x + s * pose.y), s * pose.x - c * pose.y
        return (self._G_basis @ np.array([c, s, 1.0, q_x, q_y])).tolist()

    def _board_roi(self, G: list[float]) -> tuple[tuple[int, int, int, int] | None, bool]:
        """Sensor-pixel box [u0, u1) x [v0, v1) holding the board (None: not in view); does it cross z = 0?"""
        g00, g01, g02, g10, g11, g12, g20, g21, g22 = G
        us, vs, n_near = [], [], 0
        for a, b in self._corners:
            depth = g20 * a + g21 * b + g22  # X in F: along the optical axis
            if depth <= NEAR:
                n_near += 1
            else:
                us.append((g00 * a + g01 * b + g02) / depth)
                vs.append((g10 * a + g11 * b + g12) / depth)
        w, h = self.intrinsics.width, self.intrinsics.height
        if n_near == 4:
            return None, False
        if n_near:  # the board crosses the camera's plane: bound by the whole image
            return (0, w, 0, h), True
        u0, u1 = max(math.floor(min(us) - 1.0), 0), min(math.ceil(max(us) + 2.0), w)
        v0, v1 = max(math.floor(min(vs) - 1.0), 0), min(math.ceil(max(vs) + 2.0), h)
        if u0 >= u1 or v0 >= v1:
            return None, False
        return (u0, u1, v0, v1), False

    def _level_for(self, G: list[float]) -> int:
        """Pyramid level whose texels map closest to one supersampled pixel at the board's centre."""
        width, height = self.texture_size
        a, b = width / 2.0, height / 2.0
        g00, g01, g02, g10, g11, g12, g20, g21, g22 = G
        w = g20 * a + g21 * b + g22
        pu, pv = (g00 * a + g01 * b + g02) / w, (g10 * a + g11 * b + g12) / w
        # J = d(u, v)/d(a, b) = (G[:2, :2] - p G[2, :2]) / w
        det = ((g00 - pu * g20) * (g11 - pv * g21) - (g01 - pu * g21) * (g10 - pv * g20)) / (w * w)
        scale = math.sqrt(abs(det)) * self.supersample  # supersampled pixels per texel
        if not 0 < scale < 1:
            return 0 if scale >= 1 else len(self.levels) - 1
        return int(min(math.floor(math.log2(1.0 / scale)), len(self.levels) - 1))

    def render(self, pose: Pose2D, out: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]:
        """The noise-free mono8 image (height, width) of the board from ``pose`` (x, y, theta in F*)."""
        w, h = self.intrinsics.width, self.intrinsics.height
        frame = np.empty((h, w), np.uint8) if out is None else out
        frame.fill(self._background)
        self.draw(pose, frame)
        return frame

    def draw(self, pose: Pose2D, out: NDArray[np.uint8]) -> tuple[int, int, int, int] | None:
        """Draws the board from ``pose`` into ``out`` (mono8, the sensor's size) over the returned box
        [u0, u1) x [v0, v1) only, background where the board is not; the pixels outside the box are
        left as they were (``render`` fills them with the background). None: the board is out of view
        and nothing was drawn."""
        G = self._texture_to_image(pose)
        roi, crosses = self._board_roi(G)
        if roi is None:
            return None
        u0, u1, v0, v1 = roi
        k = self._level_for(G)
        S = self.supersample
        f = 2**k
        # Forward map F = A^-1 G L: level-k texel -> supersampled ROI sample, with
        # L: level-k texel -> level-0 texel, a0 = f a_k + (f - 1)/2 (INTER_AREA halvings average 2x2 blocks),
        # A: supersampled ROI sample (j, i) -> sensor pixel, u = u0 + (j + 0.5)/S - 0.5.
        # warpPerspective inverts F itself (LU, double), as np.linalg.solve(G L, A) did here before.
        c = (f - 1) / 2.0
        du, dv = S * (u0 - 0.5) + 0.5, S * (v0 - 0.5) + 0.5  # A^-1: j = S u - du, i = S v - dv
        g00, g01, g02, g10, g11, g12, g20, g21, g22 = G
        rows = (
            (S * g00 - du * g20, S * g01 - du * g21, S * g02 - du * g22),
            (S * g10 - dv * g20, S * g11 - dv * g21, S * g12 - dv * g22),
            (g20, g21, g22),
        )  # A^-1 G
        F = np.array([[f * x, f * y, z + c * (x + y)] for x, y, z in rows])  # (A^-1 G) L
        background = self._background
        sup = self._super[: (v1 - v0) * S, : (u1 - u0) * S]
        if crosses:
            try:
                to_texture = np.linalg.inv(F)
            except np.linalg.LinAlgError:
                return None
        cv2.warpPerspective(
            self.levels[k],
            F,
            (sup.shape[1], sup.shape[0]),
            dst=sup,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=background,
        )
        if crosses:  # blank the samples whose ray meets the plane behind the camera (a warp cannot tell)
            jj, ii = np.meshgrid(np.arange(sup.shape[1]), np.arange(sup.shape[0]))
            sup[to_texture[2, 0] * jj + to_texture[2, 1] * ii + to_texture[2, 2] <= 0] = background
        if S == 1:
            out[v0:v1, u0:u1] = sup
        else:
            cv2.resize(sup, (u1 - u0, v1 - v0), dst=out[v0:v1, u0:u1], interpolation=cv2.INTER_AREA)
        return roi


class DotBoardRenderer(PlanarBoardRenderer):
    """The board of dark dots: discs of ``radius`` (m) centred on ``points_star``; ``margin`` (m,
    default 2 radii) of white past the outermost dots."""

    def __init__(
        self,
        intrinsics: Intrinsics,
        points_star: ArrayLike,
        radius: float,
        margin: float | None = None,
        look: BoardLook | None = None,
        supersample: int = 2,
    ) -> None:
        if not radius > 0:
            raise ConfigError(f"dot radius must be positive, got {radius}")
        self.radius = float(radius)
        margin = 2.0 * radius if margin is None else float(margin)
        super().__init__(intrinsics, points_star, margin, self.radius / TEXELS_PER_RADIUS, look, supersample)

    @property
    def dot_texels(self) -> NDArray[np.float64]:
        return self.point_texels

    def _master_texture(self) -> NDArray[np.float32]:
        """Level 0 in float32: board grey everywhere, minus each dot's exact disc coverage (supersampled)."""
        width, height = self.texture_size
        look = self.look
        tex = np.full((height, width), look.board, np.float32)
        r = self.radius / self.texel
        k = COVERAGE_SUBSAMPLES
        offsets = (np.arange(k) + 0.5) / k - 0.5
        for a_c, b_c in self.point_texels:
            a0, a1 = max(math.floor(a_c - r - 1), 0), min(math.ceil(a_c + r + 1) + 1, width)
            b0, b1 = max(math.floor(b_c - r - 1), 0), min(math.ceil(b_c + r + 1) + 1, height)
            da = (np.arange(a0, a1)[:, None] + offsets[None, :]).ravel() - a_c
            db = (np.arange(b0, b1)[:, None] + offsets[None, :]).ravel() - b_c
            inside = (db[:, None] ** 2 + da[None, :] ** 2 <= r * r).astype(np.float32)
            coverage = inside.reshape(b1 - b0, k, a1 - a0, k).mean(axis=(1, 3))
            roi = tex[b0:b1, a0:a1]
            np.minimum(roi, look.board - (look.board - look.dot) * coverage, out=roi)
        return tex


class MarkerBoardRenderer(PlanarBoardRenderer):
    """A board of ArUco / AprilTag markers whose outer corners are ``points_star``: four per marker,
    marker k of ``marker_ids`` at rows 4k..4k+3, clockwise from its printed top-left (OpenCV's corner
    order), so the detector's corner 4 * id + c is row 4k + c. Any convex quadrilateral works; the
    marker is drawn into it by the homography from its cells, with each texel's ink coverage
    (``COVERAGE_SUBSAMPLES`` per side). ``margin`` (m) is the white quiet zone past the outer corners.
    """

    def __init__(
        self,
        intrinsics: Intrinsics,
        points_star: ArrayLike,
        dictionary: str,
        marker_ids: tuple[int, ...] | list[int],
        margin: float = 0.03,
        look: BoardLook | None = None,
        supersample: int = 2,
    ) -> None:
        from wmr_hil.vision.aruco import dictionary_from_name  # cv2.aruco: only a marker board needs it

        points = np.asarray(points_star, dtype=float).reshape(-1, 3)
        self.marker_ids = tuple(int(i) for i in marker_ids)
        if points.shape[0] != 4 * len(self.marker_ids) or not self.marker_ids:
            raise ConfigError(f"{len(self.marker_ids)} markers need {4 * len(self.marker_ids)} corner points")
        self._dictionary = dictionary_from_name(dictionary)
        self.cells = int(self._dictionary.markerSize) + 2  # bits plus the one-bit black border
        sides = np.linalg.norm(points.reshape(-1, 4, 3) - np.roll(points.reshape(-1, 4, 3), 1, axis=1), axis=2)
        texel = float(sides.min()) / (self.cells * TEXELS_PER_CELL)
        super().__init__(intrinsics, points, margin, texel, look, supersample)

    def _master_texture(self) -> NDArray[np.float32]:
        width, height = self.texture_size
        look = self.look
        tex = np.full((height, width), look.board, np.float32)
        k = COVERAGE_SUBSAMPLES
        n = self.cells
        cell_edges = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32)
        for j, marker_id in enumerate(self.marker_ids):
            cells = cv2.aruco.generateImageMarker(self._dictionary, marker_id, n, borderBits=1)
            quad = self.point_texels[4 * j : 4 * j + 4]
            a0, b0 = np.floor(quad.min(axis=0)).astype(int) - 1
            a1, b1 = np.ceil(quad.max(axis=0)).astype(int) + 2
            a0, b0, a1, b1 = max(a0, 0), max(b0, 0), min(a1, width), min(b1, height)
            # fine sample (x, y) of the ROI -> level-0 texel a = a0 + (x + 0.5)/k - 0.5
            fine = (quad - [a0, b0] + 0.5) * k - 0.5
            H = cv2.getPerspectiveTransform(cell_edges, fine.astype(np.float32))
            ink = cv2.warpPerspective(
                255 - cells, H, ((a1 - a0) * k, (b1 - b0) * k), flags=cv2.INTER_NEAREST, borderValue=0
            )
            coverage = cv2.resize(ink.astype(np.float32) / 255.0, (a1 - a0, b1 - b0), interpolation=cv2.INTER_AREA)
            roi = tex[b0:b1, a0:a1]
            np.minimum(roi, look.board - (look.board - look.dot) * coverage, out=roi)
        return tex


def marker_wall_points(
    layout: list[list[int]] | tuple[tuple[int, ...], ...],
    side: float,
    gap: float,
    distance: float = 2.0,
    centre: tuple[float, float] = (0.0, 0.0),
) -> tuple[NDArray[np.float64], tuple[int, ...]]:
    """[target] points and [grabber] marker_ids of a grid of markers on a wall ``distance`` m ahead of F*.

    ``layout[row][col]`` are the marker ids as seen from F* (row 0 on top, column 0 on the left of the
    image); ``side`` is a marker's outer side (m), ``gap`` the white between markers (m), ``centre``
    the grid's centre (Y left, Z up, m). Points are each marker's corners top-left, top-right,
    bottom-right, bottom-left as seen from F* (image right is -Y, image down is -Z).
    """
    rows = len(layout)
    cols = max(len(r) for r in layout)
    width, height = cols * side + (cols - 1) * gap, rows * side + (rows - 1) * gap
    y_left, z_top = centre[0] + width / 2.0, centre[1] + height / 2.0
    points: list[tuple[float, float, float]] = []
    ids: list[int] = []
    for r, row in enumerate(layout):
        for c, marker_id in enumerate(row):
            y0, z0 = y_left - c * (side + gap), z_top - r * (side + gap)
            points += [(distance, y0, z0), (distance, y0 - side, z0), (distance, y0 - side, z0 - side)]
            points.append((distance, y0, z0 - side))
            ids.append(int(marker_id))
    return np.asarray(points, dtype=float), tuple(ids)
