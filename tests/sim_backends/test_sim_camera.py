"""The simulated camera: dot centroids land on the exact projections; lifecycle, clock, noise, pose input.

Reference for "where a dot should be": ``project_target`` (eq. 5 through the pinhole model), which
shares no code with the renderer's texture warp. The centroid measured here is a plain intensity-
weighted mean over a window on the board (the board is given the background's grey, so the window
never sees an edge), independent of ``wmr_hil.vision``.
"""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest
from wmr_hil.sim_backends.board_renderer import BoardLook, DotBoardRenderer
from wmr_hil.sim_backends.sim_camera import SimCamera

from tests.sim_backends.scenes import POINTS, POINTS_9, RADIUS, SMALL, VGA
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import LifecycleError
from wmr_hil.geometry.camera import inside_image, pixels_from_m
from wmr_hil.geometry.planar import normalized_points, points_in_current_frame
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.lifecycle import Lifecycle

FLAT = BoardLook(dot=20.0, board=220.0, background=220.0)


def _poses(n: int, seed: int = 0) -> list[Pose2D]:
    rng = np.random.default_rng(seed)
    return [Pose2D(rng.uniform(-1.2, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3)) for _ in range(n)]


def _window_centroid(img: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    u0, v0 = round(uv[0]) - half, round(uv[1]) - half
    sub = 220.0 - img[v0 : v0 + 2 * half + 1, u0 : u0 + 2 * half + 1].astype(float)
    rows, cols = np.mgrid[v0 : v0 + sub.shape[0], u0 : u0 + sub.shape[1]]
    return np.array([(sub * cols).sum(), (sub * rows).sum()]) / sub.sum()


def _area_centroid_of_projected_disc(points: np.ndarray, i: int, pose: Pose2D, camera, n_star) -> np.ndarray:
    """Exact area centroid of dot i's image: the projected circle as a 2000-gon (shoelace formula)."""
    e1 = np.cross(n_star, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_star, e1)
    phi = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    rim = points[i] + RADIUS * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    uv = pixels_from_m(normalized_points(points_in_current_frame(rim, pose.x, pose.y, pose.theta)), camera)
    x, y = uv[:, 0], uv[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = cross.sum() / 2
    return np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * area)


@pytest.mark.parametrize("camera", [VGA, SMALL], ids=["640x480", "260x260"])
@pytest.mark.parametrize("points", [POINTS, POINTS_9], ids=["wall4", "tilted9"])
def test_dot_centroids_land_on_the_projected_centres(camera, points) -> None:
    renderer = DotBoardRenderer(camera, points, RADIUS, look=FLAT)
    render_err, bias = [], []
    for pose in _poses(12):
        img = renderer.render(pose)
        true = project_target(points, pose, camera)
        half = int(np.ceil(RADIUS / 1.0 * camera.fx / 1.2)) + 3  # dot radius at >= 1.2 m, plus 3 px
        for i in np.flatnonzero(true.visible & inside_image(true.uv, camera, margin=half + 1)):
            exact = _area_centroid_of_projected_disc(points, i, pose, camera, renderer.n_star)
            got = _window_centroid(img, true.uv[i], half)
            render_err.append(got - exact)
            bias.append(exact - true.uv[i])
    render_err, bias = np.array(render_err), np.array(bias)
    total = render_err + bias
    print(
        f"\n{camera.width}x{camera.height} {len(points)} dots, {len(total)} samples: "
        f"projective bias max {np.abs(bias).max():.4f} px; rendering max {np.abs(render_err).max():.4f} "
        f"rms {np.sqrt((render_err**2).mean()):.4f} px; centroid - projection max {np.abs(total).max():.4f} px"
    )
    assert len(total) >= 20
    # Measured: the warp and 8-bit output put the centroid within 0.03 px (rms 0.005-0.008 px) of the
    # projected disc's exact area centroid. That centroid is off the projected centre by up to 0.06 px
    # (wall) / 0.11 px (tilted board) at 640x480 for 3 cm dots 1-3 m away: geometry, a real camera too.
    assert np.abs(render_err).max() < 0.05
    assert np.abs(bias).max() < 0.2
    assert np.abs(total).max() < 0.25


def test_goal_view_matches_the_projection_exactly_enough() -> None:
    renderer = DotBoardRenderer(VGA, POINTS, RADIUS, look=FLAT, supersample=4)
    img = renderer.render(Pose2D(0.0, 0.0, 0.0))
    true = project_target(POINTS, Pose2D(0.0, 0.0, 0.0), VGA)
    for uv in true.uv:  # fronto-parallel: no projective bias at all
        assert np.linalg.norm(_window_centroid(img, uv, 14) - uv) < 0.02


def test_board_out_of_view_is_plain_background() -> None:
    renderer = DotBoardRenderer(VGA, POINTS, RADIUS)
    img = renderer.render(Pose2D(0.0, 0.0, np.pi))  # facing away
    assert (img == round(renderer.look.background)).all()


def test_board_crossing_the_camera_plane_shows_no_ghost() -> None:
    # Next to the wall, turned left along it: the board spans both sides of the camera's image plane.
    renderer = DotBoardRenderer(SMALL, POINTS_9, RADIUS, margin=0.5)
    pose = Pose2D(1.7, 0.0, 1.2)
    img = renderer.render(pose)
    changed = np.argwhere(img != round(renderer.look.background))
    assert changed.size > 0
    # every non-background pixel's ray must meet the plane in front of the camera
    from wmr_hil.geometry.camera import m_from_pixels
    from wmr_hil.geometry.planar import q_from_pose, rotation_from_theta

    n = rotation_from_theta(pose.theta) @ renderer.n_star
    d = renderer.d_star + n @ q_from_pose(pose.x, pose.y, pose.theta)
    m = m_from_pixels(changed[:, ::-1].astype(float), SMALL)
    depth = d / (m @ n)
    assert (depth > 0).mean() > 0.99  # antialiased edge pixels of the near-plane cut may straddle


def _camera(fps: float = 0.0, noise: float = 0.0, seed: int = 0, stop: threading.Event | None = None) -> SimCamera:
    return SimCamera(DotBoardRenderer(SMALL, POINTS, RADIUS), Pose2D(-0.5, 0.1, 0.1), fps, 0.8, noise, seed, stop)


def test_lifecycle_and_frames() -> None:
    camera = _camera()
    with pytest.raises(LifecycleError):
        camera.grab()
    with camera:
        frames = [camera.grab() for _ in range(3)]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert all(f.image.shape == (260, 260) and f.image.dtype == np.uint8 for f in frames)
    assert frames[0].stamp_ns <= frames[1].stamp_ns <= frames[2].stamp_ns
    camera.close()
    camera.close()
    assert camera.state is Lifecycle.CLOSED
    with pytest.raises(LifecycleError):
        camera.grab()


def test_pose_input_moves_the_picture_and_noise_is_seeded() -> None:
    a, b = _camera(noise=3.0, seed=7), _camera(noise=3.0, seed=7)
    with a, b:
        fa, fb = a.grab(), b.grab()
        assert np.array_equal(fa.image, fb.image)
        a.set_pose(Pose2D(0.0, 0.0, 0.0))
        moved = a.grab()
    diff = np.abs(moved.image.astype(int) - fb.image.astype(int))
    assert (diff > 50).sum() > 100


def test_frame_clock_skips_missed_ticks_instead_of_queueing() -> None:
    camera = _camera(fps=200.0)
    with camera:
        first = camera.grab()
        time.sleep(0.05)  # ten periods
        late = camera.grab()
        nxt = camera.grab()
    assert late.seq - first.seq >= 5
    assert nxt.seq == late.seq + 1
    assert camera.dropped == late.seq - first.seq - 1


class _WaitLog(threading.Event):
    """The camera's stop event, noting each wait: its timeout and whether the event (not the timeout) ended it."""

    def __init__(self) -> None:
        super().__init__()
        self.waits: list[tuple[float | None, bool]] = []

    def wait(self, timeout: float | None = None) -> bool:
        woken = super().wait(timeout)
        self.waits.append((timeout, woken))
        return woken


def test_stop_waiting_wakes_a_slow_clock() -> None:
    """A grab sleeping for its tick is woken by stop_waiting and returns that tick's frame (no frame
    counted as dropped); later grabs do not sleep, and still count one tick a frame."""
    stop = _WaitLog()
    camera = _camera(fps=0.2, stop=stop)  # a 5 s period
    with camera:
        first = camera.grab()  # tick 0 is due at once: no wait
        threading.Timer(0.05, camera.stop_waiting).start()
        woken = camera.grab()  # sleeps for tick 1, 5 s away, until woken
        later = camera.grab()
    assert [first.seq, woken.seq, later.seq] == [0, 1, 2]
    assert camera.dropped == 0 and camera.frames == 3
    assert stop.is_set()
    (timeout, by_event), *after = stop.waits
    assert 0 < timeout <= 5.0 and by_event  # the wait for tick 1 (at most a period) ended by the event
    assert all(woken_at_once for _, woken_at_once in after)  # the event stays set: no more sleeping


@pytest.mark.parametrize("points", [POINTS, POINTS_9], ids=["wall4", "tilted9"])
def test_per_frame_homography_is_eq_10_through_the_camera(points) -> None:
    # The renderer computes G = K C^T H M per frame as a linear combination of precomputed matrices;
    # references: eq. (10) from the geometry package and the paper -> OpenCV map column by column.
    from wmr_hil.geometry.frames import opencv_from_paper
    from wmr_hil.geometry.planar import euclidean_homography, q_from_pose

    renderer = DotBoardRenderer(SMALL, points, RADIUS)
    for pose in _poses(20, seed=3):
        H = euclidean_homography(pose.theta, q_from_pose(pose.x, pose.y, pose.theta) / renderer.d_star, renderer.n_star)
        G = SMALL.K @ opencv_from_paper((H @ renderer.M).T).T
        np.testing.assert_allclose(renderer.homography_texture_to_image(pose), G, rtol=1e-12, atol=1e-9)


def test_draw_touches_only_its_box_and_render_reuses_out() -> None:
    renderer = DotBoardRenderer(VGA, POINTS_9, RADIUS)
    pose = Pose2D(-0.3, 0.1, 0.1)
    reference = renderer.render(pose)
    canvas = np.full((VGA.height, VGA.width), 7, np.uint8)
    u0, u1, v0, v1 = renderer.draw(pose, canvas)
    assert np.array_equal(canvas[v0:v1, u0:u1], reference[v0:v1, u0:u1])
    canvas[v0:v1, u0:u1] = 7
    assert (canvas == 7).all()  # nothing drawn outside the box
    assert (np.delete(np.delete(reference, np.s_[v0:v1], 0), np.s_[u0:u1], 1) == 110).all()
    out = np.zeros_like(reference)
    assert renderer.render(pose, out=out) is out and np.array_equal(out, reference)
    assert renderer.draw(Pose2D(0.0, 0.0, np.pi), canvas) is None  # facing away: nothing to draw


def _moving_poses() -> list[Pose2D]:
    # an approach, a turn until the board leaves the view and back, random jumps: the camera redraws
    # only the board's box over the frame before, so every kind of change follows another here
    turn = [Pose2D(-0.6, 0.0, th) for th in np.linspace(0.0, 2.5, 8)]
    return [Pose2D(-1.0 + 0.1 * k, 0.02 * k, 0.01 * k) for k in range(6)] + turn + turn[::-1] + _poses(8, seed=5)


@pytest.mark.parametrize("camera", [VGA, SMALL], ids=["640x480", "260x260"])
@pytest.mark.parametrize("blur", [0.0, 0.8, 2.0])
def test_noise_free_frames_are_the_whole_image_blurred(camera, blur) -> None:
    # Reference: the renderer's whole image and OpenCV's Gaussian over all of it, as configured
    # (kernel 2 ceil(3 sigma) + 1); the camera blurs only around the board's box.
    import cv2

    renderer = DotBoardRenderer(camera, POINTS_9, RADIUS, margin=0.1)
    sim = SimCamera(renderer, Pose2D(0.0, 0.0, 0.0), 0.0, blur, 0.0, 0)
    ksize = 2 * int(np.ceil(3.0 * blur)) + 1
    for pose in _moving_poses():
        expected = renderer.render(pose)
        if blur:
            expected = cv2.GaussianBlur(expected, (ksize, ksize), blur)
        assert np.array_equal(sim.render(pose), expected)


@pytest.mark.parametrize("blur", [0.0, 1.0])
def test_noise_has_the_configured_sigma_and_zero_mean_on_and_off_the_board(blur) -> None:
    sigma = 4.0
    noisy = SimCamera(DotBoardRenderer(SMALL, POINTS, RADIUS), Pose2D(0.0, 0.0, 0.0), 0.0, blur, sigma, seed=11)
    clean = SimCamera(DotBoardRenderer(SMALL, POINTS, RADIUS), Pose2D(0.0, 0.0, 0.0), 0.0, blur, 0.0)
    residuals = []
    for pose in _moving_poses():
        a, b = noisy.render(pose).astype(int), clean.render(pose).astype(int)
        keep = (b > 3 * sigma) & (b < 255 - 3 * sigma)  # away from saturation (it clips the noise)
        residuals.append((a - b)[keep])
        board = b != 110
        if board.sum() > 1000:  # on the board alone too, where the noise is added rather than copied
            r = (a - b)[board & keep]
            assert abs(r.mean()) < 0.15 and abs(r.std() - sigma) < 0.25
    r = np.concatenate(residuals)
    # noise rounded to whole grey levels: variance sigma^2 + 1/12
    assert abs(r.mean()) < 0.05
    assert abs(r.std() - np.sqrt(sigma**2 + 1 / 12)) < 0.05
    assert set(np.unique(r)) <= set(range(-int(6 * sigma), int(6 * sigma) + 1))


def test_seeded_noise_repeats_over_a_sequence_and_seeds_differ() -> None:
    def frames(seed: int) -> list[np.ndarray]:
        sim = SimCamera(DotBoardRenderer(SMALL, POINTS, RADIUS), Pose2D(0.0, 0.0, 0.0), 0.0, 0.8, 3.0, seed)
        return [sim.render(pose) for pose in _moving_poses()]

    a, b, c = frames(3), frames(3), frames(4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not any(np.array_equal(x, z) for x, z in zip(a, c, strict=True))
    assert not any(x is y or np.shares_memory(x, y) for x, y in itertools.pairwise(a))  # fresh frames


def test_without_target_points_the_board_of_a_board_teach_file_is_drawn(tmp_path) -> None:
    """A teach file taught from a board (its pose in the taught image gives its points in F*) is
    enough for the simulated camera: rendered at the goal, it shows the taught image again."""
    import cv2
    from wmr_hil.drivers.camera import CameraScene, GrabberSettings
    from wmr_hil.sim_backends.board_renderer import DotBoardRenderer
    from wmr_hil.sim_backends.sim_camera import SimCamera, SimSettings

    from wmr_hil.errors import ConfigError
    from wmr_hil.geometry.camera import Intrinsics
    from wmr_hil.kinematics.unicycle import Pose2D
    from wmr_hil.nodes.teach import main as teach
    from wmr_hil.teach import load_teach
    from wmr_hil.vision.board import board_facing, board_toml, default_board, find_board_points, load_board

    (tmp_path / "board.toml").write_text(board_toml(default_board("dots")))
    board = load_board(tmp_path / "board.toml")
    k = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
    world = DotBoardRenderer(k, board_facing(board, 1.1, (0.1, 0.25)), board.dot_radius, board.margin)
    cv2.imwrite(str(tmp_path / "goal.png"), world.render(Pose2D(0.0, 0.0, 0.0)))
    (tmp_path / "robot.toml").write_text("[camera]\nfx = 600.0\nfy = 600.0\ncx = 320.0\ncy = 240.0\n")
    args = ["--config", str(tmp_path / "robot.toml"), "--board", str(tmp_path / "board.toml")]
    assert teach([*args, "--source", str(tmp_path / "goal.png"), "--out", str(tmp_path / "t.json")]) == 0
    taught = load_teach(tmp_path / "t.json")
    grabber = GrabberSettings(fps=0.0, teach_file=str(tmp_path / "t.json"))
    camera = SimCamera.from_settings(grabber, SimSettings(), CameraScene(k, np.empty((0, 3)), Pose2D(0, 0, 0)))
    assert camera.renderer.radius == board.dot_radius
    seen = find_board_points(board, camera.render(Pose2D(0.0, 0.0, 0.0)))
    assert seen.ids == taught.ids
    np.testing.assert_allclose(seen.uv, taught.uv, atol=0.02)
    empty = CameraScene(k, np.empty((0, 3)), Pose2D(0, 0, 0))
    with pytest.raises(ConfigError, match="a teach file taught from a board"):
        SimCamera.from_settings(GrabberSettings(fps=0.0), SimSettings(), empty)
