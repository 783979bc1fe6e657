"""The CAN bench's CiA 402 part (``wmr-hil bench --can ... --protocol cia402``): the faults it drives and
the CANopen checks it makes on the observer's record (candump on SocketCAN, python-can on zenoh:).

The simulated drives are ``wmr-hil sim-drive`` (its signals fault one drive and silence the other,
as nothing on the bus can); the host is ``wmr-hil base``. After the common profile
(wmr_hil/nodes/can_bench.py) the bench, acting as servo and operator:

    fault     commands 0.2 m/s, SIGUSR1 to sim-drive: drive 1 sends EMCY 0x2310 and faults; the host
              must report it (its status ERROR) and quick-stop both drives
    reset     a fault reset while a non-zero command stands (refused), then at rest (done:
              wmr_hil/fault_reset.py, as ``wmr-hil drive reset-fault`` asks it)
    freeze    commands 0.2 m/s, SIGSTOP to the host: its heartbeat stops, each drive's consumer runs
              out (EMCY 0x8130, quick stop); SIGCONT once both EMCYs are on the wire; the thawed host
              finds the drives out of operation enabled and trips; reset again
    silence   commands 0.2 m/s, SIGUSR2 to sim-drive: drive 2 falls off the bus; the host must stop
              drive 1 (RPDO1 0x02 quick stop) within its drive_timeout of drive 2's last heartbeat

Each check splits into what the protocol and the code guarantee (``Check.passed``: frame contents,
their order, the states) and the wall clock (``Check.on_time``: periods, jitter, rates, delays), which
a VM run reports as LATE. Waits between the steps are liveness bounds, not measurements.
"""

from __future__ import annotations

import math
import signal
import struct
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from wmr_hil import topics
from wmr_hil.drivers.cia402 import (
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    PROFILE_VELOCITY,
    Cia402Settings,
    State402,
    axis_per_output_radian,
    state_from_statusword,
)
from wmr_hil.errors import MessageError
from wmr_hil.fault_reset import FaultResetReply, request_reset
from wmr_hil.messages import Health, HealthLevel

# can_bench imports this module only when a run is cia402's, so this import finds it loaded
from wmr_hil.nodes.can_bench import BenchRun, Check, CommandSample, WireFrame

if TYPE_CHECKING:
    from wmr_hil.drivers.base_driver import BaseSettings

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_HEARTBEAT = 0x8130
EMCY_OVER_CURRENT = 0x2310  # what sim-drive's SIGUSR1 raises
NMT_RESET_COMMUNICATION = 0x82
NMT_START = 0x01
#: Expedited SDO download command bytes by size, and the upload answers' (CiA 301).
SDO_DOWNLOAD = {0x2F: "<B", 0x2B: "<H", 0x27: "<I", 0x23: "<I"}
SDO_UPLOAD_ANSWER = {0x4F: "<B", 0x4B: "<H", 0x47: "<I", 0x43: "<I"}
SDO_UPLOAD_REQUEST = 0x40
BENCH_SPEED = 0.2  # m/s, the fault phases' command

#: [base.cia402] on a slow host (a VM under TCG: Python 10-15x slower): the times of
#: tests/drivers/test_cia402_vcan.py, so the loaded host's own lateness trips nothing. Its [base]
#: cmd_timeout is SLOW_CMD_TIMEOUT: the refused reset needs the command to stand between two arrivals.
SLOW_HOST = {
    "heartbeat_period": 0.2,
    "consumer_time": 3.0,
    "drive_heartbeat_period": 0.2,
    "drive_timeout": 3.0,
    "sync_period": 0.05,  # 100 TPDOs/s: the VM's first cia402 bench (SYNC 20 ms) fell behind its frames
    "sdo_timeout": 3.0,
    "mode_timeout": 6.0,
    "state_timeout": 6.0,
    "boot_timeout": 300.0,
}


