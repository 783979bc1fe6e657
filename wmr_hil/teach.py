"""Teach files: the desired image (ids and pixels of the target's points at the goal pose).

A teach file also records the intrinsics and the target it was taken with, because the desired
normalized points m_i* (eq. 2) are only meaningful for that camera. JSON, versioned::

    {"format": "wmr-hil-teach", "version": 1, "ids": [...], "uv": [[u, v], ...],
     "intrinsics": {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": ..., "height": ..., "skew": 0,
                    "dist": []},
     "target": {"kind": "dots", ...}, "frames": N, "pixel_std": s, "created": "ISO time",
     "n_star": {"n": [x, y, z], "std_deg": s, "d_star": m, "views": k},
     "level_tilt": {"pitch": rad, "roll": rad, "pitch_std": rad, "roll_std": null, "views": k, ...}}

``n_star`` is optional: the target's normal in F* measured at teach time from a short baseline of known
motion (``geometry.baseline_normal``), so the servo can hold it from the start instead of a prior.
``level_tilt`` is optional too (a file without it reads as before): the camera's pitch left over by
[mount] as the same baseline's views measure it (``geometry.mount_estimate.pitch_from_baseline``, the
roll held: ``roll_std`` null), which the servo's online estimate starts its correction from when it is
resolved (``control.online_level``).

The baseline ``wmr-hil teach`` drives (``BaselineSettings``, the [teach] table; ``baseline_step`` the
pure rule of its motion): straight back from the goal in ``views`` equal steps to ``baseline`` m at
most ``speed``, standing still at each stop while its view is grabbed, then forward to the goal
again. The base driver's own limits, ramp and watchdog apply to every command as to the servo's.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.baseline_normal import TaughtNormal
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels
from wmr_hil.geometry.mount_estimate import LevelTilt
from wmr_hil.geometry.planar import wrap_angle
from wmr_hil.kinematics.limits import step_toward
from wmr_hil.kinematics.unicycle import Pose2D

FORMAT = "wmr-hil-teach"
VERSION = 1


@dataclass(frozen=True)
class TeachFile:
    """The desired image: point ids, their pixels (N, 2), and the camera and target they belong to."""

    ids: tuple[int, ...]
    uv: NDArray[np.float64]
    intrinsics: Intrinsics
    target: Mapping[str, Any] = field(default_factory=dict)
    frames: int = 1
    pixel_std: float = 0.0
    created: str = ""
    #: n* measured at teach time (``geometry.baseline_normal.TaughtNormal``), None if not measured.
    n_star: TaughtNormal | None = None
    #: the camera's residual pitch from the baseline's views (``LevelTilt``, roll held), None if not measured.
    level_tilt: LevelTilt | None = None

    def __post_init__(self) -> None:
        uv = np.asarray(self.uv, dtype=float)
        if uv.ndim != 2 or uv.shape != (len(self.ids), 2):
            raise ConfigError(f"teach: {len(self.ids)} ids need a ({len(self.ids)}, 2) pixel array, got {uv.shape}")
        if len(self.ids) < 3:
            raise ConfigError(f"teach: {len(self.ids)} points taught, at least 3 are needed")
        if len(set(self.ids)) != len(self.ids):
            raise ConfigError("teach: point ids are not unique")
        if not np.isfinite(uv).all():
            raise ConfigError("teach: a taught pixel is NaN or infinite")
        if self.n_star is not None:
            n = self.n_star
            if not (all(math.isfinite(v) for v in n.n_star) and math.hypot(*n.n_star) > 0.5):
                raise ConfigError(f"teach: n_star must be a unit normal, got {list(n.n_star)}")
            if not (math.isfinite(n.std_deg) and n.std_deg >= 0 and math.isfinite(n.d_star) and n.d_star > 0):
                raise ConfigError(f"teach: n_star std_deg must be >= 0 and d_star > 0, got {n.std_deg}, {n.d_star}")
        if self.level_tilt is not None:
            t = self.level_tilt
            if not (all(math.isfinite(v) and abs(v) < 0.5 for v in (t.pitch, t.roll)) and t.pitch_std >= 0):
                raise ConfigError(
                    f"teach: level_tilt pitch and roll must be finite rad under 0.5, got {t.pitch}, {t.roll}"
                )

    def m_star(self, intrinsics: Intrinsics | None = None) -> NDArray[np.float64]:
        """m_i* (N, 3) through the teach file's intrinsics (or others, e.g. a newer calibration)."""
        return m_from_pixels(self.uv, intrinsics or self.intrinsics)

    def to_json(self) -> dict[str, Any]:
        k = self.intrinsics
        return {
            "format": FORMAT,
            "version": VERSION,
            "ids": list(self.ids),
            "uv": np.asarray(self.uv, float).tolist(),
            "intrinsics": {
                "fx": k.fx,
                "fy": k.fy,
                "cx": k.cx,
                "cy": k.cy,
                "width": k.width,
                "height": k.height,
                "skew": k.skew,
                "dist": list(k.dist),
            },
            "target": dict(self.target),
            "frames": self.frames,
            "pixel_std": self.pixel_std,
            "created": self.created or dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            **({} if self.n_star is None else {"n_star": taught_normal_to_json(self.n_star)}),
            **({} if self.level_tilt is None else {"level_tilt": level_tilt_to_json(self.level_tilt)}),
        }


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def level_tilt_to_json(t: LevelTilt) -> dict[str, Any]:
    """The teach file's "level_tilt" object: rad; a std not estimated (the held roll) is null."""
    return {
        "pitch": t.pitch, "roll": t.roll, "pitch_std": _finite_or_none(t.pitch_std),
        "roll_std": _finite_or_none(t.roll_std), "correlation": t.correlation,
        "rms_residual": t.rms_residual, "views": t.views, "dof": t.dof,
    }  # fmt: skip


