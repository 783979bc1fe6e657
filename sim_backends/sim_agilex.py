"""A simulated AgileX base: drivers/agilex.dbc on a python-can bus, as a Scout's controller answers.

Each ``step(dt)``:

1. reads the frames queued on the bus: 0x421 selects the control mode (the base powers up in
   ``start_mode``, standby by default as the manual says; in "rc" the remote control holds it and
   0x421 is ignored), 0x111 sets the twist to drive but only in CAN command mode with the vehicle
   normal and no fault (in standby the base answers nothing but 0x421, as the manual says; such
   frames are counted as rejected; in CAN command mode every 0x111 counts as the host heard, for the
   timeout), 0x441 clears the injected errors;
2. without a 0x111 for [sim_base] cmd_timeout it stops and sets the high-level communication error bit
   (0x0200). The real base's timeout is 500 ms per the Scout 2.0 manual (table 3.4), which does not
   say what the base then does nor which bit it sets: stopping and this bit are this simulation's
   reading; leaving CAN command mode also stops it;
3. moves with the motor lag and the exact-arc pose of every simulated base (``SimMotion``), the twist
   through [sim_base] kinematics;
4. sends 0x221 (the realised twist) and 0x311 (the wheel odometers: the travel of each side, distance
   -/+ heading x track_width / 2, floored to whole mm as an encoder counts) at [sim_base]
   feedback_rate_hz, and 0x211 (state, mode, battery, errors, rolling count) at status_rate_hz; the
   real base sends them every 20, 20 and 100 ms.

``pose`` is the true pose, what ``wmr-hil sim-base`` publishes for the simulated camera. No I/O but
its bus and no clock of its own: time is the sum of the steps.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import can
from wmr_hil.drivers.agilex import (
    CTRL_MODE_CONFIG_ID,
    ERROR_BITS,
    MOTION_COMMAND_ID,
    STATE_RESET_CONFIG_ID,
    TIMEOUT_BIT,
    AgilexProtocol,
    ControlMode,
    VehicleState,
)
from wmr_hil.sim_backends.sim_base import ORIGIN, SimBaseSettings, SimulatedBase

from wmr_hil.errors import ConfigError, MessageError
from wmr_hil.kinematics.drive import Twist
from wmr_hil.kinematics.unicycle import Pose2D

log = logging.getLogger(__name__)

START_MODES = {"standby": ControlMode.STANDBY, "can": ControlMode.CAN, "rc": ControlMode.RC}


@dataclass(frozen=True)
class SimAgilexSettings:
    """[sim_base.agilex]: what the simulated AgileX base adds to [sim_base]."""

    start_mode: str = "standby"  # "standby" (power-up, the manual) | "can" | "rc" (the remote control holds it)
    battery_voltage: float = 25.0  # V reported in 0x211 (a Scout's pack: 22 V protection, 29.2 V full)

    def __post_init__(self) -> None:
        if self.start_mode not in START_MODES:
            raise ConfigError(
                f"[sim_base.agilex] start_mode must be one of {list(START_MODES)}, got {self.start_mode!r}"
            )
        if not 0 <= self.battery_voltage <= 6553.5:
            raise ConfigError("[sim_base.agilex] battery_voltage must be in [0, 6553.5] V")


@dataclass
class SimAgilexStats:
    accepted: int = 0  # 0x111 driven
    rejected: int = 0  # undecodable frames, and 0x111 outside CAN command mode
    mode_changes: int = 0
    timeouts: int = 0
    feedback_sent: int = 0
    send_errors: int = 0


class SimAgilexBase(SimulatedBase):
    """The simulated AgileX base on ``bus``; ``pose`` the true pose in F*, ``twist`` the realised twist."""

    settings_type = SimAgilexSettings

    @classmethod
    def from_settings(cls, bus: can.BusABC, settings: SimBaseSettings, options: Any, start: Pose2D) -> SimAgilexBase:
        return cls(bus, settings, options, start)

    def __init__(
        self,
        bus: can.BusABC,
        settings: SimBaseSettings,
        options: SimAgilexSettings | None = None,
        start: Pose2D = ORIGIN,
        protocol: AgilexProtocol | None = None,
    ) -> None:
        self.bus = bus
        self.settings = settings
        self.options = options or SimAgilexSettings()
        self.kinematics = settings.drive_kinematics()
        self.protocol = protocol or AgilexProtocol()
        self.stats = SimAgilexStats()
        self.t = 0.0
        self.motion = settings.motion(start)
        self.mode = START_MODES[self.options.start_mode]
        self.vehicle_state = VehicleState.NORMAL
        self.error_code = 0
        self._last_command_t: float | None = None
        self._timed_out = True
        self._count = 0
        self._next_feedback = 0.0
        self._next_status = 0.0

    @property
    def pose(self) -> Pose2D:
        return self.motion.pose

    @property
    def twist(self) -> Twist:
        return self.motion.twist

    @property
    def timed_out(self) -> bool:
        return self._timed_out

    def inject(self, *, error_code: int | None = None, vehicle_state: VehicleState | None = None) -> None:
        """Set error bits or the vehicle state, as a fault on the real base would (tests, the bench).
        Any error but the timeout bit, or a vehicle state other than normal, stops the base."""
        if error_code is not None:
            self.error_code = error_code
        if vehicle_state is not None:
            self.vehicle_state = vehicle_state
        if not self._may_drive():
            self.motion.target = (0.0, 0.0)

    def odometers_mm(self) -> tuple[int, int]:
        """Each side's travel as its encoder measured it (``SimMotion``'s error model), distance -/+
        heading x track / 2, floored to whole mm."""
        half_track = 0.5 * self.kinematics.track_width
        left = self.motion.measured_distance - self.motion.measured_turned * half_track
        right = self.motion.measured_distance + self.motion.measured_turned * half_track
        return math.floor(left * 1000.0), math.floor(right * 1000.0)

    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        self._receive()
        self._check_timeout()
        self.motion.move(dt)
        self.t += dt
        self._report()

    def _may_drive(self) -> bool:
        faults = self.error_code & ~ERROR_BITS[TIMEOUT_BIT]
        return self.mode is ControlMode.CAN and self.vehicle_state is VehicleState.NORMAL and not faults

    def _receive(self) -> None:
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as err:
                log.warning("CAN receive failed: %s", err)
                return
            if msg is None:
                return
            if msg.is_error_frame:
                continue
            try:
                if msg.arbitration_id == CTRL_MODE_CONFIG_ID:
                    self._on_mode(self.protocol.decode_control_mode(msg))
                elif msg.arbitration_id == MOTION_COMMAND_ID:
                    self._on_motion(msg)
                elif msg.arbitration_id == STATE_RESET_CONFIG_ID and self.protocol.decode_error_clear(msg) == 0:
                    self.error_code = 0
            except MessageError as err:
                self.stats.rejected += 1
                if self.stats.rejected <= 10:
                    log.warning("rejected frame %#x: %s", msg.arbitration_id, err)

    def _on_mode(self, mode: int) -> None:
        if self.mode is ControlMode.RC:
            return  # the remote control has priority (the manual's 3.3.1)
        if mode not in (ControlMode.STANDBY, ControlMode.CAN, ControlMode.UART):
            self.stats.rejected += 1
            return
        if mode != self.mode:
            self.mode = ControlMode(mode)
            self.stats.mode_changes += 1
            log.info("control mode %s", self.mode.name)
        if self.mode is not ControlMode.CAN:
            self.motion.target = (0.0, 0.0)

    def _on_motion(self, msg: can.Message) -> None:
        command = self.protocol.decode_motion_command(msg)
        if self.mode is not ControlMode.CAN:
            self.stats.rejected += 1  # standby answers only 0x421
            return
        # The host is heard, fault or not: the timeout is of the communication, the fault of the base.
        self._last_command_t = self.t
        if self._timed_out:
            self._timed_out = False
            self.error_code &= ~ERROR_BITS[TIMEOUT_BIT]
        if not self._may_drive():
            self.stats.rejected += 1  # a fault keeps the wheels still
            return
        self.stats.accepted += 1
        self.motion.set_twist(command.linear, command.angular)

    def _check_timeout(self) -> None:
        last = self._last_command_t
        if self._timed_out or (last is not None and self.t - last <= self.settings.cmd_timeout):
            return
        self._timed_out = True
        self.stats.timeouts += 1
        self.motion.target = (0.0, 0.0)
        self.error_code |= ERROR_BITS[TIMEOUT_BIT]
        log.warning("no motion command (0x111) for %.3f s: stopping", self.settings.cmd_timeout)

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError as err:
            self.stats.send_errors += 1
            if self.stats.send_errors <= 10:
                log.warning("CAN send failed: %s", err)

    def _report(self) -> None:
        if self.t >= self._next_feedback:
            self._next_feedback = max(self._next_feedback + 1.0 / self.settings.feedback_rate_hz, self.t)
            twist = self.motion.twist
            self._send(self.protocol.encode_motion_state(twist.v, twist.w))
            self._send(self.protocol.encode_odometry(*self.odometers_mm()))
            self.stats.feedback_sent += 1
        if self.t >= self._next_status:
            self._next_status = max(self._next_status + 1.0 / self.settings.status_rate_hz, self.t)
            msg = self.protocol.encode_system_state(
                int(self.vehicle_state), int(self.mode), self.options.battery_voltage, self.error_code, self._count
            )
            self._count = (self._count + 1) % 256
            self._send(msg)
