"""``wmr-hil bench faults``: the judging of a trial (pure), and the CI subset on the running stack.

The live test asserts what the code guarantees, counted in frames on the wire: after the servo is
killed, frozen or its camera killed, at most cmd_timeout x rate_hz (+ the commands in flight) non-zero
wheel command frames reach the bus, then zero ones only; a flood of bad payloads at a standing robot
moves nothing and crashes nothing. Never a wall-clock bound.
"""

from __future__ import annotations

import math

import pytest
from wmr_hil.drivers.base_driver import BaseSettings

from wmr_hil.nodes import fault_bench
from wmr_hil.nodes.fault_bench import Fault, Trial, WireFrame, judge, summarize, table

T0 = 1_000_000_000_000
#: Non-zero frames the driver may still send after its last command: the watchdog's cmd_timeout at
#: rate_hz, plus one frame per command still in flight (the ring of two) and the one being sent.
WATCHDOG_FRAMES = math.ceil(BaseSettings().cmd_timeout * BaseSettings().rate_hz) + 3


class _Wire:
    def __init__(self, frames: list[WireFrame]) -> None:
        self.frames = frames

    def snapshot(self, kind: str, since_ns: int, until_ns: int | None = None) -> list[WireFrame]:
        return [f for f in self.frames if f.kind == kind and since_ns <= f.stamp_ns < (until_ns or 2**63)]


def _cmds(zeros: list[bool]) -> list[WireFrame]:
    return [WireFrame(T0 + 20_000_000 * (k + 1), "cmd", z, 1) for k, z in enumerate(zeros)]


def _fault(judge_as: str = "cmd") -> Fault:
    return Fault("x", lambda run: None, judge=judge_as)


def test_a_cut_is_timed_and_counted_from_the_injection() -> None:
    trial = judge(_fault(), _Wire(_cmds([False] * 4 + [True] * 10)), T0, T0 + 10**9, None, {}, True)  # type: ignore[arg-type]
    assert (trial.ms_to_zero, trial.frames_to_zero, trial.stays_zero) == (100.0, 4, True)


def test_a_non_zero_frame_after_the_first_zero_one_is_not_staying_zero() -> None:
    trial = judge(_fault(), _Wire(_cmds([False, True, True, False, True])), T0, T0 + 10**9, None, {}, True)  # type: ignore[arg-type]
    assert trial.stays_zero is False and trial.frames_to_zero == 1


def test_never_zero_and_the_load_gap() -> None:
    assert judge(_fault(), _Wire(_cmds([False] * 5)), T0, T0 + 10**9, None, {}, True).ms_to_zero is None  # type: ignore[arg-type]
    frames = [*_cmds([False] * 3), WireFrame(T0 + 160_000_000, "cmd", False, 1)]  # a 100 ms hole: 5 periods
    trial = judge(_fault("load"), _Wire(frames), T0, T0 + 10**9, None, {}, True)  # type: ignore[arg-type]
    assert trial.max_gap_periods == 5.0


def test_the_table_has_one_row_per_fault() -> None:
    trials = [
        Trial("SIGKILL servo", ms, 3, True, None, None, {"base": "no valid command"}, ramp_frames=0, stop="cut")
        for ms in (80, 90, 100)
    ]
    rows = summarize(trials)
    assert rows[0]["ms_to_zero"] == [80, 90, 100] and rows[0]["frames_to_zero_max"] == 3
    assert "| SIGKILL servo | cut: no ramp | 80/90/100 | <= 3 | yes | — | — | base: no valid command |" in table(rows)


def _ramp(start: float, step: float, hold: int = 3) -> list[WireFrame]:
    """Frames at the commanded speed, then ramping down by ``step`` per frame (as the driver's ramp)."""
    speeds = [start] * hold
    while speeds[-1] - step > 1e-9:
        speeds.append(speeds[-1] - step)
    speeds.append(0.0)
    return [WireFrame(T0 + 20_000_000 * (k + 1), "cmd", v == 0.0, 1, v, v * 5) for k, v in enumerate(speeds)]


