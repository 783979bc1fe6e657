"""The servo process: tracks in, the same command as the in-process servo out; bad input dropped."""

from __future__ import annotations

import queue
import time

import numpy as np
import pytest

from wmr_hil import topics
from wmr_hil.closed_loop.scenario import DEFAULT_POINTS
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.control.visual_servo import ServoConfig, VisualServo
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.messages import PointTracks, ServoModeCode, ServoState, VelocityCommand
from wmr_hil.nodes.servo import ServoProcess, build_servo
from wmr_hil.runtime import Node
from wmr_hil.teach import TeachFile, save_teach
from wmr_hil.transport import ZenohSettings, open_session

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
POINTS = np.array(DEFAULT_POINTS)


@pytest.fixture
def teach_path(tmp_path):
    img = project_target(POINTS, Pose2D(0, 0, 0), CAMERA)
    path = tmp_path / "teach.json"
    save_teach(TeachFile(tuple(range(len(POINTS))), img.uv, CAMERA, {"kind": "dots"}), path)
    return path


def test_build_servo_from_config(teach_path) -> None:
    setup = build_servo({"servo": {"teach_file": str(teach_path)}, "controller": {"k_v": 0.5}})
    assert setup.teach.ids == (0, 1, 2, 3)
    assert setup.servo.config.law_params == {"k_v": 0.5}


def test_servo_process_answers_tracks_like_the_core(zenoh_router: ZenohSettings, teach_path) -> None:
    setup = build_servo({"servo": {"teach_file": str(teach_path)}})
    reference = VisualServo(setup.teach.ids, setup.teach.m_star(), ServoConfig())
    cmds: queue.Queue[VelocityCommand] = queue.Queue()
    states: queue.Queue[ServoState] = queue.Queue()
    probe = open_session(zenoh_router)
    subs = [
        probe.declare_subscriber(
            topics.cmd_vel("t2"), lambda s: cmds.put(VelocityCommand.decode(s.payload.to_bytes()))
        ),
        probe.declare_subscriber(
            topics.servo_state("t2"), lambda s: states.put(ServoState.decode(s.payload.to_bytes()))
        ),
    ]
    pub = probe.declare_publisher(topics.tracks("t2", "cam0"))
    try:
        with Node("servo", "t2", zenoh_router, handle_signals=False) as node:
            process = ServoProcess(node, setup.servo, setup.intrinsics, "cam0")
            deadline = time.monotonic() + 5
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            pose = Pose2D(-0.6, 0.1, 0.05)
            img = project_target(POINTS, pose, CAMERA)
            stamp = 1_000_000_000
            pub.put(b"\x01\x01garbage")  # malformed: counted, never answered
            pub.put(PointTracks(stamp, 7, 0, (0, 1, 2, 3), img.uv).encode())
            cmd = cmds.get(timeout=5)
            state = states.get(timeout=5)
            expected = reference.update([0, 1, 2, 3], m_from_pixels(img.uv, CAMERA), stamp * 1e-9)
            assert cmd.frame_stamp_ns == stamp and cmd.frame_seq == 7
            assert cmd.v_c == pytest.approx(expected.v_c, abs=1e-12)
            assert cmd.w_c == pytest.approx(expected.w_c, abs=1e-12)
            assert state.mode == ServoModeCode.RUNNING and state.theta == pytest.approx(0.05, abs=1e-9)
            # Two points only: the target is lost, the command is zero and says so.
            pub.put(PointTracks(stamp + 10**7, 8, 0, (0, 1), img.uv[:2]).encode())
            lost = cmds.get(timeout=5)
            assert (lost.v_c, lost.w_c) == (0.0, 0.0)
            assert states.get(timeout=5).mode == ServoModeCode.LOST  # the first state was consumed above
            assert process.rejects.total == 1
            assert cmds.empty()
    finally:
        for s in subs:
            s.undeclare()
        probe.close()


@pytest.mark.parametrize("listener", ["cmd_vel", "servo_state"])
def test_the_first_answer_waits_for_a_subscriber(zenoh_router: ZenohSettings, teach_path, listener: str) -> None:
    """A command put before the servo's peer knows of any subscriber reaches nobody: the frame its
    clock starts at would be missing from a recording. So frames wait (dropped, counted) until one
    subscribes to the commands or the state; the law's clock starts at the first frame answered."""
    setup = build_servo({"servo": {"teach_file": str(teach_path)}})
    img = project_target(POINTS, Pose2D(-0.6, 0.1, 0.05), CAMERA)
    with Node("servo", "t3", zenoh_router, handle_signals=False) as node:
        process = ServoProcess(node, setup.servo, setup.intrinsics, "cam0", subscribe=False)
        process.take(PointTracks(1_000_000_000, 1, 0, (0, 1, 2, 3), img.uv))
        assert process.last_output is None and node.counters.dropped == 1
        with open_session(zenoh_router) as probe:
            key = topics.cmd_vel("t3") if listener == "cmd_vel" else topics.servo_state("t3")
            probe.declare_subscriber(key, lambda _s: None)
            deadline = time.monotonic() + 5
            seq = 2
            while process.last_output is None:
                assert time.monotonic() < deadline, "the servo never answered once a subscriber came"
                process.take(PointTracks(1_000_000_000 + seq * 10**7, seq, 0, (0, 1, 2, 3), img.uv))
                seq += 1
                time.sleep(0.01)
        assert process.last_output.t == 0.0  # the clock started at the first frame answered


def test_without_any_subscriber_the_servo_answers_after_the_startup_wait(
    zenoh_router: ZenohSettings, teach_path, monkeypatch
) -> None:
    from wmr_hil.nodes import servo as servo_node

    monkeypatch.setattr(servo_node, "STARTUP_WAIT", 0.05)
    setup = build_servo({"servo": {"teach_file": str(teach_path)}})
    img = project_target(POINTS, Pose2D(-0.6, 0.1, 0.05), CAMERA)
    with Node("servo", "t4", zenoh_router, handle_signals=False) as node:
        process = ServoProcess(node, setup.servo, setup.intrinsics, "cam0", subscribe=False)
        time.sleep(0.1)
        process.take(PointTracks(1_000_000_000, 1, 0, (0, 1, 2, 3), img.uv))
        assert process.last_output is not None and node.counters.dropped == 0
