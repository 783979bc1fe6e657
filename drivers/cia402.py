"""CiA 402 wheel drives over CANopen ([base] protocol "cia402"), with the ``canopen`` package (2.4.x).

One drive per axis (a node each: Roboteq, Maxon EPOS4, Copley, ...), in profile velocity mode (3): the
left and right wheel of a differential base, or the drive and the steer motor of a synchro base.
``Cia402Base`` is a ``BaseDriver``: the limits, ramps, watchdog, odometry, health and latency records
are the base class's; this module adds what a CANopen drive needs::

    configure   NMT reset communication, each drive's boot-up awaited (boot_timeout: a drive not yet
                powered boots later); by SDO: device type 0x1000 is a 402 drive, 0x6502 offers profile
                velocity, heartbeats (0x1017 the drive's own, 0x1016 its consumer of the host's),
                0x6007 abort-connection option (3 quick stop), 0x60FF = 0, 0x6060 = 3 confirmed on
                0x6061 (a timeout is an error: canopen's ``BaseNode402.op_mode`` only logs a warning);
                PDO mapping (RPDO1 0x6040 + 0x60FF, applied on reception; TPDO1 0x6041 + 0x6064 and
                TPDO2 0x606C, sent on every SYNC); NMT operational; SYNC from the host
                (``network.sync.start``: python-can's ``send_periodic``, a kernel BCM task on SocketCAN);
                every drive's heartbeat heard once.
    activate    per drive: 0x60FF = 0 by SDO, then the state machine by SDO (a drive in FAULT: none is
                walked; the driver runs tripped, every wheel in quick stop, until the operator's reset)
                SWITCH ON DISABLED -0x06-> READY TO SWITCH ON -0x07-> SWITCHED ON -0x0F-> OPERATION ENABLED
    command     RPDO1 per drive (0x0F, velocity) at once and at rate_hz
    deactivate  RPDO1 (0x07 disable operation, 0): each drive stops by its 0x605C and stays switched on
    close       SYNC stopped, the host's heartbeat ends: the drives' consumers then quick-stop them

Safety (ros2_canopen issue 288, "the robot keeps moving" when the application died):

- The host produces its heartbeat (0x700 + host_node_id, state 0x05 operational) from ``update``, the
  driver's own loop, and not from a kernel task: a frozen host (SIGSTOP, a deadlock) then falls silent
  like a dead one, and each drive's consumer (0x1016) runs out and applies 0x6007 (quick stop). The
  SYNC may go on from the kernel; without the heartbeat it moves nothing. Only while the driver blocks
  in its SDO sequences (start, walk, fault reset) does a helper thread beat for it.
- The host consumes every drive's heartbeat (0x1017): a drive silent for ``drive_timeout``, or not
  operational, or an EMCY, or a statusword that left OPERATION ENABLED (a fault), trips the driver:
  every drive gets quick stop (controlword 0x02, velocity 0) from then on, whatever is commanded.
- A trip is cleared only by the operator (``reset_fault``), refused while a non-zero command stands;
  it resets faulted drives (the 0x80 edge) and walks every drive to OPERATION ENABLED again with
  0x60FF written 0 first (ros_canopen issue 111: a leftover target velocity moved a motor on re-init).
  Activation never resets a fault by itself: a drive found in FAULT at start-up trips the driver
  (it keeps running, so ``wmr-hil drive reset-fault`` has a loop to reach).

Units ([base.cia402], ``Cia402Wheels``): wheel rad/s (``axis_per_output_radian``) x polarity x
gear_ratio = motor rad/s; 0x60FF is ``target_units_per_rpm`` per motor r/min, 0x606C
``actual_units_per_rpm``; 0x6064 counts ``counts_per_rev`` per motor revolution.

The dual-channel form (one node driving both wheels, ZLAC8015D-type, sub-index 1 left / 2 right) is
``Cia402Settings.layout = "dual_channel"``, refused: public information does not suffice for it. What
the public community drivers show (0x60FF:03 packing left in the low 16 bits and right in the
high 16, 0x200F selecting synchronous control) is not a vendor document, and its PDO layout, the types
of 0x606C:01/02 and 0x6064:01/02 and the per-channel statusword are not public; docs/drives.md says so.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import Enum
from importlib import resources
from typing import Any, NamedTuple

import can
import canopen
from canopen.emcy import EmcyError
from canopen.pdo.base import PdoMap
from canopen.sdo.exceptions import SdoError
from wmr_hil.drivers.base_driver import ORIGIN, STOP, BaseDriver, BaseSettings, WheelFeedback
from wmr_hil.drivers.can_protocol import BaseStatus, DriveState
from wmr_hil.drivers.reset_rule import refuse_unless_at_rest

from wmr_hil.errors import ConfigError, DeviceError
from wmr_hil.kinematics.drive import DriveKind, DriveKinematics
from wmr_hil.kinematics.unicycle import Pose2D

log = logging.getLogger(__name__)

#: the project's EDS (drivers/cia402_wheel.eds), used when [base.cia402] eds is empty
EDS_NAME = "cia402_wheel.eds"
PROFILE_VELOCITY = 3  # 0x6060 modes of operation: profile velocity mode
DEVICE_PROFILE_402 = 0x0192  # 0x1000 low 16 bits
PV_SUPPORTED = 1 << 2  # 0x6502 bit 2
NMT_OPERATIONAL = 0x05
INT32_MAX = 2**31 - 1

# Controlword 0x6040 commands (CiA 402, bits 7 and 3..0).
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_DISABLE_OPERATION = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80  # its 0 -> 1 edge


def eds_path() -> str:
    """The project's EDS file, installed beside this module."""
    return str(resources.files("wmr_hil.drivers").joinpath(EDS_NAME))