SLOW_CMD_TIMEOUT = 0.5
#: [base] and [sim_base] on a slow host: fewer frames and steps per second for an emulated CPU (the VM's
#: first run at the defaults: commands 5 s late, 2.08 TPDOs per SYNC, the drives' heartbeats unheard 3 s)
SLOW_BASE = {"cmd_timeout": SLOW_CMD_TIMEOUT, "rate_hz": 20.0}
SLOW_SIM = {"step_hz": 100.0}


def host_options(judge_timing: bool) -> dict[str, float]:
    """The bench's [base.cia402] (the defaults on a host whose timing is judged)."""
    return {} if judge_timing else dict(SLOW_HOST)


# --- decoding the record ---------------------------------------------------------------------------------


class Sdo(NamedTuple):
    t: float
    index: int
    subindex: int
    value: int


class Rpdo(NamedTuple):
    t: float
    controlword: int
    velocity: int


class Tpdo1(NamedTuple):
    t: float
    statusword: int
    position: int


def sdo_downloads(frames: list[WireFrame], node: int) -> list[Sdo]:
    """Every expedited SDO download (a write) to ``node``, in order."""
    out = []
    for f in frames:
        if f.arbitration_id == 0x600 + node and len(f.data) == 8 and f.data[0] in SDO_DOWNLOAD:
            index, sub = struct.unpack_from("<HB", f.data, 1)
            (value,) = struct.unpack_from(SDO_DOWNLOAD[f.data[0]], f.data, 4)
            out.append(Sdo(f.t, index, sub, value))
    return out


def sdo_upload_answers(frames: list[WireFrame], node: int) -> list[Sdo]:
    """Every expedited SDO upload answer (a read's value) from ``node``, in order."""
    out = []
    for f in frames:
        if f.arbitration_id == 0x580 + node and len(f.data) == 8 and f.data[0] in SDO_UPLOAD_ANSWER:
            index, sub = struct.unpack_from("<HB", f.data, 1)
            (value,) = struct.unpack_from(SDO_UPLOAD_ANSWER[f.data[0]], f.data, 4)
            out.append(Sdo(f.t, index, sub, value))
    return out


def rpdos(frames: list[WireFrame], node: int) -> list[Rpdo]:
    """RPDO1 (0x6040 U16 + 0x60FF I32) to ``node``."""
    return [
        Rpdo(f.t, *struct.unpack("<Hi", f.data))
        for f in frames
        if f.arbitration_id == 0x200 + node and len(f.data) == 6
    ]


def tpdo1(frames: list[WireFrame], node: int) -> list[Tpdo1]:
    """TPDO1 (0x6041 U16 + 0x6064 I32) of ``node``."""
    return [
        Tpdo1(f.t, *struct.unpack("<Hi", f.data))
        for f in frames
        if f.arbitration_id == 0x180 + node and len(f.data) == 6
    ]


def emcys(frames: list[WireFrame], node: int, code: int) -> list[float]:
    """The times of ``node``'s EMCY frames with error ``code``."""
    return [
        f.t
        for f in frames
        if f.arbitration_id == 0x80 + node and len(f.data) >= 2 and struct.unpack_from("<H", f.data)[0] == code
    ]


def heartbeats(frames: list[WireFrame], node: int) -> list[tuple[float, int]]:
    return [(f.t, f.data[0]) for f in frames if f.arbitration_id == 0x700 + node and len(f.data) == 1]


def decode_commands(base: BaseSettings, options: Cia402Settings, frames: list[WireFrame]) -> list[CommandSample]:
    """Each RPDO1 pair (the left drive's, then the right's: ``Cia402Base._write_axes``) as the twist it
    drives, through the drives' units and polarities and the base's kinematics."""
    kinematics = base.drive_kinematics()
    per_output = axis_per_output_radian(kinematics)
    left, right = options.nodes
    out = []
    pending: tuple[float, int] | None = None
    for f in frames:
        if f.arbitration_id == 0x200 + left and len(f.data) == 6:
            pending = (f.t, struct.unpack("<Hi", f.data)[1])
        elif f.arbitration_id == 0x200 + right and len(f.data) == 6 and pending is not None:
            a = _wheel_speed(options, pending[1], options.left_polarity) * per_output[0]
            b = _wheel_speed(options, struct.unpack("<Hi", f.data)[1], options.right_polarity) * per_output[1]
            twist = kinematics.twist_from_axes(a, b)
            out.append(CommandSample(pending[0], twist.v, twist.w, None))
            pending = None
    return out


