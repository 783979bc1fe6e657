"""Per-frame cost of the camera side: rendering, dot detection + tracking (a full detection every
frame, and the camera's way: dots followed in windows between full detections), ArUco detection, KLT, and
the camera process's whole step (sim render + the dots pipeline with outlier rejection + PointTracks
encoding), with the load average it ran under (this machine is shared: compare medians of one run).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
from wmr_hil.drivers.camera import CameraScene, GrabberSettings
from wmr_hil.sim_backends.board_renderer import DotBoardRenderer
from wmr_hil.sim_backends.planar_textures import aruco_board_texture, look_at, warp_texture
from wmr_hil.sim_backends.sim_camera import SimCamera, SimSettings

from bench.stats import fmt, summarize_ns, time_calls
from wmr_hil.closed_loop.scenario import DEFAULT_POINTS
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.nodes.camera import build_pipeline, taught_image, tracks_message
from wmr_hil.vision.aruco import ArucoSettings, MarkerDetector
from wmr_hil.vision.dot_blobs import DotDetectorSettings
from wmr_hil.vision.dot_detection import detect_dots
from wmr_hil.vision.dot_measurement import dots_near, dots_near_reference, warm_up
from wmr_hil.vision.dot_tracking import DotTracker
from wmr_hil.vision.klt import KltSettings, Tracker
from wmr_hil.vision.targets import DotTargetDetector

CAMERAS = {
    "260x260": Intrinsics(260.0, 260.0, 130.0, 130.0, 260, 260),
    "640x480": Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480),
}


def _poses(n: int) -> list[Pose2D]:
    """A smooth approach: what a tracker sees frame after frame at a high rate."""
    return [Pose2D(-1.0 + 0.6 * k / n, 0.1 * np.sin(k / n * 3), 0.05 * np.cos(k / n * 2)) for k in range(n)]


def camera_step(camera: Intrinsics, frames: int) -> dict[str, float]:
    """What the camera process does per frame with the sim backend: grab (render at the pose),
    pipeline (detect, track, reject outliers), PointTracks encoded."""
    points = np.array(DEFAULT_POINTS)
    poses = _poses(frames)
    settings = GrabberSettings(fps=0.0)
    scene = CameraScene(camera, points, poses[0])
    pipeline = build_pipeline(settings, *taught_image(settings, scene))
    with SimCamera.from_settings(settings, SimSettings(), scene) as sim:

        def step(i: int) -> None:
            sim.set_pose(poses[i % len(poses)])
            frame = sim.grab()
            out = pipeline.update(frame.image, frame.seq)
            tracks_message(out.points, frame.stamp_ns, frame.seq, 0).encode()

        return time_calls(step, frames)


def dots_near_python_vs_kernel(camera: Intrinsics, points: np.ndarray, radius: float, frames: int) -> dict[str, Any]:
    """dots_near in Python and compiled (numba), called in turn on the same frames (the machine's
    load drifts: interleaved, the two see the same), last frame's dots as predictions."""
    renderer = DotBoardRenderer(camera, points, radius)
    images = [renderer.render(p) for p in _poses(200)]
    found = [detect_dots(im) for im in images]
    calls = [(images[i], found[i - 1].uv, found[i - 1].side) for i in range(1, len(images))]
    clock = time.perf_counter_ns
    python, kernel = np.empty(frames, np.int64), np.empty(frames, np.int64)
    for i in range(-50, frames):
        image, uv, side = calls[i % len(calls)]
        t0 = clock()
        dots_near_reference(image, uv, side)
        t1 = clock()
        dots_near(image, uv, side)
        t2 = clock()
        if i >= 0:
            python[i], kernel[i] = t1 - t0, t2 - t1
    return {"python": summarize_ns(python), "numba": summarize_ns(kernel)}


