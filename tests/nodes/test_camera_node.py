"""The camera process over Zenoh: tracks with the taught ids, TruePose moves the picture, images on demand."""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
import pytest
from wmr_hil.drivers.camera import GrabberSettings
from wmr_hil.sim_backends.sim_camera import SimCamera, SimSettings

from tests.sim_backends.scenes import POINTS, SMALL
from wmr_hil import topics
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.errors import DeviceError
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import Health, HealthLevel, ImageMsg, PointTracks, TruePose
from wmr_hil.nodes.camera import CameraProcess, CameraScene, build_pipeline, main, taught_image
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, open_session

SCENE = CameraScene(SMALL, POINTS, Pose2D(-0.5, 0.1, 0.1))


def _wait(condition, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_camera_process_publishes_tracks_and_images_only_when_watched(zenoh_router: ZenohSettings) -> None:
    settings = GrabberSettings(fps=0.0)
    tracks: queue.Queue[PointTracks] = queue.Queue()
    probe = open_session(zenoh_router)
    try:
        probe.declare_subscriber(
            topics.tracks("t3", "cam0"), lambda s: tracks.put(PointTracks.decode(s.payload.to_bytes()))
        )
        pose_pub = probe.declare_publisher(topics.true_pose("t3"))
        camera = SimCamera.from_settings(settings, SimSettings(noise=1.0), SCENE)
        with Node("camera", "t3", zenoh_router, handle_signals=False) as node, camera:
            process = CameraProcess(node, camera, build_pipeline(settings, *taught_image(settings, SCENE)), settings)
            assert _wait(lambda: pose_pub.matching_status.matching)
            first = process.step()
            assert first.ids == (0, 1, 2, 3)
            np.testing.assert_allclose(first.uv, project_target(POINTS, SCENE.start, SMALL).uv, atol=0.2)
            got = tracks.get(timeout=5)
            assert got.seq == first.seq and got.ids == first.ids
            assert process.images_sent == 0  # nobody asked for images

            goal = Pose2D(0.0, 0.0, 0.0)
            pose_pub.put(TruePose(time.time_ns(), 1, goal.x, goal.y, goal.theta).encode())
            assert _wait(lambda: camera.pose == goal)
            at_goal = process.step()
            np.testing.assert_allclose(at_goal.uv, project_target(POINTS, goal, SMALL).uv, atol=0.1)
            assert at_goal.seq > first.seq and at_goal.stamp_ns >= first.stamp_ns

            images: queue.Queue[ImageMsg] = queue.Queue()
            sub = probe.declare_subscriber(
                topics.image("t3", "cam0"), lambda s: images.put(ImageMsg.decode(s.payload.to_bytes()))
            )
            assert _wait(lambda: process._image_wanted.is_set())
            shown: dict[int, PointTracks] = {}
            deadline = time.monotonic() + 5
            while images.empty() and time.monotonic() < deadline:  # a stream: the first put may race routing
                msg = process.step()
                shown[msg.seq] = msg
                time.sleep(0.01)
            image = images.get(timeout=1)
            assert image.seq in shown and (image.width, image.height) == (SMALL.width, SMALL.height)
            sub.undeclare()
            assert _wait(lambda: not process._image_wanted.is_set())
            sent = process.images_sent
            process.step()
            assert process.images_sent == sent
            process.close()
    finally:
        probe.close()


def test_the_preview_carries_at_most_preview_rate_frames_by_capture_stamp(zenoh_router: ZenohSettings) -> None:
    """A live view's frames (``topics.preview``) are thinned to [grabber] preview_rate by capture stamp,
    each exactly one published frame; the recorder's key (``topics.image``) stays unwatched and empty."""
    settings = GrabberSettings(fps=0.0, preview_rate=10.0)
    camera = SimCamera.from_settings(settings, SimSettings(), SCENE)
    probe = open_session(zenoh_router)
    try:
        with Node("camera", "t5", zenoh_router, handle_signals=False) as node, camera:
            process = CameraProcess(node, camera, build_pipeline(settings, *taught_image(settings, SCENE)), settings)
            previews: queue.Queue[ImageMsg] = queue.Queue()
            probe.declare_subscriber(
                topics.preview("t5", "cam0"), lambda s: previews.put(ImageMsg.decode(s.payload.to_bytes()))
            )
            assert _wait(lambda: process._preview_wanted.is_set())
            shown: dict[int, PointTracks] = {}
            for _ in range(60):  # the sim camera's stamps are its own 30 Hz clock (fps 0: as fast as asked)
                msg = process.step()
                shown[msg.seq] = msg
            stamps = [msg.stamp_ns for msg in shown.values()]
            span_s = (max(stamps) - min(stamps)) * 1e-9
            assert _wait(lambda: previews.qsize() >= process.previews_sent)
            got = [previews.get_nowait() for _ in range(previews.qsize())]
            assert got and all(g.seq in shown and g.stamp_ns == shown[g.seq].stamp_ns for g in got)
            assert len(got) == process.previews_sent <= 10.0 * span_s + 1
            gaps = np.diff([g.stamp_ns for g in got]) * 1e-9
            assert (gaps >= 0.05 - 1e-9).all()  # half a period of slack, never closer
            assert process.images_sent == 0  # nobody records: every frame stays local
            process.close()
    finally:
        probe.close()


def test_camera_waits_for_a_tracks_subscriber(zenoh_router: ZenohSettings) -> None:
    settings = GrabberSettings(fps=0.0)
    camera = SimCamera.from_settings(settings, SimSettings(), SCENE)
    probe = open_session(zenoh_router)
    try:
        with Node("camera", "t4", zenoh_router, handle_signals=False) as node, camera:
            process = CameraProcess(node, camera, build_pipeline(settings, *taught_image(settings, SCENE)), settings)
            t0 = time.monotonic()
            assert not process.wait_for_subscriber(0.2)
            assert time.monotonic() - t0 >= 0.2
            probe.declare_subscriber(topics.tracks("t4", "cam0"), lambda s: None)
            assert process.wait_for_subscriber(5.0)
            process.close()
    finally:
        probe.close()


def _exit_status(argv: list[str]) -> int:
    """``main``'s exit status: returned (0), or raised as SystemExit by ``exits_with``."""
    try:
        return main(argv)
    except SystemExit as done:
        return int(done.code or 0)


CAMERA_CONFIG = (
    '[robot]\nname = "t4"\n[zenoh]\nconnect = ["{endpoint}"]\n'
    "[camera]\nfx = 250.0\nfy = 250.0\ncx = 130.0\ncy = 130.0\nwidth = 260\nheight = 260\n"
    "[target]\npoints = [[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]]\n"
    '[grabber]\nbackend = "sim"\nfps = 200.0\n'
)


def test_main_runs_a_few_frames_and_reports_bad_config(tmp_path, zenoh_router: ZenohSettings, caplog) -> None:
    config = tmp_path / "camera.toml"
    text = CAMERA_CONFIG.format(endpoint=zenoh_router.connect[0])
    config.write_text(text + "[grabber.sim]\nnoise = 1.0\n")
    assert main(["--config", str(config), "--frames", "20"]) == 0
    assert main(["--config", str(config), "--frames", "3", "--noise", "2", "--seed", "5"]) == 0
    assert _exit_status(["--config", str(config), "--fps", "-1"]) == 2
    assert "[grabber] fps must be >= 0" in caplog.text
    # an option of another backend's table
    assert _exit_status(["--config", str(config), "--replay-rate", "2"]) == 2
    assert "--replay-rate is a setting of [grabber.opencv] or [grabber.replay], not of the sim backend" in caplog.text
    # a key of the old single [grabber] table says where it went
    config.write_text(text + "noise = 2\n")
    assert _exit_status(["--config", str(config), "--frames", "1"]) == 2
    assert "[grabber] noise moved to [grabber.sim]" in caplog.text
    # a typo in the backend's own table, found before the rest of the config ([target] missing here)
    config.write_text('[grabber]\nbackend = "sim"\n[grabber.sim]\nnosie = 2.0\n')
    assert _exit_status(["--config", str(config)]) == 2
    assert "[grabber.sim] has unknown keys ['nosie']; known: ['blur', 'board_margin', 'dot_radius'" in caplog.text
    # a failure at run time: exit 1
    config.write_text(text.replace('backend = "sim"', 'backend = "opencv"') + '[grabber.opencv]\nsource = "none.avi"\n')
    assert _exit_status(["--config", str(config), "--frames", "1"]) == 1
    assert "camera source 'none.avi': no such file" in caplog.text


def test_main_runs_every_marker_target_kind(tmp_path, zenoh_router: ZenohSettings) -> None:
    from wmr_hil.sim_backends.board_renderer import marker_wall_points

    points, _ = marker_wall_points([[0, 1]], side=0.2, gap=0.1)
    endpoint = zenoh_router.connect[0]
    config = tmp_path / "markers.toml"
    config.write_text(
        f'[robot]\nname = "t5"\n[zenoh]\nconnect = ["{endpoint}"]\n'
        "[camera]\nfx = 600.0\nfy = 600.0\ncx = 320.0\ncy = 240.0\nwidth = 640\nheight = 480\n"
        f"[target]\npoints = {points.tolist()}\n"
        '[grabber]\nbackend = "sim"\nfps = 0.0\n'
    )
    for kind in ("aruco", "apriltag"):
        args = ["--config", str(config), "--target", kind, "--marker-ids", "0,1", "--detect-every", "3"]
        assert main([*args, "--frames", "6"]) == 0
    assert _exit_status(["--config", str(config), "--target", "aruco", "--frames", "1"]) == 2  # no marker ids


def test_a_servo_in_the_process_gets_the_tracks_before_anybody_hears_of_them(zenoh_router: ZenohSettings) -> None:
    """``wmr-hil robot``: the wheels first. The tracks go out on Zenoh only after the in-process
    consumer (the servo, and through it the driver's CAN frame) has answered them; the latency log's
    third column is then when they were handed over."""
    import io

    from wmr_hil.nodes.camera import run

    settings = GrabberSettings(fps=0.0)
    camera = SimCamera.from_settings(settings, SimSettings(), SCENE)
    heard: list[int] = []  # seqs the probe received, in order
    answered: list[tuple[int, int]] = []  # (seq, how many the probe had heard when the servo got it)
    probe = open_session(zenoh_router)
    log = io.StringIO()
    try:
        probe.declare_subscriber(
            topics.tracks("t6", "cam0"), lambda s: heard.append(PointTracks.decode(s.payload.to_bytes()).seq)
        )
        with Node("camera", "t6", zenoh_router, handle_signals=False) as node, camera:
            process = CameraProcess(
                node, camera, build_pipeline(settings, *taught_image(settings, SCENE)), settings, log
            )
            assert process.wait_for_subscriber(5.0)

            def servo(msg: PointTracks) -> None:
                time.sleep(0.02)  # an answer slower than a loopback hop: a put made before it arrives first
                answered.append((msg.seq, len(heard)))

            run(node, camera, process, 5, on_tracks=servo, systemd=False)
            assert _wait(lambda: len(heard) == 5)
            process.close()
    finally:
        probe.close()
    assert [seq for seq, _ in answered] == heard
    assert [n for _, n in answered] == list(range(5))  # frame k answered before its tracks went out
    rows = [tuple(int(v) for v in line.split(",")) for line in log.getvalue().splitlines()]
    assert len(rows) == 5 and all(stamp <= grabbed <= handed for stamp, grabbed, handed in rows)


@pytest.mark.parametrize("ids", [(), (4,), (0, 1, 2, 3), (3, 1, 2, 0), (7, 2, 9, 2)])
def test_tracks_message_sorts_by_id_and_owns_its_pixels(ids: tuple[int, ...]) -> None:
    """Ids ascending with their pixels (a stable sort, as np.argsort(kind="stable")), in an array of
    the message's own: the detector may reuse its array for the next frame."""
    from wmr_hil.nodes.camera import tracks_message
    from wmr_hil.vision.points import ImagePoints

    uv = np.arange(2 * len(ids), dtype=float).reshape(-1, 2) + 0.25
    points = ImagePoints(ids, uv)
    msg = tracks_message(points, 11, 12, 3)
    order = np.argsort(np.asarray(ids, dtype=np.int64), kind="stable")
    assert msg.ids == tuple(ids[k] for k in order)
    assert np.array_equal(msg.uv, uv[order]) and msg.uv.shape == (len(ids), 2)
    assert (msg.stamp_ns, msg.seq, msg.camera_id) == (11, 12, 3)
    assert not np.shares_memory(msg.uv, points.uv)


def test_the_demos_child_config_carries_the_sim_cameras_table(tmp_path) -> None:
    """A scenario's [grabber.sim] reaches the camera process through the config the demo writes for
    its children (nodes/demo.py process_config, written by dump_toml), as [grabber.sim]."""
    import tomllib

    from wmr_hil.drivers.camera import backend_settings, grabber_settings

    from wmr_hil.closed_loop.scenario import scenario_from_dict
    from wmr_hil.config import dump_toml
    from wmr_hil.nodes.demo import demo_scenario_dict, process_config

    data = demo_scenario_dict()
    data["grabber"] = {"fps": 50.0, "sim": {"noise": 2.0, "blur": 0.5}}
    doc = process_config(data, scenario_from_dict(data), tmp_path, "demo-test", "tcp/127.0.0.1:1")
    text = dump_toml(doc)
    assert "[grabber.sim]\nnoise = 2.0\nblur = 0.5\n" in text
    child = tomllib.loads(text)
    grabber = grabber_settings(child)
    assert (grabber.backend, grabber.fps) == ("sim", 50.0)
    assert backend_settings(grabber, child) == SimSettings(noise=2.0, blur=0.5)


class _UnpluggableCamera(SimCamera):
    """The simulated camera, whose reads fail (DeviceError, as an unplugged device's) while ``unplugged`` is set."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.unplugged = threading.Event()

    def _grab(self):
        if self.unplugged.is_set():
            raise DeviceError("camera 'sim': no frame: the source is lost (reconnecting)")
        return super()._grab()


def test_a_failing_camera_is_logged_once_counted_publishes_nothing_meanwhile_and_resumes(
    zenoh_router: ZenohSettings, caplog
) -> None:
    """Issue 17: the camera unplugged, as the process sees it (the real device: tests/drivers/test_v4l2_vivid.py)."""
    from wmr_hil.nodes.camera import run

    caplog.set_level(logging.INFO, logger="wmr_hil.camera")
    settings = GrabberSettings(fps=100.0, detect_every=5)
    camera = _UnpluggableCamera.from_settings(settings, SimSettings(), SCENE)
    tracks: list[PointTracks] = []
    health: list[Health] = []
    probe = open_session(zenoh_router)
    try:
        probe.declare_subscriber(
            topics.tracks("t7", "cam0"), lambda s: tracks.append(PointTracks.decode(s.payload.to_bytes()))
        )
        probe.declare_subscriber(
            topics.health("t7", "camera"), lambda s: health.append(Health.decode(s.payload.to_bytes()))
        )
        with Node("camera", "t7", zenoh_router, handle_signals=False) as node, camera:
            process = CameraProcess(node, camera, build_pipeline(settings, *taught_image(settings, SCENE)), settings)
            resets = []
            reset = process.pipeline.tracker.reset
            process.pipeline.tracker.reset = lambda: (resets.append(len(tracks)), reset())[1]
            loop = threading.Thread(target=run, args=(node, camera, process, 0), kwargs={"systemd": False})
            loop.start()
            try:
                assert _wait(lambda: len(tracks) >= 3)
                camera.unplugged.set()
                assert _wait(lambda: any(h.level == HealthLevel.ERROR and h.silent == 1 for h in health), 10.0)
                before = len(tracks)
                time.sleep(0.3)
                assert len(tracks) == before  # nothing published while the camera fails
                camera.unplugged.clear()
                assert _wait(lambda: len(tracks) > before + 2)
                assert _wait(lambda: health[-1].level != HealthLevel.ERROR, 10.0)
            finally:
                node.stopping.set()
                loop.join(timeout=10.0)
            process.close()
    finally:
        probe.close()
    seqs = [m.seq for m in tracks]
    assert seqs == sorted(set(seqs))  # each frame once, in order
    assert len(resets) == 1 and health[-1].silent == 1  # one episode: the tracker forgot its points once
    assert caplog.text.count("camera failing") == 1 and caplog.text.count("camera back after") == 1
