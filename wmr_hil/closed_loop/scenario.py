"""Scenario files (TOML): the camera, the target, the start pose, the controller and the simulation.

Every table and key is optional except ``target.points``; unknown keys, wrong types and degenerate
targets raise ConfigError with the offending key named. Units: metres, radians, seconds, pixels. The
world frame is the desired camera frame F*, in the paper's convention (X forward, Y left, Z up); with a
[mount] it is the robot frame at the goal (the wheel-axis midpoint, at the height where mount ``up`` is
0), which for the default mount is the camera's F*.

The camera as believed and as it is (docs/mount.md): [camera] and [mount] are what the servo is told
(the config a robot's servo gets); the simulated world renders with [sim] ``true_mount`` (a table with
[mount]'s keys; a key it leaves out is [mount]'s) and the [camera] intrinsics, while the servo believes the focal
lengths scaled by 1 + [sim] ``intrinsics_error`` and the principal point moved by [sim] ``cx_error``,
``cy_error`` (px): ``Scenario.believed_camera``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wmr_hil.bundled import resolve_scenario
from wmr_hil.config import section
from wmr_hil.control.online_level import LevelSettings, level_settings_from_table
from wmr_hil.control.settings import ActuatorModel, servo_config_from_table
from wmr_hil.control.visual_servo import ServoConfig
from wmr_hil.errors import ConfigError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.geometry.mount import Mount, MountSettings
from wmr_hil.geometry.planar import plane_from_points
from wmr_hil.kinematics.odometry import OdometryErrorModel
from wmr_hil.kinematics.unicycle import Pose2D

#: The built-in target: 4 points on a wall 2 m ahead of the goal (F*, metres).
DEFAULT_POINTS = ((2.0, 0.3, 0.2), (2.0, -0.3, 0.25), (2.0, 0.05, -0.3), (2.0, -0.2, -0.2))


@dataclass(frozen=True)
class SimSettings:
    """[sim]: the in-process run. The actuator (``closed_loop``) is ideal by default; as on the robot,
    the twist can reach the ramp ``latency`` s plus ``latency_periods`` control periods after its
    image, ramp at a_max (m/s^2) and alpha_max (rad/s^2) per axis as ``wmr_hil.drivers.base_driver`` does
    (left out: no ramp), and follow with a first-order lag motor_tau (s) as ``wmr_hil.sim_backends.sim_base``.

    odometry: the robot has wheel encoders (default): between two control updates the servo is given
    the TRUE motion as a differential base's odometry measures it (``kinematics.odometry``'s error
    model: odometry_radius_error and odometry_track_error relative, odometry_slip in m per sqrt(m) of
    wheel travel, odometry_slip_turn in rad per sqrt(rad)); false: no odometry reaches the law.
    """

    duration: float = 60.0
    control_period: float = 0.001
    pixel_noise: float = 0.0
    quantize: bool = False
    intrinsics_error: float = 0.0
    integrator: str = "exact"
    seed: int = 0
    tol_position: float = 0.01
    tol_angle: float = 0.00873
    stop_at_convergence: bool = True
    field_of_view: bool = True
    a_max: float = math.inf
    alpha_max: float = math.inf
    motor_tau: float = 0.0
    latency: float = 0.0
    latency_periods: int = 0
    odometry: bool = True
    odometry_radius_error: float = 0.01
    odometry_track_error: float = 0.01
    odometry_slip: float = 0.005
    odometry_slip_turn: float = 0.01
    #: m the simulated teach drives straight back from the goal to measure n* (``simulate.teach_in_sim``);
    #: 0: no baseline, n* from the [controller] prior and the views as before.
    teach_baseline: float = 0.3
    #: frames the simulated teach averages per view (``wmr-hil teach --frames``' default). 30 frames left
    #: the taught image's own noise worth 1-4 cm at the goal on the 4-dot wall at 0.5 px: the one-view
    #: Cramer-Rao bound (53 mm) over sqrt(30); 300 frames bring it to ~3 mm.
    teach_frames: int = 300
    #: px, the believed principal point minus the true one (a calibration error; docs/mount.md).
    cx_error: float = 0.0
    cy_error: float = 0.0

    @property
    def odometry_model(self) -> OdometryErrorModel:
        """The [sim] odometry_* keys as the error model (ValueError outside its bounds)."""
        return OdometryErrorModel(
            self.odometry_radius_error, self.odometry_track_error, self.odometry_slip, self.odometry_slip_turn
        )

    @property
    def command_delay(self) -> float:
        """Seconds from an image to its twist reaching the ramp: latency + latency_periods periods."""
        return self.latency + self.latency_periods * self.control_period

    @property
    def actuated(self) -> bool:
        """True when the robot does not realise the commanded twist at once (ramps, lag or delay)."""
        ramped = math.isfinite(self.a_max) or math.isfinite(self.alpha_max)
        return ramped or self.motor_tau > 0 or self.command_delay > 0


def actuator_model(sim: SimSettings) -> ActuatorModel:
    """The robot a law is told of: the sim's ramps, and its delay plus motor lag as the lag."""
    return ActuatorModel(sim.a_max, sim.alpha_max, sim.command_delay + sim.motor_tau)


