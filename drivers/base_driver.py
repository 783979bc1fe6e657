"""The motor driver interface: every command is validated, limited and watched before it reaches a motor.

``BaseDriver`` does the shared work; a backend implements only ``_write_axes`` (send one wheel command)
and ``_read_feedback`` (collect what the base reported). ``CanBase`` speaks drivers/wmr_base.dbc on any
python-can bus; ``LoopbackBase`` is an ideal in-process base for contract tests.

    command(v, w)  ->  finite and within the protocol's range? (else CommandError, counted)
                   ->  saturate to v_max, w_max (and wheel_speed_max, keeping the curvature)
                   ->  target;  the output ramps to it at a_max, alpha_max
    update()       ->  watchdog: no valid command for cmd_timeout -> target and output zero at once
                   ->  send the output when the period (1/rate_hz) is due

A new command is sent at once (low latency), then the periodic rate goes on, so the base always hears
a live host. Lifecycle: configure -> activate -> deactivate -> close; commands are refused
(LifecycleError) unless active; close is idempotent and the driver is a context manager. The driver
is thread-safe: Zenoh callbacks may call ``command`` while a loop calls ``spin_once``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from types import TracebackType

import can
from wmr_hil.drivers.can_protocol import BaseProtocol, BaseStatus

from wmr_hil.errors import CommandError, DeviceError, LifecycleError, MessageError
from wmr_hil.kinematics.drive import DriveKind, DriveKinematics, Twist
from wmr_hil.kinematics.odometry import OdometryState, odometry_update
from wmr_hil.kinematics.unicycle import Pose2D

log = logging.getLogger(__name__)

ORIGIN = Pose2D(0.0, 0.0, 0.0)


class Lifecycle(Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    CLOSED = "closed"


_ACTIVE = Lifecycle.ACTIVE  # an Enum member lookup costs ~80 ns, on every command


@dataclass(frozen=True)
class BaseSettings:
    """[base]: the motor driver. Speeds in m/s and rad/s, accelerations per second, times in seconds."""

    can: str = "socketcan:can0"  # see wmr_hil.drivers.can_bus.open_bus
    kinematics: str = "synchro"  # or "differential"
    wheel_radius: float = 0.1  # differential only
    track_width: float = 0.5  # differential only
    v_max: float = 1.0
    w_max: float = 2.0
    wheel_speed_max: float = 20.0  # rad/s, differential only
    a_max: float = 1.0
    alpha_max: float = 4.0
    cmd_timeout: float = 0.1
    rate_hz: float = 50.0
    send_retries: int = 1  # immediate retries of a failed send
    reopen_after: int = 3  # consecutive failed sends before the bus is reopened
    feedback_timeout: float = 0.5  # no feedback for this long -> health WARN

    def __post_init__(self) -> None:
        if self.kinematics not in tuple(DriveKind):
            raise ValueError(f"kinematics must be one of {[k.value for k in DriveKind]}, got {self.kinematics!r}")
        for name in ("v_max", "w_max", "wheel_speed_max", "a_max", "alpha_max", "cmd_timeout", "rate_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.send_retries < 0 or self.reopen_after < 1 or self.feedback_timeout <= 0:
            raise ValueError("send_retries must be >= 0, reopen_after >= 1, feedback_timeout > 0")
        self.drive_kinematics()  # validates wheel_radius and track_width

    def drive_kinematics(self) -> DriveKinematics:
        return DriveKinematics(DriveKind(self.kinematics), self.wheel_radius, self.track_width)


@dataclass
class DriverStats:
    """Counters of one driver; reported in the base's Health."""

    commands: int = 0
    rejected: int = 0
    saturated: int = 0
    frames_sent: int = 0
    send_errors: int = 0
    reopens: int = 0
    watchdog_trips: int = 0
    feedback: int = 0
    feedback_rejected: int = 0
    feedback_lost: int = 0


@dataclass(frozen=True)
class WheelFeedback:
    """One feedback cycle from a backend: axis speeds and raw wrapping positions with their scales."""

    speed_a: float
    speed_b: float
    position_a: int
    position_b: int
    scale_a: float
    scale_b: float