class State402(Enum):
    """The CiA 402 power drive state machine's states."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


#: (mask, value) of the statusword 0x6041 for each state (CiA 402 / IEC 61800-7-201, bits 0-3, 5, 6)
STATUS_PATTERNS: tuple[tuple[int, int, State402], ...] = (
    (0x4F, 0x00, State402.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State402.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State402.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State402.SWITCHED_ON),
    (0x6F, 0x27, State402.OPERATION_ENABLED),
    (0x6F, 0x07, State402.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State402.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State402.FAULT),
)


def state_from_statusword(statusword: int) -> State402 | None:
    """The 402 state a statusword shows; None for a pattern the profile does not define."""
    for mask, value, state in STATUS_PATTERNS:
        if statusword & mask == value:
            return state
    return None


#: the controlword that leads on from each state toward OPERATION ENABLED (the walk of ``activate``)
WALK: dict[State402, int] = {
    State402.SWITCH_ON_DISABLED: CW_SHUTDOWN,
    State402.READY_TO_SWITCH_ON: CW_SWITCH_ON,
    State402.SWITCHED_ON: CW_ENABLE_OPERATION,
    State402.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,  # back to SWITCH ON DISABLED, then the walk
}


def axis_per_output_radian(kinematics: DriveKinematics) -> tuple[float, float]:
    """Axis units (``DriveKinematics``'s a, b) per radian at each drive's output shaft (after the gear).

    Differential: the axes are the wheels' rad/s, so (1, 1). Synchro: axis a is the drive speed in m/s,
    the drive motor turning the wheels (a = r phi), and axis b the steer rate in rad/s, the steer motor
    turning the turret: (wheel_radius, 1).
    """
    if kinematics.kind is DriveKind.SYNCHRO:
        return kinematics.wheel_radius, 1.0
    return 1.0, 1.0


@dataclass(frozen=True)
class Cia402Wheels:
    """What the host and the simulated drives share: node ids, polarity and the units of each drive.

    "left" and "right" are the axes a and b of ``DriveKinematics``: the left and right wheels of a
    differential base, or the drive and the steer motor of a synchro base; the "wheel" is the drive's
    output shaft after the gear."""

    left_node: int = 1
    right_node: int = 2
    left_polarity: int = 1  # +1: positive motor speed drives the robot forward
    right_polarity: int = -1  # mirrored motor on the right side
    gear_ratio: float = 1.0  # motor revolutions per wheel revolution (hub motors: 1)
    counts_per_rev: float = 4096.0  # 0x6064 increments per motor revolution
    target_units_per_rpm: float = 10.0  # 0x60FF units per motor r/min (10: 0.1 r/min, fine enough near the goal)
    actual_units_per_rpm: float = 10.0  # 0x606C units per motor r/min (ZLAC8015D-type: 10, 0.1 r/min)

    def __post_init__(self) -> None:
        for name in ("left_node", "right_node"):
            if not 1 <= getattr(self, name) <= 127:
                raise ValueError(f"{name} must be a CANopen node id 1..127, got {getattr(self, name)!r}")
        if self.left_node == self.right_node:
            raise ValueError(f"left_node and right_node are both {self.left_node}")
        for name in ("left_polarity", "right_polarity"):
            if getattr(self, name) not in (1, -1):
                raise ValueError(f"{name} must be 1 or -1, got {getattr(self, name)!r}")
        for name in ("gear_ratio", "counts_per_rev", "target_units_per_rpm", "actual_units_per_rpm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value!r}")

    @property
    def nodes(self) -> tuple[int, int]:
        return self.left_node, self.right_node

    @property
    def polarities(self) -> tuple[int, int]:
        return self.left_polarity, self.right_polarity

    def motor_rpm(self, wheel_speed: float, polarity: int) -> float:
        """Motor r/min of a wheel turning at ``wheel_speed`` rad/s (positive: forward)."""
        return wheel_speed * polarity * self.gear_ratio * 60.0 / (2.0 * math.pi)

    def target_raw(self, wheel_speed: float, polarity: int) -> int:
        """0x60FF for ``wheel_speed`` rad/s."""
        return round(self.motor_rpm(wheel_speed, polarity) * self.target_units_per_rpm)

    def wheel_speed(self, actual_raw: int, polarity: int) -> float:
        """Wheel rad/s (positive: forward) from 0x606C."""
        rpm = actual_raw / self.actual_units_per_rpm
        return rpm * 2.0 * math.pi / 60.0 / self.gear_ratio * polarity

    @property
    def wheel_rad_per_count(self) -> float:
        """Wheel radians per 0x6064 increment."""
        return 2.0 * math.pi / (self.counts_per_rev * self.gear_ratio)

    @property
    def wheel_speed_limit(self) -> float:
        """The largest wheel rad/s whose 0x60FF fits an INTEGER32."""
        return INT32_MAX / self.target_units_per_rpm / self.gear_ratio / 60.0 * 2.0 * math.pi


@dataclass(frozen=True)
class Cia402Settings(Cia402Wheels):
    """[base.cia402]: the host's side of the drives. Times in seconds."""

    layout: str = "per_wheel"  # "per_wheel"; "dual_channel" (one node, sub 1/2) is not implemented
    eds: str = ""  # the drives' EDS or DCF; empty: the project's drivers/cia402_wheel.eds
    host_node_id: int = 127  # the host's heartbeat COB-ID is 0x700 + this
    heartbeat_period: float = 0.05  # the host's heartbeat
    consumer_time: float = 0.2  # 0x1016 on each drive: the host silent this long -> 0x6007
    abort_connection_option: int = 3  # 0x6007: 1 fault, 2 disable voltage, 3 quick stop
    drive_heartbeat_period: float = 0.05  # 0x1017 written to each drive
    drive_timeout: float = 0.2  # a drive silent this long -> every wheel stopped
    sync_period: float = 0.01
    sdo_timeout: float = 0.3
    boot_timeout: float = 10.0  # each drive's boot-up after the NMT reset, and its heartbeat after the start
    mode_timeout: float = 0.5  # 0x6061 must show profile velocity within this
    state_timeout: float = 0.5  # each step of the state machine

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.layout != "per_wheel":
            raise ValueError(
                f"layout {self.layout!r}: only 'per_wheel' is implemented (the dual-channel drives' PDO "
                "layout is not public, see docs/drives.md)"
            )
        if not 1 <= self.host_node_id <= 127 or self.host_node_id in self.nodes:
            raise ValueError(f"host_node_id must be 1..127 and no drive's, got {self.host_node_id!r}")
        if self.abort_connection_option not in (1, 2, 3):
            raise ValueError("abort_connection_option must be 1 (fault), 2 (disable voltage) or 3 (quick stop)")
        for name in ("heartbeat_period", "drive_heartbeat_period", "sync_period", "sdo_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("mode_timeout", "state_timeout", "boot_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        # A consumer must outlast two producer periods, or one late heartbeat stops the wheels.
        if not 2 * self.heartbeat_period <= self.consumer_time <= 65.535:
            raise ValueError("consumer_time must be >= 2 heartbeat_period and <= 65.535 (0x1016 in ms)")
        if not 2 * self.drive_heartbeat_period <= self.drive_timeout:
            raise ValueError("drive_timeout must be >= 2 drive_heartbeat_period")
        if self.drive_heartbeat_period > 65.535:
            raise ValueError("drive_heartbeat_period must be <= 65.535 (0x1017 in ms)")


class DriveFeedback(NamedTuple):
    """One SYNC's TPDOs of one drive, raw."""

    statusword: int
    position: int
    velocity: int


class Cia402Base(BaseDriver):
    """Two CiA 402 drives on a python-can bus: the left and right wheel of a differential base, or the
    drive and steer motor of a synchro base (``axis_per_output_radian``); module docstring.

    The driver owns the bus; ``close`` shuts it down. canopen's notifier thread delivers SDO answers,
    TPDOs, heartbeats and EMCYs; it never takes the driver's lock (an SDO wait holds it), so feedback
    crosses to the driver's loop through a queue.
    """

    settings_type = Cia402Settings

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
    ) -> Cia402Base:
        # A CANopen network cannot be swapped under its nodes, so a lost bus is not reopened here: the
        # drives' consumers stop the wheels and the process's supervisor restarts it.
        return cls(bus, settings, options, start=start, clock=clock, wall_ns=wall_ns)

    def __init__(
        self,
        bus: can.BusABC,
        settings: BaseSettings,
        options: Cia402Settings | None = None,
        *,
        start: Pose2D = ORIGIN,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__(settings, start=start, clock=clock, wall_ns=wall_ns)
        self.bus = bus
        self.options = options = options or Cia402Settings()
        self._per_output = axis_per_output_radian(self.kinematics)
        if options.consumer_time <= options.heartbeat_period + 1.0 / settings.rate_hz:
            # the heartbeat is sent from update(), which runs every 1/rate_hz at worst
            raise ConfigError("[base.cia402] consumer_time must exceed heartbeat_period + 1/[base] rate_hz")
        limit = options.wheel_speed_limit
        self._axis_limits = (limit * self._per_output[0], limit * self._per_output[1])
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.1  # the notifier thread's recv timeout: how long close() waits
        eds = options.eds or eds_path()
        self.drives = [self.network.add_node(node_id, eds) for node_id in options.nodes]
        for drive in self.drives:
            drive.sdo.RESPONSE_TIMEOUT = options.sdo_timeout
            drive.nmt.add_heartbeat_callback(self._heartbeat_callback(drive.id))
            drive.emcy.add_callback(self._emcy_callback(drive.id))
        self._rx: queue.SimpleQueue[WheelFeedback | BaseStatus] = queue.SimpleQueue()
        self._rx_lock = threading.Lock()  # the notifier thread's own state below
        self._heard: dict[int, float] = {}  # node id -> driver clock at its last heartbeat
        self._nmt_state: dict[int, int] = {}
        self._cycle: dict[int, dict[str, int]] = {}  # node id -> this SYNC's TPDO values so far
        self._statusword: dict[int, int] = {}
        self._booted: set[int] = set()  # the drives whose boot-up came since the last NMT reset
        self._alarms: list[str] = []  # trips found in the notifier thread, acted on in update()
        self.fault: str | None = None  # why the wheels are held stopped; cleared by reset_fault()
        self.emcy_log: list[tuple[int, EmcyError]] = []
        self._next_heartbeat = 0.0
        self._heartbeat_running = False
        self._sync_stopped = False
        self._host_heartbeat = can.Message(
            arbitration_id=0x700 + options.host_node_id, data=[NMT_OPERATIONAL], is_extended_id=False
        )

    # --- configure: NMT, SDO, PDO, SYNC ----------------------------------------------------------------

    def _on_configure(self) -> None:
        if self.bus.state is can.BusState.ERROR:
            raise DeviceError(f"CAN bus {self.bus.channel_info} is in the error state")
        self.network.connect()  # the bus is given: this starts canopen's notifier thread on it
        try:
            self._reset_communication()
            for drive in self.drives:
                self._configure_drive(drive)
            self._send_heartbeat(self._clock())  # the drives' consumers start at the first one
            self._heartbeat_running = True
            with self._heartbeat_meanwhile():
                for drive in self.drives:
                    drive.nmt.state = "OPERATIONAL"
                self.network.sync.start(self.options.sync_period)
                self._wait_heard()
        except Exception:
            self._heartbeat_running = False
            self._stop_sync()
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
            raise
        log.info(
            "CiA 402 drives %s configured: profile velocity, SYNC %.0f ms, host heartbeat %.0f ms (consumer %.0f ms)",
            list(self.options.nodes),
            1e3 * self.options.sync_period,
            1e3 * self.options.heartbeat_period,
            1e3 * self.options.consumer_time,
        )

    def _sdo(self, drive: canopen.RemoteNode, what: str, action: Callable[[], Any]) -> Any:
        """``action`` (an SDO transfer), its failure a DeviceError naming the drive and ``what``."""
        try:
            return action()
        except SdoError as err:
            raise DeviceError(f"drive {drive.id}: {what}: {err}") from err
        except can.CanError as err:
            raise DeviceError(f"drive {drive.id}: {what}: CAN: {err}") from err

    def _write(self, drive: canopen.RemoteNode, index: int, subindex: int, value: int) -> None:
        def write() -> None:
            entry = drive.sdo[index] if subindex == 0 else drive.sdo[index][subindex]
            entry.raw = value

        self._sdo(drive, f"writing 0x{index:04X}:{subindex:02X} = {value}", write)

    def _read(self, drive: canopen.RemoteNode, index: int, subindex: int = 0) -> int:
        def read() -> int:
            entry = drive.sdo[index] if subindex == 0 else drive.sdo[index][subindex]
            return int(entry.raw)

        return self._sdo(drive, f"reading 0x{index:04X}:{subindex:02X}", read)

    def _configure_drive(self, drive: canopen.RemoteNode) -> None:
        o = self.options
        device_type = self._read(drive, 0x1000)
        if device_type & 0xFFFF != DEVICE_PROFILE_402:
            raise DeviceError(f"drive {drive.id}: device type 0x{device_type:08X} is not a CiA 402 drive")
        if not self._read(drive, 0x6502) & PV_SUPPORTED:
            raise DeviceError(f"drive {drive.id}: 0x6502 does not offer profile velocity mode")
        self._write(drive, 0x1017, 0, round(1e3 * o.drive_heartbeat_period))
        self._write(drive, 0x1016, 1, o.host_node_id << 16 | round(1e3 * o.consumer_time))
        self._write(drive, 0x6007, 0, o.abort_connection_option)
        self._write(drive, 0x60FF, 0, 0)
        self._write(drive, 0x6060, 0, PROFILE_VELOCITY)
        self._confirm_mode(drive)
        self._map_pdos(drive)

    def _reset_communication(self) -> None:
        """NMT reset communication to each drive, then its boot-up (0x700 + id, 0x00) within boot_timeout.

        CiA 302's start-up: the drives' communication objects (PDO maps, heartbeats) start from their
        defaults, and a drive powered after the host is met when it boots. SDO is not polled while
        waiting: a slow drive would answer the requests that timed out, and canopen's client would read
        such a late answer as the answer to its next request."""
        with self._rx_lock:
            self._booted.clear()
        for drive in self.drives:
            drive.nmt.state = "RESET COMMUNICATION"
        deadline = time.monotonic() + self.options.boot_timeout
        while time.monotonic() < deadline:
            with self._rx_lock:
                if all(d.id in self._booted for d in self.drives):
                    return
            time.sleep(0.005)
        with self._rx_lock:
            missing = [d.id for d in self.drives if d.id not in self._booted]
        raise DeviceError(f"drives {missing}: no boot-up within {self.options.boot_timeout:g} s of the NMT reset")

    def _confirm_mode(self, drive: canopen.RemoteNode) -> None:
        """0x6061 must show profile velocity within mode_timeout: a drive that did not switch is an error."""
        deadline = time.monotonic() + self.options.mode_timeout
        while True:
            shown = self._read(drive, 0x6061)
            if shown == PROFILE_VELOCITY:
                return
            if time.monotonic() >= deadline:
                raise DeviceError(
                    f"drive {drive.id}: 0x6061 shows mode {shown}, not profile velocity ({PROFILE_VELOCITY}), "
                    f"{self.options.mode_timeout:g} s after 0x6060 = {PROFILE_VELOCITY}"
                )
            time.sleep(0.01)

    def _map_pdos(self, drive: canopen.RemoteNode) -> None:
        """RPDO1 0x6040 + 0x60FF (applied on reception); TPDO1 0x6041 + 0x6064 and TPDO2 0x606C on every
        SYNC; any other PDO of the drive's EDS off. Written by SDO (canopen's ``PdoMap.save``)."""

        def setup(pdo: PdoMap, cob_id: int, trans_type: int, entries: tuple[int, ...]) -> None:
            pdo.clear()
            for index in entries:
                pdo.add_variable(index)
            pdo.cob_id = cob_id
            pdo.trans_type = trans_type
            pdo.enabled = True
            pdo.save()

        def save() -> None:
            for number, pdo in drive.rpdo.map.items():
                if number != 1:
                    pdo.read()
                    pdo.enabled = False
                    pdo.save()
            for number, pdo in drive.tpdo.map.items():
                if number not in (1, 2):
                    pdo.read()
                    pdo.enabled = False
                    pdo.save()
            setup(drive.rpdo[1], 0x200 + drive.id, 255, (0x6040, 0x60FF))
            setup(drive.tpdo[1], 0x180 + drive.id, 1, (0x6041, 0x6064))
            setup(drive.tpdo[2], 0x280 + drive.id, 1, (0x606C,))

        self._sdo(drive, "mapping the PDOs", save)
        drive.tpdo[1].add_callback(self._tpdo_callback(drive.id, "status"))
        drive.tpdo[2].add_callback(self._tpdo_callback(drive.id, "velocity"))

    def _wait_heard(self) -> None:
        """Every drive's heartbeat heard once, operational, within boot_timeout of the NMT start."""
        deadline = time.monotonic() + self.options.boot_timeout
        while time.monotonic() < deadline:
            with self._rx_lock:
                if all(self._nmt_state.get(d.id) == NMT_OPERATIONAL for d in self.drives):
                    return
            time.sleep(0.005)
        with self._rx_lock:
            missing = [d.id for d in self.drives if self._nmt_state.get(d.id) != NMT_OPERATIONAL]
        raise DeviceError(f"drives {missing}: no operational heartbeat within {self.options.boot_timeout:g} s")

    # --- the state machine -----------------------------------------------------------------------------

    def _state(self, drive: canopen.RemoteNode) -> State402 | None:
        return state_from_statusword(self._read(drive, 0x6041))

    def _enable(self, drive: canopen.RemoteNode) -> None:
        """0x60FF = 0, then the walk to OPERATION ENABLED by SDO, each step confirmed on 0x6041 within
        state_timeout; DeviceError otherwise. A drive in FAULT is refused: only ``reset_fault`` resets."""
        self._write(drive, 0x60FF, 0, 0)  # a leftover target velocity must not move the wheel
        for _ in range(len(WALK) + 2):
            state = self._state(drive)
            if state is State402.OPERATION_ENABLED:
                return
            if state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
                raise DeviceError(f"drive {drive.id} is in {state.value}: an operator's fault reset is needed")
            if state is State402.NOT_READY_TO_SWITCH_ON or state is None:
                self._wait_state(
                    drive, lambda s: s not in (State402.NOT_READY_TO_SWITCH_ON, None), "to leave its self-test"
                )
                continue
            controlword = WALK[state]
            self._write(drive, 0x6040, 0, controlword)
            self._wait_state(
                drive, lambda s, before=state: s is not before, f"to leave {state.value} on 0x{controlword:02X}"
            )
        raise DeviceError(f"drive {drive.id}: operation enabled not reached, it is in {self._state(drive)}")

    def _wait_state(self, drive: canopen.RemoteNode, done: Callable[[State402 | None], bool], what: str) -> None:
        deadline = time.monotonic() + self.options.state_timeout
        while True:
            state = self._state(drive)
            if done(state):
                if state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
                    raise DeviceError(f"drive {drive.id} went to {state.value} {what}")
                return
            if time.monotonic() >= deadline:
                shown = state.value if state else "an undefined statusword"
                raise DeviceError(
                    f"drive {drive.id}: still {shown} {self.options.state_timeout:g} s after waiting {what}"
                )
            time.sleep(0.005)

    def _on_activate(self) -> None:
        if self.fault is not None:
            raise DeviceError(f"the drives are stopped ({self.fault}): reset_fault() first")
        faulted = [d.id for d in self.drives if self._state(d) in (State402.FAULT, State402.FAULT_REACTION_ACTIVE)]
        if faulted:
            # A drive left in FAULT (a trip before a restart): the driver runs with every wheel held in
            # quick stop rather than exiting, so the operator's reset (``wmr-hil drive reset-fault``) has
            # a loop to reach; an exited driver could take none.
            self.fault = f"drives {faulted} in FAULT at start-up"
            log.error("starting with every wheel held stopped (%s): an operator's fault reset is needed", self.fault)
        else:
            with self._heartbeat_meanwhile():
                for drive in self.drives:
                    self._enable(drive)
        with self._rx_lock:
            self._cycle.clear()
            self._alarms.clear()  # a drive disabled while inactive left operation enabled: not a trip
            self._statusword.clear()
        super()._on_activate()
        if self.fault is None:
            log.info("CiA 402 drives %s operation enabled", list(self.options.nodes))
        else:
            self._rx.put(self._base_status())

    def reset_fault(self) -> None:
        """The operator's fault reset: each faulted drive gets the 0x80 edge, every drive the walk to
        OPERATION ENABLED again (0x60FF = 0 first), and the trip is cleared. Refused (CommandError)
        while a non-zero command stands (the watchdog zeroes a stale one after cmd_timeout), and while
        the fresh feedback shows the robot still moving (faster than ``STANDSTILL``: the drives are
        still ramping down). Stale feedback (a silent drive completes no cycle) does not refuse: the
        reset's SDO walk then finds out whether the drive answers."""
        with self._lock:
            refuse_unless_at_rest(self._target, self._output, self.odometry, self.feedback_stale())
            with self._heartbeat_meanwhile():
                self._reset_and_walk()
            log.warning("fault reset by the operator (was: %s)", self.fault)
            self.fault = None
            self._rx.put(self._base_status())

    def _reset_and_walk(self) -> None:
        for drive in self.drives:
            if self._state(drive) in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
                self._write(drive, 0x6040, 0, 0x00)
                self._write(drive, 0x6040, 0, CW_FAULT_RESET)  # the 0 -> 1 edge of bit 7
                self._wait_state(
                    drive, lambda s: s not in (State402.FAULT, State402.FAULT_REACTION_ACTIVE), "fault reset"
                )
        now = self._clock()
        with self._rx_lock:
            self._alarms.clear()
            self._cycle.clear()
            for drive in self.drives:
                self._heard[drive.id] = now  # the silent drive gets a full drive_timeout to be heard again
        if self.active:
            for drive in self.drives:
                self._enable(drive)

    @contextmanager
    def _heartbeat_meanwhile(self) -> Iterator[None]:
        """The host's heartbeat from a helper thread while the driver blocks in SDO transfers (the start,
        the walk, a fault reset: on a slow or loaded bus longer than a consumer time). Only for as long
        as the driver is at that work: elsewhere the heartbeat is the loop's (``update``), so a loop that
        stops falls silent."""
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(self.options.heartbeat_period):
                self._transmit_heartbeat()

        thread = threading.Thread(target=beat, name="cia402-heartbeat", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()
        self._next_heartbeat = self._clock()  # the loop's next update() sends the next one

    # --- commands --------------------------------------------------------------------------------------

    def _send(self, *, enable: bool) -> bool:
        if self.fault is not None:
            # Held in quick stop: the output does not ramp toward what is commanded meanwhile (the target
            # is kept, so a reset is refused while a non-zero command stands), and the drives enabled
            # again by the reset start from zero, never from a speed commanded while they were held.
            self._output = STOP
        return super()._send(enable=enable)

    def _write_axes(self, a: float, b: float, enable: bool) -> None:
        o = self.options
        if self.fault is not None:
            words = ((CW_QUICK_STOP, 0), (CW_QUICK_STOP, 0))
        elif enable:
            words = (
                (CW_ENABLE_OPERATION, o.target_raw(a / self._per_output[0], o.left_polarity)),
                (CW_ENABLE_OPERATION, o.target_raw(b / self._per_output[1], o.right_polarity)),
            )
        else:
            words = ((CW_DISABLE_OPERATION, 0), (CW_DISABLE_OPERATION, 0))
        for drive, (controlword, velocity) in zip(self.drives, words, strict=True):
            self._send_rpdo(drive, controlword, velocity)

    def _send_rpdo(self, drive: canopen.RemoteNode, controlword: int, velocity: int) -> None:
        rpdo = drive.rpdo[1]
        rpdo[0x6040].raw = controlword
        rpdo[0x60FF].raw = velocity
        last_err: can.CanError | None = None
        for _ in range(1 + self.settings.send_retries):
            try:
                rpdo.transmit()
                return
            except can.CanError as err:
                last_err = err
        raise DeviceError(f"drive {drive.id}: RPDO not sent: {last_err}") from last_err

    # --- supervision: the host's heartbeat, the drives' heartbeats, EMCY, statuswords -------------------

    def update(self) -> None:
        """The host's heartbeat when due, the drives' supervision, then ``BaseDriver.update``."""
        with self._lock:
            now = self._clock()
            if self._heartbeat_running and now >= self._next_heartbeat:
                self._send_heartbeat(now)
            if self.active:
                self._supervise(now)
        super().update()

    def _send_heartbeat(self, now: float) -> None:
        self._next_heartbeat = max(self._next_heartbeat + self.options.heartbeat_period, now)
        self._transmit_heartbeat()

    def _transmit_heartbeat(self) -> None:
        try:
            self.bus.send(self._host_heartbeat, timeout=self.options.heartbeat_period / 4)
        except can.CanError as err:
            log.warning("host heartbeat not sent: %s", err)

    def _supervise(self, now: float) -> None:
        with self._rx_lock:
            alarms, self._alarms = self._alarms, []
            silent = [node for node, t in self._heard.items() if now - t > self.options.drive_timeout]
        for node in silent:
            alarms.append(f"drive {node} silent for more than {self.options.drive_timeout:g} s (no heartbeat)")
        if alarms and self.fault is None:
            self._trip("; ".join(alarms))

    def _trip(self, reason: str) -> None:
        """Hold every wheel stopped: quick stop to each drive now and in every command from here on."""
        self.fault = reason
        log.error("stopping every wheel: %s", reason)
        self._target = self._output = STOP
        for drive in self.drives:
            try:
                self._send_rpdo(drive, CW_QUICK_STOP, 0)
            except DeviceError as err:
                log.error("%s", err)
        self._rx.put(self._base_status())

    def _base_status(self) -> BaseStatus:
        state = DriveState.FAULT if self.fault else (DriveState.ENABLED if self.active else DriveState.DISABLED)
        return BaseStatus(
            state, self.timed_out, self.kinematics.kind, (self.fault,) if self.fault else (), 0, math.nan, 0
        )

    # The callbacks run in canopen's notifier thread: they record and queue, and never take self._lock.

    def _heartbeat_callback(self, node: int) -> Callable[[int], None]:
        def on_heartbeat(nmt_state: int) -> None:
            now = self._clock()
            with self._rx_lock:
                self._heard[node] = now
                before = self._nmt_state.get(node)
                self._nmt_state[node] = nmt_state
                if nmt_state == 0:
                    self._booted.add(node)
                if before == NMT_OPERATIONAL and nmt_state != NMT_OPERATIONAL:
                    self._alarms.append(f"drive {node} left NMT operational (heartbeat state 0x{nmt_state:02X})")

        return on_heartbeat

    def _emcy_callback(self, node: int) -> Callable[[EmcyError], None]:
        def on_emcy(emcy: EmcyError) -> None:
            self.emcy_log.append((node, emcy))
            if emcy.code & 0xFF00 == 0:
                log.info("drive %d: EMCY error reset", node)
                return
            log.error("drive %d: EMCY 0x%04X %s (register 0x%02X)", node, emcy.code, emcy.get_desc(), emcy.register)
            with self._rx_lock:
                self._alarms.append(f"drive {node} EMCY 0x{emcy.code:04X} {emcy.get_desc()}".rstrip())
            self._rx.put(self._base_status())  # wakes the loop, whose update() trips

        return on_emcy

    def _tpdo_callback(self, node: int, part: str) -> Callable[[PdoMap], None]:
        def on_tpdo(pdo: PdoMap) -> None:
            if part == "status":
                values = {"statusword": int(pdo[0x6041].raw), "position": int(pdo[0x6064].raw)}
            else:
                values = {"velocity": int(pdo[0x606C].raw)}
            with self._rx_lock:
                self._on_tpdo(node, values)

        return on_tpdo

    def _on_tpdo(self, node: int, values: dict[str, int]) -> None:
        """One TPDO of ``node`` (with _rx_lock held): a cycle is complete when every drive's two TPDOs of
        one SYNC are in; a TPDO that finds its own part already there starts a new cycle (one lost)."""
        statusword = values.get("statusword")
        if statusword is not None:
            before = self._statusword.get(node)
            self._statusword[node] = statusword
            state = state_from_statusword(statusword)
            if (
                before is not None
                and state_from_statusword(before) is State402.OPERATION_ENABLED
                and (state is not State402.OPERATION_ENABLED)
            ):
                shown = state.value if state else "undefined"
                self._alarms.append(f"drive {node} left operation enabled: statusword 0x{statusword:04X} ({shown})")
                self._rx.put(self._base_status())
        cycle = self._cycle.setdefault(node, {})
        if set(values) & set(cycle):
            self.stats.feedback_lost += 1
            self._cycle = {node: {}}
            cycle = self._cycle[node]
        cycle.update(values)
        if len(self._cycle) < len(self.drives) or any(len(c) < 3 for c in self._cycle.values()):
            return
        left, right = (DriveFeedback(**self._cycle[d.id]) for d in self.drives)
        self._cycle = {}
        o = self.options
        ka, kb = self._per_output
        self._rx.put(
            WheelFeedback(
                o.wheel_speed(left.velocity, o.left_polarity) * ka,
                o.wheel_speed(right.velocity, o.right_polarity) * kb,
                left.position * o.left_polarity,
                right.position * o.right_polarity,
                o.wheel_rad_per_count * ka,
                o.wheel_rad_per_count * kb,
            )
        )

    def _read_feedback(self, timeout: float) -> list[WheelFeedback | BaseStatus]:
        items: list[WheelFeedback | BaseStatus] = []
        try:
            items.append(self._rx.get(timeout=timeout) if timeout > 0 else self._rx.get_nowait())
        except queue.Empty:
            return items
        while True:
            try:
                items.append(self._rx.get_nowait())
            except queue.Empty:
                return items

    def drive_states(self) -> dict[int, State402 | None]:
        """The newest statusword of each drive (from its TPDO1) as its 402 state."""
        with self._rx_lock:
            return {node: state_from_statusword(word) for node, word in self._statusword.items()}

    # --- close -----------------------------------------------------------------------------------------

    def _stop_sync(self) -> None:
        """Stop the SYNC task once: canopen's ``SyncProducer.stop`` keeps its task, and stopping a
        SocketCAN BCM task twice is an OS error."""
        if self._sync_stopped:
            return
        self._sync_stopped = True
        try:
            self.network.sync.stop()
        except can.CanError as err:
            log.warning("stopping SYNC: %s", err)

    def _on_close(self) -> None:
        """SYNC and the host's heartbeat end (the drives' consumers stop them if anything still moves),
        canopen's notifier stops, the bus is shut down."""
        self._heartbeat_running = False
        self._stop_sync()
        if self.network.notifier is not None:
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
        self.bus.shutdown()
