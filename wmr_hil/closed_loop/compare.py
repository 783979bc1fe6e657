"""``wmr-hil sim --compare``: the faithful law (27) against ``polar_fov`` on the same start poses.

Both laws run the whole measurement chain under the same realistic settings (``realistic``: a 30 Hz
control period, 0.5 px pixel noise, 5 % focal-length error, the scenario's v/w saturation, and the
robot's actuator: 1 m/s^2 and 4 rad/s^2 ramps, 0.05 s motor lag, one frame of latency) and the same
seed, so the rows differ only by the law. ``ideal`` is the same without noise, miscalibration or
actuator (the scenario's own [sim] actuator is kept).
Each target of COMPARE_TARGETS can be run: the scenario's own and ``grid16``, a larger, denser one.

What this is not: an evaluation of the deployed path. ``realistic`` holds n* at its prior by default
(``known_normal``), which the servo never does, and the seven starts are the ones the law was tuned
on. ``wmr-hil sim --sweep`` (``wmr_hil.closed_loop.sweep``) is that evaluation: random cases, other
targets and cameras, through the scenario path unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wmr_hil.closed_loop.scenario import Scenario, actuator_model
from wmr_hil.closed_loop.simulate import SimResult, run_closed_loop, summary
from wmr_hil.control.settings import law_params_for_camera
from wmr_hil.geometry.estimate import NormalPolicy
from wmr_hil.kinematics.unicycle import Pose2D

#: 0.5-1.6 m from the goal, behind-left and behind-right, one with a 0.45 rad heading; all see the
#: whole target with the default 20 px margin at t = 0 (the built-in start (-1, 0.3, 0.3) does not:
#: one point is at u = 646 px, outside a 640 px image).
COMPARE_STARTS = (
    Pose2D(-0.5, 0.0, 0.0),
    Pose2D(-1.0, 0.3, 0.1),
    Pose2D(-1.5, 0.5, 0.0),
    Pose2D(-1.2, -0.6, 0.2),
    Pose2D(-0.8, 0.8, -0.3),
    Pose2D(-1.0, -0.8, 0.3),
    Pose2D(-1.4, -0.5, 0.45),
)
COMPARE_LAWS = ("fang2002", "polar_fov")

#: A larger, denser target for the precision the small default wall cannot give (docs/regulator.md):
#: 16 dots in a 0.8 m x 0.6 m grid on the same wall, point 0 at its top left.
GRID16_POINTS = tuple((2.0, y, z) for y in (0.4, 0.4 / 3, -0.4 / 3, -0.4) for z in (0.3, 0.1, -0.1, -0.3))

#: Per target: its points (None: the scenario's own) and the polar_fov noise model measured at the goal
#: with 0.5 px (standard deviation of one view's theta and s, ``polar_state_filter``).
COMPARE_TARGETS: dict[str, tuple[tuple[tuple[float, float, float], ...] | None, dict[str, float]]] = {
    "scenario": (None, {}),
    "grid16": (GRID16_POINTS, {"theta_noise": 0.013, "s_noise": 0.003}),
}


#: The robot's actuator as the multi-process run has it: the driver's ramps (wmr_hil.drivers.base_driver
#: defaults), the simulated base's motor lag and one frame of command latency at 30 Hz.
REALISTIC_ACTUATOR = {"a_max": 1.0, "alpha_max": 4.0, "motor_tau": 0.05, "latency_periods": 1}


def realistic(scenario: Scenario, duration: float = 20.0, known_normal: bool = True, actuator: bool = True) -> Scenario:
    """``scenario`` at 30 Hz with 0.5 px noise and 5 % intrinsics error, for ``duration`` seconds, and
    (``actuator``) the ramps, motor lag and latency of ``REALISTIC_ACTUATOR``.

    known_normal: hold n* at the scenario's prior instead of re-estimating it from views. With 0.5 px
    of noise the held-n* belief of ``geometry.estimate`` can settle on a wrong normal (about 20 deg off
    for the default wall), which biases theta by ~0.2 rad for either law; this isolates the laws.
    """
    sim = dataclasses.replace(
        scenario.sim, control_period=1.0 / 30.0, pixel_noise=0.5, intrinsics_error=0.05, duration=duration
    )
    if actuator:
        sim = dataclasses.replace(sim, **REALISTIC_ACTUATOR)  # type: ignore[arg-type]
    servo = scenario.servo
    if known_normal:
        servo = dataclasses.replace(servo, normal=dataclasses.replace(servo.normal, min_translation=math.inf))
        assert isinstance(servo.normal, NormalPolicy)
    return dataclasses.replace(scenario, sim=sim, servo=servo)


def ideal(scenario: Scenario, duration: float = 20.0) -> Scenario:
    """``scenario`` at 30 Hz without pixel noise or intrinsics error (saturation kept), for ``duration`` s."""
    sim = dataclasses.replace(
        scenario.sim, control_period=1.0 / 30.0, pixel_noise=0.0, intrinsics_error=0.0, duration=duration
    )
    return dataclasses.replace(scenario, sim=sim)


def with_law(scenario: Scenario, law: str, target: str = "scenario") -> Scenario:
    """``scenario`` driven by ``law``: its own gains if it is the scenario's law, else the defaults; with
    ``target`` (a key of COMPARE_TARGETS) its points and, for polar_fov, its noise model."""
    points, noise = COMPARE_TARGETS[target]
    params = dict(scenario.servo.law_params) if law == scenario.servo.law else {}
    if law == "polar_fov":
        params.update(noise)
    if points is not None:
        scenario = dataclasses.replace(scenario, target_points=np.array(points))
        params.pop("fov_y_min", None)  # the bounds come from the camera, not from the target
    sv = scenario.servo
    believed = scenario.camera.scaled(1.0 + scenario.sim.intrinsics_error)
    params = law_params_for_camera(law, params, believed, sv.v_max, sv.w_max, actuator_model(scenario.sim))
    return dataclasses.replace(scenario, servo=dataclasses.replace(scenario.servo, law=law, law_params=params))


@dataclass(frozen=True)
class CompareRow:
    law: str
    start: Pose2D
    result: SimResult
    target: str = "scenario"

    @property
    def summary(self) -> dict[str, object]:
        return summary(self.result)


def compare_laws(
    scenario: Scenario,
    starts: Sequence[Pose2D] = COMPARE_STARTS,
    laws: Sequence[str] = COMPARE_LAWS,
    targets: Sequence[str] = ("scenario",),
) -> list[CompareRow]:
    """Run every law from every start on every target (``scenario`` as given: apply ``realistic`` or
    ``ideal`` first if wanted)."""
    rows = []
    for target in targets:
        for pose in starts:
            for law in laws:
                run = dataclasses.replace(with_law(scenario, law, target), start=pose)
                rows.append(CompareRow(law, pose, run_closed_loop(run), target))
    return rows


def markdown_table(rows: Sequence[CompareRow]) -> str:
    """One line per (start, law): time to tolerance, final errors, visibility, peak |v| and |w|."""
    if not rows:
        return ""
    sim = rows[0].result.scenario.sim
    head = (
        f"| target | start (x, y, theta) | law | time to {sim.tol_position * 100:g} cm / "
        f"{math.degrees(sim.tol_angle):.2g} deg | final e_t (mm) | final e_o (deg) | "
        "target visible throughout | peak abs v (m/s) | peak abs w (rad/s) |"
    )
    lines = [head, "|" + "---|" * 9]
    for row in rows:
        s = row.summary
        t = s["time_to_tolerance"]
        visible = "yes" if s["target_visible"] else f"no (min {s['min_points_visible']} points)"
        lines.append(
            f"| {row.target} | ({row.start.x:g}, {row.start.y:g}, {row.start.theta:g}) | {row.law} | "
            f"{'not within ' + format(s['duration'], '.0f') + ' s' if t is None else format(t, '.1f') + ' s'} | "
            f"{float(s['e_t_norm']) * 1000:.1f} | {math.degrees(abs(float(s['e_o']))):.2f} | {visible} | "
            f"{float(s['peak_v']):.2f} | {float(s['peak_w']):.2f} |"
        )
    return "\n".join(lines)


def plot_comparison(rows: Sequence[CompareRow], path: str | Path, start: Pose2D | None = None) -> None:
    """PNG of both laws' runs from ``start`` (default: the first start in ``rows``)."""
    from wmr_hil.closed_loop.plot import plot_trace

    start = start if start is not None else rows[0].start
    chosen = [r for r in rows if r.start == start and r.target == rows[0].target]
    sim = chosen[0].result.scenario.sim
    plot_trace(
        [r.result.trace for r in chosen],
        chosen[0].result.scenario.target_points,
        path,
        title=f"start ({start.x:g}, {start.y:g}, {start.theta:g}), target {rows[0].target}: "
        f"{1 / sim.control_period:.0f} Hz, {sim.pixel_noise:g} px noise, {sim.intrinsics_error:.0%} intrinsics error"
        + (
            f", ramps {sim.a_max:g}/{sim.alpha_max:g}, lag {sim.motor_tau:g} s, delay {sim.command_delay:.3g} s"
            if sim.actuated
            else ""
        ),
        labels=[r.law for r in chosen],
    )
