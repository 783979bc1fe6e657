"""A simulated base that speaks drivers/wmr_base.dbc on a python-can bus, like the real drive electronics.

Each ``step(dt)``:

1. reads the command frames queued on the bus; a frame with a bad checksum, or whose rolling counter
   does not advance by 1..max_counter_jump (1: exactly +1) from the last accepted frame, is rejected
   and counted (``RejectedCmds`` in BASE_STATUS); a rejected frame's counter never becomes the
   reference (a forger's frame would re-synchronise the check to its own sequence), so after a lost
   frame every frame is rejected until the command timeout starts a new sequence;
2. without a valid command for ``cmd_timeout`` it stops (state TIMEOUT, CmdTimeout set), as a real
   drive does when the host goes silent; Enable = 0 stops and disables it;
3. moves each axis with a first-order motor lag (time constant ``motor_tau``), integrated exactly
   over the step: y(t+dt) = u + (y - u) exp(-dt/tau);
4. integrates its true pose from the realised twist (exact arc), and the encoders, which count
   that true motion through the odometry error model (odometry_*: 1 % radius and track errors and
   wheel slip by default, ``kinematics.odometry``), quantised to ``encoder_counts_per_unit`` counts
   per metre (drive) or radian (steer, wheel) (3 and 4 are ``SimMotion``, which every protocol's
   simulated base shares);
5. sends the feedback frames at ``feedback_rate_hz`` and BASE_STATUS at ``status_rate_hz``.

No I/O but its bus and no clock of its own: time is the sum of the steps.

Protocols: ``wmr-hil sim-base`` simulates the base of [base] ``protocol``, the same key the driver
reads. ``SIM_BASES`` maps it to "module:Class" (a ``SimulatedBase``), imported on first use
(``sim_base_class``); [sim_base] holds what every simulated base shares (the motors, encoders, rates,
the command timeout), each protocol's own keys are its table [sim_base.<protocol>]::

    wmr      wmr_hil.sim_backends.sim_base:SimBase          drivers/wmr_base.dbc (this module)
    cia402   wmr_hil.sim_backends.sim_cia402:SimCia402Base  simulated CiA 402 wheel drives
    agilex   wmr_hil.sim_backends.sim_agilex:SimAgilexBase  a simulated AgileX base
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import can
import numpy as np
from wmr_hil.drivers.base_driver import NoOptions, load_registered, protocol_tables
from wmr_hil.drivers.can_protocol import BaseProtocol, DriveState, counter_accepted

from wmr_hil.config import section
from wmr_hil.errors import MessageError
from wmr_hil.kinematics.drive import DriveKind, DriveKinematics, Twist
from wmr_hil.kinematics.odometry import EXACT_ODOMETRY, OdometryErrorModel, measured_arc
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact

log = logging.getLogger(__name__)

ORIGIN = Pose2D(0.0, 0.0, 0.0)

#: [base] protocol -> the simulated base speaking it, "module:Class"; its own keys are [sim_base.<protocol>]
SIM_BASES: dict[str, str] = {
    "wmr": "wmr_hil.sim_backends.sim_base:SimBase",
    "cia402": "wmr_hil.sim_backends.sim_cia402:SimCia402Base",
    "agilex": "wmr_hil.sim_backends.sim_agilex:SimAgilexBase",
}


#: [sim_base]'s odometry_* keys of encoders that count the true motion (a test of a protocol's counting).
EXACT_ENCODERS: dict[str, float] = {
    "odometry_radius_error": 0.0,
    "odometry_track_error": 0.0,
    "odometry_slip": 0.0,
    "odometry_slip_turn": 0.0,
}


@dataclass(frozen=True)
class SimBaseSettings:
    """[sim_base]: the simulated base. Times in seconds, rates in Hz."""

    can: str = "zenoh:can0"
    kinematics: str = "synchro"
    wheel_radius: float = 0.1
    track_width: float = 0.5
    motor_tau: float = 0.05
    encoder_counts_per_unit: float = 5000.0  # per m (drive) or rad (steer, wheel)
    cmd_timeout: float = 0.2
    max_counter_jump: int = 1  # a jump of 2-3 is a lost frame or a second sender: refused (issue 17)
    feedback_rate_hz: float = 100.0
    status_rate_hz: float = 10.0
    step_hz: float = 500.0  # the node's step rate
    pose_rate_hz: float = 100.0  # TruePose publishing rate of the node
    # The encoders' error model (kinematics.odometry): relative radius and track errors, slip per
    # sqrt(m) of wheel travel and per sqrt(rad) turned, the slip's seed. All 0: exact odometry.
    odometry_radius_error: float = 0.01
    odometry_track_error: float = 0.01
    odometry_slip: float = 0.005
    odometry_slip_turn: float = 0.01
    odometry_seed: int = 0

    def __post_init__(self) -> None:
        if self.kinematics not in tuple(DriveKind):
            raise ValueError(f"kinematics must be one of {[k.value for k in DriveKind]}, got {self.kinematics!r}")
        for name in (
            "motor_tau",
            "encoder_counts_per_unit",
            "cmd_timeout",
            "feedback_rate_hz",
            "status_rate_hz",
            "step_hz",
            "pose_rate_hz",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 1 <= self.max_counter_jump <= 15:
            raise ValueError("max_counter_jump must be in 1..15")
        self.drive_kinematics()
        try:
            self.odometry_error()
        except ValueError as err:
            raise ValueError(f"odometry_{err}") from err

    def drive_kinematics(self) -> DriveKinematics:
        return DriveKinematics(DriveKind(self.kinematics), self.wheel_radius, self.track_width)

    def odometry_error(self) -> OdometryErrorModel:
        """The odometry_* keys as the encoders' error model."""
        return OdometryErrorModel(
            self.odometry_radius_error, self.odometry_track_error, self.odometry_slip, self.odometry_slip_turn
        )

    def motion(self, start: Pose2D) -> SimMotion:
        """The shared motion of a simulated base with these motors and encoders, from ``start``."""
        return SimMotion(self.drive_kinematics(), self.motor_tau, start, self.odometry_error(), self.odometry_seed)


