"""Simulated CiA 402 drives on a python-can bus: two canopen LocalNodes (left, right wheel; or drive, steer).

Each drive is a ``canopen.LocalNode`` with the project's EDS (drivers/cia402_wheel.eds): canopen's SDO
server and NMT slave answer the host, and this module does what LocalNode lacks (canopen issues 145
and 558: its PDOs are not tied to its object dictionary; no SYNC-triggered TPDOs; 286: no heartbeat
consumer)::

    RPDO     a frame on 0x1400:01's COB-ID is unpacked by 0x1600's mapping into the object dictionary
             (transmission type 255: applied on reception; 0-240: at the next SYNC)
    TPDO     on each SYNC, every valid TPDO (0x1800+n) of transmission type 1-240 whose SYNC count is
             due is packed from the object dictionary by 0x1A00+n's mapping and sent
    consumer 0x1016:01 (producer node id << 16 | ms): from the first heartbeat heard, one missing
             for longer than that trips it: EMCY 0x8130, and in OPERATION ENABLED 0x6007's action
             (1 fault, 2 disable voltage, 3 quick stop)
    producer its own heartbeat every 0x1017 ms of simulated time (NmtSlave's producer is a wall-clock
             thread, which a stepped simulation cannot have)

The 402 state machine runs on every controlword (SDO or RPDO) with the fault reset on bit 7's rising
edge only; quick stop (and the fault reaction) ramps the motor down at 0x6085, then goes to SWITCH ON
DISABLED (0x605A 0-4; 5-8 stay in QUICK STOP ACTIVE) or FAULT. In OPERATION ENABLED and profile
velocity (0x6061 = 3) the motor follows 0x60FF with the first-order lag of ``sim_base`` ([sim_base]
motor_tau); otherwise it has no torque and runs down with the same lag (a model: a real wheel coasts).
0x6061 follows 0x6060 after ``mode_delay`` (a slow drive for the host's confirmation timeout).
Encoders count [sim_base.cia402] counts_per_rev per motor revolution into 0x6064 (INTEGER32, wrapping).

Like ``SimBase``: no I/O but its bus (no canopen notifier thread: ``step`` reads the bus) and no clock
of its own; time is the sum of the steps, so every timeout above is in simulated time.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import can
import canopen
from canopen.nmt import NMT_STATES, NmtSlave
from canopen.sdo.exceptions import SdoAbortedError
from wmr_hil.drivers.cia402 import (
    CW_FAULT_RESET,
    PROFILE_VELOCITY,
    Cia402Wheels,
    State402,
    axis_per_output_radian,
    eds_path,
)
from wmr_hil.sim_backends.sim_base import SimBaseSettings, SimulatedBase

from wmr_hil.kinematics.drive import Twist
from wmr_hil.kinematics.unicycle import Pose2D, integrate_unicycle_exact

log = logging.getLogger(__name__)

ORIGIN = Pose2D(0.0, 0.0, 0.0)
SYNC_ID = 0x80
NMT_CODE = {name: code for code, name in NMT_STATES.items()}
PDO_NOT_VALID = 1 << 31
NMT_RESET_COMMUNICATION = 0x82
MAX_FRAMES_PER_STEP = 256
EMCY_HEARTBEAT = 0x8130  # CiA 301: life guard error or heartbeat error
ABORT_VALUE_RANGE = 0x06090030  # SDO abort: value range of parameter exceeded

#: the statusword of each state (bit 9 remote set; bit 4 voltage enabled where power is on)
STATUSWORD: dict[State402, int] = {
    State402.NOT_READY_TO_SWITCH_ON: 0x0200,
    State402.SWITCH_ON_DISABLED: 0x0240,
    State402.READY_TO_SWITCH_ON: 0x0231,
    State402.SWITCHED_ON: 0x0233,
    State402.OPERATION_ENABLED: 0x0237,
    State402.QUICK_STOP_ACTIVE: 0x0217,
    State402.FAULT_REACTION_ACTIVE: 0x021F,
    State402.FAULT: 0x0208,
}


@dataclass(frozen=True)
class SimCia402Settings(Cia402Wheels):
    """[sim_base.cia402]: the simulated drives (node ids and units as [base.cia402]'s). Times in seconds."""

    eds: str = ""  # empty: the project's drivers/cia402_wheel.eds
    mode_delay: float = 0.0  # 0x6061 shows a new 0x6060 this long after it was written

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.mode_delay) and self.mode_delay >= 0):
            raise ValueError(f"mode_delay must be >= 0, got {self.mode_delay!r}")