def _wheel_speed(options: Cia402Settings, target_raw: int, polarity: int) -> float:
    """The wheel rad/s a 0x60FF value commands (``Cia402Wheels.target_raw`` inverted)."""
    rpm = target_raw / options.target_units_per_rpm
    return rpm * 2.0 * math.pi / 60.0 / options.gear_ratio * polarity


def command_resolution(base: BaseSettings, options: Cia402Settings) -> tuple[float, float]:
    """The twist of one 0x60FF unit on each wheel: how far a decoded command may sit from the limit."""
    kinematics = base.drive_kinematics()
    per_output = axis_per_output_radian(kinematics)
    unit_a = abs(_wheel_speed(options, 1, 1)) * per_output[0]
    unit_b = abs(_wheel_speed(options, 1, 1)) * per_output[1]
    twist = kinematics.twist_from_axes(unit_a, unit_b)
    turn = kinematics.twist_from_axes(-unit_a, unit_b)
    return abs(twist.v) + abs(turn.v), abs(twist.w) + abs(turn.w)


# --- the fault phases ------------------------------------------------------------------------------------


class FaultPhases(NamedTuple):
    """Wall times (time.time) of what the bench did, and the operator's replies."""

    marks: dict[str, float]
    replies: dict[str, FaultResetReply]
    errors_reported: dict[str, bool]  # phase -> the host's status went ERROR


class StatusWatch:
    """The host's Health on wmr/<robot>/base/status (1 Hz): (its stamp, its level) as they come."""

    def __init__(self, session: Any, robot: str) -> None:
        self.seen: list[tuple[float, int]] = []
        self._changed = threading.Condition()
        self._sub = session.declare_subscriber(topics.base_status(robot), self._on_status)

    def _on_status(self, sample: Any) -> None:
        try:
            health = Health.decode(sample.payload.to_bytes())
        except MessageError:
            return
        with self._changed:
            self.seen.append((health.stamp_ns * 1e-9, health.level))
            self._changed.notify_all()

    def reported(self, level: HealthLevel, after: float) -> bool:
        """A status stamped after ``after`` (time.time) showed ``level``: one made after the event."""
        with self._changed:
            return any(t > after and seen == int(level) for t, seen in self.seen)

    def wait(self, level: HealthLevel, after: float, timeout: float) -> bool:
        with self._changed:
            return self._changed.wait_for(
                lambda: any(t > after and seen == int(level) for t, seen in self.seen), timeout
            )

    def close(self) -> None:
        self._sub.undeclare()


