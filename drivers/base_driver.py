"""The motor driver interface: every command is validated, limited and watched before it reaches a motor.

``BaseDriver`` does the shared work; a backend implements only ``_write_axes`` (send one wheel command)
and ``_read_feedback`` (collect what the base reported), both abstract, so a backend missing one cannot
be made (python-can's ``BusABC`` does the same). ``BusDriver`` adds what every protocol on a python-can
bus shares (sends with retries, the bus reopened, the queue drained); ``CanBase`` speaks
drivers/wmr_base.dbc with it; ``LoopbackBase`` is an ideal in-process base for contract tests.

Protocols: [base] ``protocol`` names the driver that speaks the base's protocol on the bus; every one
of them is a ``BaseDriver``, so the limits, ramps, watchdog, odometry, health and latency records
below are the same for each. ``PROTOCOLS`` maps the name to "module:Class", imported on first use
(``driver_class``), so a missing library (canopen) breaks only its own protocol::

    wmr      wmr_hil.drivers.base_driver:CanBase   [base.wmr]     drivers/wmr_base.dbc, the simulator's reference
    cia402   wmr_hil.drivers.cia402:Cia402Base     [base.cia402]  per-wheel CANopen CiA 402 drives
    agilex   wmr_hil.drivers.agilex:AgilexBase     [base.agilex]  AgileX Scout/Hunter/Tracer/Ranger (ugv_sdk)

[base] holds what every protocol shares; each protocol's own keys are its table [base.<protocol>],
the fields of its driver's ``settings_type``. ``base_config`` reads both from a config document and
``driver_from_settings`` builds the driver of [base] protocol on a bus, as every process does.

    command(v, w)  ->  finite and within the protocol's range? (else CommandError, counted)
                   ->  limited: one common scale into v_max, w_max, then on a differential base one
                       more into wheel_speed_max (``wmr_hil.kinematics.limits``, policy 1: the
                       curvature v/w is kept)
                   ->  target;  the output ramps to it, v at a_max and w at alpha_max (policy 2)
    update()       ->  watchdog: no valid command for cmd_timeout -> target and output zero at once
                   ->  send the output when the period (1/rate_hz) is due
    a failed send  ->  the link is down (an interface down, a full tx queue: ENETDOWN, ENOBUFS): target
                       and output zero, commands refused, zero frames tried at the rate; the first
                       frame that goes out again is zero, and commands are obeyed again from it
    cut()          ->  target and output zero and a zero frame now (a caller's category-0 stop)

A new command is sent at once (low latency), then the periodic rate goes on, so the base always hears
a live host. The link's loss is one episode (``link_down``; ``stats.link_lost`` counts them): logged
once when the first send fails and once when a frame goes out again, never per frame; meanwhile the
base hears nothing and stops on its own command timeout, and when the link comes back the driver's
first frame is a zero command, never the last one from before the loss, and then a ramp from zero.
(Frames the kernel's tx queue or the controller still held from before the loss go out ahead of it:
on a bus nobody acks they fill the queue before the send fails; docs/faults.md.)
Lifecycle (``wmr_hil.lifecycle.HardwarePart``): configure -> activate -> deactivate ->
close; activating sends a zero command, deactivating a zero command with the drive disabled; commands
are refused (LifecycleError) unless active; close is idempotent. ``with driver:`` configures and
activates, and closes on the way out. The driver is thread-safe: Zenoh callbacks may call ``command``
while a loop calls ``spin_once``.
"""

from __future__ import annotations

import importlib
import logging
import math
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple, Self

import can
from wmr_hil.drivers.can_protocol import BaseProtocol, BaseStatus

from wmr_hil.config import section
from wmr_hil.errors import CommandError, ConfigError, DeviceError, MessageError
from wmr_hil.kinematics.drive import DriveKind, DriveKinematics, Twist
from wmr_hil.kinematics.limits import Twist2D, ramp_twist, saturate_twist
from wmr_hil.kinematics.odometry import OdometryState, odometry_update
from wmr_hil.kinematics.unicycle import Pose2D
from wmr_hil.lifecycle import HardwarePart, Lifecycle
from wmr_hil.messages import MAX_ABS_V, MAX_ABS_W