def run(frames: int = 2000) -> dict[str, Any]:
    results: dict[str, Any] = {"load_average": os.getloadavg()[0]}
    print(f"load average {results['load_average']:.2f} on {os.cpu_count()} CPUs")
    points = np.array(DEFAULT_POINTS)
    for name, camera in CAMERAS.items():
        renderer = DotBoardRenderer(camera, points, 0.03)
        poses = _poses(frames)
        out = np.empty((camera.height, camera.width), np.uint8)
        render = time_calls(lambda i, r=renderer, p=poses, o=out: r.render(p[i % len(p)], out=o), frames)
        images = [renderer.render(p) for p in poses]
        goal = project_target(points, Pose2D(0.0, 0.0, 0.0), camera)
        tracker = DotTracker(list(range(len(points))), goal.uv, camera)
        detect = time_calls(lambda i, im=images: detect_dots(im[i % len(im)]), frames)
        full = time_calls(lambda i, im=images, t=tracker: t.update(detect_dots(im[i % len(im)]).uv), frames)
        dots = DotTargetDetector(DotDetectorSettings(), DotTracker(list(range(len(points))), goal.uv, camera))
        track = time_calls(lambda i, im=images, d=dots: d.detect(im[i % len(im)]), frames)
        results[f"dots_{name}"] = {
            "render": render,
            "detect": detect,
            "detect_and_track_full": full,
            "detect_and_track": track,
            "full_detections": dots.full_detections,
        }
        print(fmt(f"render dot board, {name}", render))
        print(fmt(f"detect dots (whole image), {name}", detect))
        print(fmt(f"detect + track dots, full detection, {name}", full))
        print(fmt(f"detect + track dots (windows), {name}", track))
        print(f"  ({dots.full_detections} full detections in {frames + 50} frames)")
        print(f"  -> {1e6 / (render['median_us'] + track['median_us']):.0f} frames/s for render + detect + track")
        step = camera_step(camera, frames)
        results[f"dots_{name}"]["camera_step"] = step
        print(fmt(f"camera step (render + pipeline + encode), {name}", step))
        print(f"  -> {1e6 / step['median_us']:.0f} frames/s for the camera process's step")
    if warm_up():
        grid = np.array([(2.0, y, z) for y in np.linspace(-0.3, 0.3, 4) for z in np.linspace(-0.25, 0.25, 4)])
        for name, pts, radius in (("4 dots", points, 0.03), ("16 dots", grid, 0.02)):
            ab = dots_near_python_vs_kernel(CAMERAS["260x260"], pts, radius, frames)
            results[f"dots_near_260x260_{name.replace(' ', '_')}"] = ab
            print(fmt(f"dots_near in Python, 260x260, {name}", ab["python"]))
            print(fmt(f"dots_near compiled (numba), 260x260, {name}", ab["numba"]))
            print(f"  -> {ab['python']['median_us'] / ab['numba']['median_us']:.1f}x (medians, interleaved)")
    else:
        print("dots_near: no compiled kernel (numba missing or WMR_HIL_NUMBA=0)")
    # ArUco at 640x480: a 2x2 board of 8 cm markers 1.5 m ahead, seen from a slowly moving camera.
    camera = CAMERAS["640x480"]
    texture = aruco_board_texture("DICT_4X4_50", [[0, 1], [2, 3]], marker_px=80, gap_px=40)
    w, h = texture.size_m
    images = []
    for k in range(60):
        R, t = look_at([w / 2 + 0.2 * np.sin(k / 10), h / 2, -1.5 + 0.005 * k], [w / 2, h / 2, 0.0])
        images.append(warp_texture(texture, camera.K, R, t, (camera.width, camera.height), supersample=2))
    n = min(frames, 600)
    for refine in ("subpix", "edges"):
        detector = MarkerDetector(ArucoSettings(dictionary="DICT_4X4_50", refine=refine))
        s = time_calls(lambda i, d=detector: d.detect(images[i % len(images)]), n, warmup=10)
        results[f"aruco_640x480_{refine}"] = s
        print(fmt(f"ArUco detect ({refine}), 640x480", s))
    detector = MarkerDetector(ArucoSettings(dictionary="DICT_4X4_50", refine="edges"))
    klt = Tracker(detector.detect, KltSettings(detect_every=10))
    s = time_calls(lambda i: klt.update(images[i % len(images)]), n, warmup=10)
    results["aruco_640x480_klt_every_10"] = s
    print(fmt("ArUco + KLT (detect every 10th), 640x480", s))
    every_frame = results["aruco_640x480_edges"]["median_us"]
    print(f"  -> {every_frame / s['median_us']:.1f}x cheaper than detecting every frame (medians)")
    return results


if __name__ == "__main__":
    run()