def run_fault_phases(
    run: BenchRun,
    session: Any,
    send: Callable[[float, float], None],
    live: Callable[[], list[WireFrame]],
    options: Cia402Settings,
    liveness: float,
) -> FaultPhases:
    """Drive the phases of the module docstring. ``send(v, w)`` is one servo command; ``live()`` the
    frames seen so far (at least the EMCYs); ``liveness`` the bound of every wait (s)."""
    marks: dict[str, float] = {}
    replies: dict[str, FaultResetReply] = {}
    reported: dict[str, bool] = {}
    status = StatusWatch(session, run.robot)
    host = _proc(run, "base")
    drives = _proc(run, "sim-drive")
    left, right = options.nodes

    def hold(v: float, w: float, seconds: float, until: Callable[[], bool] = lambda: False) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if until():
                return True
            send(v, w)
            time.sleep(1.0 / 30.0)
        return until()

    def reset(name: str, commanding: bool) -> None:
        stop = threading.Event()
        servo = None
        if commanding:  # a non-zero command stands throughout the request
            servo = threading.Thread(target=lambda: hold(BENCH_SPEED, 0.0, liveness, stop.is_set), daemon=True)
            servo.start()
            time.sleep(0.2)
        try:
            replies[name] = request_reset(session, run.robot, liveness)
        except Exception as err:  # the reply's absence is a check's detail
            replies[name] = FaultResetReply("", False, f"no answer: {err}")
        finally:
            stop.set()
            if servo is not None:
                servo.join()
        marks[name] = time.time()

    def rest() -> None:  # commands stop; the watchdog zeroes; the drives stand
        time.sleep(max(run.base.cmd_timeout * 3, 0.5))

    try:
        # fault: EMCY 0x2310 from the left drive while driving
        hold(BENCH_SPEED, 0.0, 1.0)
        marks["fault"] = time.time()
        drives.send_signal(signal.SIGUSR1)
        reported["fault"] = hold(BENCH_SPEED, 0.0, liveness, lambda: status.reported(HealthLevel.ERROR, marks["fault"]))
        hold(BENCH_SPEED, 0.0, 0.5)
        reset("reset refused", commanding=True)
        rest()
        reset("reset after the fault", commanding=False)
        hold(0.0, 0.0, 0.5)

        # freeze: the host's heartbeat stops while driving
        hold(BENCH_SPEED, 0.0, 1.0)
        marks["freeze"] = time.time()
        host.send_signal(signal.SIGSTOP)
        try:

            def both_ran_out() -> bool:
                seen = live()
                return all(any(t > marks["freeze"] for t in emcys(seen, n, EMCY_HEARTBEAT)) for n in (left, right))

            both = hold(BENCH_SPEED, 0.0, liveness, both_ran_out)
            reported["freeze: both consumers ran out"] = both
        finally:
            marks["thaw"] = time.time()
            host.send_signal(signal.SIGCONT)
        reported["thaw"] = status.wait(HealthLevel.ERROR, marks["thaw"], liveness)
        rest()
        reset("reset after the freeze", commanding=False)
        hold(0.0, 0.0, 0.5)

        # silence: drive 2 falls off the bus while driving
        hold(BENCH_SPEED, 0.0, 1.0)
        marks["silence drive"] = time.time()
        drives.send_signal(signal.SIGUSR2)
        reported["silence drive"] = hold(
            BENCH_SPEED, 0.0, liveness, lambda: status.reported(HealthLevel.ERROR, marks["silence drive"])
        )
        hold(BENCH_SPEED, 0.0, 0.5)
        marks["end"] = time.time()
    finally:
        status.close()
    return FaultPhases(marks, replies, reported)


def _proc(run: BenchRun, verb: str) -> Any:
    for proc in run.procs:
        if isinstance(proc.args, list) and len(proc.args) > 3 and proc.args[3] == verb:
            return proc
    raise RuntimeError(f"the bench has no {verb} process")


# --- the checks ------------------------------------------------------------------------------------------


def checks(
    run: BenchRun,
    frames: list[WireFrame],
    phases: dict[str, tuple[float, float]],
    faults: FaultPhases | None,
    options: Cia402Settings,
    sim_log: str,
) -> list[Check]:
    out: list[Check] = []
    nodes = options.nodes
    running = (phases["forward"][0], phases["silence"][1])
    out.append(_startup_check(frames, nodes))
    out.append(_mode_check(frames, nodes))
    out.append(_enable_check(frames, nodes))
    out.append(_sync_check(frames, running, options))
    out.append(_tpdo_check(frames, running, nodes))
    out.append(_heartbeat_check(frames, running, options))
    out.append(_watchdog_controlword_check(frames, phases, nodes))
    if faults is None:
        return out
    m = faults.marks
    out.append(_emcy_check(frames, m, faults, nodes))
    out.append(_reset_check(frames, m, faults, nodes))
    out.append(_freeze_check(frames, m, faults, options, sim_log))
    out.append(_silence_check(frames, m, faults, options))
    return out


