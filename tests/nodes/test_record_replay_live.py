"""A live demo recorded with ``--record``, then reproduced: ``replay --check`` and the replay camera.

One short run of the whole stack as processes (the paper's law from straight behind, as in
test_demo.py) is recorded to run.mcap; the module then checks what the file holds (channels, schemas,
log times = capture stamps), that ``wmr-hil replay --check`` reproduces its tracks and commands (and
fails with another gain), and that the recorded images played by ``wmr-hil camera --source replay:``
into a servo process give the recorded commands, frame by frame.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from tests.nodes.test_demo import _short_scenario
from wmr_hil import topics
from wmr_hil.closed_loop.scenario import scenario_from_dict
from wmr_hil.config import dump_toml
from wmr_hil.messages import ImageMsg, PointTracks, VelocityCommand
from wmr_hil.nodes.demo import Demo, DemoSettings
from wmr_hil.recording.foxglove_messages import decode_raw_image
from wmr_hil.recording.mcap_writer import RAW_ENCODING, RAW_PREFIX, decode_payload, iter_raw
from wmr_hil.transport import ZenohSettings, open_session

pytestmark = pytest.mark.slow

WAIT = 30.0  # s: generous deadline for processes to start or finish (not a timing assertion)
CMD_TOL = 1e-9


def _cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "wmr_hil.cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recorded_demo(tmp_path_factory) -> tuple[Path, dict]:
    """The run folder of a converged demo with --record, and its summary."""
    tmp = tmp_path_factory.mktemp("live")
    scenario = tmp / "short.toml"
    scenario.write_text(dump_toml(_short_scenario()))
    run_dir = tmp / "run"
    proc = _cli("demo", "--scenario", str(scenario), "--run-dir", str(run_dir), "--timeout", "40", "--record", "--json")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run_dir, json.loads(proc.stdout)


def test_the_demo_records_every_topic_into_the_run_folder(recorded_demo) -> None:
    run_dir, summary = recorded_demo
    rec = summary["recording"]
    print(f"\nrecording: {json.dumps(rec, indent=1)}")
    assert rec["path"] == str(run_dir / "run.mcap")
    counts = {key.split("/", 2)[2]: n for key, n in rec["messages"].items()}  # without wmr/<robot>/
    for name in ("camera/cam0/image", "camera/cam0/tracks", "servo/cmd_vel", "servo/state", "sim/true_pose"):
        assert counts.get(name, 0) > 10, name
    assert "record.log" in {p.name for p in (run_dir / "logs").iterdir()}
    assert "image subscriber present" in (run_dir / "logs" / "camera.log").read_text()


def test_the_run_folder_holds_a_candump_log_of_the_bus(recorded_demo) -> None:
    """can0.log: the frames the driver and the simulated base exchanged over zenoh:can0, in candump
    format, read back with python-can's own reader."""
    import can

    run_dir, _ = recorded_demo
    frames = list(can.CanutilsLogReader(run_dir / "can0.log"))
    assert len(frames) > 100 and {f.channel for f in frames} == {"can0"}
    stamps = [f.timestamp for f in frames]
    assert all(1.6e9 < t < 4e9 for t in stamps)  # the senders' CLOCK_REALTIME stamps, in s
    # both sides of the bus: the driver's command frames and the base's feedback frames
    from wmr_hil.drivers.can_protocol import BaseProtocol

    from wmr_hil.kinematics.drive import DriveKind

    protocol = BaseProtocol(DriveKind.SYNCHRO)  # the demo's base
    ids = {f.arbitration_id for f in frames}
    assert protocol.command_id in ids and set(protocol.feedback_ids.values()) <= ids