def level_tilt_from_json(data: Any) -> LevelTilt:
    """The teach file's "level_tilt" object (``level_tilt_to_json``); null stds are NaN."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"level_tilt must be an object, got {data!r}")

    def num(key: str) -> float:
        value = data.get(key)
        return math.nan if value is None else float(value)

    return LevelTilt(
        pitch=float(data["pitch"]), roll=float(data["roll"]), pitch_std=num("pitch_std"), roll_std=num("roll_std"),
        correlation=float(data.get("correlation", 0.0)), rms_residual=num("rms_residual"),
        views=int(data.get("views", 0)), dof=int(data.get("dof", 0)),
    )  # fmt: skip


def taught_normal_to_json(n: TaughtNormal) -> dict[str, Any]:
    return {"n": list(n.n_star), "std_deg": n.std_deg, "d_star": n.d_star, "views": n.views,
            "separation_deg": n.separation_deg}  # fmt: skip


def taught_normal_from_json(data: Any) -> TaughtNormal:
    """The teach file's "n_star" object (``taught_normal_to_json``)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"n_star must be an object, got {data!r}")
    n = [float(v) for v in data["n"]]
    if len(n) != 3:
        raise ConfigError(f"n_star n must be [x, y, z], got {n}")
    return TaughtNormal(
        (n[0], n[1], n[2]), float(data["std_deg"]), float(data["d_star"]), int(data.get("views", 1)),
        float(data.get("separation_deg", math.nan)),
    )  # fmt: skip