@dataclass(frozen=True)
class OdometrySample:
    """The driver's dead-reckoned pose and measured twist after one feedback cycle."""

    stamp: float  # driver clock, s
    pose: Pose2D
    twist: Twist


@dataclass
class LatencyLog:
    """Command -> CAN frame latencies in ns (bounded): from the camera frame, and from the command's arrival."""

    size: int = 10_000
    from_frame_ns: deque[int] = field(default_factory=deque)
    from_arrival_ns: deque[int] = field(default_factory=deque)

    def add(self, frame_stamp_ns: int, arrival_ns: int, sent_ns: int) -> None:
        # Once per command: the two queues written out rather than looped over (no tuples built per call).
        if frame_stamp_ns > 0:
            queue = self.from_frame_ns
            queue.append(sent_ns - frame_stamp_ns)
            if len(queue) > self.size:
                queue.popleft()
        if arrival_ns > 0:
            queue = self.from_arrival_ns
            queue.append(sent_ns - arrival_ns)
            if len(queue) > self.size:
                queue.popleft()

    @staticmethod
    def _percentile(values: deque[int], q: float) -> float:
        ordered = sorted(values)
        return float(ordered[min(len(ordered) - 1, int(q * len(ordered)))]) if ordered else math.nan

    def summary(self) -> dict[str, float]:
        """p50/p99 in microseconds and the sample counts."""
        return {
            "arrival_to_can_p50_us": self._percentile(self.from_arrival_ns, 0.5) / 1e3,
            "arrival_to_can_p99_us": self._percentile(self.from_arrival_ns, 0.99) / 1e3,
            "frame_to_can_p50_us": self._percentile(self.from_frame_ns, 0.5) / 1e3,
            "frame_to_can_p99_us": self._percentile(self.from_frame_ns, 0.99) / 1e3,
            "samples": float(len(self.from_arrival_ns)),
        }


# The per-command helpers below spell min(x, y) as ``y if y < x else x`` and max(x, y) as
# ``y if y > x else x``: the builtins' own comparisons in their order, so the same floats (signed zeros
# and NaN included), at a fifth of the builtins' call cost on every command.


def _clamp(value: float, limit: float) -> float:
    """max(-limit, min(limit, value)), exactly."""
    low = -limit
    value = value if value < limit else limit
    return value if value > low else low


def _step_toward(current: float, target: float, max_step: float) -> float:
    """current + max(-max_step, min(max_step, target - current)), exactly (``_clamp`` inlined: twice a command)."""
    step, low = target - current, -max_step
    step = step if step < max_step else max_step
    return current + (step if step > low else low)


def _synchro_axes(v: float, w: float) -> tuple[float, float]:
    return v, w


def _axes_function(kinematics: DriveKinematics) -> Callable[[float, float], tuple[float, float]]:
    """``kinematics.axes_from_twist`` without the speeds dataclass it builds per call: the same expressions
    in the same order, so the same floats (tests/drivers/test_base_driver.py holds them equal)."""
    if kinematics.kind is DriveKind.SYNCHRO:
        return _synchro_axes
    r, track = kinematics.wheel_radius, kinematics.track_width

    def differential_axes(v: float, w: float) -> tuple[float, float]:
        half = 0.5 * w * track
        return (v - half) / r, (v + half) / r

    return differential_axes