def test_channels_schemas_and_log_times(recorded_demo) -> None:
    run_dir, _ = recorded_demo
    with open(run_dir / "run.mcap", "rb") as f:
        reader = make_reader(f)  # the seeking reader: the recorder was stopped cleanly (footer written)
        summary = reader.get_summary()
        assert summary is not None
        channels = summary.channels.values()
        schemas = summary.schemas
        by_topic = {c.topic: c for c in channels}
        image_topics = [t for t in by_topic if t.endswith("/camera/cam0/image") and not t.startswith(RAW_PREFIX)]
        assert len(image_topics) == 1
        image = by_topic[image_topics[0]]
        # each image once: protobuf foxglove.RawImage, no raw copy
        assert image.message_encoding == "protobuf" and schemas[image.schema_id].name == "foxglove.RawImage"
        assert schemas[image.schema_id].encoding == "protobuf" and RAW_PREFIX + image.topic not in by_topic
        foxglove = {"foxglove.RawImage", "foxglove.ImageAnnotations", "foxglove.PoseInFrame", "foxglove.Log"}
        for c in channels:
            schema = schemas[c.schema_id]
            if c.topic.startswith(RAW_PREFIX):
                assert c.message_encoding == RAW_ENCODING and schema.encoding == RAW_ENCODING
                assert schema.name.startswith("wmr_hil.") and c.topic[len(RAW_PREFIX) :] in by_topic
            elif c.message_encoding == "protobuf":
                assert schema.name in foxglove and schema.encoding == "protobuf"
            else:
                assert c.message_encoding == "json" and schema.encoding == "jsonschema"
                assert RAW_PREFIX + c.topic in by_topic
        names = {schemas[c.schema_id].name for c in channels}
        assert foxglove <= names  # the points, the poses and the health's log lines beside the image
        assert {
            schemas[c.schema_id].name
            for c in channels
            if c.topic.endswith("/servo/cmd_vel") and c.message_encoding == "json"
        } == {"wmr_hil.VelocityCommand"}
        first = decode_raw_image(next(m for _, c, m in reader.iter_messages(topics=[image.topic])).data)
        assert first.encoding == "mono8" and first.width == 640 and first.height == 480
    n = 0
    for rec in _raw_records(run_dir / "run.mcap"):
        msg = decode_payload(rec.data)
        assert rec.log_time == msg.stamp_ns  # log time: the capture / message stamp
        assert rec.publish_time >= msg.stamp_ns  # publish time: when the recorder received it
        n += 1
    assert n > 100


def _raw_records(path: Path):
    from wmr_hil.recording.mcap_writer import read_messages

    return (r for r in read_messages(path) if r.encoding == RAW_ENCODING)


