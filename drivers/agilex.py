"""The AgileX base protocol (Scout, Scout Mini, Tracer; Hunter and Ranger in part): drivers/agilex.dbc.

An AgileX base is a complete base with its own motor drivers: the host sends a twist, the base reports
its state, its measured twist and its wheel odometers. Classic CAN 2.0B at 500 kbit/s, 11-bit ids,
big-endian (Motorola) signals, no checksum (protocol v2)::

    0x111 MOTION_COMMAND      host -> base  linear 0.001 m/s (mm/s), angular 0.001 rad/s, lateral, steering (int16)
    0x421 CTRL_MODE_CONFIG    host -> base  control mode: 0 standby, 1 CAN command, 2 serial
    0x441 STATE_RESET_CONFIG  host -> base  clear errors: 0 all
    0x211 SYSTEM_STATE        base -> host  vehicle state, control mode, battery 0.1 V, 16-bit error code, count
    0x221 MOTION_STATE        base -> host  the measured twist, as 0x111
    0x311 ODOMETRY            base -> host  left and right wheel odometers, int32 mm

Source: westonrobot/ugv_sdk, src/protocol_v2/agilex_protocol_v2.h (ids, frame structs: every 16- and
32-bit field high byte first) and src/protocol_v2/agilex_msg_parser_v2.c (DecodeCanFrameV2 and
EncodeCanFrameV2: signedness and scales), include/ugv_sdk/details/interface/agilex_types.h (the enums)
and agilex_message.h (the error masks); units, periods and the base's command timeout from the Scout 2.0
user manual v1.3.0 in the same repository (docs/protocol_v2, section 3.3.1). tests/drivers/
test_agilex_protocol.py checks each frame's bytes against values worked out from those functions.

What the public sources leave open, and what this module does about it:

* The base's own command timeout: the manual's table 3.4 gives 0x111 a receive timeout of 500 ms, but
  says nothing of what the base does then; the simulated base stops (``sim_backends/sim_agilex.py``),
  and the host never relies on it: its own watchdog ([base] cmd_timeout) sends zeros first.
* The error word: ugv_sdk reads bytes 4-5 of 0x211 as one big-endian 16-bit word and names its bits
  (0x0100 motor driver, 0x0200 high-level communication, 0x0001 battery fault, 0x0002 battery warning,
  0x0004 RC signal loss, 0x0008-0x0040 motor 1-4 communication, 0x0080 steer encoder); the Scout
  manual's table 3.2 puts battery fault, battery warning and RC loss in bits 0-2 of byte 4. The SDK's
  reading is followed (it is the code that runs against the bases); any bit set that it does not name
  is still reported, as ``ErrorBit<n>``, so no fault goes unseen whichever table is right.
* How the bits weigh: which bits stop the base is not documented. Here the battery warning and the RC
  signal loss (a base driven without its remote control may well report it) are logged, not faults;
  the high-level communication bit is read as the base's own command timeout (``cmd_timeout``); every
  other bit, an emergency stop or a system exception is a fault (health ERROR).
* Rounding: ugv_sdk truncates (``(int16_t)(v * 1000)``); this driver rounds to the nearest unit, a
  difference below 0.5 mm/s or 0.5 mrad/s.

Hunter (Ackermann) takes a steering angle (bytes 6-7) rather than an angular rate, and Ranger has motion
modes (0x141); this driver sends the twist (linear, angular) with lateral and steering 0, which is what
ugv_sdk's ScoutBase and TracerBase send (SetMotionCommand); a Hunter needs the steering mapping added.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any, NamedTuple

import can
import cantools
import cantools.database
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from wmr_hil.drivers.base_driver import ORIGIN, BaseSettings, BusDriver, WheelFeedback
from wmr_hil.drivers.can_protocol import BaseStatus, DriveState, wrap_position_raw
from wmr_hil.drivers.reset_rule import refuse_unless_at_rest

from wmr_hil.errors import ConfigError, DeviceError, MessageError
from wmr_hil.kinematics.drive import DriveKind, DriveKinematics
from wmr_hil.kinematics.unicycle import Pose2D

log = logging.getLogger(__name__)

DBC_PATH = Path(__file__).with_name("agilex.dbc")
BIT_RATE = 500_000  # bit/s, every AgileX base (the manual's 3.3.1)
COMMAND_PERIOD = 0.020  # s, 0x111 as the manual's table 3.4 sends it (ugv_sdk: at 50 Hz or more)
BASE_COMMAND_TIMEOUT = 0.5  # s, the manual's receive timeout of 0x111 (what the base then does: not stated)

MOTION_COMMAND_ID = 0x111
SYSTEM_STATE_ID = 0x211
MOTION_STATE_ID = 0x221
ODOMETRY_ID = 0x311
CTRL_MODE_CONFIG_ID = 0x421
STATE_RESET_CONFIG_ID = 0x441

#: The 16-bit error word of 0x211 (bytes 4-5, big-endian): ugv_sdk's SYSTEM_ERROR_*_MASK, as signals.
ERROR_BITS: dict[str, int] = {
    "BatteryFault": 0x0001,
    "BatteryWarning": 0x0002,
    "RcSignalLoss": 0x0004,
    "Motor1CommError": 0x0008,
    "Motor2CommError": 0x0010,
    "Motor3CommError": 0x0020,
    "Motor4CommError": 0x0040,
    "SteerEncoderError": 0x0080,
    "MotorDriverError": 0x0100,
    "HlCommError": 0x0200,
}
#: Bits that are logged, not faults (see the module's text), and the one read as the base's timeout.
WARNING_BITS = frozenset({"BatteryWarning", "RcSignalLoss"})
TIMEOUT_BIT = "HlCommError"


class ControlMode(IntEnum):
    """AgxControlMode (agilex_types.h)."""

    STANDBY = 0
    CAN = 1
    UART = 2
    RC = 3


class VehicleState(IntEnum):
    """AgxVehicleState (agilex_types.h)."""

    NORMAL = 0
    ESTOP = 1
    EXCEPTION = 2


class SystemState(NamedTuple):
    """A decoded 0x211. ``vehicle_state`` and ``control_mode`` stay plain ints: a value no enum names
    is reported, not refused."""

    vehicle_state: int
    control_mode: int
    battery_voltage: float  # V
    error_code: int  # bytes 4-5, big-endian
    count: int

    @property
    def errors(self) -> tuple[str, ...]:
        """Names of the error bits set, ugv_sdk's masks first, then any other bit as ErrorBit<n>."""
        named = tuple(name for name, mask in ERROR_BITS.items() if self.error_code & mask)
        known = sum(ERROR_BITS.values())
        other = tuple(f"ErrorBit{n}" for n in range(16) if self.error_code & ~known & (1 << n))
        return named + other