def teach_from_json(data: Mapping[str, Any], source: str = "teach file") -> TeachFile:
    """Validate a parsed teach document; ConfigError naming what is wrong (and the key, where one is)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source} is not a wmr-hil teach file (a JSON {type(data).__name__}, not an object)")
    if data.get("format") != FORMAT:
        raise ConfigError(f"{source} is not a wmr-hil teach file (format {data.get('format')!r})")
    if data.get("version") != VERSION:
        raise ConfigError(f"{source} has teach version {data.get('version')!r}; this build reads {VERSION}")
    try:
        k = data["intrinsics"]
        intrinsics = Intrinsics(
            fx=float(k["fx"]),
            fy=float(k["fy"]),
            cx=float(k["cx"]),
            cy=float(k["cy"]),
            width=int(k["width"]),
            height=int(k["height"]),
            skew=float(k.get("skew", 0.0)),
            dist=tuple(float(d) for d in k.get("dist", ())),
        )
        return TeachFile(
            ids=tuple(int(i) for i in data["ids"]),
            uv=np.asarray(data["uv"], dtype=float).reshape(-1, 2),
            intrinsics=intrinsics,
            target=dict(data.get("target", {})),
            frames=int(data.get("frames", 1)),
            pixel_std=float(data.get("pixel_std", 0.0)),
            created=str(data.get("created", "")),
            n_star=taught_normal_from_json(data["n_star"]) if data.get("n_star") is not None else None,
            level_tilt=level_tilt_from_json(data["level_tilt"]) if data.get("level_tilt") is not None else None,
        )
    except KeyError as err:
        raise ConfigError(f"{source}: key {err} is missing") from err
    except (TypeError, ValueError, AttributeError, OverflowError) as err:
        if isinstance(err, ConfigError):
            raise
        raise ConfigError(f"{source}: malformed ({err!r})") from err


def load_teach(path: str | Path) -> TeachFile:
    """Read and validate a teach file: ConfigError naming the file for anything but a usable one (not
    UTF-8, not JSON, another format, a missing key, too few, non-finite or collinear points)."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except OSError as err:
        raise ConfigError(f"cannot read teach file {path}: {err.strerror}") from err
    except UnicodeDecodeError as err:
        byte = f"byte {err.start} is {err.object[err.start]:#04x}"
        raise ConfigError(f"teach file {path} is not a text (UTF-8) file: {byte}") from err
    except (json.JSONDecodeError, RecursionError) as err:
        raise ConfigError(f"teach file {path} is not JSON: {err}") from err
    teach = teach_from_json(data, f"teach file {path}")
    check_not_collinear(teach, f"teach file {path}")
    return teach


def check_not_collinear(teach: TeachFile, source: str = "teach file") -> None:
    """ConfigError when the taught points cannot give a homography: (nearly) collinear in the image
    (Fang et al. 2002, eqs. 16-17 rank deficient), or fewer than 3 off camera height (eq. 15). The
    servo's own rule (``homography.planar_target``), applied when the file is read, not at the first
    frame: a collinear teach file was accepted and the robot never moved."""
    from wmr_hil.errors import GeometryError
    from wmr_hil.geometry.homography import planar_target

    try:
        target = planar_target(teach.m_star())
    except GeometryError as err:  # intrinsics that make a taught pixel non-finite, say fx = 0
        raise ConfigError(f"{source}: {err}") from err
    problem = target.collinear or (str(target.unusable) if target.unusable is not None else None)
    if problem is not None:
        raise ConfigError(f"{source}: points {list(teach.ids)}: {problem}; teach again with the whole target in view")