@dataclass
class SimBaseStats:
    accepted: int = 0
    rejected_checksum: int = 0
    rejected_counter: int = 0
    rejected_other: int = 0
    timeouts: int = 0
    feedback_sent: int = 0
    send_errors: int = 0

    @property
    def rejected(self) -> int:
        return self.rejected_checksum + self.rejected_counter + self.rejected_other


class SimulatedBase(ABC):
    """What ``wmr-hil sim-base`` steps, whatever the protocol: ``step(dt)`` reads the bus, moves and
    reports; ``pose`` is the true pose in F* (what the simulated camera renders from), ``timed_out``
    whether it stopped for want of commands, ``stats`` counts ``accepted``, ``rejected`` and
    ``send_errors`` (the process's Health)."""

    #: the dataclass of the protocol's own table [sim_base.<protocol>], whose fields are its keys
    settings_type: ClassVar[type[Any]] = NoOptions
    pose: Pose2D
    stats: Any

    @classmethod
    @abstractmethod
    def from_settings(cls, bus: can.BusABC, settings: SimBaseSettings, options: Any, start: Pose2D) -> SimulatedBase:
        """The simulated base on ``bus`` from [sim_base] and its table ``options`` (a ``settings_type``)."""

    @abstractmethod
    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds."""

    @property
    @abstractmethod
    def timed_out(self) -> bool:
        """Stopped because no valid command came for its command timeout."""


def sim_base_class(protocol: str) -> type[SimulatedBase]:
    """The simulated base of [base] ``protocol``, imported now; ConfigError if unknown or not installed."""
    return load_registered(SIM_BASES, protocol, "[base] protocol", SimulatedBase)


def sim_base_settings(data: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> SimBaseSettings:
    """[sim_base]'s shared keys from ``data`` with ``overrides``; its protocols' tables are ``sim_options``'s."""
    flat, _ = protocol_tables(data, "sim_base", SIM_BASES)
    return section(SimBaseSettings, {"sim_base": flat}, "sim_base", overrides)


def sim_options(protocol: str, data: Mapping[str, Any]) -> Any:
    """[sim_base.<protocol>] of ``data`` as the simulated base's ``settings_type``."""
    cls = sim_base_class(protocol)
    _, tables = protocol_tables(data, "sim_base", SIM_BASES)
    table = f"sim_base.{protocol}"
    return section(cls.settings_type, {table: tables.get(protocol, {})}, table)