class MotionState(NamedTuple):
    """A decoded 0x221 (or 0x111): m/s, rad/s, m/s, rad."""

    linear: float
    angular: float
    lateral: float
    steering: float


class Odometer(NamedTuple):
    """A decoded 0x311: each side's wheel odometer, mm, signed 32-bit (wraps)."""

    left_mm: int
    right_mm: int


def load_database(path: str | Path = DBC_PATH) -> Database:
    """drivers/agilex.dbc as a cantools database."""
    db = cantools.database.load_file(str(path))
    if not isinstance(db, Database):
        raise MessageError(f"{path} is not a CAN database")
    return db


class AgilexProtocol:
    """Encoder/decoder of the AgileX frames (cantools, strict: a value outside a signal's range is a
    MessageError, never a wrapped frame). Stateless."""

    def __init__(self, db: Database | None = None) -> None:
        self.db = db or load_database()
        self._messages: dict[int, DbcMessage] = {m.frame_id: m for m in self.db.messages}

    def message(self, frame_id: int) -> DbcMessage:
        return self._messages[frame_id]

    def _encode(self, frame_id: int, values: dict[str, float]) -> can.Message:
        m = self._messages[frame_id]
        try:
            data = m.encode(values, scaling=True, strict=True)
        except (cantools.database.EncodeError, ValueError, KeyError) as err:
            raise MessageError(f"{m.name}: {err}") from err
        return can.Message(arbitration_id=frame_id, is_extended_id=False, data=data)

    def _decode(self, frame_id: int, msg: can.Message) -> dict[str, Any]:
        m = self._messages[frame_id]
        if msg.arbitration_id != frame_id or msg.is_extended_id or msg.is_remote_frame:
            raise MessageError(f"frame {msg.arbitration_id:#x} is not {m.name}")
        if len(msg.data) != m.length:
            raise MessageError(f"{m.name}: {len(msg.data)} data bytes, expected {m.length}")
        return m.decode(bytes(msg.data), decode_choices=False, scaling=False)  # type: ignore[return-value]

    # --- host -> base ---------------------------------------------------------------------------------

    def encode_motion_command(
        self, linear: float, angular: float, lateral: float = 0.0, steering: float = 0.0
    ) -> can.Message:
        """0x111: the twist (m/s, rad/s), to the nearest mm/s and mrad/s."""
        return self._motion(MOTION_COMMAND_ID, linear, angular, lateral, steering)

    def encode_control_mode(self, mode: ControlMode) -> can.Message:
        """0x421: select the control mode (8 bytes, as ugv_sdk's EnableCommandedMode sends it)."""
        return self._encode(CTRL_MODE_CONFIG_ID, {"ControlMode": int(mode)})

    def encode_error_clear(self, which: int = 0) -> can.Message:
        """0x441: clear errors (0: all)."""
        return self._encode(STATE_RESET_CONFIG_ID, {"ErrorClear": which})

    def decode_motion_command(self, msg: can.Message) -> MotionState:
        return self._motion_state(MOTION_COMMAND_ID, msg)

    def decode_control_mode(self, msg: can.Message) -> int:
        return int(self._decode(CTRL_MODE_CONFIG_ID, msg)["ControlMode"])

    def decode_error_clear(self, msg: can.Message) -> int:
        return int(self._decode(STATE_RESET_CONFIG_ID, msg)["ErrorClear"])

    # --- base -> host ---------------------------------------------------------------------------------

    def encode_system_state(
        self, vehicle_state: int, control_mode: int, battery_voltage: float, error_code: int, count: int
    ) -> can.Message:
        values: dict[str, float] = {
            "VehicleState": vehicle_state,
            "ControlMode": control_mode,
            "BatteryVoltage": battery_voltage,
            "Count": count % 256,
        }
        unknown = error_code & ~sum(ERROR_BITS.values())
        if unknown:
            raise MessageError(f"SYSTEM_STATE: error bits {unknown:#06x} have no signal")
        values.update({name: int(bool(error_code & mask)) for name, mask in ERROR_BITS.items()})
        return self._encode(SYSTEM_STATE_ID, values)

    def decode_system_state(self, msg: can.Message) -> SystemState:
        raw = self._decode(SYSTEM_STATE_ID, msg)
        scale = self._messages[SYSTEM_STATE_ID].get_signal_by_name("BatteryVoltage").scale
        # The whole word from the bytes, so a bit no signal names is seen too (ErrorBit<n>).
        error_code = int.from_bytes(bytes(msg.data)[4:6], "big")
        return SystemState(
            int(raw["VehicleState"]),
            int(raw["ControlMode"]),
            raw["BatteryVoltage"] * scale,
            error_code,
            int(raw["Count"]),
        )

    def encode_motion_state(
        self, linear: float, angular: float, lateral: float = 0.0, steering: float = 0.0
    ) -> can.Message:
        return self._motion(MOTION_STATE_ID, linear, angular, lateral, steering)

    def decode_motion_state(self, msg: can.Message) -> MotionState:
        return self._motion_state(MOTION_STATE_ID, msg)

    def encode_odometry(self, left_mm: int, right_mm: int) -> can.Message:
        """0x311; the odometers wrap into signed 32 bits, as a base's counters do."""
        values = {"LeftWheel": wrap_position_raw(left_mm), "RightWheel": wrap_position_raw(right_mm)}
        return self._encode(ODOMETRY_ID, values)

    def decode_odometry(self, msg: can.Message) -> Odometer:
        raw = self._decode(ODOMETRY_ID, msg)
        return Odometer(int(raw["LeftWheel"]), int(raw["RightWheel"]))

    # --- shared layout of 0x111 and 0x221 ---------------------------------------------------------

    def _motion(self, frame_id: int, linear: float, angular: float, lateral: float, steering: float) -> can.Message:
        values = {"LinearVelocity": linear, "AngularVelocity": angular, "LateralVelocity": lateral}
        return self._encode(frame_id, {**values, "SteeringAngle": steering})

    def _motion_state(self, frame_id: int, msg: can.Message) -> MotionState:
        raw = self._decode(frame_id, msg)
        m = self._messages[frame_id]
        names = ("LinearVelocity", "AngularVelocity", "LateralVelocity", "SteeringAngle")
        return MotionState(*(raw[n] * m.get_signal_by_name(n).scale for n in names))


