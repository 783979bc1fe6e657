"""A frame stamped in the future (forged, or another host's clock far off) is refused by the servo's
handler and counted: it never becomes the stream's last frame, so it holds nothing for TrackFreshness's
1 s rebase and never moves the law's clock (issue 17: one mutated tracks message stopped the robot
through the envelope, "no progress for 416 s"). Stamps and arrival times are given: nothing here
depends on the machine's timing."""

from __future__ import annotations

import numpy as np
import pytest

from wmr_hil.closed_loop.scenario import DEFAULT_POINTS
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import PointTracks, VelocityCommand
from wmr_hil.nodes.servo import MAX_TRACK_AHEAD_NS, ServoProcess, build_servo
from wmr_hil.runtime import Node
from wmr_hil.teach import TeachFile, save_teach
from wmr_hil.transport import ZenohSettings

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
POINTS = np.array(DEFAULT_POINTS)
MS = 1_000_000
YEAR_2200_NS = 7_258_118_400 * 10**9


@pytest.fixture
def teach_path(tmp_path):
    img = project_target(POINTS, Pose2D(0, 0, 0), CAMERA)
    path = tmp_path / "teach.json"
    save_teach(TeachFile(tuple(range(len(POINTS))), img.uv, CAMERA, {"kind": "dots"}), path)
    return path


def test_a_future_stamped_frame_is_refused_counted_and_holds_nothing(zenoh_router: ZenohSettings, teach_path) -> None:
    setup = build_servo({"servo": {"teach_file": str(teach_path)}})
    img = project_target(POINTS, Pose2D(-0.6, 0.1, 0.05), CAMERA)
    answered: list[VelocityCommand] = []
    with Node("servo", "ahead1", zenoh_router, handle_signals=False) as node:
        process = ServoProcess(node, setup.servo, setup.intrinsics, "cam0", subscribe=False, on_command=answered.append)
        t0 = 1_800_000_000_000 * MS

        def genuine(k: int) -> None:  # a frame every 33 ms, delivered 2 ms after its capture
            process.take(PointTracks(t0 + k * 33 * MS, k, 0, (0, 1, 2, 3), img.uv), t0 + k * 33 * MS + 2 * MS)

        for k in range(1, 4):
            genuine(k)
        arrival = t0 + 3 * 33 * MS + 5 * MS
        for stamp in (YEAR_2200_NS, arrival + MAX_TRACK_AHEAD_NS + 1):  # far ahead, and just beyond the bound
            process.take(PointTracks(stamp, 10**6, 0, (0, 1, 2, 3), img.uv), arrival)
        assert process.not_answered["ahead"] == 2 and node.counters.rejected == 2
        assert len(answered) == 3
        assert node.counters.dropped == 0  # its seq was not taken as a gap in the stream
        genuine(4)  # the very next genuine frame is answered: no 1 s rebase
        assert len(answered) == 4 and answered[-1].frame_seq == 4
        assert process.not_answered["older"] == 0
        # the law's clock followed the genuine frames only: frame 4 is 99 ms after frame 1
        assert process.last_output is not None and process.last_output.t == pytest.approx(0.099, abs=1e-6)
        # a frame within the bound (another host's clock a little ahead) is answered as before
        process.take(PointTracks(t0 + 5 * 33 * MS, 5, 0, (0, 1, 2, 3), img.uv), t0 + 5 * 33 * MS - MAX_TRACK_AHEAD_NS)
        assert len(answered) == 5 and process.not_answered["ahead"] == 2
