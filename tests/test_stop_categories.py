"""The two kinds of stop (docs/faults.md), in simulated time: which faults cut to zero at once, which ramp.

A silent servo (killed, frozen, its router gone, every command rejected) is cut to zero by the motor
driver's watchdog at once, no ramp: stop category 0 at the command level (IEC 60204-1 style). A lost
target (and a degenerate view, an inconsistent depth ratio, the goal reached) is the servo commanding
zero at once; the driver ramps to it at a_max and alpha_max: a controlled stop (category 1 style)
whose length is bounded by max(|v|/a_max, |w|/alpha_max) <= max(v_max/a_max, w_max/alpha_max).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from wmr_hil.drivers.base_driver import BaseSettings, LoopbackBase

from wmr_hil.closed_loop.scenario import DEFAULT_POINTS
from wmr_hil.closed_loop.simulate import project_target
from wmr_hil.control.visual_servo import ServoConfig, ServoMode, VisualServo
from wmr_hil.geometry.camera import Intrinsics, m_from_pixels
from wmr_hil.kinematics.unicycle import Pose2D

CAMERA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
SETTINGS = BaseSettings(can="virtual:stops", v_max=1.0, w_max=2.0, a_max=1.0, alpha_max=4.0, cmd_timeout=0.1)
PERIOD = 1.0 / SETTINGS.rate_hz
STEP = 0.002  # s of simulated time per driver update


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _outputs(driver: LoopbackBase, clock: Clock, seconds: float, command: tuple[float, float] | None):
    """(t, v, w) of the driver's output every step, commanding every 20 ms when ``command`` is given."""
    out = []
    for i in range(round(seconds / STEP)):
        clock.t += STEP
        if command is not None and i % 10 == 0:
            driver.command(*command)
        driver.update()
        out.append((clock.t, driver.output.v, driver.output.w))
    return out


def _driving(clock: Clock) -> LoopbackBase:
    driver = LoopbackBase(SETTINGS, clock=clock)
    driver.configure()
    driver.activate()
    _outputs(driver, clock, 2.0, (0.32, 1.6))  # up to speed, turning
    assert math.isclose(driver.output.v, 0.32) and math.isclose(driver.output.w, 1.6)
    return driver


def test_a_silent_servo_is_cut_to_zero_at_once_by_the_watchdog() -> None:
    clock = Clock()
    driver = _driving(clock)
    t_last = clock.t - 9 * STEP  # the last command of the loop above went out 9 steps ago
    trace = _outputs(driver, clock, 0.5, None)
    moving = [(t, v, w) for t, v, w in trace if (v, w) != (0.0, 0.0)]
    stopped = [t for t, v, w in trace if (v, w) == (0.0, 0.0)]
    assert stopped and stopped[0] - t_last <= SETTINGS.cmd_timeout + STEP + 1e-9
    # full speed, then zero: no value in between (no ramp)
    assert all(math.isclose(v, 0.32) and math.isclose(w, 1.6) for _, v, w in moving)
    assert all(t < stopped[0] for t, _, _ in moving) and driver.timed_out
    driver.close()


def test_a_lost_target_is_a_controlled_stop_of_bounded_length() -> None:
    # The servo's side: the first view with fewer than 3 taught points commands zero, at once.
    points = np.array(DEFAULT_POINTS)
    servo = VisualServo(
        tuple(range(len(points))),
        m_from_pixels(project_target(points, Pose2D(0, 0, 0), CAMERA).uv, CAMERA),
        ServoConfig(),
    )
    img = project_target(points, Pose2D(-0.8, 0.1, 0.05), CAMERA)
    running = servo.update((0, 1, 2, 3), m_from_pixels(img.uv, CAMERA), 1.0)
    lost = servo.update((0, 1), m_from_pixels(img.uv[:2], CAMERA), 1.033)
    assert running.mode is ServoMode.RUNNING and (running.v_c, running.w_c) != (0.0, 0.0)
    assert lost.mode is ServoMode.LOST and (lost.v_c, lost.w_c) == (0.0, 0.0)
    # The driver's side: the zero command is ramped to, v at a_max and w at alpha_max.
    clock = Clock()
    driver = _driving(clock)
    t0 = clock.t
    trace = _outputs(driver, clock, 1.5, (0.0, 0.0))
    t_stop = next(t for t, v, w in trace if (v, w) == (0.0, 0.0)) - t0
    bound = max(0.32 / SETTINGS.a_max, 1.6 / SETTINGS.alpha_max)  # 0.4 s: the turn is the longer axis
    assert bound - PERIOD <= t_stop <= bound + 2 * PERIOD  # controlled: over many periods, and bounded
    speeds = [(abs(v), abs(w)) for _, v, w in trace]
    assert all(a[0] >= b[0] and a[1] >= b[1] for a, b in itertools.pairwise(speeds))  # never speeds up
    v_zero = next(t for t, v, _ in trace if v == 0.0) - t0
    assert v_zero < t_stop  # the axes ramp apart: it still turns after it stopped driving (docs/faults.md)
    worst = max(SETTINGS.v_max / SETTINGS.a_max, SETTINGS.w_max / SETTINGS.alpha_max)
    assert t_stop <= worst + 2 * PERIOD
    assert not driver.timed_out
    driver.close()
