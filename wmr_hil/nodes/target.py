"""``wmr-hil target``: a printable target at true scale with its board file, and a check of a photographed print.

    wmr-hil target --kind dots --out target.svg                 # target.svg + target.board.toml
    wmr-hil target --kind aruco --size 0.3 --out target.svg
    wmr-hil target --check photo.png --board target.board.toml --config robot.toml

The SVG's page is the board at 1:1 (width and height in millimetres) with ``margin`` of white around
the ink (the quiet zone marker detection needs), then a 100 mm scale bar with 10 mm ticks and a
caption. Print it at 100 % ("actual size", no fit-to-page) and measure the bar: the method itself
does not need the print's scale (the law uses only the image, eqs. 12-17 work up to the scale d*),
but the board's pose derived from it (the simulated camera, the precision ``wmr-hil teach`` reports
in metres) does. Layouts (``wmr_hil.vision.board.default_board``): dots, a square of 4 with a fifth
on its top side at one third (one reading only, so the ids are the same whichever way the board is
seen: rows of the board file); markers, a 2 x 2 grid of ids 0-3, their corners 4 * id + c clockwise
from each marker's top-left as printed.

``--check PHOTO`` finds the board's points in the photo (the [camera] of ``--config``), and says
which ids are found and which are missing, how well the board's layout explains them (the RMS of
the planar PnP fit, px) and the print's aspect (its height/width scale ratio, from the fit with the
layout stretched in y; 1 for a true print). A uniform scale cannot be seen in a photo of the print
alone: that is the scale bar's job. Exit 0 when every id is found, the fit is within ``--tol-px``
and the aspect within 1 %; 1 otherwise; 2 for bad input.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import cv2
import numpy as np

from wmr_hil.config import intrinsics_from_config, load_toml
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.vision.board import (
    BOARD_KINDS,
    Board,
    board_pose,
    board_toml,
    default_board,
    find_board_points,
    load_board,
    pose_from_object_points,
)
from wmr_hil.vision.points import ImagePoints

log = logging.getLogger("wmr_hil.target")

#: The scale bar's length (mm) and the page's strip below the board that holds it and the caption (mm).
SCALE_BAR_MM = 100.0
STRIP_MM = 22.0
#: Largest aspect error (|height/width scale - 1|) a print passes with.
MAX_ASPECT_ERROR = 0.01


def _mm(metres: float) -> str:
    return f"{metres * 1000.0:.4f}".rstrip("0").rstrip(".")


def target_svg(board: Board, caption: str = "") -> str:
    """The page: the board at 1:1 (SVG user unit = 1 mm, board metre x maps to x mm from the page's
    left after the margin), the scale bar and a caption below it."""
    x0, y0, x1, y1 = board.ink_extent()
    left, top = x0 - board.margin, y0 - board.margin
    width_m, board_h = (x1 + board.margin) - left, (y1 + board.margin) - top
    page_w = max(width_m * 1000.0, SCALE_BAR_MM + 20.0)
    page_h = board_h * 1000.0 + STRIP_MM
    ox = (page_w - width_m * 1000.0) / 2.0  # board centred on a page widened for the bar

    def X(x: float) -> str:
        return f"{ox + (x - left) * 1000.0:.4f}"

    def Y(y: float) -> str:
        return f"{(y - top) * 1000.0:.4f}"

    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{page_w:.4f}mm" height="{page_h:.4f}mm" '
        f'viewBox="0 0 {page_w:.4f} {page_h:.4f}">',
        f"<!-- wmr-hil target: {board.kind}; print at 100 % (actual size); 1 user unit = 1 mm -->",
        f'<rect x="0" y="0" width="{page_w:.4f}" height="{page_h:.4f}" fill="white"/>',
        f'<g id="board" fill="black" shape-rendering="crispEdges" data-left-mm="{ox:.4f}">',
    ]
    if board.kind == "dots":
        for k, (x, y) in enumerate(board.points):
            out.append(f'<circle id="dot{k}" cx="{X(x)}" cy="{Y(y)}" r="{_mm(board.dot_radius)}"/>')
    else:
        from wmr_hil.vision.aruco import dictionary_from_name  # cv2.aruco only for markers

        dic = dictionary_from_name(board.marker_dictionary)
        n = int(dic.markerSize) + 2
        cell = board.marker_size / n
        for marker_id, (cx, cy) in zip(board.marker_ids, board.points, strict=True):
            bits = cv2.aruco.generateImageMarker(dic, marker_id, n, borderBits=1)
            mx, my = cx - board.marker_size / 2.0, cy - board.marker_size / 2.0
            out.append(f'<g id="marker{marker_id}">')
            for r in range(n):
                c = 0
                while c < n:  # one rect per run of black cells: no hairlines between cells
                    if bits[r, c] != 0:
                        c += 1
                        continue
                    run = c
                    while c < n and bits[r, c] == 0:
                        c += 1
                    out.append(
                        f'<rect x="{X(mx + run * cell)}" y="{Y(my + r * cell)}" width="{_mm((c - run) * cell)}" '
                        f'height="{_mm(cell)}"/>'
                    )
            out.append("</g>")
    out.append("</g>")
    bar_y = board_h * 1000.0 + 6.0
    bar_x = (page_w - SCALE_BAR_MM) / 2.0
    out.append(f'<g id="scale-bar" stroke="black" stroke-width="0.3" data-length-mm="{SCALE_BAR_MM:g}">')
    out.append(f'<line x1="{bar_x:.4f}" y1="{bar_y:.4f}" x2="{bar_x + SCALE_BAR_MM:.4f}" y2="{bar_y:.4f}"/>')
    for k in range(11):
        tick = 3.0 if k % 5 == 0 else 1.5
        x = bar_x + 10.0 * k
        out.append(f'<line x1="{x:.4f}" y1="{bar_y - tick:.4f}" x2="{x:.4f}" y2="{bar_y:.4f}"/>')
    out.append("</g>")
    text = caption or f"{board.kind} target: the bar is {SCALE_BAR_MM:g} mm when printed at 100 %"
    out.append(
        f'<text x="{page_w / 2:.4f}" y="{bar_y + 7.0:.4f}" font-family="sans-serif" font-size="3.5" '
        f'text-anchor="middle">{text}</text>'
    )
    out.append("</svg>")
    return "\n".join(out) + "\n"


def write_target(board: Board, svg_path: Path, board_path: Path) -> None:
    """The SVG page and its board file."""
    svg_path.parent.mkdir(parents=True, exist_ok=True)
    name = board_path.name
    caption = f"{board.kind} target, board file {name}: the bar is {SCALE_BAR_MM:g} mm at 100 %"
    svg_path.write_text(target_svg(board, caption), encoding="utf-8")
    comment = (
        f"wmr-hil target: the board printed in {svg_path.name} (print at 100 %, check the {SCALE_BAR_MM:g} mm bar).\n"
        "Give it to teach: wmr-hil teach --board THIS_FILE ... ; ids: dots by row, markers 4 * id + corner."
    )
    board_path.write_text(board_toml(board, comment), encoding="utf-8")


def print_aspect(board: Board, points: ImagePoints, intrinsics: Intrinsics) -> float:
    """The print's height/width scale ratio: the k minimising the PnP residual of the board's points
    with y stretched by k (golden-section over 0.8-1.25; 1 for a true print). Measured on rendered
    photos 1.1 m away: true 1.02 / 1.05 / 1.10 read 1.0197 / 1.0500 / 1.0997."""
    index = {i: k for k, i in enumerate(board.point_ids)}
    obj = board.object_points()[[index[i] for i in points.ids]]

    def rms(k: float) -> float:
        return pose_from_object_points(obj * [1.0, k, 1.0], points.uv, intrinsics).rms_px

    a, b = 0.8, 1.25
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = rms(c), rms(d)
    for _ in range(40):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = rms(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = rms(d)
    return (a + b) / 2.0


def check_photo(board: Board, image: np.ndarray, intrinsics: Intrinsics, tol_px: float) -> tuple[bool, list[str]]:
    """Is the photographed print the board? (pass, report lines)."""
    h, w = image.shape[:2]
    if (w, h) != (intrinsics.width, intrinsics.height):
        raise ConfigError(f"the photo is {w}x{h}, [camera] says {intrinsics.width}x{intrinsics.height}")
    points = find_board_points(board, image)
    wanted = board.point_ids
    found = [i for i in wanted if i in points.ids]
    missing = [i for i in wanted if i not in points.ids]
    lines = [f"ids found: {len(found)} of {len(wanted)}" + (f"; missing {missing}" if missing else "")]
    if len(found) < 4:
        lines.append("too few board points to check the layout (4 needed)")
        return False, lines
    mask = [i in wanted for i in points.ids]
    points = points.subset(mask)
    pose = board_pose(board, points.ids, points.uv, intrinsics)
    aspect = print_aspect(board, points, intrinsics)
    lines.append(f"layout fit: rms {pose.rms_px:.3f} px over {len(points)} points (tolerance {tol_px:g} px)")
    lines.append(f"print aspect (height/width scale): {aspect:.4f}")
    lines.append(
        f"board seen {pose.distance:.3f} m away, tilted {math.degrees(pose.tilt):.1f} deg "
        "(at the board file's scale: a uniform print scale is not visible in a photo, measure the bar)"
    )
    ok = not missing and pose.rms_px <= tol_px and abs(aspect - 1.0) <= MAX_ASPECT_ERROR
    lines.append("print OK" if ok else "print does NOT match the board file")
    return ok, lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil target", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument("--kind", choices=BOARD_KINDS, default="dots", help="what is printed")
    parser.add_argument("--size", type=float, default=0.16, help="the ink's side (m; 0.16 fits A4 and Letter)")
    parser.add_argument("--dictionary", default="", help="markers: cv2.aruco DICT_* name ('': the kind's default)")
    parser.add_argument("--dot-radius", type=float, default=0.0, help="dots: radius (m; 0: size / 16)")
    parser.add_argument("--out", type=Path, default=Path("target.svg"), help="the SVG page to write")
    parser.add_argument("--board", type=Path, help="board file to write (default: OUT with .board.toml), or to check")
    parser.add_argument("--check", metavar="PHOTO", type=Path, help="check a photographed print against --board")
    parser.add_argument("--config", help="TOML config whose [camera] took the photo (--check)")
    parser.add_argument("--tol-px", type=float, default=1.0, help="--check: largest RMS of the layout fit (px)")
    args = parser.parse_args(argv)
    if args.check is None:
        with exits_with(2, log):
            board = default_board(args.kind, args.size, args.dictionary, args.dot_radius)
            board_path = args.board or args.out.with_suffix(".board.toml")
            write_target(board, args.out, board_path)
        log.info("wrote %s and %s (%s, ink %.0f mm)", args.out, board_path, board.kind, args.size * 1000)
        return 0
    with exits_with(2, log):
        if args.board is None:
            raise ConfigError("--check needs --board (the board file the print was made from)")
        board = load_board(args.board)
        intrinsics = intrinsics_from_config(load_toml(args.config) if args.config else {})
        image = cv2.imread(str(args.check), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ConfigError(f"cannot read the photo {args.check}")
        ok, lines = check_photo(board, image, intrinsics, args.tol_px)
    for line in lines:
        print(line)
    return 0 if ok else 1