log = logging.getLogger(__name__)

ORIGIN = Pose2D(0.0, 0.0, 0.0)
STOP = Twist2D(0.0, 0.0)

#: [base] protocol -> the driver speaking it, "module:Class"; its own keys are the table [base.<protocol>]
PROTOCOLS: dict[str, str] = {
    "wmr": "wmr_hil.drivers.base_driver:CanBase",
    "cia402": "wmr_hil.drivers.cia402:Cia402Base",
    "agilex": "wmr_hil.drivers.agilex:AgilexBase",
}


@dataclass(frozen=True)
class BaseSettings:
    """[base]: the motor driver. Speeds in m/s and rad/s, accelerations per second, times in seconds."""

    protocol: str = "wmr"  # "wmr" | "cia402" | "agilex" (PROTOCOLS); its own keys are in [base.<protocol>]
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
    feedback_timeout: float = 0.5  # no feedback for this long -> health WARN; while commanded, silent (nodes/base.py)
    #: True lets cmd_timeout, rate_hz, v_max and w_max go beyond SAFETY_BOUNDS (a warning at every start).
    unsafe_override: bool = False

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"[base] protocol {self.protocol!r} is unknown; known: {sorted(PROTOCOLS)}")
        if self.kinematics not in tuple(DriveKind):
            raise ValueError(f"kinematics must be one of {[k.value for k in DriveKind]}, got {self.kinematics!r}")
        for name in ("v_max", "w_max", "wheel_speed_max", "a_max", "alpha_max", "cmd_timeout", "rate_hz"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be finite and > 0, got {getattr(self, name)!r}")
        beyond = safety_bounds_exceeded(self)
        if beyond and not self.unsafe_override:
            raise ValueError(f"{'; '.join(beyond)} (a setting beyond it needs [base] unsafe_override = true)")
        for what in beyond:
            log.warning("[base] unsafe_override: %s", what)
        if self.send_retries < 0 or self.reopen_after < 1 or self.feedback_timeout <= 0:
            raise ValueError("send_retries must be >= 0, reopen_after >= 1, feedback_timeout > 0")
        self.drive_kinematics()  # validates wheel_radius and track_width

    def drive_kinematics(self) -> DriveKinematics:
        return DriveKinematics(DriveKind(self.kinematics), self.wheel_radius, self.track_width)


#: What no [base] setting may exceed without ``unsafe_override`` (issue 17: cmd_timeout = 1e9 kept the
#: wheels at 0.32 m/s after the servo died): key -> (lowest, highest). The speeds: VelocityCommand's range.
SAFETY_BOUNDS: dict[str, tuple[float, float]] = {
    "cmd_timeout": (0.0, 1.0),  # s: the watchdog cuts the wheels within a second of the last command
    "rate_hz": (10.0, math.inf),  # the drives' own timeouts (a Scout: 500 ms) see a frame every 0.1 s
    "v_max": (0.0, MAX_ABS_V),
    "w_max": (0.0, MAX_ABS_W),
}


def safety_bounds_exceeded(settings: BaseSettings) -> list[str]:
    """One line per [base] setting outside SAFETY_BOUNDS (empty: within them)."""
    out = []
    for name, (low, high) in SAFETY_BOUNDS.items():
        value = getattr(settings, name)
        if not low <= value <= high:
            out.append(f"[base] {name} = {value:g} is outside [{low:g}, {high:g}]")
    return out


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
    link_lost: int = 0  # episodes of failed sends (the link down, the tx queue full), each logged once
    cuts: int = 0  # cut(): a caller's stop at once (the base silent)


#: why ``command`` refuses while the link is down (the caller counts it by this reason)
LINK_DOWN = "the CAN link is down"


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
    """Command -> CAN frame latencies in ns, the newest ``size`` of each: from the camera frame, and
    from the command's arrival."""

    size: int = 10_000
    from_frame_ns: deque[int] = field(init=False)
    from_arrival_ns: deque[int] = field(init=False)

    def __post_init__(self) -> None:
        self.from_frame_ns = deque(maxlen=self.size)
        self.from_arrival_ns = deque(maxlen=self.size)

    def add(self, frame_stamp_ns: int, arrival_ns: int, sent_ns: int) -> None:
        """Record one frame sent at ``sent_ns``; a stamp of 0 (not known) is not recorded."""
        if frame_stamp_ns > 0:
            self.from_frame_ns.append(sent_ns - frame_stamp_ns)
        if arrival_ns > 0:
            self.from_arrival_ns.append(sent_ns - arrival_ns)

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


@dataclass(frozen=True)
class NoOptions:
    """The table of a protocol that has no keys of its own ([base.wmr])."""


class BaseDriver(HardwarePart, ABC):
    """Shared work of every base backend. Subclasses implement ``_write_axes`` and ``_read_feedback``,
    and set ``_axis_limits`` to the largest |a|, |b| their base accepts (or ``_twist_limits``, |v|
    and |w|, where the protocol carries the twist). A protocol's driver (one of
    ``PROTOCOLS``) also sets ``settings_type``, the dataclass of its table [base.<protocol>], and
    implements ``from_bus``."""

    part_name = "driver"
    #: the dataclass of the protocol's own table [base.<protocol>], whose fields are its keys
    settings_type: ClassVar[type[Any]] = NoOptions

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
    ) -> BaseDriver:
        """The driver on ``bus`` (which it then owns), from [base] ``settings`` and its table ``options``
        (a ``settings_type``); ``reopen`` builds a fresh bus after failed sends. Unconfigured."""
        raise NotImplementedError(f"{cls.__name__} does not run on a CAN bus")

    def __init__(
        self,
        settings: BaseSettings,
        *,
        start: Pose2D = ORIGIN,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__()
        self.settings = settings
        self.kinematics = settings.drive_kinematics()
        self.stats = DriverStats()
        self.latency = LatencyLog()
        self.status: BaseStatus | None = None
        self._clock = clock
        self._wall_ns = wall_ns
        self._period = 1.0 / settings.rate_hz
        self._odometry = OdometryState(start)
        self._last_odometry: OdometrySample | None = None
        self._target = STOP
        self._output = STOP
        self._last_command_time: float | None = None
        self._last_ramp_time: float | None = None
        self._next_send = 0.0
        self._timed_out = True
        self._last_feedback_time: float | None = None
        self._link_down_since: float | None = None  # the first failed send of the link's loss, or None
        self._link_unsent = 0  # frames not sent in this loss
        self._link_back_at: float | None = None  # when the last loss ended (clock)
        self._axis_limits = (math.inf, math.inf)
        self._twist_limits = (math.inf, math.inf)  # a protocol that carries (v, w) itself: its range

    # --- backend ---------------------------------------------------------------------------------------

    @abstractmethod
    def _write_axes(self, a: float, b: float, enable: bool) -> None:
        """Send one wheel command (axis units of ``DriveKinematics``); DeviceError if it could not be sent."""

    @abstractmethod
    def _read_feedback(self, timeout: float) -> list[WheelFeedback | BaseStatus]:
        """What the base reported, waiting at most ``timeout`` s for the first item."""

    # --- lifecycle (wmr_hil.lifecycle.HardwarePart's hooks) ---------------------------------------------

    def _on_activate(self) -> None:
        """From rest: target and output zero, the watchdog tripped until the first command, and one
        zero command sent now (the periodic sends go on from it)."""
        self._target = self._output = STOP
        self._last_command_time = None
        self._timed_out = True
        self._last_ramp_time = self._clock()
        self._emit(self._last_ramp_time)

    def _on_deactivate(self) -> None:
        """Stop the wheels: one zero command with the drive disabled."""
        self._target = self._output = STOP
        self._send(enable=False)

    def close(self) -> None:
        """Deactivate if active, then release the backend's resources, configured or not: a driver is
        handed them when it is made (``CanBase(bus)``), so it owns them from then on. Idempotent."""
        with self._lock:
            unconfigured = self.state is Lifecycle.UNCONFIGURED
            super().close()
            if unconfigured:
                self._on_close()

    def __enter__(self) -> Self:
        """Configure and activate; a driver that fails to is closed (its bus released) before the error
        goes on, as the ``with`` block's exit will not run."""
        try:
            return super().__enter__()
        except Exception:
            self.close()
            raise

    # --- commands --------------------------------------------------------------------------------------

    def _limited(self, v: float, w: float) -> Twist2D:
        """The command (v, w) within the limits; CommandError if not finite or beyond the protocol."""
        if not (math.isfinite(v) and math.isfinite(w)):
            raise CommandError(f"command ({v}, {w}) is not finite")
        a, b = self.kinematics.axes_from_twist(v, w)
        limit_a, limit_b = self._axis_limits
        limit_v, limit_w = self._twist_limits
        if abs(a) > limit_a or abs(b) > limit_b or abs(v) > limit_v or abs(w) > limit_w:
            raise CommandError(f"command ({v:g} m/s, {w:g} rad/s) is beyond the protocol's range")
        s = self.settings
        limited = saturate_twist(v, w, s.v_max, s.w_max)
        if self.kinematics.kind is DriveKind.DIFFERENTIAL:
            # One more common scale for the fastest wheel: the curvature is kept again.
            a, b = self.kinematics.axes_from_twist(limited.v, limited.w)
            fastest = max(abs(a), abs(b))
            if fastest > s.wheel_speed_max:
                k = s.wheel_speed_max / fastest
                limited = Twist2D(limited.v * k, limited.w * k)
        if limited != (v, w):
            self.stats.saturated += 1
        return limited

    def command(self, v: float, w: float, *, frame_stamp_ns: int = 0, arrival_ns: int = 0) -> int | None:
        """Set the twist to drive (m/s, rad/s) and send the wheel command at once; the send time
        (CLOCK_REALTIME ns), or None when the frame could not be sent (counted in ``stats``).

        ``frame_stamp_ns`` (the camera frame's capture stamp) and ``arrival_ns`` (when the command was
        received), both CLOCK_REALTIME, are recorded against the frame's send time in ``latency``.
        """
        with self._lock:
            self.require_active("command")
            if self._link_down_since is not None:  # the target stays zero until a zero frame went out
                raise CommandError(LINK_DOWN)
            try:
                self._target = self._limited(v, w)
            except CommandError:
                self.stats.rejected += 1
                raise
            self.stats.commands += 1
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
            if not self.active:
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
            self._target = self._output = STOP

    def _emit(self, now: float) -> bool:
        """Ramp the output toward the target and send it; the next periodic send is one period later."""
        # A clock step back ramps by nothing; a long gap (a stalled loop) by two periods at most, so the
        # first command after it cannot jump the wheels.
        dt = 0.0 if self._last_ramp_time is None else min(max(now - self._last_ramp_time, 0.0), 2 * self._period)
        self._last_ramp_time = now
        s = self.settings
        self._output = ramp_twist(self._output, self._target, dt, s.a_max, s.alpha_max)
        self._next_send = now + self._period
        return self._send(enable=True)

    def _send(self, *, enable: bool) -> bool:
        a, b = self.kinematics.axes_from_twist(self._output.v, self._output.w)
        try:
            self._write_axes(a, b, enable)
        except DeviceError as err:
            self.stats.send_errors += 1
            self._link_lost(err)
            return False
        self.stats.frames_sent += 1
        if self._link_down_since is not None:
            self._link_back()
        return True

    def _link_lost(self, err: DeviceError) -> None:
        """A send failed: the base hears nothing from here. Target and output to zero and the watchdog's
        state tripped, so that what goes out first when the link is back is a zero frame and the next
        command ramps from zero; the episode logged once."""
        self._target = self._output = STOP
        self._timed_out = True
        self._link_unsent += 1
        if self._link_down_since is None:
            self._link_down_since = self._clock()
            self.stats.link_lost += 1
            log.error(
                "wheel commands cannot be sent (%s): wheels to zero, commands refused until the link is back",
                err,
            )

    def _link_back(self) -> None:
        down = self._clock() - (self._link_down_since or 0.0)
        log.info(
            "the CAN link is back after %.2f s (%d frames not sent): a zero frame sent, commands obeyed again",
            down,
            self._link_unsent,
        )
        self._link_down_since = None
        self._link_unsent = 0
        self._link_back_at = self._clock()

    def cut(self) -> bool:
        """Stop at once (category 0): target and output zero, a zero frame sent now rather than at the
        next period, the watchdog's state tripped until the next command (which ramps from zero). For a
        caller that knows the wheels must stop (the base silent, ``BaseWatch``). True if it was sent."""
        with self._lock:
            if not self.active:
                return False
            self._target = self._output = STOP
            self._timed_out = True
            self.stats.cuts += 1
            return self._emit(self._clock())

    def reset_fault(self) -> None:
        """The operator's fault reset (wmr_hil/fault_reset.py); CommandError where the protocol has none."""
        raise CommandError(f"the {self.settings.protocol} protocol's driver has no fault reset")

    @property
    def output(self) -> Twist:
        """The twist of the last wheel command (after limits and ramp)."""
        return Twist(self._output.v, self._output.w)

    @property
    def timed_out(self) -> bool:
        return self._timed_out

    @property
    def link_down(self) -> bool:
        """A send failed and none has succeeded since: commands are refused, the output is zero."""
        return self._link_down_since is not None

    @property
    def link_back_at(self) -> float | None:
        """When the last loss of the link ended (the driver's clock), None if it never failed: nothing
        could be heard from the base before, so its silence counts from then (``BaseWatch``)."""
        return self._link_back_at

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
            wait = max(0.0, self._next_send - self._clock()) if self.active else self._period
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


class BusDriver(BaseDriver):
    """What every protocol's driver on a python-can bus shares: the bus it owns, sends with immediate
    retries (``send_retries``), a reopen tried after every ``reopen_after`` consecutive failed sends
    (``reopen``, optional: the new bus first, then the old one shut down; while none can be opened,
    the old one is kept, as a SocketCAN socket outlives its interface going down and up), the queued
    frames drained, the bus shut down on close. A failing receive is logged once until one succeeds
    and waits out its timeout, so a broken bus cannot spin the loop. A protocol implements
    ``_write_axes`` (with ``_send_frame``) and ``_read_feedback`` (with ``_received``)."""

    def __init__(
        self,
        bus: can.BusABC,
        settings: BaseSettings,
        *,
        reopen: Callable[[], can.BusABC] | None = None,
        start: Pose2D = ORIGIN,
        clock: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__(settings, start=start, clock=clock, wall_ns=wall_ns)
        self.bus = bus
        self._reopen = reopen
        self._failures = 0
        self._reopen_tries = 0  # in this run of failed sends: the first is logged, the others not
        self._recv_failing = False
        self._reject_log_budget = 10

    def _on_configure(self) -> None:
        if self.bus.state is can.BusState.ERROR:
            raise DeviceError(f"CAN bus {self.bus.channel_info} is in the error state")

    def _send_frame(self, msg: can.Message) -> None:
        """Send ``msg``, retrying at once ``send_retries`` times; DeviceError if every try failed (after
        ``reopen_after`` such failures in a row the bus is reopened)."""
        last_err: can.CanError | None = None
        for attempt in range(1 + self.settings.send_retries):
            try:
                self.bus.send(msg, timeout=self._period / 4)
            except can.CanError as err:
                last_err = err
                log.debug("CAN send failed (attempt %d): %s", attempt + 1, err)  # the caller logs the failure
                continue
            self._failures = 0
            self._reopen_tries = 0
            return
        self._failures += 1
        if self._reopen is not None and self._failures >= self.settings.reopen_after:
            self._reopen_bus()
            self._failures = 0  # the next try after reopen_after more: not one per period
        raise DeviceError(f"CAN send failed {1 + self.settings.send_retries} times: {last_err}") from last_err

    def _reopen_bus(self) -> None:
        assert self._reopen is not None
        self._reopen_tries += 1
        first = self._reopen_tries == 1  # one line per run of failures, however many tries it takes
        if first:
            log.warning("reopening the CAN bus after %d failed sends", self._failures)
        try:
            bus = self._reopen()
        except (can.CanError, DeviceError, OSError) as err:
            # The old bus stays: shut down, every later send and receive would fail on it for good.
            (log.error if first else log.debug)("reopening the CAN bus failed (kept the old one): %s", err)
            return
        old, self.bus = self.bus, bus
        try:
            old.shutdown()
        except can.CanError as err:
            log.warning("shutting the failed bus down: %s", err)
        self.stats.reopens += 1

    def _reject(self, msg: can.Message, err: MessageError) -> None:
        self.stats.feedback_rejected += 1
        if self._reject_log_budget > 0:
            self._reject_log_budget -= 1
            log.warning("rejected frame %#x: %s", msg.arbitration_id, err)

    def _received(self, timeout: float) -> Iterator[can.Message]:
        """The frames on the bus: waiting at most ``timeout`` s for the first, then what is queued.
        Error frames are counted as rejected feedback and logged, not yielded."""
        wait: float | None = timeout
        while True:
            try:
                msg = self.bus.recv(timeout=wait)
            except can.CanError as err:
                if not self._recv_failing:
                    self._recv_failing = True
                    log.warning("CAN receive failed: %s (not logged again until a frame arrives)", err)
                time.sleep(wait or 0.0)  # a receive that fails at once must not spin the loop
                return
            if msg is None:
                return
            if self._recv_failing:
                self._recv_failing = False
                log.info("CAN receive works again")
            wait = 0.0  # drain what is queued, then return
            if msg.is_error_frame:
                self.stats.feedback_rejected += 1
                log.warning("CAN error frame %s", msg)
                continue
            yield msg

    def _on_close(self) -> None:
        self.bus.shutdown()


class CanBase(BusDriver):
    """The base on a python-can bus, speaking drivers/wmr_base.dbc ([base] protocol "wmr").

    ``reopen`` (optional) builds a fresh bus after ``reopen_after`` consecutive failed sends; the old
    bus is shut down. The driver owns the bus: ``close`` shuts it down.
    """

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
    ) -> CanBase:
        return cls(bus, settings, reopen=reopen, start=start, clock=clock, wall_ns=wall_ns)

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
        super().__init__(bus, settings, reopen=reopen, start=start, clock=clock, wall_ns=wall_ns)
        self.protocol = protocol or BaseProtocol(self.kinematics.kind)
        if self.protocol.kind is not self.kinematics.kind:
            raise ValueError(f"protocol for {self.protocol.kind}, settings for {self.kinematics.kind}")
        self._axis_limits = self.protocol.command_limits()
        self._counter = 0
        self._pending: dict[str, tuple[float, int, float]] = {}  # axis -> (speed, position_raw, scale)
        self._pending_counter: int | None = None
        self._last_fb_counter: int | None = None

    def _write_axes(self, a: float, b: float, enable: bool) -> None:
        try:
            msg = self.protocol.encode_command(a, b, enable=enable, counter=self._counter)
        except MessageError as err:  # cannot happen after _limited; never send a frame we cannot encode
            raise DeviceError(f"wheel command ({a:g}, {b:g}) not encodable: {err}") from err
        self._send_frame(msg)
        self._counter = (self._counter + 1) % 16

    def _read_feedback(self, timeout: float) -> list[WheelFeedback | BaseStatus]:
        items: list[WheelFeedback | BaseStatus] = []
        for msg in self._received(timeout):
            item = self._handle(msg)
            if item is not None:
                items.append(item)
        return items

    def _handle(self, msg: can.Message) -> WheelFeedback | BaseStatus | None:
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


# --- the protocols' registry and the config ------------------------------------------------------------


def load_registered(registry: Mapping[str, str], name: str, key: str, base: type[Any]) -> type[Any]:
    """The class registered as ``name`` in ``registry`` ("module:Class"), imported now; ConfigError naming
    ``key`` (the config key that chose it) when unknown, or when its module or library cannot be
    imported (the installation's fault, found before anything moved)."""
    try:
        target = registry[name]
    except KeyError:
        raise ConfigError(f"{key} {name!r} is unknown; known: {sorted(registry)}") from None
    module_name, _, class_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ConfigError(f"{key} {name!r} cannot be loaded ({target}): {err}") from err
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise ConfigError(f"{key} {name!r}: {target} is not a {base.__name__}")
    return cls


def driver_class(protocol: str) -> type[BaseDriver]:
    """The driver of [base] ``protocol``, imported now; ConfigError if unknown or not installed."""
    return load_registered(PROTOCOLS, protocol, "[base] protocol", BaseDriver)


def protocol_tables(data: Mapping[str, Any], name: str, protocols: Mapping[str, str]) -> tuple[dict, dict]:
    """Table ``[name]`` of ``data`` split into its own keys and its protocols' tables [name.<protocol>];
    ConfigError for a table that names no protocol, or a protocol's entry that is not a table."""
    raw = data.get(name, {})
    if not isinstance(raw, Mapping):
        raise ConfigError(f"[{name}] must be a table")
    for protocol in set(raw) & set(protocols):
        if not isinstance(raw[protocol], Mapping):
            raise ConfigError(f"[{name}.{protocol}] must be a table")
    stray = sorted(k for k, v in raw.items() if isinstance(v, Mapping) and k not in protocols)
    if stray:
        raise ConfigError(f"[{name}] has tables {stray} of no protocol; known: {sorted(protocols)}")
    flat = {k: v for k, v in raw.items() if k not in protocols}
    return flat, {k: v for k, v in raw.items() if k in protocols}


def base_settings(data: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> BaseSettings:
    """[base]'s shared keys from config document ``data`` with the command line's ``overrides`` (None:
    not given); the protocols' tables [base.<protocol>] are ``protocol_options``'s."""
    flat, _ = protocol_tables(data, "base", PROTOCOLS)
    return section(BaseSettings, {"base": flat}, "base", overrides)


def protocol_options(settings: BaseSettings, data: Mapping[str, Any]) -> Any:
    """[base.<protocol>] of ``data`` for [base] protocol, as its driver's ``settings_type`` (the driver's
    module imported now: ConfigError if it cannot be)."""
    cls = driver_class(settings.protocol)
    _, tables = protocol_tables(data, "base", PROTOCOLS)
    table = f"base.{settings.protocol}"
    return section(cls.settings_type, {table: tables.get(settings.protocol, {})}, table)


class BaseConfig(NamedTuple):
    """[base] and its protocol's table, read and checked before anything is opened."""

    settings: BaseSettings
    options: Any


def base_config(data: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> BaseConfig:
    """[base] and [base.<protocol>] of config document ``data`` (ConfigError naming the table and key)."""
    settings = base_settings(data, overrides)
    return BaseConfig(settings, protocol_options(settings, data))


def driver_from_settings(
    settings: BaseSettings,
    bus: can.BusABC,
    *,
    options: Any = None,
    reopen: Callable[[], can.BusABC] | None = None,
    start: Pose2D = ORIGIN,
    clock: Callable[[], float] = time.monotonic,
    wall_ns: Callable[[], int] = time.time_ns,
) -> BaseDriver:
    """The driver of [base] protocol on ``bus`` (unconfigured; it owns the bus from here, and shuts it
    down if it cannot be built); ``options`` its table [base.<protocol>] (None: that table's defaults)."""
    try:
        cls = driver_class(settings.protocol)
        if options is None:
            options = cls.settings_type()
        elif not isinstance(options, cls.settings_type):
            raise ConfigError(f"[base.{settings.protocol}] given as {type(options).__name__}")
        return cls.from_bus(bus, settings, options, reopen=reopen, start=start, clock=clock, wall_ns=wall_ns)
    except BaseException:
        bus.shutdown()
        raise
