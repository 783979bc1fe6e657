"""The teach baseline (issue 16 item 3): its motion rule alone, and ``wmr-hil teach`` driving it end to end.

End to end on loopback as tests/nodes/test_station_stop.py runs the robot: ``wmr-hil router``,
``wmr-hil sim-base`` and ``wmr-hil base`` on the demo's config (the CAN bus over Zenoh), then
``wmr-hil teach`` in this process with the simulated camera rendering at the simulated base's true
pose: it drives the baseline itself, stores n* in the teach file, and leaves the robot at the goal.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wmr_hil.errors import ConfigError
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact
from wmr_hil.teach import BaselineSettings, baseline_step, relative_pose


def test_the_baseline_stops_where_it_should_within_its_speed_and_never_past() -> None:
    settings = BaselineSettings()
    dt = 0.02
    for start_theta in (0.0, 0.05, -0.08):
        pose, v = Pose2D(0.0, 0.0, start_theta), 0.0
        for stop in (*settings.stops, 0.0):
            for _ in range(2000):
                step = baseline_step(settings, stop, pose, v, dt)
                assert abs(step.v) <= settings.speed / math.cos(0.1) + 1e-12 and abs(step.w) <= settings.w_max
                assert abs(step.v - v) <= settings.accel * dt + 1e-12  # ramped
                v = step.v
                if step.arrived:
                    break
                pose = integrate_unicycle_exact(pose, step.v, step.w, dt)
                assert min(settings.stops) - settings.stop_tolerance <= pose.x <= settings.stop_tolerance
            assert step.arrived and abs(pose.x - stop) <= settings.stop_tolerance
            v = 0.0
        assert abs(pose.theta) < abs(start_theta) + 1e-9  # the heading is held toward the goal's


def test_the_stops_and_the_bounds() -> None:
    assert BaselineSettings(baseline=0.3, views=3).stops == pytest.approx((-0.1, -0.2, -0.3))
    for key, value in (("baseline", 2.0), ("speed", 0.0), ("views", 0), ("views", 1.5), ("odometry_timeout", -1)):
        with pytest.raises(ConfigError, match=rf"\[teach\] {key}"):
            BaselineSettings(**{key: value})


def test_relative_pose_is_the_pose_in_the_origin_frame() -> None:
    origin = Pose2D(1.0, 2.0, 0.5)
    ahead = Pose2D(1.0 + math.cos(0.5), 2.0 + math.sin(0.5), 0.6)
    rel = relative_pose(origin, ahead)
    assert (rel.x, rel.y, rel.theta) == pytest.approx((1.0, 0.0, 0.1))


def _spawn(verb: str, config: Path, log: Path) -> subprocess.Popen:
    with open(log, "w") as err:
        return subprocess.Popen(
            [sys.executable, "-m", "wmr_hil.cli", verb, "--config", str(config)],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


def _stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM the processes, the last started first, and wait for each (SIGKILL after 15 s)."""
    for proc in reversed(procs):
        proc.terminate()
    for proc in procs:
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_teach_drives_the_baseline_and_stores_n_star(tmp_path: Path) -> None:
    from wmr_hil import topics
    from wmr_hil.closed_loop.scenario import scenario_from_dict
    from wmr_hil.config import load_toml, section
    from wmr_hil.geometry.planar import plane_from_points, points_in_current_frame
    from wmr_hil.messages import TruePose
    from wmr_hil.nodes.demo import Demo, DemoSettings, demo_scenario_dict
    from wmr_hil.nodes.teach import main as teach
    from wmr_hil.teach import load_teach
    from wmr_hil.transport import ZenohSettings, open_session

    data = demo_scenario_dict()
    data["start"] = {"x": -0.4, "y": 0.1, "theta": 0.1}  # the robot stands at the goal to be taught
    config = Demo(scenario_from_dict(data), data, tmp_path, DemoSettings()).prepare()
    settings = load_toml(config)
    procs = [_spawn("router", config, tmp_path / "router.log")]
    time.sleep(0.3)
    procs += [_spawn(verb, config, tmp_path / f"{verb}.log") for verb in ("sim-base", "base")]
    poses: list[TruePose] = []
    try:
        name = settings["robot"]["name"]
        with open_session(section(ZenohSettings, settings, "zenoh")) as session:
            session.declare_subscriber(
                topics.true_pose(name), lambda s: poses.append(TruePose.decode(s.payload.to_bytes()))
            )
            out = tmp_path / "taught.json"
            status = teach(["--config", str(config), "--pose", "start", "--frames", "30", "--out", str(out)])
            assert status == 0, [p.read_text()[-2000:] for p in tmp_path.glob("*.log")]
        taught = load_teach(out)
        assert taught.n_star is not None
        start = data["start"]
        seen_from = points_in_current_frame(np.array(data["target"]["points"]), start["x"], start["y"], start["theta"])
        n_true, d_true = plane_from_points(seen_from)
        angle = math.degrees(math.acos(min(1.0, abs(float(np.dot(taught.n_star.n_star, n_true))))))
        assert angle <= max(3.0 * taught.n_star.std_deg, 1.0)
        assert taught.n_star.d_star == pytest.approx(d_true, rel=0.05)
        assert taught.n_star.views == 2
        # it went back the baseline and came to the goal again (the simulated base's truth)
        xs = [relative_pose(Pose2D(start["x"], start["y"], start["theta"]), Pose2D(p.x, p.y, p.theta)) for p in poses]
        assert min(p.x for p in xs) < -0.28 and max(abs(p.y) for p in xs) < 0.05
        assert math.hypot(xs[-1].x, xs[-1].y) < 0.03
    finally:
        _stop_all(procs)


