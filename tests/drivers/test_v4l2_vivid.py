"""A real V4L2 camera unplugged and plugged back: the kernel's ``vivid`` test driver, in the VM.

The stock Debian kernel of the VM (tests/vm/) has ``vivid`` (a virtual video capture device with a
test pattern) as a module; ``modprobe vivid`` gives a /dev/videoN that OpenCV's V4L2 backend opens
as it would a webcam. The unplug is the sysfs unbind of its platform device (``vivid.0``): the
driver's remove runs as on a USB disconnect, the node goes, and a stream in progress ends with
ENODEV. ``rmmod vivid`` is refused while a process holds the device open ("Module vivid is in
use"), so it cannot stand for an unplug. Plugged back: bind (the node comes back under its name).

Marked ``socketcan``: the VM's marker, so .ci/vm-tests.sh runs this file in the VM beside the
vcan0 tests (it selects the files that carry it); skipped wherever vivid cannot be loaded (not in
the VM, not root). Asserts what the code guarantees (a notice, no tracks while unplugged, a bounded
reopen rate, newer frames after), with liveness bounds only.
"""

from __future__ import annotations

import logging
import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
from wmr_hil.drivers.camera import CameraScene, GrabberSettings
from wmr_hil.drivers.opencv_camera import OpenCvCamera, backoff_delays

from wmr_hil import topics
from wmr_hil.errors import DeviceError
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import Health, HealthLevel, PointTracks
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, open_session

pytestmark = pytest.mark.socketcan  # the VM's marker (module docstring)

DRIVER = Path("/sys/bus/platform/drivers/vivid")
DEVICE = "vivid.0"
#: Liveness bounds (s): the emulated CPU of the VM is 10-15x slower than the host.
LIVENESS = 30.0
#: The camera's settings for these tests: a short back-off cap, so an outage of ~2 s sees several attempts.
RECONNECT_FIRST, RECONNECT_MAX = 0.1, 0.4


class Vivid(NamedTuple):
    node: str  # /dev/videoN


def _wait(condition, timeout: float = LIVENESS, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(step)
    return True


def _capture_node() -> str | None:
    for entry in sorted(Path("/sys/class/video4linux").glob("video*")):
        if (entry / "name").read_text().startswith("vivid") and (entry / "device" / "driver").exists():
            return f"/dev/{entry.name}"
    return None


def unplug() -> None:
    (DRIVER / "unbind").write_text(DEVICE)


def plug() -> None:
    (DRIVER / "bind").write_text(DEVICE)


@pytest.fixture(scope="module")
def vivid() -> Iterator[Vivid]:
    if os.geteuid() != 0 or not os.environ.get("WMR_HIL_IN_VM"):
        pytest.skip("needs the VM (tests/vm/run_in_vm.py) as root: modprobe vivid")
    # one capture node with one webcam input, no other node types (outputs, radio, SDR, touch)
    loaded = subprocess.run(
        ["modprobe", "vivid", "n_devs=1", "node_types=0x1", "num_inputs=1", "input_types=0x0"],
        capture_output=True,
        text=True,
    )
    if loaded.returncode != 0:
        pytest.skip(f"modprobe vivid failed: {loaded.stderr.strip()}")
    try:
        assert _wait(lambda: _capture_node() is not None and Path(_capture_node() or "").exists(), 10.0)
        yield Vivid(_capture_node() or "")
    finally:
        if not (DRIVER / DEVICE).exists():
            plug()
        subprocess.run(["rmmod", "vivid"], capture_output=True)


def _camera(node: str) -> OpenCvCamera:
    return OpenCvCamera(
        node, 0.0, 320, 240, reconnect_first=RECONNECT_FIRST, reconnect_max=RECONNECT_MAX, frame_timeout=1.0
    )


def _most_attempts(outage: float) -> int:
    """The most reopen attempts an outage of ``outage`` s allows: each waits its back-off delay first."""
    total, n = 0.0, 0
    for delay in backoff_delays(RECONNECT_FIRST, RECONNECT_MAX):
        total += delay
        if total > outage:
            return n
        n += 1
    return n  # pragma: no cover - the delays never end


def test_an_unplugged_device_is_noticed_reopened_at_a_bounded_rate_and_back(vivid: Vivid, caplog) -> None:
    caplog.set_level(logging.INFO, logger="wmr_hil.drivers.opencv_camera")
    camera = _camera(vivid.node)
    with camera:
        frames = [camera.grab() for _ in range(3)]
        # mono8 at the width asked (vivid's webcam input keeps 16:9: 320 x 180)
        assert frames[0].image.ndim == 2 and frames[0].image.shape[1] == 320 and frames[0].image.dtype == np.uint8
        assert [f.seq for f in frames] == sorted({f.seq for f in frames})
        t_unplug = time.monotonic()
        unplug()
        assert _wait(lambda: camera.losses == 1)  # the grab thread's read failed (ENODEV): no read blocks
        noticed = time.monotonic() - t_unplug
        last_seq = frames[-1].seq
        while True:  # at most the frame in flight at the unplug, then grab fails at once
            try:
                last_seq = camera.grab().seq
            except DeviceError as err:
                assert "lost" in str(err)
                break
            assert time.monotonic() - t_unplug < LIVENESS
        time.sleep(1.5)  # an outage of a few back-off delays
        outage = time.monotonic() - t_unplug
        attempts = camera.reopen_attempts
        assert 1 <= attempts <= _most_attempts(outage) + 1  # + the attempt in progress
        assert not Path(vivid.node).exists() and not camera.connected
        with pytest.raises(DeviceError):
            camera.grab()
        plug_wall_ns = camera._wall(time.monotonic_ns())
        plug()
        back = None
        deadline = time.monotonic() + LIVENESS
        while back is None and time.monotonic() < deadline:
            try:
                back = camera.grab()
            except DeviceError:
                time.sleep(0.05)
        assert back is not None, "the camera did not come back after the device was plugged in again"
        assert back.seq > last_seq and back.stamp_ns >= plug_wall_ns  # newer than anything before
        assert camera.reconnects == 1 and camera.losses == 1
    print(f"vivid: read failed {noticed * 1e3:.0f} ms after the unbind; {attempts} reopen attempts in {outage:.1f} s")
    assert caplog.text.count("no frame (device lost") == 1
    assert caplog.text.count("reopen attempt") <= 2  # the reason logged when new: gone, then perhaps busy
    assert "back after" in caplog.text


def _aruco_setup() -> tuple[GrabberSettings, CameraScene]:
    """A marker target the test pattern never shows: every frame's tracks hold no point, which is
    all this test needs of them (frames counted and ordered), without the dots' compiled kernel."""
    settings = GrabberSettings(backend="opencv", fps=0.0, target="aruco", marker_ids=(0,))
    corners = np.array([(2.0, 0.1, 0.1), (2.0, -0.1, 0.1), (2.0, -0.1, -0.1), (2.0, 0.1, -0.1)])
    scene = CameraScene(Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240), corners, Pose2D(-1.0, 0.0, 0.0))
    return settings, scene