def save_teach(teach: TeachFile, path: str | Path) -> None:
    """Write atomically (temp file + rename), so a crash never leaves half a teach file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(teach.to_json(), f, indent=1)
    os.replace(tmp, path)


def average_detections(
    frames: Sequence[tuple[Sequence[int], NDArray[np.float64]]], max_std: float, required: Sequence[int] | None = None
) -> tuple[tuple[int, ...], NDArray[np.float64], float]:
    """Average per-id pixels over frames; refuse a partial or noisy view.

    Returns (ids, mean uv, worst per-point std). ConfigError when an id (of ``required``, or of the
    first frame) is missing from some frame, or when a point's std exceeds ``max_std`` pixels.
    """
    if not frames:
        raise ConfigError("teach: no frames to average")
    ids = tuple(required) if required is not None else tuple(frames[0][0])
    stacks: dict[int, list[NDArray[np.float64]]] = {i: [] for i in ids}
    for k, (frame_ids, uv) in enumerate(frames):
        seen = {int(i): np.asarray(uv[j], float) for j, i in enumerate(frame_ids)}
        missing = [i for i in ids if i not in seen]
        if missing:
            raise ConfigError(f"teach: frame {k} misses points {missing}: the view is partial")
        for i in ids:
            stacks[i].append(seen[i])
    mean = np.array([np.mean(stacks[i], axis=0) for i in ids])
    std = max(float(np.linalg.norm(np.std(stacks[i], axis=0))) for i in ids)
    if std > max_std:
        raise ConfigError(f"teach: the points move by {std:.2f} px (std) over the frames, above {max_std} px")
    return ids, mean, std


@dataclass(frozen=True)
class BaselineSettings:
    """[teach]: the baseline ``wmr-hil teach`` drives to measure n* (module docstring).

    baseline: m straight back from the goal (0.3 m at 2 m gives n* to about 1 deg at 0.5 px over 300
    frames: docs/regulator.md "n* on the deployed path"); views: the stops along it, evenly spaced,
    the last at ``baseline``; speed: m/s at most; accel: m/s^2 of its ramp and of the braking toward a
    stop; settle: s standing before a view's frames are taken; stop_tolerance: m from a stop at which
    the robot counts as there; heading_gain: 1/s, the turn that holds the goal's heading (w = -gain *
    heading, at most ``w_max`` rad/s); odometry_timeout: s without odometry after which the robot is
    stopped and the teach fails; time_limit: s for the whole baseline, likewise; still_speed: m/s
    (and rad/s) below which the base counts as standing; return_to_goal: drive back to the goal after
    the last view.
    """

    baseline: float = 0.3
    views: int = 2
    speed: float = 0.1
    accel: float = 0.2
    settle: float = 0.5
    stop_tolerance: float = 0.005
    heading_gain: float = 2.0
    w_max: float = 0.3
    odometry_timeout: float = 0.3
    time_limit: float = 60.0
    still_speed: float = 0.005
    return_to_goal: bool = True

    def __post_init__(self) -> None:
        bounds = {
            "baseline": (0.05, 1.0), "speed": (0.01, 0.5), "accel": (0.01, 2.0), "settle": (0.0, 10.0),
            "stop_tolerance": (0.001, 0.05), "heading_gain": (0.0, 10.0), "w_max": (0.0, 1.0),
            "odometry_timeout": (0.05, 5.0), "time_limit": (1.0, 600.0), "still_speed": (1e-4, 0.05),
        }  # fmt: skip
        for key, (lo, hi) in bounds.items():
            value = getattr(self, key)
            if isinstance(value, bool) or not (lo <= value <= hi):
                raise ConfigError(f"[teach] {key} must be within [{lo}, {hi}], got {value!r}")
        if isinstance(self.views, bool) or not isinstance(self.views, int) or not 1 <= self.views <= 10:
            raise ConfigError(f"[teach] views must be an integer within [1, 10], got {self.views!r}")

    @property
    def stops(self) -> tuple[float, ...]:
        """x of each stop in F* (m, negative: behind the goal), nearest first."""
        return tuple(-self.baseline * (k + 1) / self.views for k in range(self.views))


class BaselineStep(NamedTuple):
    """One command of the baseline drive: the twist (m/s, rad/s) and whether the robot is at its stop."""

    v: float
    w: float
    arrived: bool


def baseline_step(settings: BaselineSettings, stop_x: float, pose: Pose2D, v_now: float, dt: float) -> BaselineStep:
    """The command toward the stop at x = stop_x on the goal's axis, from ``pose`` (the odometry's, in
    F*) while the last command was v_now, dt s ago: at most ``speed``, ramped at ``accel`` and slow
    enough to stop there (v^2 = 2 accel (remaining - stop_tolerance / 2): from the edge of the
    tolerance the ramp down to zero ends half way in), the heading held at the goal's; within
    ``stop_tolerance`` the ramp down, ``arrived`` once it is zero. The distance is measured along
    the goal's axis: the baseline is a straight line of the goal frame, whatever the heading drift."""
    remaining = stop_x - pose.x
    if abs(remaining) <= settings.stop_tolerance:
        v = step_toward(v_now, 0.0, settings.accel * dt)
        return BaselineStep(v, 0.0, v == 0.0)
    braking = math.sqrt(2.0 * settings.accel * (abs(remaining) - 0.5 * settings.stop_tolerance))
    wanted = math.copysign(min(settings.speed, braking), remaining) / max(math.cos(pose.theta), 0.5)
    v = step_toward(v_now, wanted, settings.accel * dt)
    w = min(max(-settings.heading_gain * wrap_angle(pose.theta), -settings.w_max), settings.w_max)
    return BaselineStep(v, w, False)


def relative_pose(origin: Pose2D, pose: Pose2D) -> Pose2D:
    """``pose`` (the odometry's frame) expressed in the frame of ``origin`` (the goal, F*)."""
    c, s = math.cos(origin.theta), math.sin(origin.theta)
    dx, dy = pose.x - origin.x, pose.y - origin.y
    return Pose2D(c * dx + s * dy, -s * dx + c * dy, wrap_angle(pose.theta - origin.theta))
