"""Teleop's side of who drives the robot: a ROS 2 Twist in, teleop's commands out. Pure: no I/O, no clock.

Who may drive, when, and what wins is decided where the motors are: the motor driver's command
gate (wmr_hil/command_gate.py) and its stop latch (wmr_hil/station_stop.py). In order:

1. **A station's stop** beats everything: the driver latches ``stop`` (``topics.control(robot,
   "mode")``, which the robot's access control accepts only from a commander) until ``run`` and
   drives every command it accepts as zero, the servo's and teleop's alike.
2. **The servo while it is servoing**: its commands without the idle mark drive; teleop's are
   refused meanwhile, counted and logged once per episode by the driver.
3. **Teleop when the servo is idle**: no goal, converged, not converged, stopped by its envelope
   (its commands then carry ``command_gate.IDLE_MARK``), or not running (no servo-role token, or
   no active command for ``command_gate.HOLD_NS``).

The bridge holds the teleop role (``command_gate.TeleopRole``) and turns teleop's Twists into
VelocityCommands on the driver's own command topic; the ``Arbiter`` here is what the bridge itself
decides before the driver does:

- **validation**: a Twist that is not finite, not planar (linear y/z, angular x/y) or beyond the
  wire's range (``messages.MAX_ABS_V``/``MAX_ABS_W``) is refused, counted, never forwarded; a valid
  one is saturated by the one policy (``kinematics.limits.saturate_twist`` into ``v_max``,
  ``w_max``, the [base] limits; the driver limits it again).
- **held, then timeout to zero**: teleop_twist_keyboard publishes on a key press and Nav2 at its
  controller's rate, slower than the driver's ``cmd_timeout`` (0.1 s) may allow between two
  commands; so the bridge sends teleop's last command again at every ``tick`` (its ``rate_hz``)
  until ``teleop_timeout`` s after the Twist, then one zero command, then nothing (teleop idle).
  ROS's twist_mux and Nav2's velocity smoother time out the same way.
- **the stop, mirrored**: the bridge latches the same requests by the same rule
  (``station_stop.StopLatch``): while held, teleop's Twists are refused and a zero command is sent
  at every tick, so what the ROS side sees sent is what the driver drives.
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
    """What teleop's side commands now."""

    NOBODY = "nobody"
    TELEOP = "teleop"
    STOP = "stop"


class Decision(NamedTuple):
    """A command to publish on the driver's topic: (v_c, w_c), and who it is for."""

    v_c: float
    w_c: float
    driver: Driver


@dataclass(frozen=True)
class ArbitrationSettings:
    """[ros2] teleop_timeout (s) and the [base] limits (m/s, rad/s)."""

    teleop_timeout: float = 0.5
    v_max: float = 1.0
    w_max: float = 2.0

    def __post_init__(self) -> None:
        if not 0.05 <= self.teleop_timeout <= 5.0:
            raise ConfigError(f"[ros2] teleop_timeout must be within 0.05..5 s, got {self.teleop_timeout}")
        if not 0 < self.v_max <= MAX_ABS_V or not 0 < self.w_max <= MAX_ABS_W:
            raise ConfigError(f"[ros2] v_max, w_max must be within (0, {MAX_ABS_V}], (0, {MAX_ABS_W}]")


class Arbiter:
    """The rules of the module docstring; every method takes ``now`` (s, monotonic)."""

    def __init__(self, settings: ArbitrationSettings) -> None:
        self.settings = settings
        self.latch = StopLatch()
        self.refused: Counter[str] = Counter()  # reason -> teleop Twists refused
        self.last_refused = ""  # why the last teleop Twist was refused ("": it was not)
        self._teleop_seen: float | None = None
        self._held: Decision | None = None  # teleop's last command, sent again until the timeout

    @property
    def stopped(self) -> bool:
        return self.latch.held

    def driver(self, now: float) -> Driver:
        if self.stopped:
            return Driver.STOP
        if self._teleop_seen is not None and now - self._teleop_seen < self.settings.teleop_timeout:
            return Driver.TELEOP
        return Driver.NOBODY

    def on_mode(self, mode: str, now: float) -> Decision | None:
        """A station's mode request: "stop" latches the stop (a zero command at once), "run" lifts it."""
        change = self.latch.on_request(mode)
        if change is None:
            self.refused[f"unknown mode {mode[:16]!r}"] += 1
            return None
        if change.held:
            self._teleop_seen = self._held = None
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
        elif self.stopped:
            reason = "stopped"
        self.last_refused = reason
        if reason:
            self.refused[reason] += 1
            return None
        self._teleop_seen = now
        limited = saturate_twist(twist.linear_x, twist.angular_z, self.settings.v_max, self.settings.w_max)
        self._held = Decision(limited.v, limited.w, Driver.TELEOP)
        return self._held

    def forget_teleop(self) -> None:
        """Teleop's last command is not sent again (the router was lost: a stop Twist put meanwhile never
        came, so what is held may be what teleop no longer wants); teleop drives again by a new Twist."""
        self._teleop_seen = self._held = None

    def tick(self, now: float) -> Decision | None:
        """The periodic decision: zero while stopped; teleop's last command again until
        ``teleop_timeout`` after its Twist, then one zero; None when teleop is idle."""
        if self.stopped:
            return Decision(0.0, 0.0, Driver.STOP)
        if self._teleop_seen is None:
            return None
        if now - self._teleop_seen >= self.settings.teleop_timeout:
            self._teleop_seen = self._held = None
            return Decision(0.0, 0.0, Driver.NOBODY)
        return self._held
