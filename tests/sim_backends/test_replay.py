"""The replay camera: recorded frames with their stamps and seqs, and the camera process run on them."""

from __future__ import annotations

import queue
from pathlib import Path

import numpy as np
import pytest
from wmr_hil.drivers.camera import camera_from_config, grabber_settings
from wmr_hil.sim_backends.replay import ReplayCamera

from tests.sim_backends.recorded_run import record_run, run_config
from wmr_hil import topics
from wmr_hil.config import dump_toml
from wmr_hil.errors import DeviceError, EndOfStreamError
from wmr_hil.messages import ImageMsg, PointTracks
from wmr_hil.nodes.camera import main
from wmr_hil.recording.mcap_writer import iter_recorded
from wmr_hil.transport import ZenohSettings, open_session


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[Path, dict]:
    tmp = tmp_path_factory.mktemp("replay_run")
    data = run_config(tmp, "dots")
    return record_run(tmp, data, frames=12), data


def test_frames_come_back_with_their_recorded_stamps_and_seqs(run) -> None:
    path, _ = run
    recorded = list(iter_recorded(path, ImageMsg, "/camera/cam0/image"))
    # --source replay:FILE selects the replay backend, and lands in [grabber.replay] with --replay-rate
    overrides = {"source": f"replay:{path}", "replay_rate": 0.0}
    settings = grabber_settings({"grabber": {"backend": "sim"}}, overrides)
    assert settings.backend == "replay"
    camera = camera_from_config(settings, {}, None, overrides)  # type: ignore[arg-type]  # replay needs no scene
    assert (camera.path, camera.rate) == (path, 0.0)
    with camera:
        frames = [camera.grab() for _ in recorded]
        with pytest.raises(EndOfStreamError, match="end of"):
            camera.grab()
    assert [f.seq for f in frames] == [m.seq for m in recorded]
    assert [f.stamp_ns for f in frames] == [m.stamp_ns for m in recorded]
    assert all(np.array_equal(f.image, m.as_array()) for f, m in zip(frames, recorded, strict=True))
    assert camera.dropped == 0


def test_missing_recording_or_images_is_a_device_error(run, tmp_path: Path) -> None:
    path, _ = run
    with pytest.raises(DeviceError, match="no recording"):
        ReplayCamera(tmp_path / "none.mcap").configure()
    with pytest.raises(DeviceError, match="no image of camera 'cam9'"):
        ReplayCamera(path, camera="cam9").configure()


def test_camera_process_publishes_recorded_stamps_from_a_replay(run, tmp_path: Path, zenoh_router: ZenohSettings):
    path, data = run
    config = tmp_path / "replay.toml"
    config.write_text(dump_toml({**data, "zenoh": {"mode": "client", "connect": list(zenoh_router.connect)}}))
    got: queue.Queue[PointTracks] = queue.Queue()
    probe = open_session(zenoh_router)
    try:
        probe.declare_subscriber(topics.tracks("rec1"), lambda s: got.put(PointTracks.decode(s.payload.to_bytes())))
        # the replay ends the process at the end of the recording (exit 0), at 4x the recorded timing
        assert main(["--config", str(config), "--source", f"replay:{path}", "--replay-rate", "4"]) == 0
    finally:
        probe.close()
    recorded = {m.seq: m for m in iter_recorded(path, PointTracks, "/camera/cam0/tracks")}
    published = []
    while not got.empty():
        published.append(got.get())
    assert published, "no tracks arrived"
    for msg in published:  # the same points, with the recorded capture stamps
        assert msg.stamp_ns == recorded[msg.seq].stamp_ns and msg.ids == recorded[msg.seq].ids
        np.testing.assert_array_equal(msg.uv, recorded[msg.seq].uv)