def _first(items: list[Any], after: float = -math.inf) -> Any:
    return next((i for i in items if i.t > after), None)


def _startup_check(frames: list[WireFrame], nodes: tuple[int, int]) -> Check:
    """NMT reset communication -> boot-up -> SDO configuration -> NMT start -> operational heartbeats."""
    details = []
    ok = True
    for node in nodes:
        resets = [
            f.t for f in frames if f.arbitration_id == NMT_ID and f.data[:2] == bytes([NMT_RESET_COMMUNICATION, node])
        ]
        starts = [f.t for f in frames if f.arbitration_id == NMT_ID and f.data[:2] == bytes([NMT_START, node])]
        beats = heartbeats(frames, node)
        boot = next((t for t, state in beats if state == 0x00 and resets and t > resets[0]), math.inf)
        writes = sdo_downloads(frames, node)
        config = [w.t for w in writes if w.index in (0x1017, 0x1016, 0x6007, 0x6060)]
        operational = next((t for t, state in beats if state == 0x05 and starts and t > starts[0]), math.inf)
        node_ok = (
            bool(resets and starts and config)
            and resets[0] < boot < min(config)
            and max(config) < starts[0] < operational < math.inf
        )
        ok &= node_ok
        details.append(f"drive {node}: {'reset, boot-up, SDO, start, 0x05' if node_ok else 'out of order or missing'}")
    return Check(
        "NMT start-up: reset communication, boot-up, SDO configuration, start, heartbeat operational",
        ok,
        "; ".join(details),
    )


def _mode_check(frames: list[WireFrame], nodes: tuple[int, int]) -> Check:
    """0x6060 = 3 written, then 0x6061 read back as 3 (on the wire: the drive's SDO answer)."""
    details = []
    ok = True
    for node in nodes:
        written = next(
            (w.t for w in sdo_downloads(frames, node) if (w.index, w.value) == (0x6060, PROFILE_VELOCITY)), None
        )
        shown = [
            a for a in sdo_upload_answers(frames, node) if a.index == 0x6061 and written is not None and a.t > written
        ]
        confirmed = bool(shown) and shown[-1].value == PROFILE_VELOCITY
        ok &= confirmed
        details.append(
            f"drive {node}: 0x6060 = 3 {'written' if written else 'not written'}, "
            f"0x6061 read {[a.value for a in shown]}"
        )
    return Check("0x6060 = 3 (profile velocity) confirmed by 0x6061 by SDO", ok, "; ".join(details))


def _enable_check(frames: list[WireFrame], nodes: tuple[int, int]) -> Check:
    """Every enable walk: 0x60FF = 0 before its 0x06, 0x07, 0x0F; then the TPDO1 statusword shows
    operation enabled."""
    details = []
    ok = True
    for node in nodes:
        walks = 0
        zero_first = True
        seen_zero = False
        steps: list[int] = []
        for w in sdo_downloads(frames, node):
            if (w.index, w.value) == (0x60FF, 0):
                seen_zero = True
            elif w.index == 0x6040 and w.value in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION):
                steps.append(w.value)
                if w.value == CW_ENABLE_OPERATION:
                    walks += 1
                    zero_first &= seen_zero
                    seen_zero = False
        first_enable = next(
            (w.t for w in sdo_downloads(frames, node) if (w.index, w.value) == (0x6040, CW_ENABLE_OPERATION)), math.inf
        )
        enabled = any(
            state_from_statusword(p.statusword) is State402.OPERATION_ENABLED
            for p in tpdo1(frames, node)
            if p.t > first_enable
        )
        in_order = steps[:3] == [CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION]
        ok &= walks > 0 and zero_first and enabled and in_order
        details.append(
            f"drive {node}: {walks} walks, 0x60FF = 0 before each 0x0F {'yes' if zero_first else 'NO'}, "
            f"first walk {[hex(s) for s in steps[:3]]}, TPDO1 operation enabled {'yes' if enabled else 'no'}"
        )
    return Check(
        "state machine to operation enabled (SDO walk, statusword in TPDO1), 0x60FF = 0 before each enable",
        ok,
        "; ".join(details),
    )


