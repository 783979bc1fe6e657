"""The CAN bench test: the motor driver (and the simulated base) as processes, checked on the wire.

``wmr-hil bench --can socketcan:vcan0 [--protocol wmr|agilex]`` starts a Zenoh router, ``wmr-hil
sim-base`` and ``wmr-hil base`` on the bus, both speaking [base] protocol, drives a scripted command
profile through Zenoh as the servo would, and checks what a technician would with an independent
observer on the bus: ``candump`` (can-utils) writing a candump log on SocketCAN, else a second
python-can bus of the same interface. Every frame of the log is decoded with
cantools against the protocol's DBC (drivers/wmr_base.dbc, drivers/agilex.dbc). With ``--no-sim-base``
the same run drives a real base on can0.

Per protocol: wmr checks the rolling counter and checksum of every command frame; agilex checks that
0x421 selects CAN command mode before the first 0x111 and the base's 0x211 reports it, that the base
sends 0x221 and 0x311, and that the driver stops with a zero 0x111 and standby. Then, for both, the
command rate, the limits, the ramp, the watchdog and the odometry.

Profile (seconds): forward 0.3 m/s for 2, arc 0.2 m/s + 0.5 rad/s for 2, an over-limit request of
3 m/s and 6 rad/s for 1 (plus malformed payloads; the driver scales it by one factor, to v_max and
w_max at once), then silence for 1.5 (the watchdog must stop the
wheels within cmd_timeout plus one command period).
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import can
import numpy as np

from wmr_hil import topics
from wmr_hil.command_gate import ServoRole
from wmr_hil.config import dump_toml
from wmr_hil.drivers.agilex import (
    CTRL_MODE_CONFIG_ID,
    MOTION_COMMAND_ID,
    MOTION_STATE_ID,
    ODOMETRY_ID,
    SYSTEM_STATE_ID,
    AgilexProtocol,
    ControlMode,
)
from wmr_hil.drivers.base_driver import BaseSettings
from wmr_hil.drivers.can_protocol import COUNTER_MODULO, BaseProtocol, load_database
from wmr_hil.errors import ConfigError, MessageError, WmrError
from wmr_hil.kinematics.drive import DriveKind
from wmr_hil.messages import Odometry, VelocityCommand
from wmr_hil.transport import ZenohSettings, open_session

#: [base] protocols whose frames the bench knows how to check.
BENCH_PROTOCOLS = ("wmr", "agilex", "cia402")
#: (name, duration s, v, w) of the scripted profile; None = publish nothing.
PROFILE: tuple[tuple[str, float, float | None, float | None], ...] = (
    ("forward", 2.0, 0.3, 0.0),
    ("arc", 2.0, 0.2, 0.5),
    ("over-limit", 1.0, 3.0, 6.0),
    ("silence", 1.5, None, None),
)
COMMAND_RATE = 30.0  # Hz, like the camera


@dataclass
class Check:
    """One bench row. ``passed`` is what the code guarantees (frame contents, order, limits); ``on_time``
    is the wall-clock part (rates, latencies), which a loaded or emulated host can miss for nothing."""

    name: str
    passed: bool
    detail: str
    on_time: bool = True

    def result(self, judge_timing: bool) -> str:
        if not self.passed:
            return "FAIL"
        if self.on_time:
            return "PASS"
        return "FAIL (late)" if judge_timing else "LATE (host load, not judged)"


@dataclass
class WireFrame:
    t: float  # wall-clock seconds
    arbitration_id: int
    data: bytes


@dataclass
class BenchRun:
    spec: str
    sim_base: bool
    base: BaseSettings
    workdir: Path
    protocol: str = "wmr"
    options: Any = None  # the protocol's [base.<protocol>] settings (Cia402Settings for cia402)
    robot: str = field(default_factory=lambda: f"bench{os.getpid()}")
    endpoint: str = ""
    procs: list[subprocess.Popen] = field(default_factory=list)
    startup_timeout: float = 90.0  # s for the driver to subscribe and the base to answer (STARTUP_TIMEOUT)


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _exited(run: BenchRun) -> str:
    """The bench's processes that have already exited, each with the tail of its log (what went wrong)."""
    lines = []
    for proc in run.procs:
        if proc.poll() is not None:
            verb = proc.args[3] if isinstance(proc.args, list) and len(proc.args) > 3 else "?"
            log = run.workdir / f"{verb}.log"
            tail = log.read_text(errors="replace").strip().splitlines()[-5:] if log.exists() else []
            lines.append(f"{verb} (exit {proc.returncode}): " + " | ".join(tail))
    return "; ".join(lines)


