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


# Fresh tracks (issue 17): after a stall the queued frames are dropped, never answered in a burst,
# and a frame older than the last answered is never answered after it. Stamps and arrival times are
# given, so nothing here depends on the machine's timing.
MS = 1_000_000


def test_track_freshness_drops_a_stalls_backlog_and_older_frames() -> None:
    from wmr_hil.nodes.servo import TrackFreshness

    fresh = TrackFreshness(200 * MS)
    t0 = 5_000 * MS  # delivery takes 3 ms when nothing waits
    assert [fresh.judge(t0 + k * 33 * MS, t0 + k * 33 * MS + 3 * MS) for k in range(5)] == ["fresh"] * 5
    # A 0.5 s stall: the frames captured meanwhile all arrive at its end, 467..11 ms late.
    stall_end = t0 + 4 * 33 * MS + 500 * MS
    backlog = [fresh.judge(t0 + k * 33 * MS, stall_end) for k in range(5, 19)]
    # lateness 629 - 33 k ms over the 3 ms floor: frames 5-12 beyond 200 ms, 13-18 within
    assert backlog == ["stale"] * 8 + ["fresh"] * 6
    assert fresh.judge(t0 + 12 * 33 * MS, stall_end) == "older"  # after a newer one: never
    assert fresh.judge(t0 + 18 * 33 * MS, stall_end) == "older"  # the same frame twice: once


def test_track_freshness_is_relative_so_a_replay_with_old_stamps_is_fresh() -> None:
    from wmr_hil.nodes.servo import TrackFreshness

    fresh = TrackFreshness(200 * MS)
    now = 1_800_000_000_000 * MS  # a recording made 10 days before, played at rate 1 then as fast as asked
    recorded = now - 864_000_000 * MS
    verdicts = [fresh.judge(recorded + k * 33 * MS, now + k * 33 * MS) for k in range(10)]
    verdicts += [fresh.judge(recorded + k * 33 * MS, now + 330 * MS + k * MS) for k in range(10, 30)]
    assert verdicts == ["fresh"] * 30


def test_a_future_stamped_frame_holds_the_servo_at_most_the_rebase_time() -> None:
    from wmr_hil.nodes.servo import TrackFreshness

    fresh = TrackFreshness(200 * MS, rebase_ns=1_000 * MS)
    t = 10_000 * MS
    assert fresh.judge(t, t + MS) == "fresh"
    assert fresh.judge(7_258_118_400 * 10**9, t + 10 * MS) == "fresh"  # a forged frame of the year 2200
    genuine = [fresh.judge(t + k * 33 * MS, t + k * 33 * MS + MS) for k in range(1, 60)]
    assert genuine[0] == "older" and genuine[-1] == "fresh"
    assert genuine.index("fresh") * 33 <= 1_000 + 2 * 33  # within the rebase time


def test_the_servo_answers_no_stale_tracks_and_counts_them(zenoh_router: ZenohSettings, teach_path) -> None:
    setup = build_servo({"servo": {"teach_file": str(teach_path)}})
    img = project_target(POINTS, Pose2D(-0.6, 0.1, 0.05), CAMERA)
    answered: list[VelocityCommand] = []
    with Node("servo", "t5", zenoh_router, handle_signals=False) as node:
        process = ServoProcess(node, setup.servo, setup.intrinsics, "cam0", subscribe=False, on_command=answered.append)
        t0 = time.time_ns()
        for k in range(5):
            process.take(PointTracks(t0 + k * 33 * MS, k, 0, (0, 1, 2, 3), img.uv), t0 + k * 33 * MS + 2 * MS)
        end = t0 + 4 * 33 * MS + 500 * MS  # a 0.5 s SIGSTOP, then the backlog at once
        for k in range(5, 20):
            process.take(PointTracks(t0 + k * 33 * MS, k, 0, (0, 1, 2, 3), img.uv), end)
        ages_ms = [(end - c.frame_stamp_ns) / MS for c in answered[5:]]
        assert ages_ms and max(ages_ms) <= 202 + 1e-9
        assert process.not_answered["stale"] == 20 - len(answered)
        assert node.counters.dropped == process.not_answered["stale"]  # no sequence gap: those frames were seen
        process.take(PointTracks(t0 + 10 * 33 * MS, 10, 0, (0, 1, 2, 3), img.uv), end)
        assert process.not_answered["older"] == 1 and answered[-1].frame_seq == 19