def test_the_camera_process_says_so_counts_it_publishes_nothing_stale_and_resumes(
    vivid: Vivid, zenoh_router: ZenohSettings, caplog
) -> None:
    from wmr_hil.nodes.camera import CameraProcess, build_pipeline, run, taught_image

    caplog.set_level(logging.INFO, logger="wmr_hil.camera")
    settings, scene = _aruco_setup()
    tracks: list[tuple[int, PointTracks]] = []  # (received, monotonic ns), the message
    health: list[Health] = []
    lock = threading.Lock()

    def on_tracks(sample) -> None:
        with lock:
            tracks.append((time.monotonic_ns(), PointTracks.decode(sample.payload.to_bytes())))

    def on_health(sample) -> None:
        with lock:
            health.append(Health.decode(sample.payload.to_bytes()))

    probe = open_session(zenoh_router)
    camera = _camera(vivid.node)
    try:
        probe.declare_subscriber(topics.tracks("vivid", "cam0"), on_tracks)
        probe.declare_subscriber(topics.health("vivid", "camera"), on_health)
        with Node("camera", "vivid", zenoh_router, handle_signals=False) as node, camera:
            process = CameraProcess(node, camera, build_pipeline(settings, *taught_image(settings, scene)), settings)
            loop = threading.Thread(target=run, args=(node, camera, process, 0), kwargs={"systemd": False})
            loop.start()
            try:
                assert _wait(lambda: len(tracks) >= 3)
                unplug()
                # the process says so: Health ERROR with one silent episode
                assert _wait(lambda: any(h.level == HealthLevel.ERROR and h.silent == 1 for h in health))
                with lock:
                    before = list(tracks)
                time.sleep(1.5)
                assert len(tracks) == len(before)  # nothing published while the device is away
                plugged_ns = time.monotonic_ns()
                plug()
                assert _wait(lambda: len(tracks) > len(before) + 2)
                assert _wait(lambda: health[-1].level != HealthLevel.ERROR)
            finally:
                node.stopping.set()
                loop.join(timeout=LIVENESS)
            process.close()
    finally:
        probe.close()
    seqs = [m.seq for _, m in tracks]
    assert seqs == sorted(set(seqs))  # every frame once, in order: nothing stale republished
    after = [(t, m) for t, m in tracks[len(before) :]]
    assert all(t > plugged_ns for t, _ in after)
    assert min(m.seq for _, m in after) > max(m.seq for _, m in before)
    assert health[-1].silent == 1  # one episode, counted
    assert caplog.text.count("camera failing") == 1 and caplog.text.count("camera back after") == 1