def _sync_check(frames: list[WireFrame], window: tuple[float, float], options: Cia402Settings) -> Check:
    syncs = [f.t for f in frames if f.arbitration_id == SYNC_ID and window[0] <= f.t <= window[1]]
    gaps = np.diff(syncs) if len(syncs) > 1 else np.array([math.inf])
    period = options.sync_period
    jitter = np.abs(gaps - period)
    median = float(np.median(gaps))
    p99 = float(np.percentile(jitter, 99))
    return Check(
        f"SYNC every {1e3 * period:g} ms from the host",
        len(syncs) > 20 and all(f.data == b"" for f in frames if f.arbitration_id == SYNC_ID),
        f"{len(syncs)} SYNC, period median {1e3 * median:.2f} ms, |jitter| p50 {1e3 * float(np.median(jitter)):.2f} ms "
        f"p99 {1e3 * p99:.2f} ms, largest gap {1e3 * float(gaps.max()):.1f} ms",
        # a SYNC over a period late is one a drive's TPDOs answer a cycle late: the p99 must stay under it
        on_time=abs(median - period) <= 0.1 * period and p99 < period,
    )


def _tpdo_check(frames: list[WireFrame], window: tuple[float, float], nodes: tuple[int, int]) -> Check:
    """TPDO1 (6 bytes) and TPDO2 (4 bytes) of each drive on SYNC: 4 per SYNC over the profile."""
    inside = [f for f in frames if window[0] <= f.t <= window[1]]
    syncs = sum(f.arbitration_id == SYNC_ID for f in inside)
    sizes = {0x180 + n: 6 for n in nodes} | {0x280 + n: 4 for n in nodes}
    counts = {cob: sum(f.arbitration_id == cob for f in inside) for cob in sizes}
    wrong = sum(1 for f in inside if f.arbitration_id in sizes and len(f.data) != sizes[f.arbitration_id])
    per_sync = sum(counts.values()) / syncs if syncs else 0.0
    return Check(
        "TPDO1 and TPDO2 of each drive on every SYNC",
        all(counts.values()) and wrong == 0 and per_sync <= len(sizes) + 0.05,
        f"{per_sync:.2f} TPDOs per SYNC ({', '.join(f'0x{c:03X}: {n}' for c, n in counts.items())}; "
        f"{syncs} SYNC), {wrong} of a wrong size",
        on_time=per_sync >= len(sizes) - 0.1,
    )


def _heartbeat_check(frames: list[WireFrame], window: tuple[float, float], options: Cia402Settings) -> Check:
    beats = heartbeats(frames, options.host_node_id)
    inside = [t for t, _ in beats if window[0] <= t <= window[1]]
    gaps = np.diff(inside) if len(inside) > 1 else np.array([math.inf])
    period = options.heartbeat_period
    return Check(
        f"the host's heartbeat 0x{0x700 + options.host_node_id:03X}#05 every {1e3 * period:g} ms",
        len(inside) > 5 and all(state == 0x05 for _, state in beats),
        f"{len(inside)} heartbeats, period median {1e3 * float(np.median(gaps)):.1f} ms, "
        f"largest gap {1e3 * float(gaps.max()):.1f} ms "
        f"(the drives' consumer {1e3 * options.consumer_time:g} ms)",
        on_time=float(gaps.max()) < options.consumer_time,
    )


