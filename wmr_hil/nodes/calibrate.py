"""wmr-hil calibrate: camera intrinsics from chessboard / ChArUco images, into a config's [camera] table.

    wmr-hil calibrate --images 'calib/*.png' --board chessboard --cols 10 --rows 7 --square 0.025 \\
        --config deploy/wmr-hil.toml
    wmr-hil calibrate --video 0 --frames 30 --every 10 --board charuco --cols 8 --rows 6 \\
        --square 0.03 --marker 0.022 --dictionary DICT_4X4_50 --config robot.toml

Only the values of the [camera] table of ``--config`` are rewritten, each on its own line (its
comments and other keys kept); the rest of the file, comments included, stays as it was. Without
``--config`` the table is printed only.
"""

from __future__ import annotations

import argparse
import glob
import logging
import re
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr_hil.config import dump_toml, load_toml
from wmr_hil.errors import ConfigError, DeviceError, WmrError
from wmr_hil.nodes.process import DefaultsFormatter
from wmr_hil.vision.calibration import BoardSpec, CalibrationResult, calibrate, camera_table, find_corners

log = logging.getLogger(__name__)

_TABLE_HEADER = re.compile(r"^\s*\[\s*([^\]\s]+)\s*\]\s*(#.*)?$")


def image_files(patterns: list[str]) -> list[Path]:
    """Files named by globs or directories (every .png/.jpg/.jpeg/.bmp/.tif in it), sorted."""
    files: list[Path] = []
    for pattern in patterns:
        path = Path(pattern)
        if path.is_dir():
            files += [p for p in path.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif")]
        else:
            files += [Path(p) for p in glob.glob(pattern)]
    return sorted(set(files))


def _read_images(files: list[Path]) -> Iterator[tuple[str, NDArray[np.uint8]]]:
    for f in files:
        image = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if image is None:
            log.warning("cannot read %s as an image: skipped", f)
            continue
        yield str(f), image


def _read_video(source: str, frames: int, every: int) -> Iterator[tuple[str, NDArray[np.uint8]]]:
    cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
    if not cap.isOpened():
        raise DeviceError(f"cannot open video source {source!r}")
    try:
        k = 0
        taken = 0
        while taken < frames:
            ok, frame = cap.read()
            if not ok:
                break
            if k % every == 0:
                taken += 1
                yield f"{source}#{k}", cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
            k += 1
    finally:
        cap.release()


def calibrate_images(
    images: Iterator[tuple[str, NDArray[np.uint8]]], board: BoardSpec, **kwargs: Any
) -> tuple[CalibrationResult, int]:
    """Detect the board in every image and calibrate; returns the result and the number of images."""
    views = []
    size: tuple[int, int] | None = None
    n = 0
    for name, image in images:
        n += 1
        shape = (image.shape[1], image.shape[0])
        if size is None:
            size = shape
        elif shape != size:
            raise ConfigError(f"{name} is {shape[0]}x{shape[1]}, the first image was {size[0]}x{size[1]}")
        view = find_corners(image, board)
        if view is None:
            log.info("%s: board not found", name)
            continue
        views.append(view)
    if size is None:
        raise ConfigError("no images to calibrate from")
    log.info("board found in %d of %d images", len(views), n)
    return calibrate(views, size, **kwargs), n


_KEY_LINE = re.compile(r"^(\s*)([A-Za-z_][A-Za-z0-9_]*)(\s*=\s*)([^#]*?)(\s*#.*)?$")


def _value_text(key: str, value: Any) -> str:
    """``value`` as TOML text (``dump_toml``'s spelling)."""
    return dump_toml({"t": {key: value}}).split("\n")[1].split(" = ", 1)[1]


def replace_camera_table(text: str, table: dict[str, Any]) -> str:
    """``text`` (a TOML document) with its [camera] table's keys updated from ``table``: each value
    replaced on its own line, so the line's comment, the table's comment lines and every other key and
    table are kept verbatim; a key the table did not have is added after its last key; the table is
    appended if there is none."""
    original = tomllib.loads(text) if text.strip() else {}
    old = original.get("camera", {})
    if not isinstance(old, dict):
        raise ConfigError("[camera] is not a table")
    lines = text.split("\n")
    start = next((i for i, line in enumerate(lines) if (m := _TABLE_HEADER.match(line)) and m[1] == "camera"), None)
    if start is None:
        block = dump_toml({"camera": table}).rstrip("\n")
        out = text.rstrip("\n") + ("\n\n" if text.strip() else "") + block + "\n"
    else:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
        done: set[str] = set()
        last_key = start
        for i in range(start + 1, end):
            m = _KEY_LINE.match(lines[i])
            if m is None or lines[i].lstrip().startswith("#"):
                continue
            indent, key, eq, _, comment = m.groups()
            last_key = i
            if key in table:
                lines[i] = f"{indent}{key}{eq}{_value_text(key, table[key])}{comment or ''}"
                done.add(key)
        added = [f"{key} = {_value_text(key, value)}" for key, value in table.items() if key not in done]
        lines[last_key + 1 : last_key + 1] = added
        out = "\n".join(lines)
    check = tomllib.loads(out)
    if {k: v for k, v in check.items() if k != "camera"} != {k: v for k, v in original.items() if k != "camera"}:
        raise ConfigError("rewriting [camera] would change other tables (a multi-line value in [camera]?)")
    if check.get("camera") != {**old, **table}:
        raise ConfigError("rewriting [camera] in place failed (a multi-line value in [camera]?): edit it by hand")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil calibrate", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", nargs="+", help="image files, globs or directories")
    src.add_argument("--video", help="cv2.VideoCapture source: a device index or a file / URL")
    parser.add_argument("--frames", type=int, default=30, help="frames to take from --video")
    parser.add_argument("--every", type=int, default=10, help="take every n-th frame of --video")
    parser.add_argument("--board", choices=("chessboard", "charuco"), default="chessboard", help="calibration board")
    parser.add_argument("--cols", type=int, default=9, help="squares across (inner corners: cols - 1)")
    parser.add_argument("--rows", type=int, default=6, help="squares down (inner corners: rows - 1)")
    parser.add_argument("--square", type=float, default=0.025, help="square side, m")
    parser.add_argument("--marker", type=float, default=0.018, help="ChArUco marker side, m")
    parser.add_argument("--dictionary", default="DICT_4X4_50", help="ChArUco marker dictionary")
    parser.add_argument("--min-views", type=int, default=8, help="fewest views the board must be found in")
    parser.add_argument("--max-rms", type=float, default=1.0, help="largest acceptable RMS error, px")
    parser.add_argument("--fix-k3", action="store_true", help="estimate k1 k2 p1 p2 only")
    parser.add_argument("--config", help="TOML config whose [camera] table is updated (created if missing)")
    args = parser.parse_args(argv)
    try:
        board = BoardSpec(args.board, args.cols, args.rows, args.square, args.marker, args.dictionary)
        if args.images:
            files = image_files(args.images)
            if not files:
                raise ConfigError(f"no image files match {args.images}")
            images = _read_images(files)
        else:
            images = _read_video(args.video, args.frames, max(args.every, 1))
        result, n = calibrate_images(
            images, board, min_views=args.min_views, max_rms_px=args.max_rms, fix_k3=args.fix_k3
        )
        table = camera_table(result.intrinsics)
        print(f"RMS reprojection error {result.rms_px:.4f} px over {result.views} views (of {n} images)")
        print(dump_toml({"camera": table}), end="")
        if args.config:
            path = Path(args.config)
            text = path.read_text() if path.exists() else ""
            if path.exists():
                load_toml(path)  # a clear error for an invalid file before touching it
            path.write_text(replace_camera_table(text, table))
            print(f"updated [camera] in {path}")
    except WmrError as err:
        print(f"wmr-hil calibrate: {err}", file=sys.stderr)
        return 2 if isinstance(err, ConfigError) else 1
    except OSError as err:
        print(f"wmr-hil calibrate: {err}", file=sys.stderr)
        return 1
    return 0