class SimMotion:
    """The motion every simulated base shares, whatever it speaks: two axes (``DriveKinematics``) each
    following its target with a first-order motor lag (time constant ``motor_tau``), integrated
    exactly over a step, y(t+dt) = u + (y - u) exp(-dt/tau); the true pose from the realised twist
    (exact arc); the axes' true positions (m or rad); and the distance travelled and angle turned by
    the base. The encoders count the TRUE motion through ``odometry_error`` (``kinematics.odometry``'s
    error model: radius and track errors, slip drawn from ``seed``): ``encoder_counts`` quantises the
    axis positions they measured, ``measured_distance``/``measured_turned`` are what wheel odometers
    built on them report. The default error model is exact: they count the true motion."""

    def __init__(
        self,
        kinematics: DriveKinematics,
        motor_tau: float,
        start: Pose2D = ORIGIN,
        odometry_error: OdometryErrorModel = EXACT_ODOMETRY,
        seed: int = 0,
    ) -> None:
        self.kinematics = kinematics
        self.motor_tau = motor_tau
        self.pose = start
        self.twist = Twist(0.0, 0.0)
        self.target = (0.0, 0.0)  # the axes' commanded speeds
        self.distance = 0.0  # arc length travelled, m (signed)
        self.turned = 0.0  # heading change, rad
        self.measured_distance = 0.0  # the same as the encoders measure them
        self.measured_turned = 0.0
        self.odometry_error = odometry_error
        self._rng = np.random.default_rng(seed)
        self._speed = [0.0, 0.0]
        self._position = [0.0, 0.0]  # true axis positions, m or rad
        self._measured = [0.0, 0.0]  # axis positions as the encoders count them

    @property
    def axis_speeds(self) -> tuple[float, float]:
        return self._speed[0], self._speed[1]

    def set_twist(self, v: float, w: float) -> None:
        """Command the twist (v, w): the axes' targets through the kinematics."""
        self.target = self.kinematics.axes_from_twist(v, w)

    def move(self, dt: float) -> None:
        """Advance the motors, the pose and the positions by ``dt`` s."""
        if dt == 0:
            return
        decay = math.exp(-dt / self.motor_tau)
        mean = []
        for i, u in enumerate(self.target):
            y0 = self._speed[i]
            # integral of u + (y0 - u) exp(-t/tau) over [0, dt]
            travelled = u * dt + (y0 - u) * self.motor_tau * (1.0 - decay)
            self._position[i] += travelled
            self._speed[i] = u + (y0 - u) * decay
            mean.append(travelled / dt)
        realised = self.kinematics.twist_from_axes(mean[0], mean[1])
        self.pose = integrate_unicycle_exact(self.pose, realised.v, realised.w, dt)
        self.distance += realised.v * dt
        self.turned += realised.w * dt
        self.twist = self.kinematics.twist_from_axes(self._speed[0], self._speed[1])
        if self.odometry_error == EXACT_ODOMETRY:  # bit for bit the true positions
            self._measured = list(self._position)
            self.measured_distance, self.measured_turned = self.distance, self.turned
            return
        ds, dtheta = measured_arc(self.odometry_error, self.kinematics, realised.v * dt, realised.w * dt, self._rng)
        for i, d in enumerate(self.kinematics.axes_from_twist(ds, dtheta)):  # linear: displacements too
            self._measured[i] += d
        self.measured_distance += ds
        self.measured_turned += dtheta

    def encoder_counts(self, counts_per_unit: float) -> tuple[int, int]:
        """The axes' encoders: the positions they measured quantised to whole counts (``counts_per_unit``
        per m or rad)."""
        return math.floor(self._measured[0] * counts_per_unit), math.floor(self._measured[1] * counts_per_unit)


