"""A target defined on its own board: the 2-D layout in metres on the target plane, not points in F*.

A board file (TOML, written by ``wmr-hil target``) says what is printed::

    [board]
    kind = "dots"              # "dots" | "aruco" | "apriltag"
    points = [[0.0, 0.0], [0.2, 0.0], [0.2, 0.2], [0.0, 0.2], [0.07, 0.0]]   # metres, see below
    dot_radius = 0.02          # dots: disc radius (m)
    dictionary = ""            # markers: cv2.aruco DICT_* name ("": DICT_4X4_50 / DICT_APRILTAG_36h11)
    marker_ids = []            # markers: one id per point
    marker_size = 0.0          # markers: outer side of the black border (m)
    margin = 0.04              # white quiet zone printed past the outermost ink (m)

Board coordinates are OpenCV's object convention, as the print is seen from the front: x to the
right, y down, z = 0 on the paper (into the board is +z), metres. ``points`` are the dots' centres
(point id = row) or the markers' centres (point ids 4 * marker id + c, c = 0..3 the marker's outer
corners clockwise from its top-left as printed: OpenCV's order, ``wmr_hil.vision.aruco``).

Nothing here needs the goal camera frame F*. Where the 3-D board is needed (the simulated camera's
rendering, the scenario's [target] points), it comes from the taught image: the board's pose in the
goal camera is the planar PnP of its metric layout against the taught pixels (``board_pose``,
cv2.solvePnP IPPE then iterative refinement), and its points in F* (paper frame) are
``frames.paper_from_opencv(R P + t)`` (``BoardPose.points_star``). A scenario that places a board
itself uses ``board_facing``: the board upright, facing F* at a distance.

Dots carry no ids of their own: ``identify_dots`` finds which detection is which board dot by the
homography of 4 of them explaining all the others, with the print seen from the front (no mirror).
A layout with a symmetry (a square of 4 dots) fits in several ways; it is then read upright (the
board's x axis closest to the image's u axis). ``wmr-hil target``'s dot layouts add a fifth dot
off the symmetry so that there is one fit only.
"""

from __future__ import annotations

import itertools
import logging
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.frames import paper_from_opencv
from wmr_hil.vision.points import ImagePoints

log = logging.getLogger(__name__)

BOARD_KINDS = ("dots", "aruco", "apriltag")
DEFAULT_DICTIONARY = {"aruco": "DICT_4X4_50", "apriltag": "DICT_APRILTAG_36h11"}