class _SimNmt(NmtSlave):
    """The NMT slave of a simulated drive: its heartbeat is the simulator's, on simulated time."""

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        pass

    def stop_heartbeat(self) -> None:
        pass

    def update_heartbeat(self) -> None:
        pass


class _SimNode(canopen.LocalNode):
    """A LocalNode whose NMT slave does not start canopen's wall-clock heartbeat thread."""

    def __init__(self, node_id: int, object_dictionary: Any) -> None:
        super().__init__(node_id, object_dictionary)
        self.nmt = _SimNmt(self.id, self)

    def add_write_callback(self, callback: Any) -> None:
        if isinstance(getattr(callback, "__self__", None), NmtSlave):
            return  # NmtSlave.on_write would start its heartbeat thread on a 0x1017 write
        super().add_write_callback(callback)


def lag_step(speed: float, target: float, dt: float, tau: float) -> tuple[float, float]:
    """A first-order lag over ``dt`` integrated exactly, as ``sim_base``'s motors: the new speed
    u + (y - u) exp(-dt/tau) and the distance travelled, the integral of it over [0, dt]."""
    decay = math.exp(-dt / tau)
    return target + (speed - target) * decay, target * dt + (speed - target) * tau * (1.0 - decay)


def ramp_step(speed: float, rate: float, dt: float) -> tuple[float, float]:
    """Toward zero at ``rate`` (per second) over ``dt``: the new speed and the distance travelled."""
    if speed == 0.0:
        return 0.0, 0.0
    stop_time = abs(speed) / rate if rate > 0 else math.inf
    t = min(dt, stop_time)
    new = speed - math.copysign(rate * t, speed) if t < stop_time else 0.0
    return new, 0.5 * (speed + new) * t


@dataclass
class SimDriveStats:
    rpdos: int = 0
    rpdos_rejected: int = 0
    tpdos: int = 0
    syncs: int = 0
    heartbeats: int = 0
    consumer_timeouts: int = 0
    emcys: int = 0
    send_errors: int = 0