def test_a_sequence_jump_to_the_last_u64_saturates_health(zenoh_router: ZenohSettings, teach_path) -> None:
    """Two tracks with seq 2**64 - 1 once pushed "dropped" past 64 bits and Health.encode raised."""
    from wmr_hil.messages import U64_MAX, Health

    setup = build_servo({"servo": {"teach_file": str(teach_path)}})
    img = project_target(POINTS, Pose2D(-0.6, 0.1, 0.05), CAMERA)
    with Node("servo", "t6", zenoh_router, handle_signals=False) as node:
        process = ServoProcess(node, setup.servo, setup.intrinsics, "cam0", subscribe=False, on_command=lambda c: None)
        t0 = time.time_ns()
        for k, seq in enumerate((0, U64_MAX, 1, U64_MAX)):  # 1 after the jump: a restarted camera
            process.take(PointTracks(t0 + k * MS, seq, 0, (0, 1, 2, 3), img.uv), t0 + k * MS)
        assert node.counters.dropped > U64_MAX
        node.publish_health()  # encodes: no struct.error
        h = Health(1, 1, 0, b"servo", node.counters.received, 0, 0, node.counters.dropped, 0.0)
        assert Health.decode(h.encode()).dropped == U64_MAX


def test_max_track_age_is_bounded(teach_path) -> None:
    from wmr_hil.errors import ConfigError

    for bad in (0.0, -1.0, 1e9):
        with pytest.raises(ConfigError, match="max_track_age"):
            build_servo({"servo": {"teach_file": str(teach_path), "max_track_age": bad}})


class _Sample:
    """What on_tracks reads of a zenoh.Sample."""

    def __init__(self, payload: bytes) -> None:
        self.payload = self
        self._bytes = payload
        self.key_expr = "wmr/t7/camera/cam0/tracks"

    def to_bytes(self) -> bytes:
        return self._bytes


def test_random_and_mutated_tracks_never_crash_the_servo(zenoh_router: ZenohSettings, teach_path, caplog) -> None:
    """10,000 payloads, half random bytes and half real tracks with bytes changed (those that still
    decode reach the law): each is answered, counted as rejected or dropped; the log stays a handful
    of lines per reason."""
    import logging

    setup = build_servo({"servo": {"teach_file": str(teach_path)}})
    img = project_target(POINTS, Pose2D(-0.6, 0.1, 0.05), CAMERA)
    rng = np.random.default_rng(7)
    answered: list[VelocityCommand] = []
    with (
        caplog.at_level(logging.WARNING, logger="wmr_hil.servo"),
        Node("servo", "t7", zenoh_router, handle_signals=False) as node,
    ):
        process = ServoProcess(node, setup.servo, setup.intrinsics, "cam0", subscribe=False, on_command=answered.append)
        t0 = time.time_ns()
        for k in range(10_000):
            if k % 2:
                raw = rng.integers(0, 256, int(rng.integers(0, 120)), dtype=np.uint8).tobytes()
            else:
                raw = bytearray(PointTracks(t0 + k * MS, k, 0, (0, 1, 2, 3), img.uv).encode())
                for at in rng.integers(0, len(raw), 2):
                    raw[at] = int(rng.integers(0, 256))
                raw = bytes(raw)
            process.on_tracks(_Sample(raw))
        assert node.counters.received == 10_000
        assert node.counters.rejected == process.rejects.total > 4_000
        assert answered  # mutated tracks that still decode were answered or dropped, never fatal
        assert all(abs(c.v_c) <= 20 and abs(c.w_c) <= 50 for c in answered)
        node.publish_health()
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    print(
        f"\n10,000 payloads to the servo: {len(answered)} answered, {process.rejects.total} rejected, "
        f"{dict(process.not_answered)} not answered, {len(warnings)} warning lines"
    )
    assert len(warnings) <= 8 * (len(process.rejects.by_reason) + 2)