def _wait_for_frame(run: BenchRun, observer: Observer, arbitration_id: int) -> None:
    """Wait (a liveness bound, run.startup_timeout) until the observer has seen ``arbitration_id``."""
    deadline = time.monotonic() + run.startup_timeout
    while not any(f.arbitration_id == arbitration_id for f in observer.live()):
        dead = _exited(run)
        if dead or time.monotonic() > deadline:
            raise RuntimeError(
                f"the simulated base never sent 0x{arbitration_id:03X}; exited at start-up: {dead or 'none'}"
            )
        time.sleep(0.05)


def _spawn(run: BenchRun, verb: str, config: Path) -> subprocess.Popen:
    log = open(run.workdir / f"{verb}.log", "wb")  # noqa: SIM115 - handed to the child
    proc = subprocess.Popen(
        [sys.executable, "-m", "wmr_hil.cli", verb, "--config", str(config)],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
    )
    log.close()
    run.procs.append(proc)
    return proc


class Observer:
    """Frames on the bus, seen from outside the stack: candump on SocketCAN, else a python-can bus."""

    def __init__(self, run: BenchRun, live_ids: tuple[int, ...] = ()) -> None:
        self.run = run
        self.frames: list[WireFrame] = []
        #: ids the bench waits on while it runs (``live``): candump's record is read only at the end
        self.live_ids = live_ids
        self._live: list[WireFrame] = []
        self.log_path = run.workdir / "candump.log"
        self._candump: subprocess.Popen | None = None
        self._bus: can.BusABC | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        kind, _, channel = run.spec.partition(":")
        self.kind, self.channel = kind, channel

    def start(self) -> None:
        if self.kind == "socketcan" and shutil.which("candump"):
            out = open(self.log_path, "wb")  # noqa: SIM115 - candump's stdout
            self._candump = subprocess.Popen(["candump", "-L", self.channel], stdout=out, stderr=subprocess.DEVNULL)
            out.close()
            if self.live_ids:  # a kernel-filtered socket of its own: only these ids cost the bench anything
                filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.live_ids]
                self._bus = can.Bus(interface=self.kind, channel=self.channel, can_filters=filters)
                self._thread = threading.Thread(target=self._read_live, daemon=True)
                self._thread.start()
            return
        if self.kind == "zenoh":
            deadline = time.monotonic() + STARTUP_TIMEOUT
            while self._bus is None:  # the router may still be starting
                try:
                    self._bus = can.Bus(
                        interface="zenoh", channel=self.channel, robot=self.run.robot, zenoh_connect=[self.run.endpoint]
                    )
                except Exception:  # zenoh's ZError, wrapped or not
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
        else:
            self._bus = can.Bus(interface=self.kind, channel=self.channel)
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def live(self) -> list[WireFrame]:
        """The frames seen so far: every frame on a python-can observer, ``live_ids`` beside candump."""
        return list(self._live if self._candump is not None else self.frames)

    def _read_live(self) -> None:
        assert self._bus is not None
        while not self._stop.is_set():
            msg = self._bus.recv(0.1)
            if msg is not None:
                self._live.append(WireFrame(msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def _read(self) -> None:
        assert self._bus is not None
        with open(self.log_path, "w") as log:
            while not self._stop.is_set():
                msg = self._bus.recv(0.1)
                if msg is None:
                    continue
                # the sender's stamp, as candump's: zenoh: stamps a frame when it goes on the bus (a wire
                # has no delivery delay; the bench's own arrival time would add its process's)
                t = msg.timestamp or time.time()
                self.frames.append(WireFrame(t, msg.arbitration_id, bytes(msg.data)))
                log.write(f"({t:.6f}) {self.channel} {msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}\n")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        if self._bus is not None:
            self._bus.shutdown()
        if self._candump is not None:
            self._candump.send_signal(signal.SIGINT)
            self._candump.wait(5)
            self.frames = parse_candump_log(self.log_path)


def parse_candump_log(path: Path) -> list[WireFrame]:
    """Frames of a ``candump -L`` log: ``(1700000000.123456) vcan0 100#0011223344556677``."""
    frames = []
    for line in path.read_text().splitlines():
        try:
            stamp, _iface, frame = line.split()
            ident, data = frame.split("#")
            frames.append(WireFrame(float(stamp.strip("()")), int(ident, 16), bytes.fromhex(data)))
        except ValueError:
            continue
    return frames


#: Seconds for the processes to come up: generous, as the bench also runs in a software-emulated VM
#: where importing python-can alone takes seconds.
STARTUP_TIMEOUT = 90.0


def _open_when_up(run: BenchRun, settings: ZenohSettings) -> Any:
    """A session to the bench's router, retrying while the router process starts (not after it died)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT
    while True:
        try:
            return open_session(settings)
        except WmrError as exc:
            dead = _exited(run)
            if dead or time.monotonic() > deadline:
                raise RuntimeError(f"{exc}; exited at start-up: {dead or 'none'}") from exc
            time.sleep(0.2)


def _publish_profile(
    run: BenchRun,
    odometry: list[Odometry],
    then: Callable[[Any, Callable[[float, float], int]], None] | None = None,
) -> dict[str, tuple[float, float]]:
    """Drive the profile through Zenoh; returns each phase's (start, end) wall time. ``then(session,
    send)`` runs after it on the same session (``send(v, w)``: one command as the servo)."""
    session = _open_when_up(run, ZenohSettings(connect=(run.endpoint,)))
    phases: dict[str, tuple[float, float]] = {}
    try:

        def on_odom(sample: Any) -> None:
            with contextlib.suppress(MessageError):
                odometry.append(Odometry.decode(sample.payload.to_bytes()))

        sub = session.declare_subscriber(topics.odometry(run.robot), on_odom)
        pub = session.declare_publisher(topics.cmd_vel(run.robot))
        role = ServoRole(session, run.robot, pub)  # the bench is the servo here: the driver obeys only its holder
        deadline = time.monotonic() + run.startup_timeout
        while not (pub.matching_status.matching and odometry):
            dead = _exited(run)
            if dead or time.monotonic() > deadline:
                raise RuntimeError(
                    "the motor driver never subscribed, or the base never gave feedback"
                    + (f"; exited at start-up: {dead}" if dead else "")
                )
            time.sleep(0.05)
        seq = itertools.count(1)
        send_lock = threading.Lock()

        def send(v: float, w: float) -> int:
            with send_lock:  # one sequence for every thread that commands
                n = next(seq)
                now = time.time_ns()
                pub.put(VelocityCommand(now, n, v, w, now, n).encode(), source_info=role.source_info(n))
                return n

        for name, duration, v, w in PROFILE:
            t0 = time.time()
            end = time.monotonic() + duration
            while time.monotonic() < end:
                if v is not None and w is not None:
                    n = send(v, w)
                    if name == "over-limit" and n % 10 == 0:
                        pub.put(b"\x02\x01" + b"\xff" * 48)  # right size, NaN speeds: must be dropped
                time.sleep(1.0 / COMMAND_RATE)
            phases[name] = (t0, time.time())
        if then is not None:
            then(session, send)
        sub.undeclare()
    finally:
        session.close()
    return phases


#: The acceleration check's window, in command periods. The driver ramps by a_max times the time it
#: measured since its last frame, so over a window the wire shows a_max whatever the frames' jitter;
#: between two consecutive frames one late and one on time looked like 2-3 a_max in the CI VM.
RAMP_WINDOW_PERIODS = 5


def largest_slope(samples: list[tuple[float, float]], window: float) -> float:
    """The largest |x(t2) - x(t1)| / (t2 - t1) over pairs at least ``window`` s apart (t2 the first such
    sample after t1); samples (t, x) in time order. 0 for fewer than two such samples."""
    worst = 0.0
    j = 0
    for t1, x1 in samples:
        while j < len(samples) and samples[j][0] - t1 < window:
            j += 1
        if j == len(samples):
            break
        t2, x2 = samples[j]
        worst = max(worst, abs(x2 - x1) / (t2 - t1))
    return worst


class CommandSample(NamedTuple):
    """One wheel command frame seen on the wire: its time, drive and turn (m/s and rad/s on a synchro
    or AgileX base), and its rolling counter where the protocol has one."""

    t: float
    a: float
    b: float
    counter: int | None


def acceleration_check(samples: list[CommandSample], a_max: float, period: float) -> Check:
    """The limiter's guarantee, frame by frame: a step no larger than a_max times the time since the
    previous frame (the observer's timestamps jitter: half a period and 2 cm/s of slack), but for the
    watchdog's cut to exactly zero (category 0, docs/faults.md): a host that delivers the bench's
    commands more than cmd_timeout apart (the emulated VM under load) gets one, and the ramp starts
    again from zero. A cut while driving is the wall-clock part, with the slope over a window of
    periods (a stalled host sends its steps bunched)."""
    worst = largest_slope([(c.t, c.a) for c in samples], RAMP_WINDOW_PERIODS * period)
    pairs = list(itertools.pairwise(samples))
    jumps = [
        abs(c2.a - c1.a) - (a_max * max(c2.t - c1.t, period) * 1.5 + 0.02)
        for c1, c2 in pairs
        if not (c2.a == 0.0 and c2.b == 0.0)
    ]
    cuts = sum(1 for c1, c2 in pairs if c2.a == c2.b == 0.0 and (c1.a or c1.b))
    return Check(
        "acceleration limit honoured",
        bool(samples) and max(jumps, default=0.0) <= 0.0,
        f"largest drive-speed slope over {RAMP_WINDOW_PERIODS} periods {worst:.2f} m/s^2 (limit {a_max}); "
        f"{sum(j > 0.0 for j in jumps)} frame steps over a_max x their interval; {cuts} watchdog cuts while driving",
        on_time=worst <= 1.5 * a_max + 0.2 and cuts == 0,
    )


def _decode_commands(run: BenchRun, frames: list[WireFrame]) -> tuple[list[CommandSample], list[str], str]:
    """The command frames of [base] protocol decoded twice, by the stack's decoder and by cantools
    against the protocol's DBC; the samples, the errors and the DBC's file name."""
    decoded: list[CommandSample] = []
    bad: list[str] = []
    if run.protocol == "cia402":
        from wmr_hil.nodes import can_bench_cia402 as cia402

        left, right = run.options.nodes
        bad = [
            f"0x{f.arbitration_id:03X}#{f.data.hex()}"
            for f in frames
            if f.arbitration_id in (0x200 + left, 0x200 + right) and len(f.data) != 6
        ]
        return cia402.decode_commands(run.base, run.options, frames), bad, "RPDO1 (0x6040 U16, 0x60FF I32)"
    if run.protocol == "agilex":
        agilex = AgilexProtocol()
        for f in frames:
            if f.arbitration_id != MOTION_COMMAND_ID:
                continue
            try:
                command = agilex.decode_motion_command(_message(f))
                agilex.db.decode_message(f.arbitration_id, f.data)
            except (MessageError, KeyError, ValueError) as err:
                bad.append(str(err))
                continue
            decoded.append(CommandSample(f.t, command.linear, command.angular, None))
        return decoded, bad, "agilex.dbc"
    protocol = BaseProtocol(DriveKind(run.base.kinematics))
    db = load_database()
    for f in frames:
        if f.arbitration_id != protocol.command_id:
            continue
        try:
            c = protocol.decode_command(_message(f))
            db.decode_message(f.arbitration_id, f.data)
        except (MessageError, KeyError, ValueError) as err:
            bad.append(str(err))
            continue
        decoded.append(CommandSample(f.t, c.a, c.b, c.counter))
    return decoded, bad, "wmr_base.dbc"


def _message(f: WireFrame) -> can.Message:
    return can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)


def _check_frames(
    run: BenchRun, frames: list[WireFrame], phases: dict[str, tuple[float, float]], odometry: list[Odometry]
) -> list[Check]:
    checks: list[Check] = []
    decoded, bad, dbc = _decode_commands(run, frames)
    tolerance = (1e-3, 1e-3)
    if run.protocol == "cia402":
        from wmr_hil.nodes import can_bench_cia402 as cia402

        # the profile's checks on the profile's frames: the fault phases after it command again
        decoded = [c for c in decoded if c.t <= phases["silence"][1]]
        resolution = cia402.command_resolution(run.base, run.options)
        tolerance = (max(1e-3, resolution[0]), max(1e-3, resolution[1]))
    checks.append(
        Check(
            (f"frames decode as {dbc}" if run.protocol == "cia402" else f"frames decode with cantools against {dbc}")
            + (", checksums valid" if run.protocol == "wmr" else ""),
            bool(decoded) and not bad,
            f"{len(decoded)} command frames, {len(bad)} bad {bad[:2]}",
        )
    )
    if run.protocol == "wmr":
        counters = [c.counter for c in decoded]
        jumps = [(b - a) % COUNTER_MODULO for a, b in itertools.pairwise(counters)]  # type: ignore[operator]
        checks.append(
            Check(
                "rolling counter +1 on every command frame",
                bool(jumps) and all(j == 1 for j in jumps),
                f"{sum(j != 1 for j in jumps)} irregular steps of {len(jumps)}",
            )
        )
    elif run.protocol == "agilex":
        checks += _agilex_checks(run, frames, decoded)
    t_active = [c.t for c in decoded if phases["forward"][0] <= c.t <= phases["over-limit"][1]]
    gaps = np.diff(t_active) if len(t_active) > 1 else np.array([math.inf])
    period = 1.0 / run.base.rate_hz
    rate = (len(t_active) - 1) / (t_active[-1] - t_active[0]) if len(t_active) > 1 else 0.0
    checks.append(
        Check(
            f"command frames at >= {run.base.rate_hz:g} Hz, no gap > 2 periods",
            len(t_active) > 1,
            f"{rate:.1f} frames/s, largest gap {1e3 * float(gaps.max()):.1f} ms",
            on_time=rate >= 0.95 * run.base.rate_hz and float(gaps.max()) <= 2.0 * period + 0.02,
        )
    )
    a_lim, b_lim = run.base.v_max, run.base.w_max
    peak_a = max((abs(c.a) for c in decoded), default=math.inf)
    peak_b = max((abs(c.b) for c in decoded), default=math.inf)
    checks.append(
        Check(
            "speed limits honoured (over-limit request scaled down)",
            peak_a <= a_lim + tolerance[0] and peak_b <= b_lim + tolerance[1],
            f"peak |drive| {peak_a:.3f} <= {a_lim}, peak |turn| {peak_b:.3f} <= {b_lim}",
            on_time=peak_a > 0.9 * a_lim,  # reaching the limit within the phase needs the ramp's ticks
        )
    )
    # The watchdog stops at once, by design: the ramp is checked before the silence.
    checks.append(acceleration_check([c for c in decoded if c.t < phases["silence"][0]], run.base.a_max, period))
    silence_start = phases["silence"][0]
    first_zero = next((c.t for c in decoded if c.t > silence_start and c.a == 0.0 and c.b == 0.0), math.nan)
    # Guaranteed: once the watchdog has zeroed the wheels they stay zero. When it fires is wall clock:
    # the driver counts from the last command it received, which a loaded host delivers late.
    late = [c for c in decoded if c.t >= first_zero]
    stopped = bool(late) and all(c.a == 0.0 and c.b == 0.0 for c in late)
    checks.append(
        Check(
            "watchdog: zero wheel command within cmd_timeout + 1 period of silence, and it stays",
            stopped,
            f"first zero frame {1e3 * (first_zero - silence_start):.0f} ms after the last command, "
            f"{len(late)} zero frames after",
            on_time=first_zero - silence_start <= run.base.cmd_timeout + period + 0.05,
        )
    )
    checks.append(_odometry_check(odometry, phases))
    return checks


def _agilex_checks(run: BenchRun, frames: list[WireFrame], decoded: list[CommandSample]) -> list[Check]:
    """What only the AgileX protocol has: the mode select before the first motion command, the base's
    state, motion and odometry frames at their rates, and standby when the driver stops."""
    agilex = AgilexProtocol()
    modes = [(f.t, agilex.decode_control_mode(_message(f))) for f in frames if f.arbitration_id == CTRL_MODE_CONFIG_ID]
    first_command = decoded[0].t if decoded else math.inf
    selected = [t for t, mode in modes if mode == ControlMode.CAN and t <= first_command]
    last_command = decoded[-1].t if decoded else math.inf
    standby = [t for t, mode in modes if mode == ControlMode.STANDBY and t >= last_command]
    # What the protocol guarantees, not the host's timing: a 0x211 already queued when the mode select
    # arrived may still say standby, and the base says standby again once the driver selects it at the
    # end. So: the base reports CAN mode soon after the first motion command and keeps reporting it up
    # to the driver's standby select.
    until = standby[0] if standby else math.inf
    reports = [
        (f.t, agilex.decode_system_state(_message(f)).control_mode)
        for f in frames
        if f.arbitration_id == SYSTEM_STATE_ID and first_command <= f.t < until
    ]
    first_can = next((t for t, mode in reports if mode == ControlMode.CAN), math.inf)
    held = [mode for t, mode in reports if t >= first_can]
    in_can = sum(mode == ControlMode.CAN for mode in held)
    settle = first_can - first_command
    checks = [
        Check(
            "0x421 selects CAN command mode before the first 0x111, the base's 0x211 reports it",
            bool(selected) and bool(held) and in_can == len(held) and settle <= 1.0,
            f"{len(selected)} mode selects before the first motion command; the base reports CAN mode "
            f"{1e3 * settle:.0f} ms after it, then {in_can} of {len(held)} 0x211 until the standby select",
        )
    ]
    for name, frame_id in (("0x221 motion state", MOTION_STATE_ID), ("0x311 odometry", ODOMETRY_ID)):
        times = [f.t for f in frames if f.arbitration_id == frame_id]
        rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0
        checks.append(Check(f"{name} frames from the base", rate > 10.0, f"{len(times)} frames, {rate:.1f} /s"))
    checks.append(
        Check(
            "the driver stops with a zero 0x111, then selects standby",
            bool(decoded) and (decoded[-1].a, decoded[-1].b) == (0.0, 0.0) and bool(standby),
            f"last 0x111 ({decoded[-1].a if decoded else math.nan:g}, {decoded[-1].b if decoded else math.nan:g}), "
            f"{len(standby)} standby selects after it",
        )
    )
    return checks


def _odometry_check(odometry: list[Odometry], phases: dict[str, tuple[float, float]]) -> Check:
    def at(t: float) -> Odometry | None:
        return min(odometry, key=lambda o: abs(o.stamp_ns * 1e-9 - t), default=None)

    f0, f1 = at(phases["forward"][0] + 0.7), at(phases["forward"][1])
    a0, a1 = at(phases["arc"][0] + 0.7), at(phases["arc"][1])
    if None in (f0, f1, a0, a1):
        return Check("odometry matches the commanded motion", False, "no odometry received")
    assert f0 and f1 and a0 and a1
    dt_f = (f1.stamp_ns - f0.stamp_ns) * 1e-9
    dist = math.hypot(f1.x - f0.x, f1.y - f0.y)
    dt_a = (a1.stamp_ns - a0.stamp_ns) * 1e-9
    turn = a1.theta - a0.theta
    ok = abs(dist - 0.3 * dt_f) <= 0.1 * 0.3 * dt_f and abs(turn - 0.5 * dt_a) <= 0.1 * 0.5 * dt_a
    forward = f1.x - f0.x > 0.0  # the base went the commanded way: what the code guarantees on any host
    return Check(
        "odometry matches the commanded motion (10 %)",
        forward and turn > 0.0,
        f"forward {dist:.3f} m in {dt_f:.2f} s (expected {0.3 * dt_f:.3f}); "
        f"arc turned {turn:.3f} rad in {dt_a:.2f} s (expected {0.5 * dt_a:.3f})",
        on_time=ok,  # 10 % of the commanded motion needs the driver's and the base's ticks on time
    )


def run_can_bench(
    spec: str,
    *,
    sim_base: bool = True,
    keep: str | None = None,
    printer: Callable[[str], None] = print,
    protocol: str = "wmr",
    judge_timing: bool = True,
) -> int:
    """Run the bench on bus ``spec`` with [base] ``protocol``; print the table; 0 when every check passed.

    ``judge_timing=False`` (an emulated VM, a loaded CI host) still fails on every frame's content, order
    and limits, and reports a missed rate or latency as LATE instead of failing on it."""
    base = BaseSettings(can=spec, protocol=protocol)  # an unknown protocol: ConfigError before anything starts
    if protocol not in BENCH_PROTOCOLS:
        raise ConfigError(f"the CAN bench checks the protocols {list(BENCH_PROTOCOLS)}, not {protocol!r}")
    workdir = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="wmr-hil-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    run = BenchRun(spec, sim_base, base, workdir, protocol)
    run.endpoint = f"tcp/127.0.0.1:{_free_port()}"
    tables: dict[str, Any] = {
        "robot": {"name": run.robot},
        "zenoh": {"mode": "client", "connect": [run.endpoint]},
        "base": {"can": spec, "protocol": protocol},
        "sim_base": {"can": spec},
    }
    sim_verb = "sim-base"
    live_ids: tuple[int, ...] = ()
    then: Callable[[Any, Callable[[float, float], int]], None] | None = None
    faults: list[Any] = []
    if protocol == "cia402":
        from wmr_hil.nodes import can_bench_cia402 as cia402

        host = cia402.host_options(judge_timing)
        run.options = cia402.Cia402Settings(**host)
        # sim-drive's drives turn the two wheels of a differential base; [sim_base.cia402] as the defaults
        slow: dict[str, float] = {} if judge_timing else dict(cia402.SLOW_BASE)
        run.base = base = BaseSettings(can=spec, protocol=protocol, kinematics="differential", **slow)
        tables["base"] |= {"kinematics": "differential", "cia402": host, **slow}
        if not judge_timing:
            tables["sim_base"] |= cia402.SLOW_SIM
        # the freeze (SIGSTOP) must not outlast the frozen driver's link lease, or the router drops its session
        tables["zenoh"]["lease_ms"] = 60_000
        sim_verb = "sim-drive"  # its signals fault one drive and silence the other
        live_ids = tuple(0x80 + n for n in run.options.nodes)  # the EMCYs the freeze waits for
        liveness = 10.0 if judge_timing else 120.0
        if not judge_timing:  # the VM: sim-drive's imports alone take tens of seconds, then the SDO walk
            run.startup_timeout = 300.0
        if sim_base:  # the fault phases need sim-drive's signals: a real drive is not faulted from here

            def fault_phases(session: Any, send: Callable[[float, float], int]) -> None:
                faults.append(cia402.run_fault_phases(run, session, send, observer.live, run.options, liveness))

            then = fault_phases

    # The AgileX driver gives up when the base's 0x211 does not come within its mode timeout (1 s): on
    # an emulated or loaded host the simulated base's start-up alone takes longer, so wait for it first.
    base_up_id = SYSTEM_STATE_ID if protocol == "agilex" and sim_base else None
    if base_up_id is not None:
        live_ids = (*live_ids, base_up_id)
    config = workdir / "config.toml"
    config.write_text(dump_toml(tables))
    observer = Observer(run, live_ids)
    odometry: list[Odometry] = []
    try:
        _spawn(run, "router", config)
        time.sleep(0.3)
        if sim_base:
            _spawn(run, sim_verb, config)
        observer.start()
        if base_up_id is not None:
            _wait_for_frame(run, observer, base_up_id)
        _spawn(run, "base", config)
        phases = _publish_profile(run, odometry, then)
        time.sleep(0.2)
    finally:
        # One at a time, the driver first: its last frames (a zero command, the AgileX's standby) travel
        # through the router on zenoh:, so the router must outlive it.
        for proc in reversed(run.procs):
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        observer.stop()
    checks = _check_frames(run, observer.frames, phases, odometry)
    if protocol == "cia402":
        sim_log = workdir / f"{sim_verb}.log"
        text = sim_log.read_text(errors="replace") if sim_log.exists() else ""
        checks += cia402.checks(run, observer.frames, phases, faults[0] if faults else None, run.options, text)
    printer(
        f"CAN bench on {spec} ({protocol} protocol, {'simulated' if sim_base else 'real'} base), observer: "
        f"{'candump' if observer._candump else 'python-can'}, log {observer.log_path}"
    )
    printer("| check | result | detail |\n|---|---|---|")
    for c in checks:
        printer(f"| {c.name} | {c.result(judge_timing)} | {c.detail} |")
    failed = sum(c.result(judge_timing).startswith("FAIL") for c in checks)
    printer(f"bench: {len(checks) - failed} of {len(checks)} checks passed")
    return 0 if failed == 0 else 1