def test_replay_check_reproduces_the_live_run(recorded_demo) -> None:
    run_dir, _ = recorded_demo
    proc = _cli("replay", str(run_dir / "run.mcap"), "--check", "--json")
    result = json.loads(proc.stdout)
    print(f"\nreplay --check of the live run: {result}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert result["passed"] and result["id_mismatches"] == 0
    commands = sum(1 for key, _t, _m in iter_raw(run_dir / "run.mcap") if key.endswith("/servo/cmd_vel"))
    assert result["images"] > 100 and result["commands_compared"] == commands


def test_replay_check_fails_with_another_gain(recorded_demo, tmp_path: Path) -> None:
    run_dir, _ = recorded_demo
    data = tomllib.loads((run_dir / "config.toml").read_text())
    data["controller"] = {**data["controller"], "k_v": 2.0}  # the demo runs with the default k_v
    config = tmp_path / "k_v.toml"
    config.write_text(dump_toml(data))
    proc = _cli("replay", str(run_dir / "run.mcap"), "--check", "--config", str(config), "--json")
    result = json.loads(proc.stdout)
    print(f"\nreplay --check with k_v = 2: {result}")
    assert proc.returncode == 1 and not result["passed"]
    assert result["px_max"] <= result["px_tol"] and result["v_max"] > 1e-3  # same tracks, other commands


def test_a_run_without_the_recorder_never_publishes_images(tmp_path: Path) -> None:
    data = _short_scenario()
    demo = Demo(scenario_from_dict(data), data, tmp_path, DemoSettings())
    assert not demo.settings.record
    config = demo.prepare()
    session = None
    commands = threading.Semaphore(0)
    try:
        demo.start(config)
        deadline = time.monotonic() + WAIT
        while session is None:
            try:
                session = open_session(ZenohSettings(connect=(demo.endpoint,)))
            except Exception:
                assert time.monotonic() < deadline, "the demo's router never came up"
                time.sleep(0.1)
        sub = session.declare_subscriber(topics.cmd_vel(demo.robot), lambda _s: commands.release())
        for _ in range(30):  # a second of the loop running
            assert commands.acquire(timeout=WAIT), "the servo never commanded"
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        demo.stop_children()
    camera_log = (tmp_path / "logs" / "camera.log").read_text()
    assert "tracking ids" in camera_log and "image subscriber present" not in camera_log


def _wait(predicate, what: str, proc: subprocess.Popen | None = None) -> bool:
    """Until ``predicate()`` (True) or the deadline (False); AssertionError if ``proc`` exits first."""
    deadline = time.monotonic() + WAIT
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process exited with {proc.returncode}: {proc.stderr.read()}")
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


@pytest.mark.parametrize("rate", ["0", "1"])
def test_the_replay_camera_drives_a_servo_to_the_recorded_commands(
    recorded_demo, tmp_path: Path, zenoh_router: ZenohSettings, rate: str
) -> None:
    run_dir, _ = recorded_demo
    recording = run_dir / "run.mcap"
    recorded = {msg.frame_seq: msg for key, _t, msg in iter_raw(recording) if key.endswith("/servo/cmd_vel")}
    data = tomllib.loads((run_dir / "config.toml").read_text())
    robot = "replay1"
    data["robot"] = {"name": robot}
    data["zenoh"] = {"mode": "client", "connect": list(zenoh_router.connect)}
    config = tmp_path / "config.toml"
    config.write_text(dump_toml(data))

    got: list[VelocityCommand] = []
    lock = threading.Lock()

    def on_cmd(sample: zenoh.Sample) -> None:
        with lock:
            got.append(VelocityCommand.decode(sample.payload.to_bytes()))

    env = {**os.environ, "WMR_HIL_LOG": "WARNING"}
    session = open_session(zenoh_router)
    procs: list[subprocess.Popen] = []
    try:
        session.declare_subscriber(topics.cmd_vel(robot), on_cmd)
        probe = session.declare_publisher(topics.tracks(robot, "cam0"))
        cmd = [sys.executable, "-m", "wmr_hil.cli"]
        servo = subprocess.Popen([*cmd, "servo", "--config", str(config)], stderr=subprocess.PIPE, text=True, env=env)
        procs.append(servo)
        assert _wait(lambda: probe.matching_status.matching, "the servo never subscribed to the tracks", servo)
        probe.undeclare()
        camera_args = ["camera", "--config", str(config), "--source", f"replay:{recording}", "--replay-rate", rate]
        camera = subprocess.Popen([*cmd, *camera_args], stderr=subprocess.PIPE, text=True, env=env)
        procs.append(camera)
        assert camera.wait(WAIT + 30) == 0, camera.stderr.read() if camera.stderr else ""  # end of the recording
        start = min(recorded)  # the replay starts at the first frame the recorded servo answered
        n_images = sum(1 for key, _t, m in iter_raw(recording) if key.endswith("/camera/cam0/image") and m.seq >= start)
        _wait(lambda: len(got) >= n_images, "the servo's commands", servo)  # the assertions say which are missing
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(10)
        session.close()
    with lock:
        replayed = {c.frame_seq: c for c in got}
    common = sorted(set(replayed) & set(recorded))
    missing = sorted(s for s in recorded if s >= start and s not in replayed)
    # The law remembers (n* refined over the views): after a frame lost on the way, its commands may
    # differ from the recorded ones; up to the first loss they are the same command to the bit.
    exact = [s for s in common if not missing or s < missing[0]]
    dv = max(abs(replayed[s].v_c - recorded[s].v_c) for s in exact)
    dw = max(abs(replayed[s].w_c - recorded[s].w_c) for s in exact)
    print(
        f"\nreplay camera at rate {rate}: {len(replayed)} commands, {len(common)} answered, {len(exact)} before "
        f"the first lost frame compared, |dv| {dv:.3g} |dw| {dw:.3g}"
    )
    # Tracks go out with DROP congestion control: a burst (rate 0) may lose frames on the way to the
    # servo, by design (a fresh-clone CI run lost 24 of 283, in runs of 2-5, the servo busier per frame
    # than before); at the recorded rate nearly none. The first frame must arrive (it starts the task's
    # clock); what the replay guarantees is the same command for every frame answered up to the first one
    # lost (above).
    # A full-suite run on a host at load ~8 lost 65 of ~300 in the burst: how many a burst loses is the
    # host's, so the burst's share is only "most of them".
    share = 0.5 if rate == "0" else 0.95
    assert start in replayed and len(common) >= share * n_images, f"frames not answered: {missing}"
    assert all(replayed[s].frame_stamp_ns == recorded[s].frame_stamp_ns for s in common)
    assert dv <= CMD_TOL and dw <= CMD_TOL


def _rewrite(src: Path, dst: Path, keep) -> None:
    """Copy the messages of ``src`` that ``keep(key, msg)`` accepts, and its attachments, to ``dst``."""
    from wmr_hil.recording.mcap_writer import McapRecorder, read_attachments

    with McapRecorder(dst) as recorder:
        for name, data in read_attachments(src).items():
            recorder.attach(name, data)
        for key, receive_ns, msg in iter_raw(src):
            if keep(key, msg):
                recorder.write(key, msg.encode(), receive_ns)


def test_a_recording_begun_mid_task_or_missing_images_still_checks(recorded_demo, tmp_path: Path) -> None:
    """A recorder started after the servo (the law's clock resumes at the recorded ServoState t), and
    one that lost every third image (those frames' recorded tracks feed the servo)."""
    from wmr_hil.nodes.replay import check_recording

    run_dir, _ = recorded_demo
    data = tomllib.loads((run_dir / "config.toml").read_text())
    late, sparse = tmp_path / "late.mcap", tmp_path / "sparse.mcap"

    first_stamp = {}
    for _key, _t, msg in iter_raw(run_dir / "run.mcap"):
        if isinstance(msg, PointTracks):
            first_stamp[msg.seq] = msg.stamp_ns
    cut = first_stamp[60]
    _rewrite(run_dir / "run.mcap", late, lambda _k, m: getattr(m, "frame_stamp_ns", m.stamp_ns) >= cut)
    _rewrite(run_dir / "run.mcap", sparse, lambda _k, m: not (isinstance(m, ImageMsg) and m.seq % 3 == 0))
    teach = str(run_dir / "teach.json")
    for path in (late, sparse):
        result = check_recording(path, data, teach)
        print(f"\n{path.name}: {result.summary()}")
        assert result.passed and result.frames_unrecorded == 0
    assert check_recording(sparse, data, teach).images_missing > 50


def test_a_polar_fov_run_replays_its_commands_exactly(tmp_path) -> None:
    """polar_fov fuses the driver's odometry: the replayed law gets the motion the live one got, as its
    version 2 ServoState says (before, it got none, and the commands replayed up to 0.16 m/s and 0.75
    rad/s off; from the recorded odometry alone, 0.011 m/s and 0.13 rad/s: samples cross in flight)."""
    from wmr_hil.messages import OdometryCode, ServoState

    run_dir = tmp_path / "run"
    proc = _cli("demo", "--scenario", "polar_fov", "--run-dir", str(run_dir), "--timeout", "30", "--record")
    assert proc.returncode == 0, proc.stderr[-3000:]
    states = [m for key, _t, m in iter_raw(run_dir / "run.mcap") if isinstance(m, ServoState)]
    measured = sum(s.odometry == OdometryCode.MEASURED for s in states)
    assert measured > 0.9 * len(states), f"{measured} of {len(states)} states say the law got odometry"
    check = _cli("replay", str(run_dir / "run.mcap"), "--check", "--cmd-tol", str(CMD_TOL))
    assert check.returncode == 0, check.stdout + check.stderr[-2000:]
    assert "PASS" in check.stdout
