"""Teach files: the desired image (ids and pixels of the target's points at the goal pose).

A teach file also records the intrinsics and the target it was taken with, because the desired
normalized points m_i* (eq. 2) are only meaningful for that camera. JSON, versioned::

    {"format": "wmr-hil-teach", "version": 1, "ids": [...], "uv": [[u, v], ...],
     "intrinsics": {"fx": ..., "fy": ..., "cx": ..., "cy": ..., "width": ..., "height": ..., "skew": 0,
                    "dist": []},
     "target": {"kind": "dots", ...}, "frames": N, "pixel_std": s, "created": "ISO time",
     "n_star": {"n": [x, y, z], "std_deg": s, "d_star": m, "views": k}}

``n_star`` is optional: the target's normal in F* measured at teach time from a short baseline of known
motion (``geometry.baseline_normal``), so the servo can hold it from the start instead of a prior.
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
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.baseline_normal import TaughtNormal
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels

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
        }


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
