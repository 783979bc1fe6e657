"""When an operator's fault reset may run: the robot at rest, no command standing (issue 18: "fault
reset by operator command only, never automatically while a non-zero command stands"). One rule for
every protocol that has a reset: CiA 402's walk (``Cia402Base.reset_fault``) and AgileX's 0x441."""

from __future__ import annotations

from typing import TYPE_CHECKING

from wmr_hil.errors import CommandError
from wmr_hil.kinematics.limits import Twist2D

if TYPE_CHECKING:
    from wmr_hil.drivers.base_driver import OdometrySample

#: The measured twist (m/s, rad/s) under which the robot stands, for the operator's fault reset: a real
#: drive's velocity actual jitters about zero at rest, and 1 cm/s is ten steps of 0x606C's 0.1 r/min
#: (1 mm/s at r = 0.1 m) yet far below a moving robot.
STANDSTILL = Twist2D(0.01, 0.02)


def refuse_unless_at_rest(
    target: Twist2D, output: Twist2D, sample: OdometrySample | None, stale: bool
) -> None:
    """CommandError while a non-zero command stands (the watchdog zeroes a stale one after cmd_timeout),
    while the driver's ramped output is not yet zero (the drives, enabled again, would take it at
    once: a wheel jumping to a speed nobody commands), or while fresh feedback shows the robot moving
    faster than ``STANDSTILL`` (the drives still ramp down). Stale feedback does not refuse: a silent
    drive completes no cycle, and the reset finds out."""
    if target.v != 0.0 or target.w != 0.0:
        raise CommandError("fault reset refused: a non-zero command stands; command zero first")
    if output.v != 0.0 or output.w != 0.0:
        raise CommandError(
            f"fault reset refused: the driver's output is still ramping down ({output.v:+.3f} m/s, "
            f"{output.w:+.3f} rad/s); try again once it is zero"
        )
    if sample is not None and not stale:
        v, w = sample.twist.v, sample.twist.w
        if abs(v) > STANDSTILL.v or abs(w) > STANDSTILL.w:
            raise CommandError(
                f"fault reset refused: the robot still moves ({v:+.3f} m/s, {w:+.3f} rad/s); wait until it stands"
            )