class BaseDriver:
    """Shared work of every base backend. Subclasses implement ``_write_axes`` and ``_read_feedback``."""

    def __init__(
        self,
        settings: BaseSettings,
        *,
        start: Pose2D = ORIGIN,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.settings = settings
        self.kinematics = settings.drive_kinematics()
        self.stats = DriverStats()
        self.latency = LatencyLog()
        self.status: BaseStatus | None = None
        self.state = Lifecycle.UNCONFIGURED
        self._clock = clock
        self._wall_ns = wall_ns
        self._lock = threading.RLock()
        self._period = 1.0 / settings.rate_hz
        self._odometry = OdometryState(start)
        self._last_odometry: OdometrySample | None = None
        # (v, w) tuples, not Twists: built on every command and ramp step; ``output`` makes the Twist.
        self._target = (0.0, 0.0)
        self._output = (0.0, 0.0)
        self._last_command_time: float | None = None
        self._last_ramp_time: float | None = None
        self._next_send = 0.0
        self._timed_out = True
        self._last_feedback_time: float | None = None
        self._axis_limits = (math.inf, math.inf)
        self._axes = _axes_function(self.kinematics)
        self._differential = self.kinematics.kind is DriveKind.DIFFERENTIAL

    # --- backend ---------------------------------------------------------------------------------------

    def _write_axes(self, a: float, b: float, enable: bool) -> None:
        """Send one wheel command (axis units of ``DriveKinematics``); DeviceError if it could not be sent."""
        raise NotImplementedError

    def _read_feedback(self, timeout: float) -> list[WheelFeedback | BaseStatus]:
        """What the base reported, waiting at most ``timeout`` s for the first item."""
        raise NotImplementedError

    def _on_configure(self) -> None:
        """Check the backend's resources (the bus is open, the protocol matches)."""

    def _on_close(self) -> None:
        """Release the backend's resources."""

    # --- lifecycle -------------------------------------------------------------------------------------

    def configure(self) -> None:
        with self._lock:
            self._require(Lifecycle.UNCONFIGURED, "configure")
            self._on_configure()
            self.state = Lifecycle.INACTIVE

    def activate(self) -> None:
        with self._lock:
            self._require(Lifecycle.INACTIVE, "activate")
            self._target = self._output = (0.0, 0.0)
            self._last_command_time = None
            self._timed_out = True
            self._last_ramp_time = self._clock()
            self._next_send = self._last_ramp_time
            self.state = Lifecycle.ACTIVE
            self.update()

    def deactivate(self) -> None:
        """Stop the wheels: one zero command with the drive disabled."""
        with self._lock:
            if self.state is not Lifecycle.ACTIVE:
                return
            self.state = Lifecycle.INACTIVE
            self._target = self._output = (0.0, 0.0)
            self._send(enable=False)

    def close(self) -> None:
        with self._lock:
            if self.state is Lifecycle.CLOSED:
                return
            try:
                self.deactivate()
            finally:
                self.state = Lifecycle.CLOSED
                self._on_close()

    def __enter__(self) -> BaseDriver:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _require(self, state: Lifecycle, what: str) -> None:
        if self.state is not state:
            raise LifecycleError(f"{what} needs the driver {state.value}, it is {self.state.value}")

    # --- commands --------------------------------------------------------------------------------------

    def _validated(self, v: float, w: float) -> tuple[float, float]:
        """The command (v, w) saturated to the limits; CommandError if not finite or beyond the protocol."""
        if not (math.isfinite(v) and math.isfinite(w)):
            raise CommandError(f"command ({v}, {w}) is not finite")
        limit_a, limit_b = self._axis_limits
        a, b = self._axes(v, w)
        if abs(a) > limit_a or abs(b) > limit_b:
            raise CommandError(f"command ({v:g} m/s, {w:g} rad/s) is beyond the protocol's range")
        s = self.settings
        limited_v, limited_w = _clamp(v, s.v_max), _clamp(w, s.w_max)
        if self._differential:
            a, b = self._axes(limited_v, limited_w)
            a, b = abs(a), abs(b)
            peak = b if b > a else a  # max(|a|, |b|)
            if peak > s.wheel_speed_max:
                scale = s.wheel_speed_max / peak
                limited_v, limited_w = limited_v * scale, limited_w * scale
        # As Twist equality compared them: finite values, so != is exactly "not ==" here.
        if limited_v != v or limited_w != w:
            self.stats.saturated += 1
        return limited_v, limited_w

    def command(self, v: float, w: float, *, frame_stamp_ns: int = 0, arrival_ns: int = 0) -> int | None:
        """Set the twist to drive (m/s, rad/s) and send the wheel command at once; the send time
        (CLOCK_REALTIME ns), or None when the frame could not be sent (counted in ``stats``).

        ``frame_stamp_ns`` (the camera frame's capture stamp) and ``arrival_ns`` (when the command was
        received), both CLOCK_REALTIME, are recorded against the frame's send time in ``latency``.
        """
        with self._lock:
            if self.state is not _ACTIVE:
                self._require(Lifecycle.ACTIVE, "command")  # raises
            try:
                target = self._validated(v, w)
            except CommandError:
                self.stats.rejected += 1
                raise
            self.stats.commands += 1
            self._target = target
            now = self._last_command_time = self._clock()
            if self._timed_out:
                log.info("commands resumed")
                self._timed_out = False
            if not self._emit(now):
                return None
            sent_ns = self._wall_ns()
            self.latency.add(frame_stamp_ns, arrival_ns, sent_ns)
            return sent_ns

    # --- periodic work ---------------------------------------------------------------------------------

    def update(self) -> None:
        """Watchdog and periodic send; call at least at ``rate_hz`` (``spin_once`` does)."""
        with self._lock:
            if self.state is not Lifecycle.ACTIVE:
                return
            now = self._clock()
            self._watchdog(now)
            if now >= self._next_send:
                next_send = max(self._next_send + self._period, now)  # keep the phase: no drift at 1/rate
                self._emit(now)
                self._next_send = next_send

    def _watchdog(self, now: float) -> None:
        last = self._last_command_time
        if not self._timed_out and (last is None or now - last > self.settings.cmd_timeout):
            self._timed_out = True
            self.stats.watchdog_trips += 1
            log.warning("no valid command for %.3f s: wheels to zero", self.settings.cmd_timeout)
        if self._timed_out:
            self._target = self._output = (0.0, 0.0)

    def _emit(self, now: float) -> bool:
        """Ramp the output toward the target and send it; the next periodic send is one period later."""
        last = self._last_ramp_time
        if last is None:
            dt = 0.0
        else:
            dt = now - last
            dt = 0.0 if dt < 0.0 else dt  # max(dt, 0.0)
            longest = 2 * self._period
            dt = longest if longest < dt else dt  # min(dt, longest)
        self._last_ramp_time = now
        s = self.settings
        (v, w), (target_v, target_w) = self._output, self._target
        self._output = (_step_toward(v, target_v, s.a_max * dt), _step_toward(w, target_w, s.alpha_max * dt))
        self._next_send = now + self._period
        return self._send(enable=True)

    def _send(self, *, enable: bool) -> bool:
        a, b = self._axes(*self._output)
        try:
            self._write_axes(a, b, enable)
        except DeviceError as err:
            self.stats.send_errors += 1
            if self.stats.send_errors <= 10 or self.stats.send_errors % 100 == 0:
                log.error("wheel command not sent (%d so far): %s", self.stats.send_errors, err)
            return False
        self.stats.frames_sent += 1
        return True

    @property
    def output(self) -> Twist:
        """The twist of the last wheel command (after limits and ramp)."""
        return Twist(*self._output)

    @property
    def timed_out(self) -> bool:
        return self._timed_out

    @property
    def odometry(self) -> OdometrySample | None:
        return self._last_odometry

    def feedback_stale(self) -> bool:
        last = self._last_feedback_time
        return last is None or self._clock() - last > self.settings.feedback_timeout

    def spin_once(self, max_wait: float | None = None) -> OdometrySample | None:
        """Wait for feedback until the next send is due (at most ``max_wait``), integrate it, then ``update``.

        Returns the newest odometry sample if feedback arrived, else None.
        """
        with self._lock:
            wait = max(0.0, self._next_send - self._clock()) if self.state is Lifecycle.ACTIVE else self._period
        if max_wait is not None:
            wait = min(wait, max_wait)
        items = self._read_feedback(wait)  # outside the lock: commands go out while we wait
        newest = None
        with self._lock:
            for item in items:
                if isinstance(item, BaseStatus):
                    self._on_status(item)
                    continue
                newest = self._integrate(item)
        self.update()
        return newest

    def _on_status(self, status: BaseStatus) -> None:
        previous, self.status = self.status, status
        if previous is None or (previous.state, previous.faults) != (status.state, status.faults):
            log.info("base %s%s", status.state.name, f" faults {list(status.faults)}" if status.faults else "")
        if status.kinematics is not self.kinematics.kind:
            log.error("the base reports %s kinematics, configured %s", status.kinematics, self.kinematics.kind)

    def _integrate(self, fb: WheelFeedback) -> OdometrySample:
        now = self._clock()
        self.stats.feedback += 1
        self._last_feedback_time = now
        self._odometry = odometry_update(
            self._odometry, self.kinematics, fb.position_a, fb.position_b, fb.scale_a, fb.scale_b
        )
        sample = OdometrySample(now, self._odometry.pose, self.kinematics.twist_from_axes(fb.speed_a, fb.speed_b))
        self._last_odometry = sample
        return sample


class CanBase(BaseDriver):
    """The base on a python-can bus, speaking drivers/wmr_base.dbc.

    ``reopen`` (optional) builds a fresh bus after ``reopen_after`` consecutive failed sends; the old
    bus is shut down. The driver owns the bus: ``close`` shuts it down.
    """

    def __init__(
        self,
        bus: can.BusABC,
        settings: BaseSettings,
        *,
        reopen: Callable[[], can.BusABC] | None = None,
        protocol: BaseProtocol | None = None,
        start: Pose2D = ORIGIN,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__(settings, start=start, clock=clock, wall_ns=wall_ns)
        self.bus = bus
        self.protocol = protocol or BaseProtocol(self.kinematics.kind)
        if self.protocol.kind is not self.kinematics.kind:
            raise ValueError(f"protocol for {self.protocol.kind}, settings for {self.kinematics.kind}")
        self._axis_limits = self.protocol.command_limits()
        self._reopen = reopen
        self._counter = 0
        self._failures = 0
        self._pending: dict[str, tuple[float, int, float]] = {}  # axis -> (speed, position_raw, scale)
        self._pending_counter: int | None = None
        self._last_fb_counter: int | None = None
        self._reject_log_budget = 10

    def _on_configure(self) -> None:
        if self.bus.state is can.BusState.ERROR:
            raise DeviceError(f"CAN bus {self.bus.channel_info} is in the error state")

    def _write_axes(self, a: float, b: float, enable: bool) -> None:
        try:
            msg = self.protocol.encode_command(a, b, enable=enable, counter=self._counter)
        except MessageError as err:  # cannot happen after _validated; never send a frame we cannot encode
            raise DeviceError(f"wheel command ({a:g}, {b:g}) not encodable: {err}") from err
        try:
            self.bus.send(msg, timeout=self._period / 4)
        except can.CanError as err:
            failed = err  # retried outside this handler, so that a DeviceError is chained as before
        else:
            self._counter = (self._counter + 1) % 16
            self._failures = 0
            return
        self._retry_send(msg, failed)  # DeviceError if every retry fails too

    def _retry_send(self, msg: can.Message, first_err: can.CanError) -> None:
        """Attempts 2 to 1 + send_retries of a frame whose first send failed (kept off the common path)."""
        last_err = first_err
        log.debug("CAN send failed (attempt %d): %s", 1, first_err)  # the caller logs the failure
        for attempt in range(1, 1 + self.settings.send_retries):
            try:
                self.bus.send(msg, timeout=self._period / 4)
            except can.CanError as err:
                last_err = err
                log.debug("CAN send failed (attempt %d): %s", attempt + 1, err)
                continue
            self._counter = (self._counter + 1) % 16
            self._failures = 0
            return
        self._failures += 1
        if self._reopen is not None and self._failures >= self.settings.reopen_after:
            self._reopen_bus()
        raise DeviceError(f"CAN send failed {1 + self.settings.send_retries} times: {last_err}") from last_err

    def _reopen_bus(self) -> None:
        assert self._reopen is not None
        log.warning("reopening the CAN bus after %d failed sends", self._failures)
        try:
            self.bus.shutdown()
        except can.CanError as err:
            log.warning("shutting the failed bus down: %s", err)
        try:
            self.bus = self._reopen()
        except (can.CanError, DeviceError, OSError) as err:
            log.error("reopening the CAN bus failed: %s", err)
            return
        self.stats.reopens += 1
        self._failures = 0

    def _reject(self, msg: can.Message, err: MessageError) -> None:
        self.stats.feedback_rejected += 1
        if self._reject_log_budget > 0:
            self._reject_log_budget -= 1
            log.warning("rejected frame %#x: %s", msg.arbitration_id, err)

    def _read_feedback(self, timeout: float) -> list[WheelFeedback | BaseStatus]:
        items: list[WheelFeedback | BaseStatus] = []
        wait: float | None = timeout
        while True:
            try:
                msg = self.bus.recv(timeout=wait)
            except can.CanError as err:
                log.warning("CAN receive failed: %s", err)
                break
            if msg is None:
                break
            wait = 0.0  # drain what is queued, then return
            item = self._handle(msg)
            if item is not None:
                items.append(item)
        return items

    def _handle(self, msg: can.Message) -> WheelFeedback | BaseStatus | None:
        if msg.is_error_frame:
            self.stats.feedback_rejected += 1
            log.warning("CAN error frame %s", msg)
            return None
        try:
            if msg.arbitration_id == self.protocol.status_id:
                return self.protocol.decode_status(msg)
            if self.protocol.feedback_axis(msg.arbitration_id) is None:
                return None  # another node's frame
            fb = self.protocol.decode_feedback(msg)
        except MessageError as err:
            self._reject(msg, err)
            return None
        if self._pending_counter != fb.counter:
            if self._pending:
                self.stats.feedback_lost += 1  # the other axis of the previous cycle never came
            self._pending = {}
            self._pending_counter = fb.counter
        self._pending[fb.axis] = (fb.speed, fb.position_raw, fb.position_scale)
        if len(self._pending) < 2:
            return None
        if self._last_fb_counter is not None and (fb.counter - self._last_fb_counter) % 16 != 1:
            self.stats.feedback_lost += (fb.counter - self._last_fb_counter - 1) % 16
        self._last_fb_counter = fb.counter
        (sa, pa, ka), (sb, pb, kb) = self._pending["a"], self._pending["b"]
        self._pending = {}
        self._pending_counter = None
        return WheelFeedback(sa, sb, pa, pb, ka, kb)

    def _on_close(self) -> None:
        self.bus.shutdown()


class LoopbackBase(BaseDriver):
    """An ideal base in process: the wheels follow each command at once, and report it as feedback.

    For contract tests and dry runs; ``sent`` keeps every (a, b, enable) written.
    """

    SCALE = 1e-4  # position units per count, as in the DBC

    def __init__(self, settings: BaseSettings, **kwargs: object) -> None:
        super().__init__(settings, **kwargs)  # type: ignore[arg-type]
        self.sent: list[tuple[float, float, bool]] = []
        self._axis_limits = BaseProtocol(self.kinematics.kind).command_limits()  # the same base as on CAN
        self._position = [0.0, 0.0]
        self._speeds = (0.0, 0.0)
        self._last_read: float | None = None

    def _write_axes(self, a: float, b: float, enable: bool) -> None:
        self._advance()
        self.sent.append((a, b, enable))
        self._speeds = (a, b) if enable else (0.0, 0.0)

    def _advance(self) -> None:
        now = self._clock()
        if self._last_read is not None:
            dt = now - self._last_read
            self._position = [p + s * dt for p, s in zip(self._position, self._speeds, strict=True)]
        self._last_read = now

    def _read_feedback(self, timeout: float) -> list[WheelFeedback | BaseStatus]:
        self._advance()
        pa, pb = (round(p / self.SCALE) for p in self._position)
        return [WheelFeedback(*self._speeds, pa, pb, self.SCALE, self.SCALE)]
