"""``wmr-hil teach``: from a scenario (exact projection at F*) and from a camera (averaged, refused when bad)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from wmr_hil.drivers.camera import GrabberSettings
from wmr_hil.sim_backends.sim_camera import SimCamera, SimSettings

from tests.sim_backends.scenes import POINTS, SMALL
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import ConfigError
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.lifecycle import Lifecycle
from wmr_hil.nodes.camera import CameraScene
from wmr_hil.nodes.teach import main, teach_from_camera, teach_from_scenario
from wmr_hil.teach import load_teach

SCENARIO = """
[camera]
fx = 250.0
fy = 250.0
cx = 130.0
cy = 130.0
width = 260
height = 260
[target]
points = [[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]]
[start]
x = -0.5
y = 0.1
theta = 0.1
[grabber]
backend = "sim"
[grabber.sim]
noise = 2.0
blur = 0.7
dot_radius = 0.025
"""

GOAL = Pose2D(0.0, 0.0, 0.0)
SCENE = CameraScene(SMALL, POINTS, Pose2D(-0.5, 0.1, 0.1))


@pytest.fixture
def scenario(tmp_path: Path) -> Path:
    path = tmp_path / "scenario.toml"
    path.write_text(SCENARIO)
    return path


def test_from_scenario_is_the_exact_projection_at_the_goal(scenario: Path, tmp_path: Path) -> None:
    out = tmp_path / "teach.json"
    assert main(["--from-scenario", str(scenario), "--out", str(out)]) == 0
    teach = load_teach(out)
    true = project_target(POINTS, GOAL, SMALL)
    assert teach.ids == (0, 1, 2, 3)
    np.testing.assert_allclose(teach.uv, true.uv, atol=1e-12)
    assert teach.intrinsics == SMALL
    assert teach.target["kind"] == "dots" and teach.target["radius"] == 0.025  # [grabber.sim] dot_radius
    assert teach_from_scenario(str(scenario)).ids == teach.ids
    assert teach_from_scenario(str(scenario), dot_radius=0.04).target["radius"] == 0.04  # --dot-radius


def test_from_a_sim_camera_averages_to_the_projection(scenario: Path, tmp_path: Path) -> None:
    out = tmp_path / "teach.json"
    # --no-baseline: no robot to drive here (the baseline's test: test_teach_baseline.py)
    assert main(["--config", str(scenario), "--out", str(out), "--frames", "12", "--no-baseline"]) == 0
    teach = load_teach(out)
    exact = project_target(POINTS, GOAL, SMALL).uv
    err = np.linalg.norm(teach.uv - exact, axis=1)
    print(
        f"\nteach from sim camera (noise 2, blur 0.7, 12 frames): worst {err.max():.4f} px, std {teach.pixel_std:.4f}"
    )
    assert teach.ids == (0, 1, 2, 3)
    assert err.max() < 0.05  # fronto-parallel at the goal: no projective bias
    assert teach.frames == 12 and 0 < teach.pixel_std < 0.5
    assert teach.target["source"] == "sim" and teach.target["radius"] == 0.025


def _sim(**look: float) -> SimCamera:
    """The simulated camera at [start] with [grabber.sim] ``look``; teach renders from its pose."""
    return SimCamera.from_settings(GrabberSettings(fps=0.0), SimSettings(**look), SCENE)


def test_teach_at_another_pose() -> None:
    pose = Pose2D(-0.3, 0.05, 0.05)
    camera = _sim()
    teach = teach_from_camera(GrabberSettings(fps=0.0), camera, SCENE, pose, frames=3, max_std=0.5)
    exact = project_target(POINTS, pose, SMALL).uv
    assert np.abs(teach.uv - exact).max() < 0.1
    assert teach.target["pose"] == [pose.x, pose.y, pose.theta] and "radius" not in teach.target
    assert camera.pose == pose and camera.state is Lifecycle.CLOSED


def test_refuses_a_noisy_view() -> None:
    with pytest.raises(ConfigError, match="std"):
        teach_from_camera(GrabberSettings(fps=0.0), _sim(noise=6.0), SCENE, GOAL, frames=8, max_std=0.001)


def test_refuses_a_partial_view() -> None:
    # A fifth dot whose centre is in the image but whose disc is cut by the border: never detected.
    points = np.vstack([POINTS, [[2.0, 1.035, 0.0]]])  # u = 130 + 250 * 1.035 / 2 = 259.4
    scene = CameraScene(SMALL, points, SCENE.start)
    with pytest.raises(ConfigError, match="partial"):
        camera = SimCamera.from_settings(GrabberSettings(fps=0.0), SimSettings(), scene)
        teach_from_camera(GrabberSettings(fps=0.0), camera, scene, GOAL, frames=3, max_std=0.5)


def test_cli_errors_are_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--from-scenario", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "t.json")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert not (tmp_path / "t.json").exists()


MARKER_SCENARIO = """
[camera]
fx = 600.0
fy = 600.0
cx = 320.0
cy = 240.0
width = 640
height = 480
[target]
points = {points}
[start]
x = -0.5
y = 0.1
theta = 0.1
[grabber]
backend = "sim"
target = "{kind}"
marker_ids = {ids}
[grabber.sim]
noise = 1.0
"""


@pytest.mark.parametrize("kind", ["aruco", "apriltag"])
def test_marker_targets_are_taught_from_a_scenario_and_a_camera(kind: str, tmp_path: Path) -> None:
    from wmr_hil.sim_backends.board_renderer import marker_wall_points

    from wmr_hil.geometry.camera import Intrinsics

    points, ids = marker_wall_points([[3, 7]], side=0.2, gap=0.1)
    scenario = tmp_path / "markers.toml"
    scenario.write_text(MARKER_SCENARIO.format(points=points.tolist(), kind=kind, ids=list(ids)))
    exact = project_target(points, GOAL, Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)).uv
    corner_ids = (12, 13, 14, 15, 28, 29, 30, 31)  # 4 * marker id + corner
    for args in (["--from-scenario", str(scenario)], ["--config", str(scenario), "--frames", "3", "--no-baseline"]):
        out = tmp_path / "teach.json"
        assert main([*args, "--out", str(out)]) == 0
        teach = load_teach(out)
        assert teach.ids == corner_ids
        assert np.abs(teach.uv - exact).max() < 0.1
        assert teach.target["kind"] == kind and teach.target["marker_ids"] == [3, 7]
        assert teach.target["dictionary"] == ("DICT_4X4_50" if kind == "aruco" else "DICT_APRILTAG_36h11")


# --- teaching from a board and the goal image alone ------------------------------------------------

ROBOT = """
[camera]
fx = 600.0
fy = 600.0
cx = 320.0
cy = 240.0
width = 640
height = 480
"""


def _goal_images(tmp_path: Path, kind: str, distance: float = 1.2, centre=(0.05, 0.2), n: int = 1, noise=0.0):
    """A board file and ``n`` goal images of it (PNG, the renderer's view from F*), with the true points in F*."""
    import cv2
    from wmr_hil.sim_backends.board_renderer import DotBoardRenderer, MarkerBoardRenderer
    from wmr_hil.sim_backends.planar_textures import add_noise

    from wmr_hil.geometry.camera import Intrinsics
    from wmr_hil.vision.board import board_facing, board_toml, default_board, load_board

    (tmp_path / "board.toml").write_text(board_toml(default_board(kind)))
    board = load_board(tmp_path / "board.toml")
    star = board_facing(board, distance, centre)
    k = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
    if kind == "dots":
        renderer = DotBoardRenderer(k, star, board.dot_radius, board.margin)
    else:
        renderer = MarkerBoardRenderer(k, star, board.marker_dictionary, board.marker_ids, board.margin)
    rng = np.random.default_rng(1)
    clean = renderer.render(GOAL)
    for j in range(n):
        cv2.imwrite(str(tmp_path / f"goal_{j:03d}.png"), add_noise(clean, noise, rng) if noise else clean)
    (tmp_path / "robot.toml").write_text(ROBOT)
    return board, star, k


@pytest.mark.parametrize("kind", ["dots", "aruco", "apriltag"])
def test_a_single_goal_image_and_the_board_are_enough(kind: str, tmp_path: Path) -> None:
    board, star, k = _goal_images(tmp_path, kind)
    out = tmp_path / "teach.json"
    args = ["--config", str(tmp_path / "robot.toml"), "--board", str(tmp_path / "board.toml")]
    assert main([*args, "--source", str(tmp_path / "goal_000.png"), "--out", str(out)]) == 0
    teach = load_teach(out)
    assert teach.ids == board.point_ids and teach.frames == 1
    np.testing.assert_allclose(teach.uv, project_target(star, GOAL, k).uv, atol=0.1)
    # the board's pose from the taught image: its points in F* as the scene had them
    np.testing.assert_allclose(np.array(teach.target["points"]), star, atol=0.003)
    assert teach.target["kind"] == kind and teach.target["layout"] == [list(p) for p in board.points]


def test_an_image_sequence_is_averaged_and_a_folder_read(tmp_path: Path) -> None:
    _, star, k = _goal_images(tmp_path, "dots", n=4, noise=2.0)
    args = ["--config", str(tmp_path / "robot.toml"), "--board", str(tmp_path / "board.toml")]
    for source in (str(tmp_path / "goal_%03d.png"), str(tmp_path)):
        out = tmp_path / "teach.json"
        assert main([*args, "--source", source, "--out", str(out)]) == 0
        teach = load_teach(out)
        assert teach.frames == 4 and 0 < teach.pixel_std < 0.5
        np.testing.assert_allclose(teach.uv, project_target(star, GOAL, k).uv, atol=0.1)


def test_the_goal_image_is_checked(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    args = ["--config", str(tmp_path / "robot.toml"), "--board", str(tmp_path / "board.toml")]
    source = ["--source", str(tmp_path / "goal_000.png"), "--out", str(tmp_path / "t.json")]
    _goal_images(tmp_path, "dots", distance=1.2)
    with caplog.at_level("WARNING"):
        assert main([*args, *source, "--precision", "0.05"]) == 0
    assert not [r for r in caplog.records if "goal image" in r.getMessage()]
    # far away: the pose bound misses 1 cm; and at the image's edge, at camera height
    _goal_images(tmp_path, "dots", distance=2.5, centre=(1.19, 0.07))
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert main([*args, *source]) == 0
    text = " ".join(r.getMessage() for r in caplog.records)
    assert "allows" in text and "--precision asks 10.0 mm" in text
    assert "border" in text and "camera height" in text
    # a config whose [target] says the board stands 2.2 m ahead: this image was taken 1 m closer
    _, star, _ = _goal_images(tmp_path, "dots", distance=1.2)
    far = star + np.array([1.0, 0.0, 0.0])
    (tmp_path / "robot.toml").write_text(ROBOT + f"[target]\npoints = {far.tolist()}\n")
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert main([*args, *source]) == 0
    assert "puts the board 1.000 m from where the config's [target]" in " ".join(r.getMessage() for r in caplog.records)


def test_no_board_in_the_goal_image_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import cv2

    _goal_images(tmp_path, "aruco")
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640), 200, np.uint8))
    args = ["--config", str(tmp_path / "robot.toml"), "--board", str(tmp_path / "board.toml")]
    assert main([*args, "--source", str(tmp_path / "blank.png"), "--out", str(tmp_path / "t.json")]) == 2
    assert "is not found in the goal image" in capsys.readouterr().err