@dataclass(frozen=True)
class Board:
    """[board] of a board file; its fields are the file's keys (see the module docstring)."""

    kind: str = "dots"
    points: tuple[tuple[float, float], ...] = ()
    dot_radius: float = 0.0
    dictionary: str = ""
    marker_ids: tuple[int, ...] = ()
    marker_size: float = 0.0
    margin: float = 0.04
    source: str = field(default="", compare=False)  # the file it was read from (not a key)

    def __post_init__(self) -> None:
        where = f"board {self.source}" if self.source else "board"
        object.__setattr__(self, "points", tuple((float(x), float(y)) for x, y in self.points))
        object.__setattr__(self, "marker_ids", tuple(int(i) for i in self.marker_ids))
        if self.kind not in BOARD_KINDS:
            raise ConfigError(f"{where}: kind {self.kind!r} is unknown; known: {list(BOARD_KINDS)}")
        if self.margin < 0:
            raise ConfigError(f"{where}: margin must be >= 0")
        if self.kind == "dots":
            if len(self.points) < 4:
                raise ConfigError(f"{where}: a dot board needs at least 4 points (identification needs 4)")
            if not self.dot_radius > 0:
                raise ConfigError(f"{where}: dot_radius must be > 0 (m)")
            if self.marker_ids:
                raise ConfigError(f"{where}: marker_ids are for marker boards, not dots")
            gaps = [math.dist(a, b) for a, b in itertools.combinations(self.points, 2)]
            if min(gaps) < 3 * self.dot_radius:
                raise ConfigError(f"{where}: dots closer than 3 radii ({min(gaps):.4f} m) merge when seen from afar")
        else:
            if len(self.marker_ids) != len(self.points) or not self.points:
                raise ConfigError(f"{where}: give one marker id per point (the markers' centres)")
            if len(set(self.marker_ids)) != len(self.marker_ids) or min(self.marker_ids) < 0:
                raise ConfigError(f"{where}: marker_ids must be distinct and >= 0")
            if not self.marker_size > 0:
                raise ConfigError(f"{where}: marker_size must be > 0 (m, the outer side of the black border)")
            if len(self.points) > 1:
                gaps = [max(abs(a[0] - b[0]), abs(a[1] - b[1])) for a, b in itertools.combinations(self.points, 2)]
                if min(gaps) < self.marker_size:
                    raise ConfigError(f"{where}: markers overlap (centres closer than marker_size)")
        if self.kind == "dots" and np.linalg.matrix_rank(np.c_[self.xy, np.ones(len(self.points))], 1e-9) < 3:
            raise ConfigError(f"{where}: the dots are collinear")

    @property
    def xy(self) -> NDArray[np.float64]:
        """``points`` as an (N, 2) array (board metres)."""
        return np.asarray(self.points, dtype=float).reshape(-1, 2)

    @property
    def marker_dictionary(self) -> str:
        return self.dictionary or DEFAULT_DICTIONARY.get(self.kind, "")

    @property
    def point_ids(self) -> tuple[int, ...]:
        """The ids of ``object_points``' rows: dot rows, or 4 * marker id + corner."""
        if self.kind == "dots":
            return tuple(range(len(self.points)))
        return tuple(4 * m + c for m in self.marker_ids for c in range(4))

    def object_points(self) -> NDArray[np.float64]:
        """The target's points on the board (N, 3), z = 0, in ``point_ids`` order."""
        if self.kind == "dots":
            xy = self.xy
        else:
            h = self.marker_size / 2.0
            corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])  # TL, TR, BR, BL as printed
            xy = (self.xy[:, None, :] + corners[None]).reshape(-1, 2)
        return np.c_[xy, np.zeros(xy.shape[0])]

    def ink_extent(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): the box the ink covers on the board (m), before the margin."""
        r = self.dot_radius if self.kind == "dots" else self.marker_size / 2.0
        xy = self.xy
        return (
            float(xy[:, 0].min() - r),
            float(xy[:, 1].min() - r),
            float(xy[:, 0].max() + r),
            float(xy[:, 1].max() + r),
        )

    def describe(self) -> dict[str, Any]:
        """The board as a teach file's "target" records it (the file's keys, plus where it came from)."""
        out: dict[str, Any] = {"kind": self.kind, "layout": [list(p) for p in self.points], "margin": self.margin}
        if self.kind == "dots":
            out["radius"] = self.dot_radius
        else:
            out |= {"dictionary": self.marker_dictionary, "marker_ids": list(self.marker_ids)}
            out["marker_size"] = self.marker_size
        if self.source:
            out["board_file"] = self.source
        return out


BOARD_KEYS = tuple(f.name for f in fields(Board) if f.name != "source")


def board_from_table(table: Mapping[str, Any], source: str = "") -> Board:
    """A [board] table (parsed TOML) as a Board; ConfigError naming an unknown key or a bad value."""
    unknown = sorted(set(table) - set(BOARD_KEYS))
    if unknown:
        raise ConfigError(f"board {source}: unknown keys {unknown}; known: {list(BOARD_KEYS)}")
    try:
        return Board(**dict(table), source=source)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"board {source}: {err}") from err


def load_board(path: str | Path) -> Board:
    """Read a board file; ConfigError naming the file and what is wrong."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as err:
        raise ConfigError(f"cannot read board file {path}: {err.strerror}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"board file {path} is not TOML: {err}") from err
    if not isinstance(data.get("board"), Mapping):
        raise ConfigError(f"board file {path} has no [board] table")
    return board_from_table(data["board"], str(path))


def board_toml(board: Board, comment: str = "") -> str:
    """The board file's text (comment lines first)."""
    lines = [f"# {line}" if line else "#" for line in comment.splitlines()]
    lines += ["[board]", f'kind = "{board.kind}"']
    pts = ", ".join(f"[{x:.9g}, {y:.9g}]" for x, y in board.points)
    what = "dot" if board.kind == "dots" else "marker"
    lines.append(f"points = [{pts}]   # m, x right, y down as printed; {what} centres")
    if board.kind == "dots":
        lines.append(f"dot_radius = {board.dot_radius:.9g}")
    else:
        lines.append(f'dictionary = "{board.marker_dictionary}"')
        lines.append(f"marker_ids = [{', '.join(str(i) for i in board.marker_ids)}]")
        lines.append(f"marker_size = {board.marker_size:.9g}   # m, outer side of the black border")
    lines.append(f"margin = {board.margin:.9g}   # m of white past the outermost ink")
    return "\n".join(lines) + "\n"


def default_board(kind: str, size: float = 0.16, dictionary: str = "", dot_radius: float = 0.0) -> Board:
    """A board whose ink spans ``size`` metres (0.16: its page, margin and scale bar fit A4 and
    Letter). Dots: a square of 4 with a fifth on its top side at 1/3 (no symmetry: one
    identification), radius size / 16. Markers: a 2 x 2 grid of ids 0-3, side 0.4 size, gap 0.2 size."""
    if not size > 0:
        raise ConfigError("target size must be > 0 (m)")
    if kind == "dots":
        r = dot_radius or size / 16.0
        s = size - 2 * r
        pts = ((0.0, 0.0), (s, 0.0), (s, s), (0.0, s), (s / 3.0, 0.0))
        return Board("dots", pts, dot_radius=r, margin=2 * r)
    if kind not in BOARD_KINDS:
        raise ConfigError(f"target kind {kind!r} is unknown; known: {list(BOARD_KINDS)}")
    side = size * 0.4
    c = side / 2.0
    pts = ((c, c), (size - c, c), (size - c, size - c), (c, size - c))
    dictionary = dictionary or DEFAULT_DICTIONARY[kind]
    return Board(kind, pts, dictionary=dictionary, marker_ids=(0, 1, 2, 3), marker_size=side, margin=side / 4.0)


# --- the board in an image -------------------------------------------------------------------------


class BoardPose(NamedTuple):
    """The board in the goal camera: p_cam = R P + t (OpenCV frame), and the RMS reprojection (px)."""

    R: NDArray[np.float64]
    t: NDArray[np.float64]
    rms_px: float

    def points_cv(self, board: Board) -> NDArray[np.float64]:
        return board.object_points() @ self.R.T + self.t

    def points_star(self, board: Board) -> NDArray[np.float64]:
        """[target] points in F* (paper frame, metres), ``board.point_ids`` order."""
        return paper_from_opencv(self.points_cv(board))

    @property
    def distance(self) -> float:
        """Distance (m) from the camera to the board's origin."""
        return float(np.linalg.norm(self.t))

    @property
    def tilt(self) -> float:
        """Angle (rad) between the board's normal and the optical axis (0: seen face on)."""
        return float(math.acos(min(1.0, abs(self.R[2, 2]))))


def board_pose(board: Board, ids: Sequence[int], uv: ArrayLike, intrinsics: Intrinsics) -> BoardPose:
    """The board's pose in the camera that saw its points ``ids`` at pixels ``uv`` (N, 2).

    Planar PnP: cv2.solvePnP with SOLVEPNP_IPPE (the planar case's two candidates, the better kept),
    then SOLVEPNP_ITERATIVE from it. GeometryError for fewer than 4 points or an id not on the board."""
    index = {i: k for k, i in enumerate(board.point_ids)}
    missing = [i for i in ids if i not in index]
    if missing:
        raise GeometryError(f"points {missing} are not on the board")
    if len(ids) < 4:
        raise GeometryError(f"{len(ids)} board points seen: the pose needs 4")
    return pose_from_object_points(board.object_points()[[index[i] for i in ids]], uv, intrinsics)


def pose_from_object_points(obj: ArrayLike, uv: ArrayLike, intrinsics: Intrinsics) -> BoardPose:
    """``board_pose`` of planar object points (N, 3), z = 0, seen at pixels ``uv`` (N, 2)."""
    obj = np.asarray(obj, dtype=float).reshape(-1, 3)
    img = np.asarray(uv, dtype=float).reshape(-1, 1, 2)
    dist = np.asarray(intrinsics.dist, float) if intrinsics.dist else None
    ok, rvec, tvec = cv2.solvePnP(obj.reshape(-1, 1, 3), img, intrinsics.K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise GeometryError("the board's pose cannot be found from these points")
    ok, rvec, tvec = cv2.solvePnP(
        obj.reshape(-1, 1, 3), img, intrinsics.K, dist, rvec, tvec, True, flags=cv2.SOLVEPNP_ITERATIVE
    )
    proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, intrinsics.K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    if t[2] <= 0:
        raise GeometryError("the board's pose puts it behind the camera")
    return BoardPose(R, t, rms)


def board_facing(board: Board, distance: float, centre: tuple[float, float] = (0.0, 0.0)) -> NDArray[np.float64]:
    """[target] points in F* (paper frame) of the board upright on a wall ``distance`` m ahead, facing
    F*, its ink's centre at ``centre`` = (Y left, Z up) m: board x right is -Y, board y down is -Z."""
    x0, y0, x1, y1 = board.ink_extent()
    P = board.object_points()
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    return np.c_[np.full(P.shape[0], float(distance)), centre[0] - (P[:, 0] - cx), centre[1] - (P[:, 1] - cy)]


class DotIdentity(NamedTuple):
    """Which detection is which board dot: ids (board rows), their pixels, the fit's RMS residual (px)."""

    ids: tuple[int, ...]
    uv: NDArray[np.float64]
    rms_px: float


def _signed_area(p: NDArray[np.float64]) -> float:
    return float((p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[2, 0] - p[0, 0]) * (p[1, 1] - p[0, 1]))


def _basis(xy: NDArray[np.float64]) -> list[int]:
    """4 board dots spanning the board best (the largest convex quadrilateral), in hull order: the
    homography's basis."""
    best: list[int] = [0, 1, 2, 3]
    best_area = -1.0
    for combo in itertools.combinations(range(xy.shape[0]), 4):
        hull = cv2.convexHull(xy[list(combo)].astype(np.float32), returnPoints=False).ravel()
        if len(hull) < 4:
            continue
        area = cv2.contourArea(xy[[combo[k] for k in hull]].astype(np.float32))
        if area > best_area:
            best, best_area = [combo[k] for k in hull], area
    return best


def _convex_signs(p: NDArray[np.float64]) -> set[float]:
    """The signs of the turns of the closed quadrilateral p (4, 2): one sign iff it is convex."""
    return {math.copysign(1.0, _signed_area(p[[k, (k + 1) % 4, (k + 2) % 4]])) for k in range(4)}


def identify_dots(board: Board, uv: ArrayLike, tol: float = 0.25) -> DotIdentity:
    """Name the detected dot centroids ``uv`` (M, 2) after the board's dots, with no prior pose.

    Every ordered choice of 4 detections for the board's 4 spanning dots gives a homography; it is
    kept when it maps every board dot within ``tol`` times the smallest projected dot spacing of a
    distinct detection, and the 4 dots' quadrilateral stays convex with its orientation (the print
    seen from the front: no mirror, no fold through the line at infinity). Among
    fits of equal count the least residual wins, and where a symmetric layout fits several ways the
    one whose board x axis is closest to the image's u axis (read upright). GeometryError when no
    fit explains every dot (a dot hidden, or too many blobs to try: at most 12)."""
    det = np.asarray(uv, dtype=float).reshape(-1, 2)
    xy = board.xy
    n, m = xy.shape[0], det.shape[0]
    if m < n:
        raise GeometryError(f"{m} dots found, the board has {n}")
    if m > 12:
        raise GeometryError(f"{m} dark blobs found: too many to tell the board's {n} dots (clear the background)")
    basis = _basis(xy)
    src = xy[basis].astype(np.float32)
    board_signs = _convex_signs(xy[basis])
    centre = xy.mean(axis=0)
    fits: list[tuple[float, float, tuple[int, ...]]] = []
    for choice in itertools.permutations(range(m), 4):
        dst = det[list(choice)]
        if _convex_signs(dst) != board_signs:  # seen from behind (mirrored) or through infinity
            continue
        H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
        proj = cv2.perspectiveTransform(xy.reshape(-1, 1, 2), H).reshape(-1, 2)
        spacing = min(math.dist(a, b) for a, b in itertools.combinations(proj, 2))
        d = np.linalg.norm(proj[:, None, :] - det[None, :, :], axis=2)
        nearest = d.argmin(axis=1)
        if len(set(nearest.tolist())) < n or (d[np.arange(n), nearest] > tol * spacing).any():
            continue
        rms = float(np.sqrt(np.mean(d[np.arange(n), nearest] ** 2)))
        c = cv2.perspectiveTransform(np.array([[centre, centre + np.array([1e-3, 0.0])]]), H)[0]
        heading = abs(math.atan2(c[1, 1] - c[0, 1], c[1, 0] - c[0, 0]))
        fits.append((rms, heading, tuple(nearest.tolist())))
    if not fits:
        raise GeometryError(f"no view of the board explains {n} of the {m} dots found (a dot hidden or merged?)")
    best = min(f[0] for f in fits)
    # a symmetric layout's fits are equally good (to the noise): read it upright
    rms, _, match = min((f for f in fits if f[0] <= best + 0.5), key=lambda f: f[1])
    return DotIdentity(tuple(range(n)), det[list(match)], rms)


def find_board_points(board: Board, image: NDArray[np.uint8], refine: str = "edges") -> ImagePoints:
    """The board's points in a mono8 image with their board ids, no prior pose needed: dots by
    ``detect_dots`` and ``identify_dots`` (empty, with a log line, when they cannot be named), markers
    by their own ids (``MarkerDetector``, corner refinement ``refine``)."""
    if board.kind == "dots":
        from wmr_hil.vision.dot_detection import detect_dots

        dots = detect_dots(image)
        try:
            ident = identify_dots(board, dots.uv)
        except GeometryError as err:
            log.warning("%s", err)
            return ImagePoints.empty()
        return ImagePoints(ident.ids, ident.uv)
    from wmr_hil.vision.aruco import ArucoSettings, MarkerDetector

    return MarkerDetector(ArucoSettings(board.marker_dictionary, board.marker_ids, refine)).detect(image)


#: [target]'s keys when it names a board file instead of listing points (a scenario's world)
TARGET_BOARD_KEYS = ("board", "distance", "centre")


def expand_target_board(data: Mapping[str, Any], base_dir: str | Path = ".") -> dict[str, Any]:
    """A config document whose [target] places a board file, written out as the rest of the stack reads it.

    ``[target] board = "target.board.toml"`` (relative to ``base_dir``, the config's folder),
    ``distance`` (m, default 2) and ``centre`` ([Y left, Z up] m of the ink's centre, default [0, 0]):
    the board upright on a wall facing F* (``board_facing``). The result has [target] ``points`` (F*,
    paper frame, ``point_ids`` order), and [grabber] ``target``, ``dictionary``, ``marker_ids`` and
    [grabber.sim] ``dot_radius`` and ``board_margin`` from the board wherever the document gives none.
    A document whose [target] names no board is returned as it is."""
    target = data.get("target")
    if not isinstance(target, Mapping) or "board" not in target:
        return dict(data)
    unknown = sorted(set(target) - set(TARGET_BOARD_KEYS))
    if unknown:
        raise ConfigError(f"[target] with a board takes {list(TARGET_BOARD_KEYS)}, not {unknown} (no points)")
    path = Path(base_dir) / str(target["board"])
    board = load_board(path)
    distance = target.get("distance", 2.0)
    centre = target.get("centre", [0.0, 0.0])
    ok_centre = isinstance(centre, list) and len(centre) == 2 and all(isinstance(v, int | float) for v in centre)
    if not isinstance(distance, int | float) or not distance > 0 or not ok_centre:
        raise ConfigError("[target] distance must be > 0 (m) and centre [Y, Z] (m)")
    points = board_facing(board, float(distance), (float(centre[0]), float(centre[1])))
    out = {k: v for k, v in data.items()}
    out["target"] = {"points": points.tolist()}
    grabber = dict(out.get("grabber", {}))
    grabber.setdefault("target", board.kind)
    if board.kind != "dots":
        grabber.setdefault("dictionary", board.marker_dictionary)
        grabber.setdefault("marker_ids", list(board.marker_ids))
    sim = dict(grabber.get("sim", {}))
    if board.kind == "dots":
        sim.setdefault("dot_radius", board.dot_radius)
    sim.setdefault("board_margin", board.margin)
    grabber["sim"] = sim
    out["grabber"] = grabber
    return out