def _watchdog_controlword_check(
    frames: list[WireFrame], phases: dict[str, tuple[float, float]], nodes: tuple[int, int]
) -> Check:
    """In the profile's silence: the watchdog's zeros keep the drives enabled (0x0F, velocity 0)."""
    start, end = phases["silence"]
    ok = True
    details = []
    for node in nodes:
        sent = [p for p in rpdos(frames, node) if start < p.t <= end]
        zeros = [p for p in sent if p.velocity == 0]
        last_moving = max((p.t for p in sent if p.velocity != 0), default=start)
        after = [p for p in sent if p.t > last_moving]
        node_ok = bool(after) and all(p.controlword == CW_ENABLE_OPERATION and p.velocity == 0 for p in after)
        ok &= node_ok
        details.append(
            f"drive {node}: {len(zeros)} zero RPDO1, controlwords {sorted({hex(p.controlword) for p in after})}"
        )
    return Check("watchdog: RPDO1 velocity 0 with 0x0F kept (enabled, standing)", ok, "; ".join(details))


def _emcy_check(frames: list[WireFrame], m: dict[str, float], faults: FaultPhases, nodes: tuple[int, int]) -> Check:
    """EMCY 0x2310 from drive 1 -> the host reports it and quick-stops both drives, whatever is commanded."""
    left = nodes[0]
    emcy = [t for t in emcys(frames, left, EMCY_OVER_CURRENT) if t > m["fault"]]
    t0 = emcy[0] if emcy else math.inf
    end = m["reset refused"]
    stopped = {n: [p for p in rpdos(frames, n) if t0 < p.t < end] for n in nodes}
    first_stop = {n: next((p.t for p in ps if p.controlword == CW_QUICK_STOP), math.inf) for n, ps in stopped.items()}
    held = all(
        ps
        and all(p.controlword == CW_QUICK_STOP and p.velocity == 0 for p in ps if p.t >= first_stop[n])
        and first_stop[n] < end
        for n, ps in stopped.items()
    )
    delay = max(first_stop.values()) - t0
    return Check(
        "EMCY 0x2310 from drive 1: reported by the host (status ERROR), both drives quick-stopped (RPDO1 0x02, 0)",
        bool(emcy) and faults.errors_reported.get("fault", False) and held,
        f"{len(emcy)} EMCY; status ERROR {'yes' if faults.errors_reported.get('fault') else 'no'}; "
        f"quick stop to both {1e3 * delay:.0f} ms after the EMCY, held with the command standing",
        on_time=delay <= 0.1,
    )


def _reset_check(frames: list[WireFrame], m: dict[str, float], faults: FaultPhases, nodes: tuple[int, int]) -> Check:
    """The operator's reset: refused while a non-zero command stands (no 0x80 on the wire), done at rest:
    0x80 edge to the faulted drive, every drive walked again with 0x60FF = 0 first."""
    r = faults.replies
    refused, done, again = r.get("reset refused"), r.get("reset after the fault"), r.get("reset after the freeze")
    left = nodes[0]
    between = [w for w in sdo_downloads(frames, left) if m["fault"] < w.t < m["reset refused"]]
    no_edge = all(not (w.index == 0x6040 and w.value & CW_FAULT_RESET) for w in between)
    walk = [w for w in sdo_downloads(frames, left) if m["reset refused"] < w.t <= m["reset after the fault"]]
    edge = any(w.index == 0x6040 and w.value == CW_FAULT_RESET for w in walk)
    enabled = all(
        any(
            state_from_statusword(p.statusword) is State402.OPERATION_ENABLED
            for p in tpdo1(frames, n)
            if m["reset after the fault"] < p.t < m["freeze"]
        )
        for n in nodes
    )
    ok = bool(refused and not refused.done and "non-zero command" in refused.detail) and no_edge
    ok &= bool(done and done.done and again and again.done) and edge and enabled
    return Check(
        "operator's fault reset: refused while a non-zero command stands, then done (0x80 edge, walk, enabled)",
        ok,
        f"refused: {refused.detail if refused else '-'}; at rest: {done.detail if done else '-'}; "
        f"after the freeze: {again.detail if again else '-'}; 0x80 edge {'yes' if edge else 'no'}, "
        f"none while refused {'yes' if no_edge else 'NO'}",
    )


