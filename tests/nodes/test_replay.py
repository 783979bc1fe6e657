"""``wmr-hil replay --check``: a recorded simulated run is reproduced; a changed gain or detector is caught."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.sim_backends.recorded_run import record_run, run_config
from wmr_hil.config import dump_toml
from wmr_hil.nodes.replay import check_recording, main


@pytest.fixture(scope="module")
def dots_run(tmp_path_factory) -> tuple[Path, dict]:
    tmp = tmp_path_factory.mktemp("dots_run")
    data = run_config(tmp, "dots", detect_every=1)
    return record_run(tmp, data, frames=40), data


def test_the_recording_is_reproduced_with_its_stored_config(dots_run, capsys) -> None:
    path, _ = dots_run
    assert main([str(path), "--check", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    print(f"\nreplay --check (dots): {result}")
    assert result["passed"] and result["images"] == 40 and result["commands_compared"] == 40
    assert result["frames_compared"] == 40 and result["id_mismatches"] == 0
    assert result["px_max"] == 0.0 and result["v_max"] == 0.0 and result["w_max"] == 0.0


def test_a_changed_gain_fails_the_check(dots_run, tmp_path: Path, capsys) -> None:
    path, data = dots_run
    changed = {**data, "controller": {**data["controller"], "k_u": 3.0}}
    config = tmp_path / "changed.toml"
    config.write_text(dump_toml(changed))
    assert main([str(path), "--check", "--config", str(config)]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out
    result = check_recording(path, changed, None)
    assert result.px_max == 0.0 and result.v_max > 0.01  # same tracks, other commands


def test_a_changed_detector_fails_the_check(dots_run) -> None:
    path, data = dots_run
    changed = {**data, "grabber": {**data["grabber"], "threshold": 60}}  # a fixed threshold instead of Otsu
    result = check_recording(path, changed, None)
    print(f"\nfixed threshold 60 instead of Otsu: {result.summary()}")
    assert not result.passed and result.px_max > 0.0  # the centroid barely moves; the commands do


@pytest.mark.parametrize(("target", "detect_every"), [("aruco", 4), ("apriltag", 1)])
def test_marker_runs_with_and_without_klt_are_reproduced(tmp_path: Path, target: str, detect_every: int) -> None:
    data = run_config(tmp_path, target, detect_every=detect_every)
    path = record_run(tmp_path, data, frames=16)
    result = check_recording(path, data, None)
    print(f"\n{target}, detect_every {detect_every}: {result.summary()}")
    assert result.passed and result.frames_compared == 16


def test_summary_and_usage_errors(dots_run, tmp_path: Path, capsys, caplog: pytest.LogCaptureFixture) -> None:
    path, _ = dots_run
    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "wmr/rec1/camera/cam0/image" in out and "wmr/rec1/servo/cmd_vel" in out
    with pytest.raises(SystemExit) as exit_:
        main([str(tmp_path / "missing.mcap"), "--check"])
    assert exit_.value.code == 2 and f"no recording {tmp_path / 'missing.mcap'}" in caplog.text


def test_the_replayed_servo_gets_the_odometry_the_live_one_had() -> None:
    """``RecordedOdometry``: the motion between two frames from the samples the recorder received before
    the frame's command (what the live servo had when it answered), not from later ones."""
    from wmr_hil.messages import Odometry
    from wmr_hil.nodes.replay import RecordedOdometry

    ms = 1_000_000
    # the base drives 0.2 m/s; a sample every 20 ms, received 1 ms after its stamp
    samples = [(k * 20 * ms + ms, Odometry(k * 20 * ms, k + 1, 0.2 * k * 0.02, 0.0, 0.0, 0.2, 0.0)) for k in range(6)]
    track = RecordedOdometry(samples)
    assert track.increment(10 * ms, 15 * ms) is None  # the first frame has no previous one
    inc = track.increment(50 * ms, 52 * ms)  # answered at 52 ms: samples 0..2 (received 1, 21, 41 ms)
    assert inc is not None and inc.ds == pytest.approx(0.2 * 0.040)
    assert inc.dt == pytest.approx(0.040)
    late = track.increment(100 * ms, None)  # a frame whose command was lost: every sample so far
    assert late is not None and late.ds == pytest.approx(0.2 * 0.050)
