"""wmr-hil calibrate: camera intrinsics from chessboard / ChArUco images, into a config's [camera] table.

    wmr-hil calibrate --images 'calib/*.png' --board chessboard --cols 10 --rows 7 --square 0.025 \\
        --config deploy/wmr-hil.toml
    wmr-hil calibrate --video 0 --frames 30 --every 10 --board charuco --cols 8 --rows 6 \\
        --square 0.03 --marker 0.022 --dictionary DICT_4X4_50 --config robot.toml
    wmr-hil calibrate --check-level --images drive/ --cols 9 --rows 6 --square 0.04 --config robot.toml
    wmr-hil calibrate --mount --odometry drive/odometry.csv --cols 9 --rows 6 --square 0.04 --config robot.toml

Only the values of the [camera] table of ``--config`` are rewritten, each on its own line (its
comments and other keys kept); the rest of the file, comments included, stays as it was. Without
``--config`` the table is printed only. Each value's standard deviation is printed with what it does
to the pose at the teach distance (``--teach-distance``, docs/mount.md eqs. E11-E12).

``--check-level``: views of the board taken while the robot drives on the floor (any planar motion,
the board anywhere in view), read with ``--config``'s [camera]: the camera's effective pitch and roll
from how far the views are from planar motion (eqs. E3-E6), beside the [mount]'s. With
``--recording run.mcap`` instead, the camera's recorded tracks of a servo run against the teach file
(``--teach``, or the one stored in the recording), through the teach file's intrinsics; no board.

``--mount``: the mount from a short known motion, a straight segment and a turn on the spot, with
the board in view (eqs. E7-E10): ``--odometry`` is a CSV file with a header ``image,x,y,theta`` and
one row per view (the image's path relative to the file; the odometry pose in m, m, rad). The yaw,
pitch, roll, forward and left of ``--config``'s [mount] are rewritten (``up`` is not observable from
planar motion and kept).
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import logging
import math
import re
import sys
import tomllib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from wmr_hil.config import dump_toml, intrinsics_from_config, load_toml, mount_from_config
from wmr_hil.errors import CalibrationError, ConfigError, DeviceError, WmrError
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels
from wmr_hil.geometry.mount_estimate import (
    BoardSighting,
    LevelTilt,
    MountFit,
    level_tilt_from_views,
    mount_from_motion,
    pose_effects_of_intrinsics_std,
    views_with,
)
from wmr_hil.messages import PointTracks
from wmr_hil.nodes.process import DefaultsFormatter
from wmr_hil.teach import TeachFile, load_teach, teach_from_json
from wmr_hil.vision.calibration import (
    BoardSpec,
    CalibrationResult,
    View,
    calibrate,
    camera_table,
    find_corners,
    upright_view,
)

log = logging.getLogger(__name__)

_TABLE_HEADER = re.compile(r"^\s*\[\s*([^\]\s]+)\s*\]\s*(#.*)?$")
#: Residual noise (px) above which --check-level's views are not of planar motion, or --mount's views
#: and odometry disagree: a detector's noise is a few tenths of a pixel.
MAX_RESIDUAL_PX = 2.0
#: Most views a check keeps (``views_with``): the bundle's size grows with them.
MAX_VIEWS = 60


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
    return replace_table(text, "camera", table)


def replace_table(text: str, name: str, table: dict[str, Any]) -> str:
    """``replace_camera_table`` for the table ``[name]`` (``--mount`` rewrites [mount])."""
    original = tomllib.loads(text) if text.strip() else {}
    old = original.get(name, {})
    if not isinstance(old, dict):
        raise ConfigError(f"[{name}] is not a table")
    lines = text.split("\n")
    start = next((i for i, line in enumerate(lines) if (m := _TABLE_HEADER.match(line)) and m[1] == name), None)
    if start is None:
        block = dump_toml({name: table}).rstrip("\n")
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
    if {k: v for k, v in check.items() if k != name} != {k: v for k, v in original.items() if k != name}:
        raise ConfigError(f"rewriting [{name}] would change other tables (a multi-line value in [{name}]?)")
    if check.get(name) != {**old, **table}:
        raise ConfigError(f"rewriting [{name}] in place failed (a multi-line value in [{name}]?): edit it by hand")
    return out


def uncertainty_lines(result: CalibrationResult, d_star: float) -> list[str]:
    """The calibrated values' standard deviations and what each does to the pose at ``d_star`` (E11-E12)."""
    std = result.std
    if std is None:
        return []
    dist = " ".join(f"{v:.2g}" for v in std.dist)
    lines = [
        f"standard deviations: fx {std.fx:.3f} fy {std.fy:.3f} cx {std.cx:.3f} cy {std.cy:.3f} px; dist [{dist}]",
        f"each alone, at the teach distance d* = {d_star:.2f} m (a square wall target of 0.25 d*, the robot 0.5 d* "
        "behind the goal, 0.1 d* aside, turned 0.1 rad; docs/mount.md E11-E12):",
    ]
    for e in pose_effects_of_intrinsics_std(result.intrinsics, *std[:4], std.dist, d_star):
        tilt = ""
        if e.parameter in ("cx", "cy"):
            tilt = f" acts as a {'pitch' if e.parameter == 'cy' else 'yaw'} of {math.degrees(e.tilt):.3f} deg;"
        unit = " px" if e.parameter in ("fx", "fy", "cx", "cy") else ""
        lines.append(
            f"  {e.parameter:>3} +-{e.std:.3g}{unit}:{tilt} heading {math.degrees(e.theta):.3f} deg, "
            f"position {e.position * 1000:.1f} mm"
        )
    return lines