class SimCia402Drive:
    """One simulated drive (module docstring) as node ``node_id`` on ``network`` (not connected: the
    owner reads the bus and hands each frame to ``on_frame`` and to ``network.notify``)."""

    def __init__(
        self,
        network: canopen.Network,
        node_id: int,
        eds: str,
        *,
        motor_tau: float,
        wheels: Cia402Wheels,
        mode_delay: float = 0.0,
    ) -> None:
        self.network = network
        self.node = _SimNode(node_id, eds)
        self._values: dict[tuple[int, int], int] = {}  # get()'s cache, emptied by each write
        network.add_node(self.node)
        self.node.add_write_callback(self._on_write)
        self.id = node_id
        self.wheels = wheels
        self.motor_tau = motor_tau
        self.mode_delay = mode_delay
        self.stats = SimDriveStats()
        self.t = 0.0
        self.state = State402.SWITCH_ON_DISABLED
        self.online = True
        self.speed = 0.0  # motor rad/s
        self.position = 0.0  # motor rad
        self.consumer_expired = False
        self.quick_stopped_at: float | None = None  # simulated time of the last entry into QUICK STOP ACTIVE
        self._controlword = 0
        self._heard: float | None = None  # simulated time of the consumer's last heartbeat
        self._next_heartbeat = 0.0
        self._mode_at: tuple[float, int] | None = None  # (when 0x6061 shows it, the mode)
        self._rpdo_pending: list[bytes] = []  # synchronous RPDOs waiting for the SYNC
        self._sync_count: dict[int, int] = {}
        self._reset_command = 0
        self._boot()

    # --- the object dictionary -------------------------------------------------------------------------

    def _entry(self, index: int, subindex: int = 0) -> Any:
        obj = self.node.object_dictionary[index]
        return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[subindex]

    def get(self, index: int, subindex: int = 0) -> int:
        """The object dictionary's value (what an SDO upload would answer); cached until written, as
        every frame reads a few (an emulated CPU could not keep up with the bus otherwise)."""
        key = (index, subindex)
        value = self._values.get(key)
        if value is None:
            value = self._values[key] = self._entry(index, subindex).decode_raw(self.node.get_data(index, subindex))
        return value

    def put(self, index: int, value: int, subindex: int = 0) -> None:
        """Store ``value`` in the object dictionary (the drive's own write: no SDO checks)."""
        entry = self._entry(index, subindex)
        if entry.data_type == canopen.objectdictionary.INTEGER32:
            value = (value + 2**31) % 2**32 - 2**31  # 0x6064 wraps as a 32-bit counter does
        self.node.set_data(index, subindex, entry.encode_raw(value))

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        """Every write into the object dictionary (SDO, RPDO or the drive's own)."""
        self._values.pop((index, subindex), None)
        if index == 0x6040:
            self._on_controlword(od.decode_raw(data))
        elif index == 0x6060:
            mode = od.decode_raw(data)
            if mode != PROFILE_VELOCITY:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # the only mode 0x6502 offers
            self._mode_at = (self.t + self.mode_delay, mode)

    # --- NMT and heartbeats ----------------------------------------------------------------------------

    def _boot(self, *, communication_only: bool = False) -> None:
        """Power-on or NMT reset node: the object dictionary to its defaults, the drive switch on disabled;
        NMT reset communication (``communication_only``): only the communication objects 0x1000-0x1FFF.
        Then boot-up sent, pre-operational."""
        self._values.clear()
        if communication_only:
            for index in [i for i in self.node.data_store if i < 0x2000]:
                del self.node.data_store[index]
        else:
            self.node.data_store.clear()
            self.state = State402.SWITCH_ON_DISABLED
            self._controlword = 0
        self._heard = None
        self.consumer_expired = False
        self._mode_at = None
        self._rpdo_pending.clear()
        self._sync_count.clear()
        self._store_status()
        self._send(0x700 + self.id, b"\x00")
        self.node.nmt.state = "PRE-OPERATIONAL"

    @property
    def last_heartbeat_heard(self) -> float | None:
        """Simulated time at which the consumer last heard the host's heartbeat."""
        return self._heard

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    def silence(self) -> None:
        """The drive falls off the bus (a cut cable): it neither hears nor answers from now on; its
        motor keeps its last command until its own consumer stops it (it hears no heartbeat either)."""
        self.online = False
        del self.network[self.id]  # canopen's SDO server and NMT slave no longer hear the bus

    def on_frame(self, msg: can.Message, now: float) -> None:
        """One frame from the bus (after ``network.notify`` gave SDO and NMT their share), read at
        simulated time ``now``: the end of the step during which it came (a frame is never taken for
        older than it is, so the consumer never runs out early)."""
        if not self.online:
            return
        can_id = msg.arbitration_id
        if can_id == SYNC_ID:
            self._on_sync()
            return
        if can_id == 0x000 and len(msg.data) >= 2 and msg.data[1] in (0, self.id):
            self._reset_command = msg.data[0]  # which reset, if this was one (NmtSlave has only the state)
            return
        consumer = self.get(0x1016, 1)
        if consumer & 0xFFFF and can_id == 0x700 + (consumer >> 16 & 0x7F) and msg.data:
            self._heard = now
            if self.consumer_expired:
                log.info("drive %d hears the host's heartbeat again", self.id)
                self.consumer_expired = False
            return
        if self.nmt_state != "OPERATIONAL":
            return
        rpdo = self.get(0x1400, 1)
        if not rpdo & PDO_NOT_VALID and can_id == rpdo & 0x7FF:
            if self.get(0x1400, 2) <= 240:
                self._rpdo_pending.append(bytes(msg.data))
            else:
                self._apply_rpdo(bytes(msg.data))

    def _heartbeat_and_consumer(self) -> None:
        period = self.get(0x1017) / 1e3
        if period > 0 and self.t >= self._next_heartbeat:
            self._next_heartbeat = max(self._next_heartbeat + period, self.t)
            self._send(0x700 + self.id, bytes([NMT_CODE[self.nmt_state]]))
            self.stats.heartbeats += 1
        timeout = (self.get(0x1016, 1) & 0xFFFF) / 1e3
        # 1 ns of slack: simulated time is a sum of float steps, and 100 ms of 1 ms steps may come out a
        # hair over 0.1 s; the consumer runs out after its time, in the step that passes it
        if timeout == 0 or self._heard is None or self.consumer_expired or self.t - self._heard <= timeout + 1e-9:
            return
        self.consumer_expired = True
        self.stats.consumer_timeouts += 1
        log.warning(
            "drive %d: no host heartbeat for %.3f s (consumer time %.3f s)", self.id, self.t - self._heard, timeout
        )
        self._emcy(EMCY_HEARTBEAT, 0x10)  # error register bit 4: communication error
        if self.state is State402.OPERATION_ENABLED:
            option = self.get(0x6007)
            if option == 1:
                self._fault(EMCY_HEARTBEAT, emcy=False)
            elif option == 2:
                self._enter(State402.SWITCH_ON_DISABLED)
            elif option == 3:
                self._enter(State402.QUICK_STOP_ACTIVE)

    # --- PDOs ------------------------------------------------------------------------------------------

    def _mapping(self, index: int) -> list[tuple[int, int, int]]:
        """(index, subindex, bytes) of each object mapped by mapping record ``index``."""
        entries = []
        for sub in range(1, self.get(index, 0) + 1):
            value = self.get(index, sub)
            entries.append((value >> 16, value >> 8 & 0xFF, (value & 0xFF) // 8))
        return entries

    def _apply_rpdo(self, data: bytes) -> None:
        mapping = self._mapping(0x1600)
        if len(data) != sum(size for _, _, size in mapping):
            self.stats.rpdos_rejected += 1
            return
        self.stats.rpdos += 1
        offset = 0
        for index, sub, size in mapping:
            self.node.set_data(index, sub, data[offset : offset + size])
            offset += size

    def _on_sync(self) -> None:
        self.stats.syncs += 1
        if self.nmt_state != "OPERATIONAL":
            return
        for data in self._rpdo_pending:
            self._apply_rpdo(data)
        self._rpdo_pending.clear()
        for n in range(4):
            if 0x1800 + n not in self.node.object_dictionary:
                continue
            cob_id = self.get(0x1800 + n, 1)
            trans_type = self.get(0x1800 + n, 2)
            if cob_id & PDO_NOT_VALID or not 1 <= trans_type <= 240:
                continue
            count = self._sync_count.get(n, 0) + 1
            self._sync_count[n] = count
            if count % trans_type:
                continue
            data = b"".join(self.node.get_data(i, s)[:size] for i, s, size in self._mapping(0x1A00 + n))
            self._send(cob_id & 0x7FF, data)
            self.stats.tpdos += 1

    # --- the 402 state machine -------------------------------------------------------------------------

    def _enter(self, state: State402) -> None:
        if state is not self.state:
            log.info("drive %d: %s -> %s", self.id, self.state.value, state.value)
            if state is State402.QUICK_STOP_ACTIVE:
                self.quick_stopped_at = self.t
        self.state = state
        self._store_status()

    def _store_status(self) -> None:
        self.put(0x6041, STATUSWORD[self.state])

    def _on_controlword(self, controlword: int) -> None:
        """CiA 402's transitions on a controlword (bits 3..0 the command, bit 7's rising edge fault reset)."""
        edge = bool(controlword & CW_FAULT_RESET and not self._controlword & CW_FAULT_RESET)
        self._controlword = controlword
        s, S = self.state, State402
        if s is S.FAULT:
            if edge:
                self.put(0x603F, 0)
                self.put(0x1001, 0)
                self._emcy(0x0000, 0)  # EMCY "error reset"
                self._enter(S.SWITCH_ON_DISABLED)
            return
        if s is S.FAULT_REACTION_ACTIVE or controlword & CW_FAULT_RESET:
            return
        disable_voltage = not controlword & 0x02
        quick_stop = controlword & 0x06 == 0x02
        shutdown = controlword & 0x07 == 0x06
        switch_on = controlword & 0x0F == 0x07  # also "disable operation"
        enable = controlword & 0x0F == 0x0F
        if disable_voltage or (quick_stop and s not in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE)):
            if s is not S.NOT_READY_TO_SWITCH_ON:
                self._enter(S.SWITCH_ON_DISABLED)
        elif quick_stop:
            self._enter(S.QUICK_STOP_ACTIVE)  # from OPERATION ENABLED; in it, the stop goes on
        elif shutdown and s in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED):
            self._enter(S.READY_TO_SWITCH_ON)
        elif switch_on and s in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED):
            self._enter(S.SWITCHED_ON)
        elif enable and s in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
            self._enter(S.OPERATION_ENABLED)  # from READY TO SWITCH ON: transitions 3 and 4 at once
        elif enable and s is S.QUICK_STOP_ACTIVE and 5 <= self.get(0x605A) <= 8:
            self._enter(S.OPERATION_ENABLED)  # transition 16

    def inject_fault(self, code: int = 0x2310, register: int = 0x03) -> None:
        """A drive fault (default 0x2310 continuous over-current): EMCY, then the fault reaction."""
        self._fault(code, register=register)

    def _fault(self, code: int, *, register: int = 0x01, emcy: bool = True) -> None:
        self.put(0x603F, code)
        self.put(0x1001, register | 0x01)
        if emcy:
            self._emcy(code, register | 0x01)
        self._enter(State402.FAULT_REACTION_ACTIVE)

    def _emcy(self, code: int, register: int) -> None:
        if self.online:
            try:
                self.node.emcy.send(code, register)
                self.stats.emcys += 1
            except can.CanError as err:
                self._send_failed(err)

    # --- the motor -------------------------------------------------------------------------------------

    def _rad_per_s(self, units: int, per_rpm: float) -> float:
        return units / per_rpm * 2.0 * math.pi / 60.0

    def step(self, dt: float) -> float:
        """Advance by ``dt`` s (after this step's frames, which came during it): the motor's travel in rad
        over the step, then the timers at its end."""
        travelled = self._move(dt)
        self.t += dt
        if self._mode_at is not None and self.t >= self._mode_at[0]:
            self.put(0x6061, self._mode_at[1])
            self._mode_at = None
        if self.online and self.nmt_state == "INITIALISING":  # an NMT reset
            self._boot(communication_only=self._reset_command == NMT_RESET_COMMUNICATION)
        self._heartbeat_and_consumer()  # offline too: a drive off the bus hears no heartbeat either
        self.put(0x6064, math.floor(self.position / (2.0 * math.pi) * self.wheels.counts_per_rev))
        rpm = self.speed * 60.0 / (2.0 * math.pi)
        self.put(0x606C, round(rpm * self.wheels.actual_units_per_rpm))
        return travelled

    def _move(self, dt: float) -> float:
        if dt == 0:
            return 0.0
        S = State402
        if self.state in (S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE):
            rate = self._rad_per_s(self.get(0x6085), self.wheels.target_units_per_rpm)
            self.speed, travelled = ramp_step(self.speed, rate, dt)
            if self.speed == 0.0:
                if self.state is S.FAULT_REACTION_ACTIVE:
                    self._enter(S.FAULT)
                elif self.get(0x605A) <= 4:
                    self._enter(S.SWITCH_ON_DISABLED)
        else:
            target = 0.0
            if self.state is S.OPERATION_ENABLED and self.get(0x6061) == PROFILE_VELOCITY:
                target = self._rad_per_s(self.get(0x60FF), self.wheels.target_units_per_rpm)
            self.speed, travelled = lag_step(self.speed, target, dt, self.motor_tau)
        self.position += travelled
        return travelled

    def _send(self, can_id: int, data: bytes) -> None:
        if not self.online:
            return
        try:
            self.network.send_message(can_id, data)
        except can.CanError as err:
            self._send_failed(err)

    def _send_failed(self, err: can.CanError) -> None:
        self.stats.send_errors += 1
        if self.stats.send_errors <= 10:
            log.warning("drive %d: CAN send failed: %s", self.id, err)


