"""The servo process hands the law the base's odometry between two frames' capture stamps.

Recorded message sequences (odometry at 100 Hz, tracks at 30 Hz, stamps fixed in the test) go
through ``ServoProcess.add_odometry`` and ``handle`` in the order they would arrive; no wall clock.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import pytest

from tests.control.test_servo_odometry import RecordingLaw
from wmr_hil import topics
from wmr_hil.closed_loop.scenario import DEFAULT_POINTS
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.control.visual_servo import ServoConfig, VisualServo
from wmr_hil.geometry.camera import Intrinsics
from wmr_hil.kinematics.odometry import pose_after_arc
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import Odometry, PointTracks
from wmr_hil.nodes.servo import ServoProcess
from wmr_hil.runtime import Node
from wmr_hil.teach import TeachFile
from wmr_hil.transport import ZenohSettings, open_session

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
POINTS = np.array(DEFAULT_POINTS)
MS = 1_000_000
T0 = 1_766_000_000_000_000_000  # a capture clock's ns (CLOCK_REALTIME in Dec 2025), fixed


def odometry_messages(v: float, w: float, start_ms: int, end_ms: int, seq0: int = 1) -> list[Odometry]:
    """What the base driver publishes driving at (v, w): its integrated pose every 10 ms."""
    pose, out = Pose2D(0.2, -0.1, 0.4), []
    for k, t_ms in enumerate(range(start_ms, end_ms, 10)):
        out.append(Odometry(T0 + t_ms * MS, seq0 + k, pose.x, pose.y, pose.theta, v, w))
        pose = pose_after_arc(pose, v * 0.01, w * 0.01)
    return out


def frame_stamps(n: int, first_ms: float = 3.3) -> list[int]:
    return [T0 + round((first_ms + k * 1000 / 30) * MS) for k in range(n)]


def tracks(stamp_ns: int, seq: int) -> PointTracks:
    uv = project_target(POINTS, Pose2D(-0.6, 0.1, 0.05), CAMERA).uv
    return PointTracks(stamp_ns, seq, 0, (0, 1, 2, 3), uv)


def play(process: ServoProcess, odometry: list[Odometry], frames: list[int], delay_ms: int = 15) -> None:
    """Deliver the messages in arrival order: a frame reaches the servo delay_ms after its capture,
    each odometry sample as it is stamped."""
    events = [(o.stamp_ns, 0, o) for o in odometry] + [(s + delay_ms * MS, 1, s) for s in frames]
    for _, kind, item in sorted(events, key=lambda e: (e[0], e[1])):
        if kind == 0:
            process.add_odometry(item)
        else:
            process.handle(tracks(item, frames.index(item)))


@pytest.fixture
def servo_and_law(zenoh_router: ZenohSettings):
    law = RecordingLaw()
    star = project_target(POINTS, Pose2D(0, 0, 0), CAMERA)
    teach = TeachFile((0, 1, 2, 3), star.uv, CAMERA, {"kind": "dots"})
    servo = VisualServo(teach.ids, teach.m_star(), ServoConfig(), law=law)
    with Node("servo", "odo", zenoh_router, handle_signals=False) as node:
        process = ServoProcess(node, servo, CAMERA, "cam0", subscribe=False, on_command=lambda c: None)
        yield process, law


def test_the_law_gets_the_motion_between_capture_stamps(servo_and_law) -> None:
    process, law = servo_and_law
    v, w = 0.25, -0.4
    frames = frame_stamps(10)
    play(process, odometry_messages(v, w, 0, 400), frames)
    assert len(law.seen) == 10 and law.seen[0].odometry is None  # the first frame has no previous one
    for k in range(1, 10):
        inc = law.seen[k].odometry
        dt = (frames[k] - frames[k - 1]) * 1e-9
        assert inc is not None
        assert (inc.ds, inc.dtheta, inc.dt) == pytest.approx((v * dt, w * dt, dt), abs=1e-9)
        assert inc.ds_std > 0 and inc.dtheta_std > 0
    assert process.odometry_missing == 0 and not process.odometry_episode.active


def test_without_odometry_the_law_gets_none_and_it_is_counted_once_logged(servo_and_law, caplog) -> None:
    process, law = servo_and_law
    with caplog.at_level(logging.WARNING, logger="wmr_hil.servo"):
        play(process, [], frame_stamps(6))
    assert [s.odometry for s in law.seen] == [None] * 6
    assert process.odometry_missing == 5 and process.odometry_episode.active
    assert [r.getMessage() for r in caplog.records if "odometry" in r.getMessage()] == [
        f"odometry: missing, the law predicts with the twist it sent (frame stamped {frame_stamps(6)[1]})"
    ]


def test_stale_odometry_is_none_until_it_comes_back(servo_and_law) -> None:
    process, law = servo_and_law
    frames = frame_stamps(15)  # 3.3 ms + k 33.3 ms
    # samples every 10 ms to 140 ms, none until 400 ms (a gap over the 200 ms bound), then again
    odometry = odometry_messages(0.2, 0.0, 0, 150) + odometry_messages(0.2, 0.0, 400, 600, seq0=100)
    play(process, odometry, frames, delay_ms=5)
    stale = [k for k, s in enumerate(law.seen) if s.odometry is None]
    # 0: the first frame. 5 (170 ms) is 30 ms past the last sample: along its twist. 6-11 (203-370
    # ms) are over 50 ms past it when they arrive; 12 (403 ms) spans the gap. 13 on are measured.
    assert stale == [0, 6, 7, 8, 9, 10, 11, 12]
    assert law.seen[5].odometry is not None and law.seen[5].odometry.ds == pytest.approx(0.2 / 30, abs=1e-9)
    assert process.odometry_missing == 7
    assert not process.odometry_episode.active and process.odometry_episode.episodes == 1


def test_a_restarted_driver_starts_the_odometry_anew(servo_and_law) -> None:
    process, _ = servo_and_law
    first = odometry_messages(0.2, 0.0, 0, 100, seq0=500)
    for o in first:
        process.add_odometry(o)
    assert process.odometry.newest_ns == first[-1].stamp_ns
    restarted = Odometry(first[-1].stamp_ns + 10 * MS, 1, 0.0, 0.0, 0.0, 0.2, 0.0)  # seq 1, from the origin
    process.add_odometry(restarted)
    assert process.odometry.pose_at(first[-1].stamp_ns) is None  # the old pose is forgotten
    assert process.odometry.pose_at(restarted.stamp_ns) == Pose2D(0.0, 0.0, 0.0)
    process.add_odometry(dataclasses.replace(first[3], seq=2))  # an old message arriving late: ignored
    assert process.odometry.newest_ns == restarted.stamp_ns


def test_odometry_arrives_on_the_drivers_topic(servo_and_law, zenoh_router: ZenohSettings) -> None:
    process, _ = servo_and_law
    probe = open_session(zenoh_router)
    pub = probe.declare_publisher(topics.odometry("odo"))
    try:
        deadline = time.monotonic() + 5
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        sent = odometry_messages(0.1, 0.0, 0, 50)
        for o in sent:
            pub.put(o.encode())
        while process.odometry.newest_ns != sent[-1].stamp_ns and time.monotonic() < deadline:
            time.sleep(0.01)
        assert process.odometry.newest_ns == sent[-1].stamp_ns
    finally:
        probe.close()
