"""One contract for every camera backend (sim, opencv on a video file, replay on a recording), and
the [grabber] tables: the shared one, one per backend, and the old flat keys refused with where they went."""

from __future__ import annotations

import dataclasses
import itertools
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from wmr_hil.drivers.camera import (
    BACKENDS,
    MOVED_KEYS,
    SHARED_KEYS,
    Camera,
    CameraScene,
    GrabberSettings,
    backend_settings,
    camera_backend,
    camera_from_config,
    grabber_settings,
)
from wmr_hil.sim_backends.board_renderer import DotBoardRenderer

from tests.sim_backends.recorded_run import record_run, run_config
from tests.sim_backends.scenes import POINTS, RADIUS, SMALL
from wmr_hil.errors import ConfigError, EndOfStreamError, LifecycleError
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.lifecycle import Lifecycle

SCENE = CameraScene(SMALL, POINTS, Pose2D(-0.5, 0.1, 0.1))
VIDEO_POSES = [Pose2D(-0.6 + 0.02 * k, 0.1, 0.1 - 0.01 * k) for k in range(8)]
RECORDED_FRAMES = 8


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A video file of the dot board (cv2.VideoWriter, MJPG AVI) and a recorded run (MCAP)."""
    tmp = tmp_path_factory.mktemp("camera_contract")
    video = tmp / "dots.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (SMALL.width, SMALL.height))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG AVI")
    renderer = DotBoardRenderer(SMALL, POINTS, RADIUS)
    for pose in VIDEO_POSES:
        writer.write(cv2.cvtColor(renderer.render(pose), cv2.COLOR_GRAY2BGR))
    writer.release()
    recording = record_run(tmp, run_config(tmp, "dots"), frames=RECORDED_FRAMES)
    return {"video": video, "recording": recording}


def _config(kind: str, sources: dict[str, Path]) -> dict[str, Any]:
    """A config document selecting backend ``kind``, its own keys in its table."""
    own = {
        "sim": {"noise": 1.0, "seed": 2},
        "opencv": {"source": str(sources["video"]), "replay_rate": 0.0},
        "replay": {"source": str(sources["recording"]), "replay_rate": 0.0},
    }[kind]
    return {"grabber": {"backend": kind, "fps": 0.0, kind: own}}


def _make(kind: str, sources: dict[str, Path]) -> Camera:
    data = _config(kind, sources)
    return camera_from_config(grabber_settings(data), data, SCENE)


#: frames a backend's source holds (None: it never ends)
LENGTH = {"sim": None, "opencv": len(VIDEO_POSES), "replay": RECORDED_FRAMES}


@pytest.mark.parametrize("kind", sorted(BACKENDS))
class TestCameraContract:
    """What the camera process relies on, for every backend."""

    def test_grab_is_refused_unless_active(self, kind: str, sources: dict[str, Path]) -> None:
        camera = _make(kind, sources)
        assert camera.state is Lifecycle.UNCONFIGURED
        with pytest.raises(LifecycleError, match="grab needs the camera active, it is unconfigured"):
            camera.grab()
        with pytest.raises(LifecycleError, match="activate needs the camera inactive"):
            camera.activate()
        camera.configure()
        with pytest.raises(LifecycleError, match="it is inactive"):
            camera.grab()
        camera.activate()
        frame = camera.grab()
        camera.deactivate()
        with pytest.raises(LifecycleError):
            camera.grab()
        camera.close()
        with pytest.raises(LifecycleError, match="it is closed"):
            camera.grab()
        assert frame.image.shape == (SMALL.height, SMALL.width)

    def test_frames_are_mono8_with_seq_increasing_by_one(self, kind: str, sources: dict[str, Path]) -> None:
        with _make(kind, sources) as camera:
            frames = [camera.grab() for _ in range(5)]
        assert all(f.image.dtype == np.uint8 and f.image.shape == (SMALL.height, SMALL.width) for f in frames)
        # fps 0 / replay rate 0: nothing is skipped, so seq goes up by one a frame and nothing is dropped
        assert all(b.seq == a.seq + 1 for a, b in itertools.pairwise(frames))
        assert all(a.stamp_ns <= b.stamp_ns for a, b in itertools.pairwise(frames))
        assert (camera.frames, camera.dropped) == (5, 0)

    def test_close_is_idempotent_in_every_state(self, kind: str, sources: dict[str, Path]) -> None:
        never_configured = _make(kind, sources)
        never_configured.close()
        never_configured.close()
        assert never_configured.state is Lifecycle.CLOSED
        active = _make(kind, sources)
        with active:
            active.grab()
            active.close()  # inside the block: the block's own close then finds it closed
            assert active.state is Lifecycle.CLOSED
        active.close()
        assert active.state is Lifecycle.CLOSED
        with pytest.raises(LifecycleError):
            active.configure()  # closed for good

    def test_context_manager_closes_on_error(self, kind: str, sources: dict[str, Path]) -> None:
        camera = _make(kind, sources)
        with pytest.raises(RuntimeError, match="boom"), camera:
            assert camera.active
            raise RuntimeError("boom")
        assert camera.state is Lifecycle.CLOSED

    def test_a_file_ends_with_end_of_stream(self, kind: str, sources: dict[str, Path]) -> None:
        length = LENGTH[kind]
        with _make(kind, sources) as camera:
            if length is None:  # a rendered picture never ends
                assert all(camera.grab().seq == k for k in range(20))
                return
            seqs = [camera.grab().seq for _ in range(length)]
            with pytest.raises(EndOfStreamError):
                camera.grab()
            with pytest.raises(EndOfStreamError):  # over for good
                camera.grab()
        assert len(seqs) == length and camera.frames == length

    def test_pose_input_only_where_rendered(self, kind: str, sources: dict[str, Path]) -> None:
        camera = _make(kind, sources)
        if camera.follows_pose:
            camera.set_pose(Pose2D(0.0, 0.0, 0.0))
        else:
            with pytest.raises(LifecycleError):
                camera.set_pose(Pose2D(0.0, 0.0, 0.0))
        camera.close()

    def test_describe_names_the_backend(self, kind: str, sources: dict[str, Path]) -> None:
        assert _make(kind, sources).describe().startswith(kind)


def test_a_backend_missing_a_hook_cannot_be_instantiated() -> None:
    class NoGrab(Camera):  # _grab left out
        settings_type = GrabberSettings

        @classmethod
        def from_settings(cls, grabber: GrabberSettings, settings: Any, scene: CameraScene) -> Camera:
            return cls()

        def _on_configure(self) -> None:
            pass

        def _on_close(self) -> None:
            pass

    with pytest.raises(TypeError, match="_grab"):
        NoGrab()


# --- the tables ----------------------------------------------------------------------------------------


def test_the_moved_keys_are_the_backends_own_keys() -> None:
    """MOVED_KEYS (the old flat table's history) agrees with the backends' settings fields, and no
    backend key is also a shared one."""
    own = {name: {f.name for f in dataclasses.fields(camera_backend(name).settings_type)} for name in BACKENDS}
    assert {key: tuple(n for n in BACKENDS if key in own[n]) for key in set().union(*own.values())} == {
        key: tuple(n for n in BACKENDS if n in names) for key, names in MOVED_KEYS.items()
    }
    assert not SHARED_KEYS & set(MOVED_KEYS)


@pytest.mark.parametrize(
    ("key", "where"),
    [
        ("noise", "[grabber] noise moved to [grabber.sim]"),
        ("width", "[grabber] width moved to [grabber.opencv]"),
        ("source", "[grabber] source moved to [grabber.opencv] or [grabber.replay]"),
    ],
)
def test_an_old_flat_key_says_where_it_moved(key: str, where: str) -> None:
    with pytest.raises(ConfigError, match=f"^{re.escape(where)}$"):
        grabber_settings({"grabber": {"backend": "sim", key: 2}})


def test_unknown_keys_name_their_table_and_its_keys() -> None:
    with pytest.raises(ConfigError, match=r"\[grabber\] has unknown keys \['nosie'\]; known: .*'fps'.*grabber\.sim"):
        grabber_settings({"grabber": {"nosie": 2.0}})
    data = {"grabber": {"backend": "sim", "sim": {"nosie": 2.0}}}
    known = sorted(f.name for f in dataclasses.fields(camera_backend("sim").settings_type))
    with pytest.raises(ConfigError) as err:
        backend_settings(grabber_settings(data), data)
    assert str(err.value) == f"[grabber.sim] has unknown keys ['nosie']; known: {known}"
    with pytest.raises(ConfigError, match=r"\[grabber.sim\] must be a table"):
        grabber_settings({"grabber": {"sim": 3}})
    with pytest.raises(ConfigError, match=r"\[grabber.sim\] blur and noise must be >= 0"):
        bad = {"grabber": {"sim": {"noise": -1.0}}}
        backend_settings(grabber_settings(bad), bad)


def test_only_the_selected_backends_table_is_read() -> None:
    data = {"grabber": {"backend": "sim", "sim": {"noise": 2.0}, "opencv": {"source": "/dev/video3", "width": 7}}}
    grabber = grabber_settings(data)
    assert backend_settings(grabber, data) == camera_backend("sim").settings_type(noise=2.0)


def test_command_line_options_land_in_their_table() -> None:
    """--noise in [grabber.sim], --source/--replay-rate in [grabber.opencv] or [grabber.replay], the
    shared ones in [grabber]; an option of another backend is refused, naming its table."""
    data = {"grabber": {"backend": "opencv", "fps": 15.0, "opencv": {"source": "2", "width": 320}}}
    overrides = {"fps": 60.0, "source": "clip.avi", "replay_rate": 2.0, "noise": None, "camera": "cam1"}
    grabber = grabber_settings(data, overrides)
    assert (grabber.backend, grabber.fps, grabber.camera) == ("opencv", 60.0, "cam1")
    opencv = backend_settings(grabber, data, overrides)
    assert (opencv.source, opencv.width, opencv.replay_rate) == ("clip.avi", 320, 2.0)

    with pytest.raises(ConfigError, match=r"^--noise is a setting of \[grabber.sim\], not of the opencv backend$"):
        backend_settings(grabber, data, {**overrides, "noise": 2.0})

    sim = grabber_settings({}, {"backend": None, "noise": 3.0, "seed": 4})
    assert sim.backend == "sim"
    look = backend_settings(sim, {}, {"noise": 3.0, "seed": 4})
    assert (look.noise, look.seed) == (3.0, 4)

    # a recording given as --source selects the replay backend over the file's, unless --backend says otherwise
    replay = grabber_settings(data, {"source": "replay:run.mcap"})
    assert replay.backend == "replay"
    assert backend_settings(replay, data, {"source": "replay:run.mcap"}).path == Path("run.mcap")
    assert grabber_settings(data, {"source": "replay:run.mcap", "backend": "opencv"}).backend == "opencv"
    with pytest.raises(ConfigError, match="is a recording"):
        backend_settings(GrabberSettings(backend="opencv"), {}, {"source": "replay:run.mcap"})


def test_a_source_is_never_ignored() -> None:
    """--source without --backend selects the backend that reads it; with a backend that does not
    read sources (sim) it is refused, naming the tables it belongs to."""
    from wmr_hil.drivers.camera import backend_settings, grabber_settings

    sim = {"grabber": {"backend": "sim"}}
    assert grabber_settings(sim, {"source": "goal.png"}).backend == "opencv"
    assert grabber_settings(sim, {"source": "replay:run.mcap"}).backend == "replay"
    assert grabber_settings({}, {"source": "0"}).backend == "opencv"
    given = {"backend": "sim", "source": "goal.png"}
    with pytest.raises(ConfigError, match=r"--source is a setting of \[grabber.opencv\] or \[grabber.replay\]"):
        backend_settings(grabber_settings(sim, given), sim, given)


def test_a_marker_board_teach_file_says_the_target(tmp_path: Path) -> None:
    """A [grabber] naming no target takes a taught board's kind, dictionary and markers from its teach file."""
    import json

    from wmr_hil.drivers.camera import grabber_settings

    teach = tmp_path / "teach.json"
    target = {"kind": "apriltag", "dictionary": "DICT_APRILTAG_16h5", "marker_ids": [4, 5]}
    teach.write_text(json.dumps({"target": target}))
    got = grabber_settings({}, {"teach_file": str(teach)})
    assert (got.target, got.dictionary, got.marker_ids) == ("apriltag", "DICT_APRILTAG_16h5", (4, 5))
    said = grabber_settings({"grabber": {"target": "dots"}}, {"teach_file": str(teach)})
    assert said.target == "dots"  # what the config says wins
    assert grabber_settings({}, {"teach_file": str(tmp_path / "none.json")}).target == "dots"