@dataclass(frozen=True)
class Scenario:
    camera: Intrinsics
    target_points: NDArray[np.float64]
    start: Pose2D
    servo: ServoConfig
    sim: SimSettings
    extra: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    #: the camera's mount as the servo believes it ([mount]) and as the simulated world has it
    #: ([sim] true_mount, default the believed one)
    mount: Mount = field(default_factory=Mount)
    true_mount: Mount = field(default_factory=Mount)
    #: [servo] level_*: the servo's online estimate of the camera's residual tilt (control.online_level)
    level: LevelSettings = field(default_factory=LevelSettings)

    @property
    def believed_camera(self) -> Intrinsics:
        """The intrinsics the servo is given: [camera] with [sim] intrinsics_error, cx_error, cy_error."""
        return believed_intrinsics(self.camera, self.sim)


def believed_intrinsics(camera: Intrinsics, sim: SimSettings) -> Intrinsics:
    """``camera`` as a calibration with [sim]'s errors believes it: focal lengths times 1 +
    intrinsics_error, principal point moved by cx_error, cy_error px (no copy when they are all 0)."""
    believed = camera.scaled(1.0 + sim.intrinsics_error)
    if sim.cx_error == 0.0 and sim.cy_error == 0.0:
        return believed
    return dataclasses.replace(believed, cx=believed.cx + sim.cx_error, cy=believed.cy + sim.cy_error)


_CAMERA_KEYS = {"fx": float, "fy": float, "cx": float, "cy": float, "width": int, "height": int, "skew": float}
_START_KEYS = {"x": float, "y": float, "theta": float}
#: [sim]'s keys and types: the fields of SimSettings.
_SIM_KEYS = {f.name: typing.get_type_hints(SimSettings)[f.name] for f in dataclasses.fields(SimSettings)}
#: Sections that belong to the multi-process run (``wmr-hil demo``); passed through unparsed here.
PROCESS_SECTIONS = ("robot", "host", "zenoh", "grabber", "servo", "base", "sim_base", "demo", "record", "view")


def _typed(section: str, key: str, value: Any, kind: type) -> Any:
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ConfigError(f"[{section}] {key} must be {kind.__name__}, got {value!r}")
    if kind is float and not math.isfinite(value):
        raise ConfigError(f"[{section}] {key} must be finite, got {value!r}")
    return value


def _section(data: Mapping[str, Any], name: str, keys: Mapping[str, type]) -> dict[str, Any]:
    raw = data.get(name, {})
    if not isinstance(raw, Mapping):
        raise ConfigError(f"[{name}] must be a table")
    unknown = sorted(set(raw) - set(keys))
    if unknown:
        raise ConfigError(f"[{name}] has unknown keys {unknown}; known: {sorted(keys)}")
    return {k: _typed(name, k, v, keys[k]) for k, v in raw.items()}