def test_a_controlled_stop_shows_its_ramp_and_a_cut_none() -> None:
    # from 0.32 m/s at a_max 1 m/s^2, 50 Hz: 0.02 m/s a frame, 15 frames between 0.32 and 0
    trial = judge(_fault(), _Wire(_ramp(0.32, 0.02)), T0, T0 + 10**9, True, {}, True)  # type: ignore[arg-type]
    assert trial.ramp_frames == 15 and trial.frames_to_zero == 3 + 15 and trial.stays_zero
    cut = judge(_fault(), _Wire(_cmds([False] * 4 + [True] * 10)), T0, T0 + 10**9, None, {}, True)  # type: ignore[arg-type]
    assert cut.ramp_frames == 0
    rows = summarize([Trial("target lost", 300.0, 18, True, True, ramp_frames=15, stop="controlled")])
    assert "| target lost | controlled: ramp 15-15 frames | 300/300/300 |" in table(rows)


def test_every_fault_names_its_stop_and_the_payload_count_is_an_option() -> None:
    every = fault_bench.faults(quick=False)
    stops = {f.name: f.stop for f in every}
    assert set(stops.values()) <= {"cut", "controlled", "the base's", "none"}
    assert stops["target lost (out of view)"] == "controlled"
    assert stops["camera unplugged (its files gone)"] == "cut"
    assert stops["SIGKILL sim-base"] == "cut" and stops["SIGKILL base"] == "the base's"
    names = [f.name for f in fault_bench.faults(quick=False, payloads=100_000)]
    assert "bad payloads while driving (100000/topic)" in names
    assert "bad payloads while stopped (2000/topic)" in {f.name for f in every}
    assert "bad payloads while stopped (300/topic)" in {f.name for f in fault_bench.faults(quick=True) if f.quick}


def test_the_link_faults_judge_the_first_frame_after_and_are_offered_only_on_socketcan(capsys) -> None:
    """Nothing reaches the wire while the link is lost: the row says whether a non-zero frame did all
    the same, and whether the first one after the link was back was zero (never a stale command)."""
    link = next(f for f in fault_bench.faults(quick=False) if f.link)
    frames = [
        *_cmds([False] * 3),
        WireFrame(T0 + 2 * 10**9, "cmd", True, 1),
        WireFrame(T0 + 2 * 10**9 + 1, "cmd", False, 1),
    ]
    t_lost, t_back = T0 + 70_000_000, T0 + 10**9
    good = judge(link, _Wire(frames), T0, t_back, True, {}, True, t_injected=t_lost)  # type: ignore[arg-type]
    assert (good.first_after_zero, good.nonzero_frames, good.stays_zero) == (True, 0, True)
    stale = [*frames[:3], WireFrame(T0 + 2 * 10**9, "cmd", False, 1)]
    bad = judge(link, _Wire(stale), T0, t_back, True, {}, True, t_injected=t_lost)  # type: ignore[arg-type]
    assert bad.first_after_zero is False and not bad.stays_zero
    rows = summarize([good, good])
    assert "0 non-zero frames on the wire while lost; the first one after: zero | — | yes | resumes" in table(rows)
    assert "NOT zero" in table(summarize([bad]))
    names = {f.name for f in fault_bench.faults(quick=False)}
    assert {"CAN interface down/up (vcan0)", "CAN tx queue full (ENOBUFS, vcan0)"} <= names
    assert {"SIGKILL robot (composed)", "SIGSTOP/SIGCONT robot (composed)", "SIGKILL sim-base (composed)"} <= names
    if fault_bench.link_missing() is not None:  # this host: a skip line naming why, and nothing run
        assert fault_bench.run_fault_bench(only="CAN ") == 0
        out = capsys.readouterr().out
        assert out.startswith("skipped: CAN interface down/up (vcan0), CAN tx queue full (ENOBUFS, vcan0): ")


class _Publisher:
    def __init__(self, sent: dict[str, list[bytes]], key: str) -> None:
        self.sent, self.key = sent, key

    def put(self, payload: bytes) -> None:
        self.sent.setdefault(self.key, []).append(payload)

    def undeclare(self) -> None:
        pass


def test_a_flood_puts_n_payloads_per_topic_in_batches_and_marks_its_forged_poses(monkeypatch) -> None:
    import threading
    from types import SimpleNamespace

    from wmr_hil import topics

    monkeypatch.setattr(fault_bench, "FLOOD_BATCH", 400)
    sent: dict[str, list[bytes]] = {}
    wire = SimpleNamespace(_lock=threading.Lock(), commands=[], tracks=[], forged=set())
    run = SimpleNamespace(
        session=SimpleNamespace(declare_publisher=lambda key: _Publisher(sent, key)),
        wire=wire,
        demo=SimpleNamespace(robot="r1"),
        flood_s=None,
        flood_started_ns=None,
    )
    fault_bench._flood(run, 1001)  # type: ignore[arg-type]
    assert sorted(sent) == sorted(
        [topics.cmd_vel("r1"), topics.tracks("r1", "cam0"), topics.true_pose("r1"), topics.can_bus("r1", "can0")]
    )
    assert all(len(p) == 1001 for p in sent.values())
    assert wire.forged == set(sent[topics.true_pose("r1")]) and run.flood_s is not None
    assert run.flood_started_ns is not None