def status_from_system_state(state: SystemState, kind: DriveKind) -> BaseStatus:
    """0x211 as the driver's ``BaseStatus``: the faults that stop the base (an emergency stop, a system
    exception, every error bit but the warnings and the timeout bit, a control mode other than CAN
    command, where the host's commands are ignored), the timeout bit as ``cmd_timeout``."""
    faults: list[str] = []
    if state.vehicle_state == VehicleState.ESTOP:
        faults.append("EStop")
    elif state.vehicle_state == VehicleState.EXCEPTION:
        faults.append("SystemException")
    elif state.vehicle_state != VehicleState.NORMAL:
        faults.append(f"VehicleState{state.vehicle_state}")
    faults += [e for e in state.errors if e not in WARNING_BITS and e != TIMEOUT_BIT]
    if state.control_mode != ControlMode.CAN:
        mode = ControlMode(state.control_mode).name if state.control_mode in set(ControlMode) else state.control_mode
        faults.append(f"ControlMode{mode}")  # e.g. ControlModeRC: the remote control has the base
    if faults:
        drive_state = DriveState.FAULT
    elif TIMEOUT_BIT in state.errors:
        drive_state = DriveState.TIMEOUT
    else:
        drive_state = DriveState.ENABLED
    return BaseStatus(
        drive_state, TIMEOUT_BIT in state.errors, kind, tuple(faults), 0, state.battery_voltage, state.count
    )