def test_a_single_image_teaches_with_target_points_too(tmp_path: Path) -> None:
    """Without a board ([target] points identify the dots), one image is one frame: no wait for 33."""
    _, star, k = _goal_images(tmp_path, "dots")
    (tmp_path / "robot.toml").write_text(ROBOT + f"[target]\npoints = {star.tolist()}\n")
    out = tmp_path / "teach.json"
    args = ["--config", str(tmp_path / "robot.toml"), "--source", str(tmp_path / "goal_000.png"), "--out", str(out)]
    assert main(args) == 0
    teach = load_teach(out)
    assert teach.frames == 1
    np.testing.assert_allclose(teach.uv, project_target(star, GOAL, k).uv, atol=0.1)


def test_a_board_is_taught_from_the_simulated_camera(tmp_path: Path) -> None:
    """A scenario placing the board file ([target] board, distance, centre), the simulated camera
    rendering it (noise 1 grey level): teach --board finds the board's pose within 2 mm."""
    from wmr_hil.vision.board import board_facing, board_toml, default_board, load_board

    (tmp_path / "board.toml").write_text(board_toml(default_board("dots")))
    board = load_board(tmp_path / "board.toml")
    scenario = tmp_path / "world.toml"
    scenario.write_text(
        ROBOT + '[target]\nboard = "board.toml"\ndistance = 1.2\ncentre = [0.05, 0.25]\n'
        '[grabber]\nbackend = "sim"\n[grabber.sim]\nnoise = 1.0\n'
    )
    out = tmp_path / "teach.json"
    args = ["--config", str(scenario), "--board", str(tmp_path / "board.toml"), "--frames", "5"]
    assert main([*args, "--out", str(out)]) == 0
    teach = load_teach(out)
    assert teach.frames == 5 and teach.target["source"] == "sim"
    np.testing.assert_allclose(np.array(teach.target["points"]), board_facing(board, 1.2, (0.05, 0.25)), atol=0.002)
