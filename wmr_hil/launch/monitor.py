"""What a run's monitor sees on the bus, and the progress line drawn from it.

The monitor subscribes to the true pose (the simulated base's), the commands, the servo's state and
every process's Health. It is a Zenoh peer of the run's router like the processes, so they send it
what it watches directly, not through the router. Its callbacks run in Zenoh's threads; whatever
reads the rows or counters from another thread takes ``Monitor.lock``.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple, TextIO

import numpy as np
import zenoh

from wmr_hil import topics
from wmr_hil.errors import WmrError
from wmr_hil.geometry.planar import q_from_pose, wrap_angle
from wmr_hil.messages import Health, MessageError, ServoModeCode, ServoState, TruePose, VelocityCommand
from wmr_hil.transport import ROBOT_PEER_LISTEN, ZenohSettings, open_session


class PoseRow(NamedTuple):
    """One true pose, s from the first one, with the command in force when it arrived."""

    t: float
    x: float
    y: float
    theta: float
    v: float
    w: float


class Errors(NamedTuple):
    """The true errors at the last pose: |e_t| (m), e_o (rad, wrapped), at t (s)."""

    e_t: float
    e_o: float
    t: float


@dataclass(frozen=True)
class Trace:
    """The rows as arrays, with the true errors: what ``plot_trace`` and ``time_to_tolerance`` read."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    w: np.ndarray
    e_t: np.ndarray
    e_o: np.ndarray

    @classmethod
    def from_rows(cls, rows: list[PoseRow]) -> Trace:
        a = np.array(rows, dtype=float).reshape(-1, len(PoseRow._fields))
        e_t = np.array([math.hypot(*q_from_pose(r.x, r.y, r.theta)[:2]) for r in rows]) if rows else np.zeros(0)
        e_o = np.array([wrap_angle(r.theta) for r in rows]) if rows else np.zeros(0)
        return cls(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], e_t, e_o)


def monitor_settings(endpoint: str) -> ZenohSettings:
    """A peer of the router at ``endpoint``, listening where the robot's processes do."""
    return ZenohSettings("peer", (endpoint,), ROBOT_PEER_LISTEN)