@dataclass(frozen=True)
class AgilexSettings:
    """[base.agilex]: the AgileX base. The bit rate (500 kbit/s) is the interface's ([base] can, or the
    SocketCAN link's own setting); the odometry track is [base] track_width."""

    mode_timeout: float = 1.0  # s configure waits for 0x211 to report CAN command mode (sent every 100 ms)
    mode_resend: float = 0.2  # s between 0x421 sends while it waits (the frame has no answer of its own)
    standby_on_deactivate: bool = True  # deactivating also selects standby (the base then ignores 0x111)

    def __post_init__(self) -> None:
        if not (self.mode_timeout > 0 and self.mode_resend > 0):
            raise ConfigError("[base.agilex] mode_timeout and mode_resend must be > 0")


class AgilexBase(BusDriver):
    """An AgileX base on a python-can bus ([base] protocol "agilex").

    configure: 0x421 CAN command mode, sent every ``mode_resend`` s until a 0x211 reports that mode, at
    most ``mode_timeout`` s (else DeviceError naming the mode the base reports: the remote control may
    hold it). activate: CAN command mode again, then the zero command of every driver. Each wheel command
    goes out as 0x111 with the twist the axes stand for; deactivate: a zero 0x111, then standby. It never
    selects the mode again by itself while running: a base that left CAN command mode (the remote
    control took it, a power cycle) is a fault in the health until the operator hands it back (the RC's
    switch back to command mode, or a restart of the driver).

    Feedback: 0x211 -> ``BaseStatus`` (``status_from_system_state``), 0x221 -> the measured twist,
    0x311 -> ``WheelFeedback`` for the odometry, from the two odometers (mm) and [base] track_width, in
    the axes of [base] kinematics. The base's rolling count in 0x211 counts lost status frames.
    """

    settings_type = AgilexSettings

    @classmethod
    def from_bus(
        cls,
        bus: can.BusABC,
        settings: BaseSettings,
        options: Any,
        *,
        reopen: Callable[[], can.BusABC] | None = None,
        start: Pose2D = ORIGIN,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> AgilexBase:
        return cls(bus, settings, options, reopen=reopen, start=start, clock=clock, wall_ns=wall_ns)

    def __init__(
        self,
        bus: can.BusABC,
        settings: BaseSettings,
        options: AgilexSettings | None = None,
        *,
        reopen: Callable[[], can.BusABC] | None = None,
        protocol: AgilexProtocol | None = None,
        start: Pose2D = ORIGIN,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__(bus, settings, reopen=reopen, start=start, clock=clock, wall_ns=wall_ns)
        self.options = options or AgilexSettings()
        self.protocol = protocol or AgilexProtocol()
        linear = self.protocol.message(MOTION_COMMAND_ID).get_signal_by_name("LinearVelocity")
        angular = self.protocol.message(MOTION_COMMAND_ID).get_signal_by_name("AngularVelocity")
        self._twist_limits = (min(-linear.minimum, linear.maximum), min(-angular.minimum, angular.maximum))
        self._odometry_axes = _OdometryAxes(self.kinematics)
        self.system_state: SystemState | None = None
        self.motion_state: MotionState | None = None
        self._last_count: int | None = None
        self._warnings: tuple[str, ...] = ()

    # --- lifecycle ------------------------------------------------------------------------------------

    def _on_configure(self) -> None:
        super()._on_configure()
        self._select_can_mode()

    def _select_can_mode(self) -> None:
        """0x421 CAN command mode until a 0x211 confirms it (real time: the base's frames on the bus)."""
        deadline = time.monotonic() + self.options.mode_timeout
        next_send = 0.0
        seen: SystemState | None = None
        while (now := time.monotonic()) < deadline:
            if now >= next_send:
                self._send_frame(self.protocol.encode_control_mode(ControlMode.CAN))
                next_send = now + self.options.mode_resend
            for msg in self._received(min(next_send, deadline) - now):
                if msg.arbitration_id != SYSTEM_STATE_ID:
                    continue
                try:
                    seen = self.protocol.decode_system_state(msg)
                except MessageError as err:
                    self._reject(msg, err)
                    continue
                if seen.control_mode == ControlMode.CAN:
                    log.info("AgileX base in CAN command mode (battery %.1f V)", seen.battery_voltage)
                    self._on_system_state(seen)
                    return
        if seen is None:
            raise DeviceError(
                f"no SYSTEM_STATE (0x211) from the AgileX base within {self.options.mode_timeout:g} s: "
                f"is it on, and the bus at {BIT_RATE // 1000} kbit/s?"
            )
        mode = ControlMode(seen.control_mode).name if seen.control_mode in set(ControlMode) else seen.control_mode
        raise DeviceError(
            f"the AgileX base stays in control mode {mode} after {self.options.mode_timeout:g} s of "
            "CAN command mode requests (0x421): with the remote control on, its mode switch decides"
        )

    def _on_activate(self) -> None:
        self._send_frame(self.protocol.encode_control_mode(ControlMode.CAN))  # after a deactivate's standby
        super()._on_activate()

    # --- commands -------------------------------------------------------------------------------------

    def _write_axes(self, a: float, b: float, enable: bool) -> None:
        twist = self.kinematics.twist_from_axes(a, b) if enable else None
        try:
            msg = self.protocol.encode_motion_command(twist.v, twist.w) if twist else self._zero()
        except MessageError as err:  # cannot happen after _limited; never send a frame we cannot encode
            raise DeviceError(f"motion command ({a:g}, {b:g}) not encodable: {err}") from err
        self._send_frame(msg)
        if not enable and self.options.standby_on_deactivate:
            self._send_frame(self.protocol.encode_control_mode(ControlMode.STANDBY))

    def _zero(self) -> can.Message:
        return self.protocol.encode_motion_command(0.0, 0.0)

    def clear_errors(self) -> None:
        """0x441 clear all errors: an operator's command, never sent by the driver on its own."""
        self._send_frame(self.protocol.encode_error_clear(0))

    def reset_fault(self) -> None:
        """The operator's fault reset (``wmr-hil drive reset-fault``): 0x441, refused while a command
        stands or the robot moves (``reset_rule``). The base's next 0x211 says whether its errors went;
        an emergency stop or the remote control's mode is not an error 0x441 clears."""
        with self._lock:
            refuse_unless_at_rest(self._target, self._output, self.odometry, self.feedback_stale())
            self.clear_errors()
        log.warning("0x441 clear errors sent by the operator (the base reported: %s)", self.status)

    # --- feedback -------------------------------------------------------------------------------------

    def _read_feedback(self, timeout: float) -> list[WheelFeedback | BaseStatus]:
        items: list[WheelFeedback | BaseStatus] = []
        for msg in self._received(timeout):
            try:
                if msg.arbitration_id == SYSTEM_STATE_ID:
                    items.append(self._on_system_state(self.protocol.decode_system_state(msg)))
                elif msg.arbitration_id == MOTION_STATE_ID:
                    self.motion_state = self.protocol.decode_motion_state(msg)
                elif msg.arbitration_id == ODOMETRY_ID:
                    items.append(self._wheel_feedback(self.protocol.decode_odometry(msg)))
            except MessageError as err:
                self._reject(msg, err)
        return items

    def _on_system_state(self, state: SystemState) -> BaseStatus:
        if self._last_count is not None and (state.count - self._last_count) % 256 != 1:
            self.stats.feedback_lost += (state.count - self._last_count - 1) % 256
        self._last_count = state.count
        self.system_state = state
        warnings = tuple(e for e in state.errors if e in WARNING_BITS)
        if warnings != self._warnings:
            log.warning("AgileX base warnings: %s", list(warnings) or "none")
            self._warnings = warnings
        return status_from_system_state(state, self.kinematics.kind)

    def _wheel_feedback(self, odometer: Odometer) -> WheelFeedback:
        motion = self.motion_state
        v, w = (motion.linear, motion.angular) if motion is not None else (0.0, 0.0)
        speed_a, speed_b = self.kinematics.axes_from_twist(v, w)
        return self._odometry_axes.feedback(odometer, speed_a, speed_b)


class _OdometryAxes:
    """Two wheel odometers (mm) as the axis positions of a kinematics, for ``odometry_update``.

    Differential: the wheels' angles, mm / wheel_radius. Synchro: the distance (left + right) / 2 and
    the heading (right - left) / track_width, each a wrapping 32-bit count (the sum and the difference
    of two wrapping counters wrap consistently, so ``wrapped_delta`` of each is exact)."""

    def __init__(self, kinematics: DriveKinematics) -> None:
        self.kind = kinematics.kind
        mm = 1e-3
        if self.kind is DriveKind.DIFFERENTIAL:
            self.scales = (mm / kinematics.wheel_radius, mm / kinematics.wheel_radius)
        else:
            self.scales = (mm / 2.0, mm / kinematics.track_width)

    def feedback(self, odometer: Odometer, speed_a: float, speed_b: float) -> WheelFeedback:
        left, right = odometer
        if self.kind is DriveKind.DIFFERENTIAL:
            a, b = left, right
        else:
            a, b = wrap_position_raw(left + right), wrap_position_raw(right - left)
        return WheelFeedback(speed_a, speed_b, a, b, *self.scales)