def board_views(
    images: Iterator[tuple[str, NDArray[np.uint8]]], board: BoardSpec
) -> tuple[list[tuple[str, View]], int]:
    """Each image's board corners (ordered from the board's top-left, ``upright_view``) where the board
    is found, with the image's name, and the number of images."""
    views = []
    n = 0
    for name, image in images:
        n += 1
        view = find_corners(image, board)
        if view is None:
            log.info("%s: board not found", name)
            continue
        views.append((name, upright_view(view, board)))
    return views, n


def _common_points(views: list[View]) -> list[View]:
    """The views restricted to the board points every one of them saw (a ChArUco board may be partial)."""
    keys = [{tuple(p) for p in v.object_points.round(9).tolist()} for v in views]
    common = set.intersection(*keys)
    out = []
    for v in views:
        keep = [tuple(p) in common for p in v.object_points.round(9).tolist()]
        order = np.lexsort(v.object_points[keep].T[::-1])
        out.append(View(v.object_points[keep][order], v.image_points[keep][order]))
    return out


def check_level(views: list[View], intrinsics: Intrinsics) -> LevelTilt:
    """The effective tilt (E3-E6) of views of the board against the first one (at least 4 points in all),
    the others thinned to distinct views by ``views_with`` (at most MAX_VIEWS: a video's every frame
    would make the bundle of E5 large and add little)."""
    if len(views) < 3:
        raise ConfigError(f"the board was found in {len(views)} views: --check-level needs at least 3")
    views = _common_points(views)
    if views[0].object_points.shape[0] < 4:
        raise ConfigError("fewer than 4 board points are seen in every view: keep the board in view")
    m = [m_from_pixels(v.image_points, intrinsics) for v in views]
    kept: tuple[NDArray[np.float64], ...] = ()
    for view in m[1:]:
        kept = views_with(kept, view, max_views=MAX_VIEWS)
    return level_tilt_from_views(list(kept), m[0])


