"""``wmr-hil teach``: record the desired image (the taught points) at the goal pose into a teach file.

    wmr-hil teach --from-scenario examples/default.toml --out teach.json
    wmr-hil teach --config robot.toml --target aruco --marker-ids 0,1,2,3 --out teach.json

Every [grabber] target kind (dots, aruco, apriltag) is taught the same way, and the teach file's
"target" records the kind, the [target] points and the dictionary and marker ids, or the dots' radius
where it is known ([grabber.sim] dot_radius: from a scenario or the simulated camera).

From a camera (``--config``, [grabber] backend ``sim``, ``opencv`` or ``replay``): ``--frames`` frames
are grabbed (after ``--warmup`` discarded ones), their points found by the camera process's pipeline
(``wmr_hil.nodes.camera.build_pipeline``) and identified with the [target] points as
the camera should see them from ``--pose`` (the goal F* by default; ``start`` for [start]; a real
camera is assumed to stand at the goal), and averaged per point (``wmr_hil.teach.average_detections``).
A frame missing a point that should be in view, or a point moving more than ``--max-std`` pixels,
refuses the teach. The sim backend renders at ``--pose`` itself.

From a scenario (``--from-scenario FILE``): no camera; the points are projected exactly at the goal
through [camera] (rounded when [sim] quantize), and the teach file records the intrinsics the robot
believes ([camera] with [sim] intrinsics_error applied), as the in-process simulator does.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys

import numpy as np

from wmr_hil.closed_loop.scenario import load_scenario
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.config import load_toml, section
from wmr_hil.drivers.camera import (
    Camera,
    CameraScene,
    GrabberSettings,
    backend_settings,
    camera_backend,
    grabber_settings,
)
from wmr_hil.errors import ConfigError, WmrError
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.nodes.camera import (
    GOAL,
    GRABBER_KEYS,
    add_grabber_arguments,
    build_pipeline,
    grabber_overrides,
    nominal_image,
    scene_from_config,
)
from wmr_hil.sim_backends.sim_camera import SimSettings
from wmr_hil.teach import TeachFile, average_detections, save_teach
from wmr_hil.vision.points import ImagePoints

log = logging.getLogger("wmr_hil.teach")


def teach_from_scenario(path: str, dot_radius: float | None = None) -> TeachFile:
    """The teach file of a scenario: its points projected exactly at F* (no camera involved).

    The ids are those of the scenario's [grabber] target (row indices for dots, 4 * marker id +
    corner for markers) and its description goes into the teach file's "target".
    """
    scenario = load_scenario(path)
    settings = grabber_settings(scenario.extra)
    # a scenario is the simulated world: its dots are [grabber.sim]'s
    tables = scenario.extra.get("grabber", {})
    given = {"dot_radius": dot_radius or None}
    sim = section(SimSettings, {"grabber.sim": tables.get("sim", {})}, "grabber.sim", given)
    point_ids = settings.target_point_ids(len(scenario.target_points))
    img = project_target(scenario.target_points, GOAL, scenario.camera)
    uv = np.round(img.uv) if scenario.sim.quantize else img.uv
    ids = tuple(point_ids[i] for i in np.flatnonzero(img.visible))
    hidden = sorted(set(point_ids) - set(ids))
    if hidden:
        log.warning("target points %s are not in view from F*: not taught", hidden)
    target = {
        **settings.target_description(scenario.target_points, sim.dot_radius),
        "pose": [0.0, 0.0, 0.0],
        "source": f"scenario {path}",
    }
    believed = scenario.camera.scaled(1.0 + scenario.sim.intrinsics_error)
    return TeachFile(ids, uv[img.visible], believed, target, frames=0, pixel_std=0.0)


def teach_from_camera(
    settings: GrabberSettings,
    camera: Camera,
    scene: CameraScene,
    pose: Pose2D,
    frames: int,
    max_std: float,
    warmup: int = 0,
    dot_radius: float | None = None,
) -> TeachFile:
    """Grab, detect, identify and average ``frames`` frames of ``camera`` (unconfigured; closed after);
    ConfigError for a partial or noisy view.

    The points are found by the camera process's own pipeline ([grabber] target, KLT, outlier
    rejection), identified against the [target] points as they should look from ``pose`` (a
    simulated camera renders from there). ``dot_radius`` goes into the teach file where known.
    """
    if frames < 1:
        raise ConfigError("teach: --frames must be at least 1")
    ids, uv = nominal_image(scene, pose, settings.target_point_ids(scene.points_star.shape[0]))
    if len(ids) < 4:
        raise ConfigError(f"teach: only {len(ids)} [target] points should be in view from {pose}; 4 are needed")
    pipeline = build_pipeline(settings, ImagePoints(ids, uv), scene.intrinsics)
    if camera.follows_pose:
        camera.set_pose(pose)
    samples: list[tuple[tuple[int, ...], np.ndarray]] = []
    with camera:
        for k in range(warmup + frames):
            frame = camera.grab()
            points = pipeline.update(frame.image, frame.seq).points
            if k >= warmup:
                samples.append((points.ids, points.uv))
    taught_ids, mean, std = average_detections(samples, max_std, required=ids)
    log.info("taught %d points over %d frames, worst std %.3f px", len(taught_ids), frames, std)
    target = {
        **settings.target_description(scene.points_star, dot_radius),
        "pose": [pose.x, pose.y, pose.theta],
        "source": camera.describe(),
    }
    return TeachFile(taught_ids, mean, scene.intrinsics, target, frames=frames, pixel_std=std)


def _pose(text: str, scene_start: Pose2D) -> Pose2D:
    if text == "goal":
        return GOAL
    if text == "start":
        return scene_start
    try:
        x, y, theta = (float(v) for v in text.split(","))
    except ValueError as err:
        raise ConfigError(f"--pose must be 'goal', 'start' or X,Y,THETA, got {text!r}") from err
    return Pose2D(x, y, theta)


#: the [grabber] keys teach takes from the command line (not the teach file it is writing)
TEACH_KEYS = tuple(k for k in GRABBER_KEYS if k != "teach_file")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="wmr-hil teach", description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="teach file to write (JSON)")
    parser.add_argument("--from-scenario", metavar="FILE", help="project the scenario's points at F* (no camera)")
    parser.add_argument("--config", help="TOML config ([camera], [target], [start], [grabber], [grabber.<backend>])")
    add_grabber_arguments(parser)
    parser.add_argument("--pose", default="goal", help="where the camera is: goal (F*), start, or X,Y,THETA")
    parser.add_argument("--frames", type=int, default=30, help="frames to average")
    parser.add_argument("--warmup", type=int, default=3, help="frames discarded first (exposure settling)")
    parser.add_argument("--max-std", type=float, default=0.5, help="refuse if a point's std exceeds this (px)")
    args = parser.parse_args(argv)
    try:
        if args.from_scenario:
            teach = teach_from_scenario(args.from_scenario, args.dot_radius)
        else:
            data = load_toml(args.config) if args.config else {}
            overrides = grabber_overrides(args, TEACH_KEYS)
            settings = grabber_settings(data, overrides)
            scene = scene_from_config(data)
            pose = _pose(args.pose, scene.start)
            if settings.backend == "sim" and settings.fps == GrabberSettings.fps and args.fps is None:
                settings = dataclasses.replace(settings, fps=0.0)  # a still scene: no frame clock to wait for
            own = backend_settings(settings, data, overrides)
            camera = camera_backend(settings.backend).from_settings(settings, own, scene)
            radius = own.dot_radius if isinstance(own, SimSettings) else None
            teach = teach_from_camera(settings, camera, scene, pose, args.frames, args.max_std, args.warmup, radius)
        save_teach(teach, args.out)
    except ConfigError as err:
        print(f"wmr-hil teach: {err}", file=sys.stderr)
        return 2
    except WmrError as err:
        print(f"wmr-hil teach: {err}", file=sys.stderr)
        return 1
    log.info("wrote %s: %d points", args.out, len(teach.ids))
    return 0
