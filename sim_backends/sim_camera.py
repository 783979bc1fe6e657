"""The ``sim`` camera backend: mono8 frames of the target at the simulated base's true pose.

Its settings are [grabber.sim] (``SimSettings``: how the board and the picture look) and [grabber]
``fps``, ``target``, ``dictionary`` and ``marker_ids``. The target is [grabber] ``target``: the dot
board (``DotBoardRenderer``: discs of ``dot_radius`` on the [target] points) or a marker board
(``MarkerBoardRenderer``: ArUco / AprilTag markers of ``dictionary`` whose outer corners are the
[target] points, four per marker of ``marker_ids``), on white board extending ``board_margin`` past
the outermost points.

Without [target] points the board is the teach file's (``scene_from_teach``): a teach file taught
from a board records the board's points in F*, derived from its pose in the taught image, and the
printed dots' radius. The pose comes from ``set_pose`` (the camera process feeds it the simulated base's TruePose
messages); until one arrives it is the scene's start pose. The frame clock is ``fps``: ``grab`` sleeps
to the next tick and renders the newest pose then, so frames never queue; a tick missed because the
caller was late is skipped and shows as a sequence gap (``Camera.dropped``). ``fps`` 0 renders at once,
as fast as it is asked. After the warp (``DotBoardRenderer``) come an optional Gaussian blur (sigma in
pixels) and Gaussian noise (sigma in grey levels, seeded; rounded to integers and added with
saturation, from a field drawn once and shifted per frame), then the 8-bit rounding a sensor does.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from wmr_hil.drivers.camera import Camera, CameraScene, GrabberSettings
from wmr_hil.sim_backends.board_renderer import DotBoardRenderer, MarkerBoardRenderer, PlanarBoardRenderer

from wmr_hil.errors import ConfigError
from wmr_hil.geometry.mount import PAPER_MOUNT, Mount, MountSettings
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.teach import load_teach

#: Extra rows and columns of the precomputed noise field, the range of its per-frame offsets.
NOISE_PAD = 64
#: Frames whose noise offsets are drawn at once (the same sequence as one draw per frame: ~5 us less a frame).
NOISE_BATCH = 64


@dataclass(frozen=True)
class SimSettings:
    """[grabber.sim]: what the simulated board and picture look like."""

    dot_radius: float = 0.03  # dot radius on the board (m)
    board_margin: float = 0.06  # white board past the outermost points (m)
    blur: float = 0.0  # Gaussian blur sigma (px)
    noise: float = 0.0  # Gaussian noise sigma (grey levels)
    supersample: int = 2  # samples per pixel side (1..8)
    seed: int = 0  # noise seed
    #: the TRUE mount the camera renders from: [forward, left, up] m and [yaw, pitch, roll] deg, as
    #: [mount]'s keys (geometry.mount); empty: the paper's camera. The servo is told [mount] (believed).
    mount: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.mount) not in (0, 6):
            raise ConfigError(
                f"[grabber.sim] mount must be [forward, left, up, yaw, pitch, roll], got {list(self.mount)}"
            )
        self.true_mount  # noqa: B018 - its bounds are checked where it is built
        if self.dot_radius <= 0 or self.board_margin < 0:
            raise ConfigError("[grabber.sim] dot_radius must be > 0 and board_margin >= 0")
        if self.blur < 0 or self.noise < 0:
            raise ConfigError("[grabber.sim] blur and noise must be >= 0")
        if not 1 <= self.supersample <= 8:
            raise ConfigError(f"[grabber.sim] supersample must be 1..8, got {self.supersample}")

    @property
    def true_mount(self) -> Mount:
        """``mount`` as a Mount (ConfigError out of [mount]'s bounds)."""
        if not self.mount:
            return PAPER_MOUNT
        try:
            return MountSettings(*self.mount).mount
        except ConfigError as err:
            raise ConfigError(f"[grabber.sim] mount: {err}") from err


def board_renderer(grabber: GrabberSettings, settings: SimSettings, scene: CameraScene) -> PlanarBoardRenderer:
    """The renderer of [grabber] ``target`` on the scene's [target] points, drawn as [grabber.sim] says,
    from the camera on [grabber.sim] ``mount``."""
    renderer = _renderer(grabber, settings, scene)
    if settings.mount:
        renderer.set_mount(settings.true_mount)
    return renderer


def _renderer(grabber: GrabberSettings, settings: SimSettings, scene: CameraScene) -> PlanarBoardRenderer:
    if grabber.target == "dots":
        return DotBoardRenderer(
            scene.intrinsics,
            scene.points_star,
            settings.dot_radius,
            settings.board_margin,
            supersample=settings.supersample,
        )
    grabber.target_point_ids(scene.points_star.shape[0])  # four corners per marker, or ConfigError
    return MarkerBoardRenderer(
        scene.intrinsics,
        scene.points_star,
        grabber.marker_dictionary,
        grabber.marker_ids,
        settings.board_margin,
        supersample=settings.supersample,
    )


def scene_from_teach(
    grabber: GrabberSettings, settings: SimSettings, scene: CameraScene
) -> tuple[CameraScene, SimSettings]:
    """A scene with no [target] points: the board of [grabber] ``teach_file`` where it was taught from
    a board (``wmr-hil teach --board``): its points in F* (``target.points``, from the board's pose in
    the taught image), and the printed dots' radius and margin. ConfigError when there is none."""
    target = load_teach(grabber.teach_file).target if grabber.teach_file else {}
    points = np.asarray(target.get("points", ()), dtype=float).reshape(-1, 3)
    if "layout" not in target or points.shape[0] < 3:
        raise ConfigError(
            "the simulated camera needs [target] points, or a teach file taught from a board (wmr-hil teach --board)"
        )
    radius = float(target.get("radius", settings.dot_radius))
    margin = float(target.get("margin", settings.board_margin))
    return dataclasses.replace(scene, points_star=points), dataclasses.replace(
        settings, dot_radius=radius, board_margin=margin
    )


class SimCamera(Camera):
    """Renders the board from the newest pose at ``fps`` frames per second (0: immediately)."""

    follows_pose = True
    settings_type = SimSettings

    def __init__(
        self,
        renderer: PlanarBoardRenderer,
        start: Pose2D,
        fps: float = 30.0,
        blur: float = 0.0,
        noise: float = 0.0,
        seed: int = 0,
        stop: threading.Event | None = None,
    ) -> None:
        super().__init__()
        if fps < 0 or blur < 0 or noise < 0:
            raise ConfigError("sim camera: fps, blur and noise must be >= 0")
        self.renderer = renderer
        self.fps = float(fps)
        self.blur = float(blur)
        self.noise = float(noise)
        self._pose = start
        self._rng = np.random.default_rng(seed)
        self._stop = stop or threading.Event()
        self._t0_ns = 0
        self._tick = -1
        h, w = renderer.intrinsics.height, renderer.intrinsics.width
        self._background = round(renderer.look.background)
        # The noise-free image, kept between frames: background except over the box last drawn
        # (``_box``), which the next frame blanks again, so a frame touches the board's box only.
        self._clean = np.full((h, w), self._background, np.uint8)
        self._blurred = np.empty((h, w), np.uint8)
        self._box: tuple[int, int, int, int] | None = None
        self._ksize = 2 * math.ceil(3.0 * self.blur) + 1 if self.blur > 0 else 0
        # Gaussian noise, drawn once: each frame adds a window at a random offset and sign (2 x 64^2
        # variants). Honest per pixel (each frame's value is one N(0, noise) draw, rounded, and the
        # pixels of a frame are independent), but frames reuse shifted windows of one field. Fresh
        # normals per frame, measured here: rng.standard_normal 0.6 ms at 260x260 and 2.9 ms at 640x480,
        # cv2.randn (OpenCV's global, per-thread RNG: no seed of ours) 0.2 and 0.7-0.9 ms, against a
        # 1.05 ms period at 955 frames/s; the window costs a ~5 us copy plus an add over the board.
        bank = self._rng.standard_normal((h + NOISE_PAD, w + NOISE_PAD)) * self.noise if self.noise > 0 else None
        self._noise_bank = np.rint(bank).astype(np.int16) if bank is not None else np.zeros((0, 0), np.int16)
        # The background plus (sign 1) or minus (sign 0) the field, saturated: what the noise makes of
        # the pixels off the board's box, copied per frame instead of added.
        noisy = [np.clip(self._background + s * self._noise_bank.astype(np.int32), 0, 255) for s in (-1, 1)]
        self._noisy_background = [n.astype(np.uint8) for n in noisy]
        self._offsets: list[list[int]] = []  # the coming frames' (dy, dx, sign), the next one last

    @classmethod
    def from_settings(cls, grabber: GrabberSettings, settings: SimSettings, scene: CameraScene) -> SimCamera:
        if scene.points_star.shape[0] == 0:
            scene, settings = scene_from_teach(grabber, settings, scene)
        renderer = board_renderer(grabber, settings, scene)
        return cls(renderer, scene.start, grabber.fps, settings.blur, settings.noise, settings.seed)

    @property
    def pose(self) -> Pose2D:
        return self._pose

    def set_pose(self, pose: Pose2D) -> None:
        """The base's newest true pose (thread-safe: one reference assignment); the next frame uses it."""
        self._pose = pose

    def stop_waiting(self) -> None:
        """Wake a ``grab`` sleeping for its tick (e.g. on shutdown); later grabs do not sleep."""
        self._stop.set()

    def describe(self) -> str:
        return "sim"

    def _on_configure(self) -> None:
        """Nothing to open: the renderer was built with the camera."""

    def _on_activate(self) -> None:
        self._t0_ns = time.monotonic_ns()
        self._tick = -1

    def _wait_for_tick(self) -> int:
        if self.fps <= 0:
            return self._tick + 1
        period = 1e9 / self.fps
        now = time.monotonic_ns()
        tick = max(self._tick + 1, math.floor((now - self._t0_ns) / period))
        delay = self._t0_ns + tick * period - now
        if delay > 0:
            self._stop.wait(delay * 1e-9)
        return tick

    def render(self, pose: Pose2D) -> NDArray[np.uint8]:
        """One frame from ``pose``: warp, blur, noise, 8-bit rounding (no clock involved).

        The board's box is the only part of the noise-free image that is not plain background, so the
        blur runs over that box grown by the kernel's radius (a uniform background blurs to itself:
        OpenCV's 8-bit Gaussian is fixed-point with weights summing to one), and the noise is added
        there; the rest of the frame is the noise field's window over the background, copied."""
        if not self._ksize and not self.noise > 0:
            return self.renderer.render(pose)  # a fresh frame, drawn in place
        clean = self._clean
        if self._box is not None:
            u0, u1, v0, v1 = self._box
            clean[v0:v1, u0:u1] = self._background
        self._box = box = self.renderer.draw(pose, clean)
        h, w = clean.shape
        if box is not None and self._ksize:
            r = self._ksize // 2
            box = _grown(box, r, w, h)  # the pixels the blur changes
            su0, su1, sv0, sv1 = _grown(box, r, w, h)  # and those it reads
            cv2.GaussianBlur(
                clean[sv0:sv1, su0:su1], (self._ksize, self._ksize), self.blur, dst=self._blurred[sv0:sv1, su0:su1]
            )
            clean = self._blurred
        frame = np.empty((h, w), np.uint8)
        if self.noise > 0:
            if not self._offsets:
                self._offsets = self._rng.integers(0, (NOISE_PAD, NOISE_PAD, 2), size=(NOISE_BATCH, 3)).tolist()[::-1]
            dy, dx, sign = self._offsets.pop()
            np.copyto(frame, self._noisy_background[sign][dy : dy + h, dx : dx + w])
            if box is not None:
                u0, u1, v0, v1 = box
                window = self._noise_bank[dy + v0 : dy + v1, dx + u0 : dx + u1]
                add = cv2.add if sign else cv2.subtract
                add(clean[v0:v1, u0:u1], window, dst=frame[v0:v1, u0:u1], dtype=cv2.CV_8U)  # saturating
        else:
            frame.fill(self._background)
            if box is not None:
                u0, u1, v0, v1 = box
                frame[v0:v1, u0:u1] = clean[v0:v1, u0:u1]
        return frame

    def _grab(self) -> tuple[NDArray[np.uint8], int, int]:
        self._tick = self._wait_for_tick()
        stamp = time.time_ns()  # the exposure: the pose now is what the sensor sees
        return self.render(self._pose), stamp, self._tick

    def _on_close(self) -> None:
        self._stop.set()


def _grown(box: tuple[int, int, int, int], r: int, w: int, h: int) -> tuple[int, int, int, int]:
    """The box [u0, u1) x [v0, v1) grown by ``r`` pixels on every side, clipped to a w x h image."""
    u0, u1, v0, v1 = box
    return max(u0 - r, 0), min(u1 + r, w), max(v0 - r, 0), min(v1 + r, h)