def test_the_image_sequence_shows_the_target_then_nothing_then_fails_then_recovers(tmp_path) -> None:
    """The camera faults' source through the real opencv backend: what ``show`` points at is what
    the next frame reads, and a picture that is gone is a DeviceError the camera process waits out."""
    from wmr_hil.drivers.opencv_camera import OpenCvCamera

    from wmr_hil.errors import DeviceError
    from wmr_hil.nodes.demo import demo_scenario_dict

    data = demo_scenario_dict()
    images = fault_bench.ImageSequence(tmp_path / "images")
    images.prepare(data)
    assert data["grabber"]["backend"] == "opencv"
    assert data["grabber"]["opencv"]["source"] == str(images.source)
    camera = OpenCvCamera(str(images.source))
    with camera:
        assert camera.image_count == fault_bench.SEQUENCE_FRAMES
        dots = camera.grab().image
        assert dots.min() < 60 < dots.max()  # dark dots on the board
        images.show("away.png")
        away = camera.grab().image
        assert away.min() == away.max()  # background only: no point in view
        images.show("gone.png")
        with pytest.raises(DeviceError):
            camera.grab()
        images.show("view.png")
        assert (camera.grab().image == dots).all()


def test_payload_generators_give_bounded_bytes() -> None:
    import random

    rng = random.Random(1)
    assert all(len(p) < 300 for p in fault_bench.random_payloads(200, rng))
    assert len(fault_bench.mutated([b"\x01" * 50], 100, rng)) == 100


@pytest.mark.slow
def test_the_ci_subset_cuts_within_the_watchdog_in_frames_and_stays_zero(tmp_path) -> None:
    chosen = [f for f in fault_bench.faults(quick=True) if f.quick]
    assert {f.name for f in chosen} >= {"SIGKILL servo", "SIGSTOP/SIGCONT servo", "SIGKILL camera"}
    for fault in chosen:
        trial = fault_bench.run_trial(tmp_path, fault, 0)
        assert trial.ms_to_zero is not None, trial
        assert trial.stays_zero, trial
        assert trial.frames_to_zero is not None and trial.frames_to_zero <= WATCHDOG_FRAMES, trial
        assert trial.note == "", trial  # no process but the one at fault exited
        if fault.recover is not None:
            assert trial.recovered, trial
        assert "base" in trial.logged, trial  # the driver said why the wheels stopped


@pytest.mark.slow
def test_the_target_lost_ramps_and_the_camera_unplugged_cuts(tmp_path) -> None:
    """The two camera faults on the image-sequence camera, counted in frames: a lost target is a
    controlled stop (the driver's ramp over several frames, at most max(v_max/a_max, w_max/alpha_max)
    of them), an unplugged camera the watchdog's cut (no ramp); both stay zero and resume."""
    s = BaseSettings()
    ramp_bound = math.ceil(max(s.v_max / s.a_max, s.w_max / s.alpha_max) * s.rate_hz) + 1
    chosen = {f.name: f for f in fault_bench.faults(quick=False) if f.images}
    lost = fault_bench.run_trial(tmp_path, chosen["target lost (out of view)"], 0)
    assert lost.ms_to_zero is not None and lost.stays_zero and lost.recovered, lost
    assert lost.ramp_frames is not None and fault_bench.RAMP_FRAMES <= lost.ramp_frames <= ramp_bound, lost
    assert lost.logged.get("servo", "").startswith("mode lost"), lost
    unplugged = fault_bench.run_trial(tmp_path, chosen["camera unplugged (its files gone)"], 0)
    assert unplugged.ms_to_zero is not None and unplugged.stays_zero and unplugged.recovered, unplugged
    assert unplugged.ramp_frames is not None and unplugged.ramp_frames < fault_bench.RAMP_FRAMES, unplugged
    assert unplugged.exited == [], unplugged
    assert "camera failing" in unplugged.logged.get("camera", ""), unplugged