def test_teach_without_a_robot_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from wmr_hil.nodes.teach import main as teach

    config = tmp_path / "robot.toml"
    config.write_text(
        "[target]\npoints = [[2.0, 0.3, 0.2], [2.0, -0.3, 0.25], [2.0, 0.05, -0.3], [2.0, -0.2, -0.2]]\n"
        '[grabber]\nbackend = "sim"\n[zenoh]\nconnect = ["tcp/127.0.0.1:9"]\n'
    )
    assert teach(["--config", str(config), "--frames", "3", "--out", str(tmp_path / "t.json")]) == 1
    assert "--no-baseline" in capsys.readouterr().err
    assert not (tmp_path / "t.json").exists()


class _FakeDrive:
    """A base on a unicycle: ``set`` twists are integrated per odometry read; ``stop_after`` reads,
    the odometry stops coming; ``drift`` m/s sideways (a slipping wheel)."""

    def __init__(self, stop_after: int | None = None, drift: float = 0.0) -> None:
        self.pose, self.twist, self.reads = Pose2D(0.5, -0.2, 0.3), (0.0, 0.0), 0
        self.stop_after, self.drift = stop_after, drift
        self.last = time.monotonic()
        self.sets: list[tuple[float, float]] = []

    def set(self, v: float, w: float) -> None:
        self.twist = (v, w)
        self.sets.append((v, w))

    def odometry(self):
        from wmr_hil.messages import Odometry

        now = time.monotonic()
        dt, self.last = now - self.last, now
        self.reads += 1
        if self.stop_after is not None and self.reads > self.stop_after:
            return Odometry(0, self.reads, self.pose.x, self.pose.y, self.pose.theta, 0.0, 0.0), 1.0
        v, w = self.twist
        p = integrate_unicycle_exact(self.pose, v, w, dt)
        side = self.drift * dt
        self.pose = Pose2D(p.x - side * math.sin(p.theta), p.y + side * math.cos(p.theta), p.theta)
        return Odometry(0, self.reads, self.pose.x, self.pose.y, self.pose.theta, v, w), 0.0


#: What a grab gives, as far as drive_baseline reads it.
_VIEW = type("View", (), {"frames": 30, "pixel_std": 0.1})()


def _fast() -> BaselineSettings:
    return BaselineSettings(speed=0.5, accel=2.0, settle=0.0)


def test_the_baseline_grabs_a_view_at_each_stop_and_returns() -> None:
    from wmr_hil.nodes.teach import drive_baseline

    drive, grabbed = _FakeDrive(), []
    views = drive_baseline(drive, _fast(), lambda at: grabbed.append(at) or _VIEW)  # type: ignore[arg-type]
    assert [round(v.pose.x, 2) for v in views] == [-0.15, -0.3] and len(grabbed) == 2
    assert all(abs(v.pose.y) < 0.01 for v in views)
    origin = Pose2D(0.5, -0.2, 0.3)
    back = relative_pose(origin, drive.pose)
    assert math.hypot(back.x, back.y) <= _fast().stop_tolerance + 1e-3 and drive.sets[-1] == (0.0, 0.0)


@pytest.mark.parametrize(
    ("drive", "message"),
    [(_FakeDrive(stop_after=20), "odometry stopped"), (_FakeDrive(drift=0.4), "left the baseline")],
)
def test_the_baseline_stops_the_robot_and_fails_when_unsafe(drive: _FakeDrive, message: str) -> None:
    from wmr_hil.errors import WmrError
    from wmr_hil.nodes.teach import drive_baseline

    with pytest.raises(WmrError, match=message):
        drive_baseline(drive, _fast(), lambda at: _VIEW)  # type: ignore[arg-type]
    assert drive.sets[-1] == (0.0, 0.0)  # stopped at once (BaselineDrive.close puts zero again after)


def test_no_odometry_is_refused_without_moving(monkeypatch: pytest.MonkeyPatch) -> None:
    import wmr_hil.nodes.teach as node

    class Silent(_FakeDrive):
        def odometry(self):
            return None

    monkeypatch.setattr(node, "ODOMETRY_WAIT", 0.2)
    drive = Silent()
    with pytest.raises(ConfigError, match="no-baseline"):
        node.drive_baseline(drive, _fast(), lambda at: _VIEW)  # type: ignore[arg-type]
    assert all(s == (0.0, 0.0) for s in drive.sets)
