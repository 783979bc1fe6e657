"""Who may drive the robot: the servo, teleop (a ROS 2 Twist) or nobody (a stop). Pure: no I/O, no clock.

The motor driver takes VelocityCommand from one topic, ``topics.cmd_vel``, and validates every one
(``wmr-hil base``'s CommandInput: decode checks, then the driver's limits). The servo publishes
there on every camera frame, whatever its mode (a zero command when lost, degenerate or at the
goal). The arbiter decides what the ROS 2 side's Twist may do, and publishes its decision on the
same topic as a VelocityCommand, so it passes the driver's validation like any other command:

1. A stop wins over everything. A station's ``stop`` mode request (``topics.control(robot,
   "mode")``, which the robot's access control accepts only from a commander) latches it until a
   ``run`` request: teleop is refused, and a zero command is published at every ``tick``. The
   latch is ``station_stop.StopLatch``, the rule the motor driver holds the same requests by.
2. The servo comes next: while it publishes (a command or a state seen within ``servo_quiet`` s),
   teleop is refused and counted; the servo's own commands go to the driver directly.
3. Teleop drives when nothing above holds: each valid Twist becomes one command, saturated by the
   one policy (``kinematics.limits.saturate_twist`` into ``v_max``, ``w_max``, the [base] limits).
   A Twist that is not finite, not planar (linear y/z, angular x/y) or beyond the wire's range
   (``messages.MAX_ABS_V``/``MAX_ABS_W``) is refused, counted, never forwarded.
4. Timeout to zero: ``teleop_timeout`` s after teleop's last Twist a zero command is published
   once (teleop is then idle; the driver's own ``cmd_timeout`` would stop it too).

The arbiter does not hold the servo: the motor driver does (wmr_hil/station_stop.py). It latches
the same ``stop`` request and, while it stands, drives every command it accepts as zero, the
servo's included; the arbiter's zeros are then only what the ROS 2 side sees sent.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

from wmr_hil.errors import ConfigError
from wmr_hil.kinematics.limits import saturate_twist
from wmr_hil.messages import MAX_ABS_V, MAX_ABS_W
from wmr_hil.ros2 import Twist
from wmr_hil.station_stop import StopLatch


class Driver(Enum):
    """Who drives the robot now."""

    NOBODY = "nobody"
    SERVO = "servo"
    TELEOP = "teleop"
    STOP = "stop"


class Decision(NamedTuple):
    """A command to publish on the driver's topic: (v_c, w_c), and who it is for."""

    v_c: float
    w_c: float
    driver: Driver


@dataclass(frozen=True)
class ArbitrationSettings:
    """[ros2] keys of the arbitration (s, m/s, rad/s)."""

    teleop_timeout: float = 0.5
    servo_quiet: float = 0.5
    v_max: float = 1.0
    w_max: float = 2.0

    def __post_init__(self) -> None:
        for name in ("teleop_timeout", "servo_quiet"):
            value = getattr(self, name)
            if not 0.05 <= value <= 5.0:
                raise ConfigError(f"[ros2] {name} must be within 0.05..5 s, got {value}")
        if not 0 < self.v_max <= MAX_ABS_V or not 0 < self.w_max <= MAX_ABS_W:
            raise ConfigError(f"[ros2] v_max, w_max must be within (0, {MAX_ABS_V}], (0, {MAX_ABS_W}]")


class Arbiter:
    """The rules of the module docstring; every method takes ``now`` (s, monotonic)."""

    def __init__(self, settings: ArbitrationSettings) -> None:
        self.settings = settings
        self.latch = StopLatch()
        self.refused: Counter[str] = Counter()  # reason -> teleop Twists refused
        self._servo_seen: float | None = None
        self._teleop_seen: float | None = None

    @property
    def stopped(self) -> bool:
        return self.latch.held

    def driver(self, now: float) -> Driver:
        if self.stopped:
            return Driver.STOP
        if self._servo_seen is not None and now - self._servo_seen < self.settings.servo_quiet:
            return Driver.SERVO
        if self._teleop_seen is not None:
            return Driver.TELEOP
        return Driver.NOBODY

    def on_servo(self, now: float) -> None:
        """The servo published (a command or a state)."""
        self._servo_seen = now
        self._teleop_seen = None  # teleop must start again once the servo is quiet

    def on_mode(self, mode: str, now: float) -> Decision | None:
        """A station's mode request: "stop" latches the stop (a zero command at once), "run" lifts it."""
        change = self.latch.on_request(mode)
        if change is None:
            self.refused[f"unknown mode {mode[:16]!r}"] += 1
            return None
        if change.held:
            self._teleop_seen = None
            return Decision(0.0, 0.0, Driver.STOP)
        return None

    def on_teleop(self, twist: Twist, now: float) -> Decision | None:
        """A teleop Twist: the command to publish, or None (counted in ``refused`` by reason)."""
        values = tuple(twist)
        reason = ""
        if not all(math.isfinite(x) for x in values):
            reason = "not finite"
        elif any(abs(x) > 1e-9 for x in (twist.linear_y, twist.linear_z, twist.angular_x, twist.angular_y)):
            reason = "not planar (linear y/z or angular x/y set)"
        elif abs(twist.linear_x) > MAX_ABS_V or abs(twist.angular_z) > MAX_ABS_W:
            reason = "beyond the wire's range"
        else:
            driver = self.driver(now)
            if driver is Driver.STOP:
                reason = "stopped"
            elif driver is Driver.SERVO:
                reason = "the servo is driving"
        if reason:
            self.refused[reason] += 1
            return None
        self._teleop_seen = now
        limited = saturate_twist(twist.linear_x, twist.angular_z, self.settings.v_max, self.settings.w_max)
        return Decision(limited.v, limited.w, Driver.TELEOP)

    def tick(self, now: float) -> Decision | None:
        """The periodic decision: zero while stopped; one zero when teleop timed out."""
        if self.stopped:
            return Decision(0.0, 0.0, Driver.STOP)
        if self._teleop_seen is not None and now - self._teleop_seen >= self.settings.teleop_timeout:
            self._teleop_seen = None
            return Decision(0.0, 0.0, Driver.NOBODY)
        return None