@dataclass
class SimCia402Stats:
    """The two drives' counters, as ``SimulatedBase`` reports them (accepted, rejected, send_errors)."""

    drives: tuple[SimDriveStats, ...]

    @property
    def accepted(self) -> int:
        return sum(d.rpdos for d in self.drives)

    @property
    def rejected(self) -> int:
        return sum(d.rpdos_rejected for d in self.drives)

    @property
    def send_errors(self) -> int:
        return sum(d.send_errors for d in self.drives)


class SimCia402Base(SimulatedBase):
    """A base of two simulated CiA 402 drives on ``bus`` ([sim_base] kinematics: left and right wheel, or
    drive and steer motor, as ``Cia402Base`` has them); ``pose`` is its true pose in F*."""

    settings_type = SimCia402Settings

    @classmethod
    def from_settings(cls, bus: can.BusABC, settings: SimBaseSettings, options: Any, start: Pose2D) -> SimCia402Base:
        return cls(bus, settings, options, start)

    def __init__(
        self,
        bus: can.BusABC,
        settings: SimBaseSettings,
        options: SimCia402Settings | None = None,
        start: Pose2D = ORIGIN,
    ) -> None:
        self.bus = bus
        self.settings = settings
        self.options = options = options or SimCia402Settings()
        self.kinematics = settings.drive_kinematics()
        self._per_output = axis_per_output_radian(self.kinematics)
        self.network = canopen.Network(bus)  # not connected: step() reads the bus, no notifier thread
        eds = options.eds or eds_path()
        self.left, self.right = (
            SimCia402Drive(
                self.network, node, eds, motor_tau=settings.motor_tau, wheels=options, mode_delay=options.mode_delay
            )
            for node in options.nodes
        )
        self.drives = (self.left, self.right)
        self.stats = SimCia402Stats(tuple(d.stats for d in self.drives))
        self.t = 0.0
        self.pose = start
        self.twist = Twist(0.0, 0.0)

    @property
    def timed_out(self) -> bool:
        """A drive's heartbeat consumer ran out (the host fell silent)."""
        return any(d.consumer_expired for d in self.drives)

    def step(self, dt: float) -> None:
        """Read the bus, advance both drives by ``dt`` s, integrate the true pose."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        self._receive(self.t + dt)
        o = self.options
        axes = [
            d.step(dt) / o.gear_ratio * polarity * k
            for d, polarity, k in zip(self.drives, o.polarities, self._per_output, strict=True)
        ]
        self.t += dt
        if dt > 0:
            realised = self.kinematics.twist_from_axes(axes[0] / dt, axes[1] / dt)
            self.pose = integrate_unicycle_exact(self.pose, realised.v, realised.w, dt)
        speeds = [
            d.speed / o.gear_ratio * p * k for d, p, k in zip(self.drives, o.polarities, self._per_output, strict=True)
        ]
        self.twist = self.kinematics.twist_from_axes(speeds[0], speeds[1])

    def _receive(self, now: float) -> None:
        """At most ``MAX_FRAMES_PER_STEP`` frames (the rest wait in the socket for the next step): a
        simulator slower than the bus must still end its steps, or its heartbeat and consumer stop."""
        for _ in range(MAX_FRAMES_PER_STEP):
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as err:
                log.warning("CAN receive failed: %s", err)
                return
            if msg is None:
                return
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)  # SDO servers, NMT slaves
            for drive in self.drives:
                drive.on_frame(msg, now)