def open_monitor_session(endpoint: str, timeout: float, give_up: Callable[[], bool]) -> zenoh.Session:
    """A session to the run's router, tried again every 0.1 s while it starts; the last error after
    ``timeout`` s or once ``give_up()`` (a process died)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session(monitor_settings(endpoint))
        except WmrError:
            if time.monotonic() > deadline or give_up():
                raise
            time.sleep(0.1)


def wait_for_sample(endpoint: str, key: str, timeout: float, give_up: Callable[[], bool]) -> bool:
    """Until the first sample on ``key``, ``give_up()`` or ``timeout`` s; True when a sample came."""
    seen = threading.Event()
    deadline = time.monotonic() + timeout
    with open_session(monitor_settings(endpoint)) as session:
        session.declare_subscriber(key, lambda _sample: seen.set())
        while not seen.wait(0.05) and not give_up() and time.monotonic() < deadline:
            pass
    return seen.is_set()


@dataclass
class Monitor:
    """The true path, the commands and their latency, the servo's mode and every process's Health."""

    rows: list[PoseRow] = field(default_factory=list)
    counts: Counter = field(default_factory=Counter)  # messages per topic: true_pose, cmd_vel, servo_state
    cmd_latency_ns: list[int] = field(default_factory=list)  # a command's stamp - its frame's capture stamp
    mode: int = ServoModeCode.IDLE
    converged_at: float | None = None  # time.monotonic() of the first CONVERGED state
    last_cmd: tuple[float, float] = (0.0, 0.0)
    health: dict[str, Health] = field(default_factory=dict)
    errors: Counter = field(default_factory=Counter)  # "topic: reason" of payloads that failed validation
    t0_ns: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def subscribe(self, session: zenoh.Session, robot: str) -> list[zenoh.Subscriber]:
        """Declare the monitor's four subscribers on ``session``; the caller undeclares them."""
        return [
            session.declare_subscriber(key, self._callback(name, handler))
            for name, key, handler in (
                ("true_pose", topics.true_pose(robot), self.on_pose),
                ("cmd_vel", topics.cmd_vel(robot), self.on_cmd),
                ("servo_state", topics.servo_state(robot), self.on_state),
                ("health", topics.health_all(robot), self.on_health),
            )
        ]

    def _callback(self, name: str, handler: Callable[[bytes], None]) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            try:
                handler(sample.payload.to_bytes())
            except MessageError as err:
                self.errors[f"{name}: {err}"] += 1

        return callback

    def on_pose(self, payload: bytes) -> None:
        msg = TruePose.decode(payload)
        with self.lock:
            self.counts["true_pose"] += 1
            if not self.t0_ns:
                self.t0_ns = msg.stamp_ns
            self.rows.append(PoseRow((msg.stamp_ns - self.t0_ns) * 1e-9, msg.x, msg.y, msg.theta, *self.last_cmd))

    def on_cmd(self, payload: bytes) -> None:
        msg = VelocityCommand.decode(payload)
        with self.lock:
            self.counts["cmd_vel"] += 1
            self.last_cmd = (msg.v_c, msg.w_c)
            self.cmd_latency_ns.append(msg.stamp_ns - msg.frame_stamp_ns)

    def on_state(self, payload: bytes) -> None:
        msg = ServoState.decode(payload)
        with self.lock:
            self.counts["servo_state"] += 1
            self.mode = msg.mode
            if msg.mode == ServoModeCode.CONVERGED and self.converged_at is None:
                self.converged_at = time.monotonic()

    def on_health(self, payload: bytes) -> None:
        msg = Health.decode(payload)
        with self.lock:
            self.health[msg.process_name] = msg

    def driven_for(self) -> float:
        """s of driving seen so far (the last pose's t), 0 before the first pose."""
        with self.lock:
            return self.rows[-1].t if self.rows else 0.0

    def settled(self, settle: float, now: float) -> bool:
        """The servo said CONVERGED at least ``settle`` s before ``now`` (time.monotonic())."""
        return self.converged_at is not None and now - self.converged_at >= settle

    def errors_now(self) -> Errors:
        """The true errors at the last pose (NaN before the first)."""
        with self.lock:
            if not self.rows:
                return Errors(math.nan, math.nan, 0.0)
            row = self.rows[-1]
        q = q_from_pose(row.x, row.y, row.theta)
        return Errors(math.hypot(q[0], q[1]), wrap_angle(row.theta), row.t)

    def trace(self) -> Trace:
        with self.lock:
            return Trace.from_rows(list(self.rows))


class ProgressLine:
    """The live line on ``stream``: redrawn in place every 0.2 s on a terminal, else a line every 2 s."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.period = 0.2 if self.tty else 2.0
        self._last = 0.0
        self._open = False  # a line drawn in place and not yet ended

    def update(self, monitor: Monitor, now: float) -> None:
        """Draw the line from ``monitor`` if the period has passed since the last one."""
        if now - self._last < self.period:
            return
        e_t, e_o, t = monitor.errors_now()
        rate = monitor.counts["cmd_vel"] / t if t > 0 else 0.0
        line = (
            f"t={t:6.2f} s  |e_t|={e_t:7.4f} m  |e_o|={math.degrees(abs(e_o)):6.2f} deg  "
            f"cmd {rate:6.1f}/s  mode {ServoModeCode(monitor.mode).name.lower()}"
        )
        print(("\r" + line) if self.tty else line, end="" if self.tty else "\n", file=self.stream, flush=True)
        self._open = self.tty
        self._last = now

    def end(self) -> None:
        """End a line drawn in place, so what is written next starts on its own line."""
        if self._open:
            print(file=self.stream, flush=True)
            self._open = False