def _vector(section: str, key: str, value: Any, n: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(f"[{section}] {key} must be a list of {n} numbers, got {value!r}")
    return tuple(_typed(section, key, v, float) for v in value)


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Validate a parsed TOML document into a Scenario (ConfigError naming the key on any problem)."""
    known = {"camera", "target", "start", "controller", "sim", "mount", *PROCESS_SECTIONS}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"unknown tables {unknown}; known: {sorted(known)}")

    cam_raw = dict(data.get("camera", {})) if isinstance(data.get("camera", {}), Mapping) else None
    if cam_raw is None:
        raise ConfigError("[camera] must be a table")
    dist = cam_raw.pop("dist", [])
    cam = _section({"camera": cam_raw}, "camera", _CAMERA_KEYS)
    if not isinstance(dist, list):
        raise ConfigError(f"[camera] dist must be a list of numbers, got {dist!r}")
    camera = Intrinsics(
        fx=cam.get("fx", 600.0),
        fy=cam.get("fy", 600.0),
        cx=cam.get("cx", 320.0),
        cy=cam.get("cy", 240.0),
        width=cam.get("width", 640),
        height=cam.get("height", 480),
        skew=cam.get("skew", 0.0),
        dist=tuple(_typed("camera", "dist", d, float) for d in dist),
    )

    target = data.get("target")
    if not isinstance(target, Mapping) or "points" not in target:
        raise ConfigError("[target] points is required: a list of [x, y, z] in F* (metres)")
    unknown = sorted(set(target) - {"points"})
    if unknown:
        raise ConfigError(f"[target] has unknown keys {unknown}; known: ['points']")
    raw_points = target["points"]
    if not isinstance(raw_points, list) or len(raw_points) < 3:
        raise ConfigError("[target] points must list at least 3 points [x, y, z]")
    points = np.array([_vector("target", "points", p, 3) for p in raw_points])
    try:
        _, d_star = plane_from_points(points)
    except ValueError as err:
        raise ConfigError(f"[target] points: {err}") from err
    planarity = float(np.linalg.svd(points - points.mean(axis=0), compute_uv=False)[-1])
    if planarity > 1e-6 * max(1.0, d_star):
        raise ConfigError(f"[target] points are not coplanar (out-of-plane singular value {planarity:.3g})")
    if (points[:, 0] <= 0).any():
        raise ConfigError("[target] every point must be in front of the goal camera (x > 0)")

    start = _section(data, "start", _START_KEYS)
    start_pose = Pose2D(start.get("x", -1.0), start.get("y", 0.3), start.get("theta", 0.3))

    sim_table = data.get("sim", {})
    true_mount_raw = sim_table.get("true_mount") if isinstance(sim_table, Mapping) else None
    if true_mount_raw is not None:
        sim_table = {k: v for k, v in sim_table.items() if k != "true_mount"}
    sim_raw = _section({"sim": sim_table}, "sim", _SIM_KEYS)
    sim = SimSettings(**sim_raw)
    if sim.duration <= 0 or sim.control_period <= 0 or sim.control_period > sim.duration:
        raise ConfigError("[sim] needs 0 < control_period <= duration")
    if sim.pixel_noise < 0 or sim.tol_position <= 0 or sim.tol_angle <= 0:
        raise ConfigError("[sim] pixel_noise must be >= 0 and the tolerances > 0")
    if sim.integrator not in ("exact", "rk4"):
        raise ConfigError(f"[sim] integrator must be 'exact' or 'rk4', got {sim.integrator!r}")
    if not (sim.a_max > 0 and sim.alpha_max > 0):
        raise ConfigError("[sim] a_max and alpha_max must be > 0 (leave them out for no ramp)")
    if sim.seed < 0:
        raise ConfigError(f"[sim] seed must be >= 0 (numpy's seeds are non-negative), got {sim.seed}")
    if not 0.0 <= sim.teach_baseline <= 2.0:
        raise ConfigError(f"[sim] teach_baseline must be within [0, 2] m, got {sim.teach_baseline}")
    if not 1 <= sim.teach_frames <= 100_000:
        raise ConfigError(f"[sim] teach_frames must be within [1, 100000], got {sim.teach_frames}")
    if sim.motor_tau < 0 or sim.latency < 0 or sim.latency_periods < 0:
        raise ConfigError("[sim] motor_tau, latency and latency_periods must be >= 0")
    if not -0.5 < sim.intrinsics_error < 0.5:
        raise ConfigError("[sim] intrinsics_error is a relative focal-length error in (-0.5, 0.5)")
    if not (abs(sim.cx_error) <= 50.0 and abs(sim.cy_error) <= 50.0):
        raise ConfigError(f"[sim] cx_error and cy_error must be within +-50 px, got {sim.cx_error}, {sim.cy_error}")
    mount = section(MountSettings, data, "mount").mount
    true_mount = mount
    if true_mount_raw is not None:
        if not isinstance(true_mount_raw, Mapping):
            raise ConfigError("[sim] true_mount must be a table with [mount]'s keys")
        believed = data.get("mount", {})
        merged = {**(believed if isinstance(believed, Mapping) else {}), **true_mount_raw}
        true_mount = section(MountSettings, {"sim.true_mount": merged}, "sim.true_mount").mount
    try:
        sim.odometry_model  # noqa: B018 - its bounds are checked where it is built
    except ValueError as err:
        raise ConfigError(f"[sim] odometry_{err}") from err
    ctrl_raw = data.get("controller", {})
    if not isinstance(ctrl_raw, Mapping):
        raise ConfigError("[controller] must be a table")
    servo = servo_config_from_table(ctrl_raw, believed_intrinsics(camera, sim), actuator_model(sim))
    if not 0 <= servo.point < len(points):
        raise ConfigError(f"[controller] point {servo.point} is not an index of target.points (0..{len(points) - 1})")
    extra = {k: dict(v) for k, v in data.items() if k in PROCESS_SECTIONS and isinstance(v, Mapping)}
    servo_table = data.get("servo", {})
    if not isinstance(servo_table, Mapping):
        raise ConfigError("[servo] must be a table")
    level = level_settings_from_table(servo_table)
    return Scenario(camera, points, start_pose, servo, sim, extra, mount, true_mount, level)


def default_scenario_dict() -> dict[str, Any]:
    """The built-in scenario: 4 points on a wall 2 m ahead, start 1 m behind and 0.3 m to the left."""
    return {"target": {"points": [list(p) for p in DEFAULT_POINTS]}}


def load_scenario(path: str | Path | None) -> Scenario:
    """Read and validate a scenario file (or a bundled example's name); None gives the built-in default."""
    if path is None:
        return scenario_from_dict(default_scenario_dict())
    path = resolve_scenario(str(path))
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as err:
        raise ConfigError(f"cannot read scenario {path}: {err.strerror}") from err
    except UnicodeDecodeError as err:  # tomllib reads UTF-8 only: a binary file fails before the parser
        raise ConfigError(f"scenario {path} is not a text (UTF-8) file: byte {err.start} is not UTF-8") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"scenario {path} is not valid TOML: {err}") from err
    if isinstance(data.get("target"), dict) and "board" in data["target"]:
        from wmr_hil.vision.board import expand_target_board  # [target] board = FILE: its points, its [grabber]

        data = expand_target_board(data, Path(path).parent)
    return scenario_from_dict(data)