def _freeze_check(
    frames: list[WireFrame], m: dict[str, float], faults: FaultPhases, options: Cia402Settings, sim_log: str
) -> Check:
    """SIGSTOP of the host: after its last heartbeat each drive's consumer runs out (EMCY 0x8130) and
    quick-stops it (the simulated drives' log), then the thawed host trips rather than drive on."""
    beats = [t for t, _ in heartbeats(frames, options.host_node_id) if m["freeze"] - 1.0 < t < m["thaw"]]
    last = max(beats, default=math.nan)
    after = {n: [t for t in emcys(frames, n, EMCY_HEARTBEAT) if last < t <= m["thaw"] + 0.5] for n in options.nodes}
    delays = [1e3 * (ts[0] - last) for ts in after.values() if ts]
    # the drives' own record (a frozen host's SYNC stops on zenoh:, so no TPDO shows it there)
    quick = [
        t
        for t in log_times(sim_log, "operation enabled -> quick stop active")
        if m["freeze"] - 1.0 < t < m["thaw"] + 1.0
    ]
    ok = all(after.values()) and len(quick) >= 2 and faults.errors_reported.get("thaw", False)
    return Check(
        "host frozen (SIGSTOP): each drive's heartbeat consumer runs out (EMCY 0x8130) and quick-stops it",
        ok,
        f"EMCY 0x8130 {[round(d) for d in delays]} ms after the host's last heartbeat "
        f"(consumer {1e3 * options.consumer_time:g} ms); {len(quick)} quick stops in the drives' log; "
        f"the thawed host tripped {'yes' if faults.errors_reported.get('thaw') else 'no'}",
        on_time=bool(delays) and max(delays) <= 1e3 * options.consumer_time + 100.0,
    )


def _silence_check(frames: list[WireFrame], m: dict[str, float], faults: FaultPhases, options: Cia402Settings) -> Check:
    """Drive 2 silenced: its heartbeats end (the last one may precede the signal by a period); only
    after it does the host stop drive 1 (RPDO1 0x02, 0, enabled 0x0F before), and it holds it there."""
    left, right = options.nodes
    start = m["silence drive"]
    beats = [t for t, _ in heartbeats(frames, right) if t < m["end"]]
    last_beat = max(beats, default=math.nan)
    to_left = [p for p in rpdos(frames, left) if start < p.t <= m["end"]]
    first_stop = next((p.t for p in to_left if p.controlword == CW_QUICK_STOP), math.inf)
    held = all(p.controlword == CW_QUICK_STOP and p.velocity == 0 for p in to_left if p.t >= first_stop)
    enabled_before = all(p.controlword == CW_ENABLE_OPERATION for p in to_left if p.t < first_stop)
    delay = first_stop - last_beat
    reported = faults.errors_reported.get("silence drive", False)
    return Check(
        "one drive silenced: the host stops the other (RPDO1 0x02 to drive 1) and holds it",
        last_beat < first_stop < math.inf and held and enabled_before and reported,
        f"drive 2's last heartbeat {1e3 * (last_beat - start):+.0f} ms from the signal; drive 1 quick-stopped "
        f"{1e3 * delay:.0f} ms after it (drive_timeout {1e3 * options.drive_timeout:g} ms); status ERROR "
        f"{'yes' if reported else 'no'}",
        on_time=delay <= options.drive_timeout + 0.1,
    )


def log_times(log_text: str, text: str) -> list[float]:
    """The wall times (time.time) of a process log's lines holding ``text`` (logging's asctime, local)."""
    out = []
    for line in log_text.splitlines():
        if text in line:
            try:
                stamp = time.strptime(line[:19], "%Y-%m-%d %H:%M:%S")
                out.append(time.mktime(stamp) + int(line[20:23]) / 1e3)
            except (ValueError, IndexError):
                continue
    return out