def read_odometry(path: Path) -> list[tuple[Path, float, float, float]]:
    """The rows (image path, x, y, theta) of an odometry CSV (header image,x,y,theta; paths relative to it)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as err:
        raise ConfigError(f"cannot read --odometry {path}: {err}") from err
    out = []
    for k, row in enumerate(rows, start=2):
        try:
            image = row["image"]
            x, y, theta = float(row["x"]), float(row["y"]), float(row["theta"])
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigError(f"{path} line {k}: expected columns image,x,y,theta (m, m, rad), got {row}") from err
        if not all(math.isfinite(v) for v in (x, y, theta)):
            raise ConfigError(f"{path} line {k}: x, y, theta must be finite")
        out.append((path.parent / image, x, y, theta))
    if not out:
        raise ConfigError(f"{path} has no views")
    return out


def mount_table(fit: MountFit) -> dict[str, float]:
    """The [mount] table of a fit (m and deg, ``geometry.mount.MountSettings``'s keys)."""
    m = fit.mount
    return {
        "forward": round(float(m.forward), 4),
        "left": round(float(m.left), 4),
        "up": float(m.up),
        "yaw": round(math.degrees(m.yaw), 3),
        "pitch": round(math.degrees(m.pitch), 3),
        "roll": round(math.degrees(m.roll), 3),
    }


def _config(path: str | None, what: str) -> dict[str, Any]:
    if not path:
        raise ConfigError(f"{what} reads the camera's intrinsics from --config FILE ([camera], from calibrate)")
    return load_toml(path)


def level_views_from_tracks(teach: TeachFile, tracks: Iterable[PointTracks]) -> tuple[list[NDArray[np.float64]], int]:
    """The normalized points (the teach file's order and intrinsics) of the recorded frames that saw
    every taught point, thinned to distinct views by ``views_with``, and the number of such frames."""
    kept: tuple[NDArray[np.float64], ...] = ()
    complete = 0
    for frame in tracks:
        index = {i: k for k, i in enumerate(frame.ids)}
        if not all(i in index for i in teach.ids):
            continue
        complete += 1
        uv = np.asarray(frame.uv, dtype=float)[[index[i] for i in teach.ids]]
        kept = views_with(kept, m_from_pixels(uv, teach.intrinsics), max_views=MAX_VIEWS)
    return list(kept), complete


def _recorded_level(args: argparse.Namespace) -> tuple[LevelTilt, Intrinsics, dict[str, Any], str]:
    """``--check-level --recording``: the tracks against the teach file (``--teach`` or the stored one)."""
    from wmr_hil.nodes.replay import CONFIG_ATTACHMENT, TEACH_ATTACHMENT
    from wmr_hil.recording.mcap_writer import check_recording_file, iter_recorded, read_attachments

    check_recording_file(args.recording)
    stored = read_attachments(args.recording)
    try:
        if args.teach:
            teach = load_teach(args.teach)
        elif TEACH_ATTACHMENT in stored:
            teach = teach_from_json(json.loads(stored[TEACH_ATTACHMENT]), f"{args.recording}'s stored teach file")
        else:
            raise ConfigError(f"{args.recording} stores no teach file: give --teach FILE (the servo's)")
        if args.config:
            data = load_toml(args.config)
        elif CONFIG_ATTACHMENT in stored:
            data = tomllib.loads(stored[CONFIG_ATTACHMENT].decode())
        else:
            data = {}
    except (UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"{args.recording}: a stored file is not readable: {err}") from err
    views, complete = level_views_from_tracks(teach, iter_recorded(args.recording, PointTracks, "/tracks"))
    if len(views) < 2:
        raise ConfigError(
            f"{args.recording}: {len(views)} distinct views with every taught point ({complete} frames): "
            "the check needs the robot to move while the target is seen"
        )
    tilt = level_tilt_from_views(views, teach.m_star(), reference_frames=max(teach.frames, 1))
    what = f"{complete} recorded frames with every taught point, {tilt.views} distinct views against the teach file's"
    return tilt, teach.intrinsics, data, what


def _run_check_level(
    args: argparse.Namespace, board: BoardSpec, images: Iterator[tuple[str, NDArray[np.uint8]]] | None
) -> None:
    if images is None:
        tilt, intrinsics, data, what = _recorded_level(args)
    else:
        data = _config(args.config, "--check-level")
        intrinsics = intrinsics_from_config(data)
        found, n = board_views(images, board)
        tilt = check_level([v for _, v in found], intrinsics)
        what = f"board found in {len(found)} of {n} images, {tilt.views} views against the first"
    mount = mount_from_config(data)
    if not tilt.rms_residual * intrinsics.fy <= MAX_RESIDUAL_PX:
        raise CalibrationError(
            f"level check: {what}: the views leave {tilt.rms_residual * intrinsics.fy:.1f} px of residual, not the "
            f"few tenths of planar motion (above {MAX_RESIDUAL_PX} px): were they taken by the robot driving on a "
            "flat floor, with the board fixed?"
        )
    print(f"level check: {what}")
    print(
        f"effective pitch {math.degrees(tilt.pitch):.3f} +- {math.degrees(tilt.pitch_std):.3f} deg, roll "
        f"{math.degrees(tilt.roll):.3f} +- {math.degrees(tilt.roll_std):.3f} deg (residual "
        f"{tilt.rms_residual * intrinsics.fy:.3f} px; yaw and cx are not observable from planar motion)"
    )
    dp = tilt.pitch - mount.pitch
    print(
        f"[mount] pitch {math.degrees(mount.pitch):.3f} deg, roll {math.degrees(mount.roll):.3f} deg: the pitch "
        f"differs by {math.degrees(dp):.3f} +- {math.degrees(tilt.pitch_std):.3f} deg, as a cy error of "
        f"{dp * intrinsics.fy:.2f} +- {tilt.pitch_std * intrinsics.fy:.2f} px would (E4); roll by "
        f"{math.degrees(tilt.roll - mount.roll):.3f} +- {math.degrees(tilt.roll_std):.3f} deg"
    )


def _run_mount(args: argparse.Namespace, board: BoardSpec) -> None:
    data = _config(args.config, "--mount")
    intrinsics = intrinsics_from_config(data)
    up = mount_from_config(data).up
    rows = read_odometry(Path(args.odometry))
    sightings = []
    for image_path, x, y, theta in rows:
        image = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ConfigError(f"cannot read {image_path} (named in {args.odometry}) as an image")
        view = find_corners(image, board)
        if view is None:
            log.info("%s: board not found", image_path)
            continue
        view = upright_view(view, board)
        sightings.append(BoardSighting(view.object_points, view.image_points, x, y, theta))
    fit = mount_from_motion(sightings, intrinsics, up=up)
    if not fit.rms_px <= MAX_RESIDUAL_PX:
        raise CalibrationError(
            f"the views and the odometry disagree by {fit.rms_px:.1f} px RMS (above {MAX_RESIDUAL_PX} px): a wheel "
            "slipping, the board moved, or the CSV's rows not matching their images"
        )
    m = fit.mount
    print(f"mount from {fit.views} views (the board found in {fit.views} of {len(rows)}), RMS {fit.rms_px:.3f} px")
    print(
        f"yaw {math.degrees(m.yaw):.3f} +- {math.degrees(fit.yaw_std):.3f} deg, "
        f"pitch {math.degrees(m.pitch):.3f} +- {math.degrees(fit.pitch_std):.3f} deg, "
        f"roll {math.degrees(m.roll):.3f} +- {math.degrees(fit.roll_std):.3f} deg"
    )
    print(
        f"forward {m.forward:.4f} +- {fit.forward_std:.4f} m, left {m.left:.4f} +- {fit.left_std:.4f} m "
        f"(up {m.up} m kept from [mount]: not observable from planar motion)"
    )
    table = mount_table(fit)
    print(dump_toml({"mount": table}), end="")
    path = Path(args.config)
    path.write_text(replace_table(path.read_text(), "mount", table))
    print(f"updated [mount] in {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil calibrate", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--images", nargs="+", help="image files, globs or directories")
    src.add_argument("--video", help="cv2.VideoCapture source: a device index or a file / URL")
    src.add_argument("--recording", help="--check-level: a wmr-hil record MCAP; its tracks against the teach file")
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
    parser.add_argument(
        "--teach-distance", type=float, default=1.0, help="d* (m) at which the uncertainties are shown as pose errors"
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--check-level", action="store_true", help="the camera's effective pitch and roll from views while driving"
    )
    mode.add_argument(
        "--mount", action="store_true", help="the [mount] from a straight segment and a turn (--odometry)"
    )
    parser.add_argument("--odometry", help="--mount: CSV image,x,y,theta (m, m, rad), one row per view")
    parser.add_argument("--teach", help="--check-level --recording: the teach file (default: the one stored in it)")
    args = parser.parse_args(argv)
    try:
        board = BoardSpec(args.board, args.cols, args.rows, args.square, args.marker, args.dictionary)
        if args.mount:
            if not args.odometry:
                raise ConfigError("--mount needs --odometry FILE (image,x,y,theta per view)")
            _run_mount(args, board)
            return 0
        if args.recording:
            if not args.check_level:
                raise ConfigError("--recording is a source of --check-level only")
            _run_check_level(args, board, None)
            return 0
        if not (args.images or args.video):
            raise ConfigError("give --images or --video")
        if not args.teach_distance > 0:
            raise ConfigError(f"--teach-distance must be positive, got {args.teach_distance}")
        if args.images:
            files = image_files(args.images)
            if not files:
                raise ConfigError(f"no image files match {args.images}")
            images = _read_images(files)
        else:
            images = _read_video(args.video, args.frames, max(args.every, 1))
        if args.check_level:
            _run_check_level(args, board, images)
            return 0
        result, n = calibrate_images(
            images, board, min_views=args.min_views, max_rms_px=args.max_rms, fix_k3=args.fix_k3
        )
        table = camera_table(result.intrinsics)
        print(f"RMS reprojection error {result.rms_px:.4f} px over {result.views} views (of {n} images)")
        print(dump_toml({"camera": table}), end="")
        print("\n".join(uncertainty_lines(result, args.teach_distance)))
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