class SimBase(SimulatedBase):
    """The simulated drive on ``bus``; ``pose`` is the true pose in F*, ``twist`` the realised twist."""

    @classmethod
    def from_settings(cls, bus: can.BusABC, settings: SimBaseSettings, options: Any, start: Pose2D) -> SimBase:
        return cls(bus, settings, start)

    def __init__(
        self,
        bus: can.BusABC,
        settings: SimBaseSettings,
        start: Pose2D = ORIGIN,
        protocol: BaseProtocol | None = None,
    ) -> None:
        self.bus = bus
        self.settings = settings
        self.kinematics = settings.drive_kinematics()
        self.protocol = protocol or BaseProtocol(self.kinematics.kind)
        self.stats = SimBaseStats()
        self.t = 0.0
        self.motion = settings.motion(start)
        self.state = DriveState.DISABLED
        self.faults: tuple[str, ...] = ()
        self._last_counter: int | None = None
        self._last_command_t: float | None = None
        self._timed_out = True
        self._fb_counter = 0
        self._status_counter = 0
        self._next_feedback = 0.0
        self._next_status = 0.0

    @property
    def timed_out(self) -> bool:
        return self._timed_out

    @property
    def pose(self) -> Pose2D:
        return self.motion.pose

    @property
    def twist(self) -> Twist:
        return self.motion.twist

    @property
    def axis_speeds(self) -> tuple[float, float]:
        return self.motion.axis_speeds

    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        self._receive()
        self._check_timeout()
        self.motion.move(dt)
        self.t += dt
        self._report()

    def _receive(self) -> None:
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as err:
                log.warning("CAN receive failed: %s", err)
                return
            if msg is None:
                return
            if msg.arbitration_id == self.protocol.command_id and not msg.is_error_frame:
                self._on_command(msg)

    def _reject(self, why: str) -> None:
        if self.stats.rejected <= 10:
            log.warning("rejected command frame: %s", why)

    def _on_command(self, msg: can.Message) -> None:
        try:
            cmd = self.protocol.decode_command(msg)
        except MessageError as err:
            if "checksum" in str(err):
                self.stats.rejected_checksum += 1
            else:
                self.stats.rejected_other += 1
            self._reject(str(err))
            return
        if not counter_accepted(self._last_counter, cmd.counter, self.settings.max_counter_jump):
            self.stats.rejected_counter += 1
            self._reject(f"counter {cmd.counter} after {self._last_counter}")
            return  # never re-synchronised on a rejected frame: only the timeout starts a new sequence
        self._last_counter = cmd.counter
        self.stats.accepted += 1
        self._last_command_t = self.t
        if cmd.clear_fault:
            self.faults = ()
        if not cmd.enable or self.faults:
            self.motion.target = (0.0, 0.0)
            self.state = DriveState.FAULT if self.faults else DriveState.DISABLED
        else:
            self.motion.target = (cmd.a, cmd.b)
            self.state = DriveState.ENABLED
        self._timed_out = False

    def _check_timeout(self) -> None:
        last = self._last_command_t
        if self._timed_out or (last is not None and self.t - last <= self.settings.cmd_timeout):
            return
        self._timed_out = True
        self.stats.timeouts += 1
        self.motion.target = (0.0, 0.0)
        self._last_counter = None  # the next host frame starts a new sequence
        if self.state is DriveState.ENABLED:
            self.state = DriveState.TIMEOUT
        log.warning("no valid command for %.3f s: stopping", self.settings.cmd_timeout)

    def encoder_counts(self) -> tuple[int, int]:
        """The encoders' readings: true positions quantised to whole counts."""
        return self.motion.encoder_counts(self.settings.encoder_counts_per_unit)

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
            cpu = self.settings.encoder_counts_per_unit
            for axis, speed, counts in zip("ab", self.motion.axis_speeds, self.encoder_counts(), strict=True):
                raw = round(counts / cpu / self.protocol.position_scale(axis))
                self._send(self.protocol.encode_feedback(axis, speed, raw, self._fb_counter))
            self._fb_counter = (self._fb_counter + 1) % 16
            self.stats.feedback_sent += 1
        if self.t >= self._next_status:
            self._next_status = max(self._next_status + 1.0 / self.settings.status_rate_hz, self.t)
            msg = self.protocol.encode_status(
                self.state,
                cmd_timeout=self._timed_out,
                faults=self.faults,
                rejected_cmds=self.stats.rejected,
                counter=self._status_counter,
            )
            self._status_counter = (self._status_counter + 1) % 16
            self._send(msg)
