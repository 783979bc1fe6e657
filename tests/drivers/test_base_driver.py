"""The motor driver: one contract run against every backend, then the CAN backend's frames byte by byte."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus
from wmr_hil.drivers.base_driver import (
    BaseDriver,
    BaseSettings,
    CanBase,
    CommandError,
    Lifecycle,
    LoopbackBase,
    NoOptions,
)
from wmr_hil.drivers.can_protocol import BaseProtocol, load_database

from tests.drivers.conftest import FakeClock
from wmr_hil.errors import ConfigError, DeviceError, LifecycleError
from wmr_hil.kinematics.drive import DriveKind, Twist

SETTINGS = BaseSettings(can="virtual:test", v_max=1.0, w_max=2.0, a_max=1.0, alpha_max=4.0, cmd_timeout=0.1)
PERIOD = 1.0 / SETTINGS.rate_hz

LastSent = Callable[[], tuple[float, float, bool] | None]


def _can_backend(
    settings: BaseSettings, clock: FakeClock, pair: tuple[can.BusABC, can.BusABC]
) -> tuple[BaseDriver, LastSent]:
    host, base = pair
    proto = BaseProtocol(DriveKind(settings.kinematics))

    def last_sent() -> tuple[float, float, bool] | None:
        last = None
        while (msg := base.recv(timeout=0)) is not None:
            cmd = proto.decode_command(msg)
            last = (cmd.a, cmd.b, cmd.enable)
        return last

    return CanBase(host, settings, clock=clock), last_sent


def _loopback_backend(
    settings: BaseSettings, clock: FakeClock, pair: tuple[can.BusABC, can.BusABC]
) -> tuple[BaseDriver, LastSent]:
    driver = LoopbackBase(settings, clock=clock)
    seen = [0]

    def last_sent() -> tuple[float, float, bool] | None:
        new = driver.sent[seen[0] :]
        seen[0] = len(driver.sent)
        return new[-1] if new else None

    return driver, last_sent


@pytest.fixture(params=[_can_backend, _loopback_backend], ids=["can", "loopback"])
def make(
    request: pytest.FixtureRequest, clock: FakeClock, bus_pair: tuple[can.BusABC, can.BusABC]
) -> Iterator[Callable[[BaseSettings], tuple[BaseDriver, LastSent]]]:
    made: list[BaseDriver] = []

    def factory(settings: BaseSettings = SETTINGS) -> tuple[BaseDriver, LastSent]:
        driver, last = request.param(settings, clock, bus_pair)
        made.append(driver)
        return driver, last

    yield factory
    for driver in made:
        driver.close()


def _active(make: Callable[..., tuple[BaseDriver, LastSent]], settings: BaseSettings = SETTINGS):
    driver, last = make(settings)
    driver.configure()
    driver.activate()
    return driver, last


def _run(driver: BaseDriver, clock: FakeClock, seconds: float, command: tuple[float, float] | None = None) -> None:
    """Advance in 2 ms steps, commanding every 20 ms if ``command`` is given."""
    steps = round(seconds / 0.002)
    for i in range(steps):
        clock.advance(0.002)
        if command is not None and i % 10 == 0:
            driver.command(*command)
        driver.update()


class TestContract:
    def test_commands_refused_unless_active(self, make) -> None:
        driver, _ = make()
        with pytest.raises(LifecycleError):
            driver.command(0.1, 0.0)
        driver.configure()
        with pytest.raises(LifecycleError):
            driver.command(0.1, 0.0)
        with pytest.raises(LifecycleError):
            driver.configure()
        driver.activate()
        driver.command(0.1, 0.0)
        driver.deactivate()
        with pytest.raises(LifecycleError):
            driver.command(0.1, 0.0)

    def test_close_is_idempotent_and_context_managed(self, make) -> None:
        driver, last = make()
        with driver as d:  # configures and activates (wmr_hil.lifecycle.HardwarePart)
            assert d is driver and d.state is Lifecycle.ACTIVE
            assert last() == (0.0, 0.0, True)  # activating sends a zero command
            d.command(0.1, 0.0)
        assert driver.state is Lifecycle.CLOSED
        assert last() == (0.0, 0.0, False)  # closing stops the wheels, the drive disabled
        driver.close()
        with pytest.raises(LifecycleError):
            driver.activate()

    def test_deactivate_sends_a_disabled_stop(self, make, clock) -> None:
        driver, last = _active(make)
        _run(driver, clock, 0.5, (0.5, 0.0))
        driver.deactivate()
        assert last() == (0.0, 0.0, False)

    @pytest.mark.parametrize(("v", "w"), [(math.nan, 0.0), (0.0, math.inf), (-math.inf, 0.0), (50.0, 0.0)])
    def test_invalid_commands_never_reach_a_motor(self, make, clock, v: float, w: float) -> None:
        driver, last = _active(make)
        last()
        with pytest.raises(CommandError):
            driver.command(v, w)
        assert driver.stats.rejected == 1
        _run(driver, clock, 0.1)
        sent = last()
        assert sent is not None and sent[:2] == (0.0, 0.0)

    def test_velocity_limits_scale_both_axes_by_one_factor(self, make, clock) -> None:
        """One common scale (wmr_hil.kinematics.limits, policy 1), no longer a clip of each axis: (3, -9)
        against v_max 1, w_max 2 scales by k = min(1/3, 2/9) = 2/9 to (2/3, -2), on the same arc."""
        driver, _ = _active(make)
        _run(driver, clock, 3.0, (3.0, -9.0))  # within the protocol, beyond v_max and w_max
        assert driver.output.w == pytest.approx(-SETTINGS.w_max)
        assert driver.output.v == pytest.approx(3.0 * 2.0 / 9.0)
        assert driver.output.v * -9.0 == pytest.approx(driver.output.w * 3.0)  # the curvature v/w kept
        assert driver.stats.saturated > 0
        _run(driver, clock, 3.0, (3.0, 0.5))  # v alone beyond: k = 1/3
        assert (driver.output.v, driver.output.w) == pytest.approx((SETTINGS.v_max, 0.5 / 3.0))

    def test_acceleration_ramp(self, make, clock) -> None:
        driver, _ = _active(make)
        start = clock.t
        _run(driver, clock, 0.2, (1.0, 2.0))
        # From rest at a_max 1 m/s^2 and alpha_max 4 rad/s^2: the last frame (at most one period ago) carries
        # v = a_max (t_send - t_activate) and w = alpha_max (t_send - t_activate).
        elapsed = clock.t - start
        assert elapsed - PERIOD - 1e-9 <= driver.output.v <= elapsed + 1e-9
        assert driver.output.w == pytest.approx(4.0 * driver.output.v)
        _run(driver, clock, 1.0, (1.0, 2.0))
        assert (driver.output.v, driver.output.w) == pytest.approx((1.0, 2.0))

    def test_watchdog_zeroes_the_wheels(self, make, clock) -> None:
        driver, last = _active(make, replace(SETTINGS, a_max=100.0, alpha_max=100.0))
        _run(driver, clock, 0.3, (0.5, 0.5))
        assert driver.output.v == pytest.approx(0.5)
        driver.command(0.5, 0.5)
        last()
        clock.advance(SETTINGS.cmd_timeout * 0.9)
        driver.update()
        assert not driver.timed_out and driver.output.v == pytest.approx(0.5)
        clock.advance(SETTINGS.cmd_timeout * 0.2)
        driver.update()
        assert driver.timed_out and driver.stats.watchdog_trips == 1
        assert last() == (0.0, 0.0, True)  # the host stays alive: zero command, still enabled
        _run(driver, clock, 0.1, (0.2, 0.0))
        assert not driver.timed_out and driver.output.v > 0

    def test_periodic_sending_at_the_rate(self, make, clock) -> None:
        driver, _ = _active(make)
        sent0 = driver.stats.frames_sent
        _run(driver, clock, 1.0)
        assert driver.stats.frames_sent - sent0 == pytest.approx(SETTINGS.rate_hz, abs=1)

    def test_new_command_is_sent_at_once(self, make, clock) -> None:
        driver, last = _active(make)
        clock.advance(0.001)
        driver.update()
        last()
        sent0 = driver.stats.frames_sent
        driver.command(0.3, 0.0, arrival_ns=1)
        assert driver.stats.frames_sent == sent0 + 1
        assert last() is not None
        assert driver.latency.summary()["samples"] == 1


class TestCanBase:
    def test_first_command_frame_bytes(self, clock, bus_pair) -> None:
        host, base = bus_pair
        driver = CanBase(host, replace(SETTINGS, a_max=100.0, alpha_max=100.0), clock=clock)
        driver.configure()
        driver.activate()  # frame 0: zero command, counter 0
        assert bytes(base.recv(timeout=0).data) == bytes.fromhex("0000000001000085")
        clock.advance(PERIOD)
        driver.command(0.5, -0.1)  # frame 1, ramp fully open
        # F4 01 = 500 mm/s, 9C FF = -100 mrad/s, 01 = Enable, 00, 01 = Counter, B7 = CRC-8/SAE-J1850 of the 7.
        msg = base.recv(timeout=0)
        assert (msg.arbitration_id, bytes(msg.data)) == (0x100, bytes.fromhex("f4019cff010001b7"))
        decoded = load_database().decode_message(msg.arbitration_id, msg.data)
        assert decoded["DriveSpeed"] == pytest.approx(0.5) and decoded["SteerRate"] == pytest.approx(-0.1)
        driver.close()

    def test_counter_rolls_over(self, clock, bus_pair) -> None:
        host, base = bus_pair
        driver = CanBase(host, SETTINGS, clock=clock)
        driver.configure()
        driver.activate()
        for _ in range(19):
            clock.advance(PERIOD)
            driver.update()
        counters = [base.recv(timeout=0).data[6] for _ in range(20)]
        assert counters == [i % 16 for i in range(20)]
        driver.close()

    def test_differential_wheel_speeds_and_limit(self, clock, bus_pair) -> None:
        host, base = bus_pair
        settings = replace(
            SETTINGS,
            kinematics="differential",
            wheel_radius=0.1,
            track_width=0.5,
            wheel_speed_max=10.0,
            a_max=100.0,
            alpha_max=100.0,
        )
        driver = CanBase(host, settings, clock=clock)
        driver.configure()
        driver.activate()
        clock.advance(PERIOD)
        driver.command(1.0, 0.0)  # 10 rad/s per wheel: at the limit
        proto = BaseProtocol(DriveKind.DIFFERENTIAL)
        base.recv(timeout=0)
        cmd = proto.decode_command(base.recv(timeout=0))
        assert (cmd.a, cmd.b) == pytest.approx((10.0, 10.0))
        clock.advance(PERIOD)
        driver.command(1.0, 2.0)  # right wheel would need 15 rad/s: both scale by 10/15, keeping the curvature
        cmd = proto.decode_command(base.recv(timeout=0))
        assert cmd.b == pytest.approx(10.0, abs=1e-3) and cmd.a == pytest.approx(10.0 / 3, abs=1e-3)
        driver.close()

    def test_send_errors_are_counted_logged_and_the_bus_reopened(self, clock, caplog) -> None:
        class BrokenBus(VirtualBus):
            def send(self, msg: can.Message, timeout: float | None = None) -> None:
                raise can.CanOperationError("No buffer space available")

        reopened: list[can.BusABC] = []

        def reopen() -> can.BusABC:
            bus = can.Bus(interface="virtual", channel="reopened")
            reopened.append(bus)
            return bus

        driver = CanBase(BrokenBus(channel="broken"), replace(SETTINGS, reopen_after=3), reopen=reopen, clock=clock)
        driver.configure()
        with caplog.at_level(logging.ERROR, logger="wmr_hil.drivers.base_driver"):
            driver.activate()
            for _ in range(2):
                clock.advance(PERIOD)
                driver.update()
        assert driver.stats.send_errors == 3
        assert "No buffer space available" in caplog.text
        assert driver.stats.reopens == 1 and driver.bus is reopened[0]
        clock.advance(PERIOD)
        driver.update()
        assert driver.stats.frames_sent >= 1
        driver.close()

    def test_the_driver_owns_its_bus_from_the_start(self, clock) -> None:
        """Closed unconfigured, or failing to configure as a ``with`` enters, the driver still shuts its
        bus down: it was handed the bus when it was made."""
        shut: list[str] = []

        class Bus(VirtualBus):
            def shutdown(self) -> None:
                shut.append(self.channel_info)
                super().shutdown()

        class ErrorBus(Bus):
            @property
            def state(self) -> can.BusState:
                return can.BusState.ERROR

        CanBase(Bus(channel="never-configured"), SETTINGS, clock=clock).close()
        with pytest.raises(DeviceError, match="error state"), CanBase(ErrorBus(channel="error"), SETTINGS, clock=clock):
            pytest.fail("entered a driver whose bus is in the error state")
        assert len(shut) == 2

    def test_a_backend_must_implement_both_methods(self) -> None:
        class WritesOnly(BaseDriver):  # no _read_feedback
            def _write_axes(self, a: float, b: float, enable: bool) -> None:
                pass

        with pytest.raises(TypeError, match="_read_feedback"):
            WritesOnly(SETTINGS)  # type: ignore[abstract]

    def test_missing_device_is_a_device_error(self) -> None:
        from wmr_hil.drivers.can_bus import open_bus

        with pytest.raises(DeviceError, match="ttyNOPE"):
            open_bus("slcan:/dev/ttyNOPE@500000")
        with pytest.raises(DeviceError, match="can9"):
            open_bus("socketcan:can9")


class _ModelCommandPath:
    """The command path written out from the policy alone (validation, wmr_hil.kinematics.limits'
    docstring, the ramp), sharing none of the driver's code: what every command must do."""

    def __init__(self, settings: BaseSettings, start: float) -> None:
        self.s = settings
        self.kinematics = settings.drive_kinematics()
        self.limits = BaseProtocol(self.kinematics.kind).command_limits()
        self.period = 1.0 / settings.rate_hz
        self.target = self.output = Twist(0.0, 0.0)
        self.last_ramp = start
        self.commands = self.rejected = self.saturated = self.wheel_scaled = 0

    def command(self, v: float, w: float, now: float) -> tuple[float, float]:
        """The wheel axes sent for command (v, w) at ``now``; CommandError as the driver raises it."""
        s, k = self.s, self.kinematics
        if not (math.isfinite(v) and math.isfinite(w)):
            self.rejected += 1
            raise CommandError(f"command ({v}, {w}) is not finite")
        a, b = k.axes_from_twist(v, w)
        if abs(a) > self.limits[0] or abs(b) > self.limits[1]:
            self.rejected += 1
            raise CommandError(f"command ({v:g} m/s, {w:g} rad/s) is beyond the protocol's range")
        # Policy 1: the largest k in (0, 1] with |k v| <= v_max and |k w| <= w_max, then on a differential
        # base the largest with every wheel within wheel_speed_max.
        scale = min(1.0, s.v_max / abs(v) if v else math.inf, s.w_max / abs(w) if w else math.inf)
        limited = Twist(v * scale, w * scale)
        if k.kind is DriveKind.DIFFERENTIAL:
            peak = max(abs(x) for x in k.axes_from_twist(limited.v, limited.w))
            if peak > s.wheel_speed_max:
                limited = Twist(limited.v * s.wheel_speed_max / peak, limited.w * s.wheel_speed_max / peak)
                self.wheel_scaled += 1
        if limited != Twist(v, w):
            self.saturated += 1
        self.commands += 1
        self.target = limited
        # Policy 2: each axis toward the target at its own rate, over the time since the last send
        # (never negative, at most two periods).
        dt = min(max(now - self.last_ramp, 0.0), 2 * self.period)
        self.last_ramp = now
        step_v, step_w = s.a_max * dt, s.alpha_max * dt
        self.output = Twist(
            self.output.v + max(-step_v, min(step_v, self.target.v - self.output.v)),
            self.output.w + max(-step_w, min(step_w, self.target.w - self.output.w)),
        )
        return k.axes_from_twist(self.output.v, self.output.w)


def _scripted_commands(settings: BaseSettings) -> Iterator[tuple[float, float, float]]:
    """(clock step, v, w): seeded random commands within, at and beyond every limit, ties, signed zeros,
    ints, non-finite values; clock steps of zero, backwards and beyond the 2-period ramp cap."""
    rng = np.random.default_rng(0)
    special = [0.0, -0.0, 0, 1, -2, settings.v_max, -settings.v_max, settings.w_max, -settings.w_max, 50.0, -1e3]
    steps = [0.0, 0.0005, 0.001, 0.002, PERIOD, 0.05, -0.001]
    for _ in range(600):
        step = steps[rng.integers(len(steps))] if rng.random() < 0.5 else float(rng.uniform(0.0, 0.01))
        v, w = (
            special[rng.integers(len(special))] if rng.random() < 0.25 else float(rng.uniform(-1.5, 1.5) * scale)
            for scale in (1.0, 2.0)
        )
        if rng.random() < 0.03:
            v = [math.nan, math.inf, -math.inf][rng.integers(3)]
        yield step, v, w


class TestCommandPath:
    @pytest.mark.parametrize(
        "settings",
        [
            SETTINGS,
            replace(SETTINGS, kinematics="differential", wheel_radius=0.1, track_width=0.5, wheel_speed_max=10.0),
            replace(SETTINGS, kinematics="differential", wheel_radius=0.07, track_width=0.33, wheel_speed_max=15.0),
        ],
        ids=["synchro", "differential", "differential-odd"],
    )
    def test_frames_outputs_stats_and_latency_follow_the_policy(self, settings, clock, bus_pair) -> None:
        host, base = bus_pair
        written: list[tuple[float, float, bool]] = []

        class Recording(CanBase):
            def _write_axes(self, a: float, b: float, enable: bool) -> None:
                written.append((a, b, enable))
                super()._write_axes(a, b, enable)

        wall = iter(range(10**9, 2 * 10**9, 1_000))
        driver = Recording(host, settings, clock=clock, wall_ns=lambda: next(wall))
        driver.configure()
        driver.activate()
        base.recv(timeout=0)
        written.clear()
        proto = BaseProtocol(DriveKind(settings.kinematics))
        ref = _ModelCommandPath(settings, clock.t)
        counter = 1
        expected_latency: list[tuple[int, int]] = []
        for k, (step, v, w) in enumerate(_scripted_commands(settings)):
            clock.advance(step)
            frame_stamp_ns, arrival_ns = (0 if k % 7 == 0 else 10**9 - 5_000), (0 if k % 11 == 0 else 10**9 - 300)
            try:
                expected = ref.command(v, w, clock.t)
            except CommandError as err:
                with pytest.raises(CommandError) as raised:
                    driver.command(v, w, frame_stamp_ns=frame_stamp_ns, arrival_ns=arrival_ns)
                assert str(raised.value) == str(err)
                assert not written and base.recv(timeout=0) is None  # nothing unvalidated reaches a motor
                continue
            driver.command(v, w, frame_stamp_ns=frame_stamp_ns, arrival_ns=arrival_ns)
            ((a, b, enable),) = written
            written.clear()
            # The same arithmetic in another order: equal to rounding.
            assert (a, b, enable) == (
                pytest.approx(expected[0], abs=1e-12),
                pytest.approx(expected[1], abs=1e-12),
                True,
            )
            assert (driver.output.v, driver.output.w) == pytest.approx((ref.output.v, ref.output.w), abs=1e-12)
            frame = base.recv(timeout=0)  # the frame carries what was written, with the next counter
            assert bytes(frame.data) == bytes(proto.encode_command(a, b, enable=True, counter=counter).data)
            counter = (counter + 1) % 16
            expected_latency.append((frame_stamp_ns, arrival_ns))
        stats = driver.stats
        assert (stats.commands, stats.rejected, stats.saturated) == (ref.commands, ref.rejected, ref.saturated)
        assert stats.frames_sent == 1 + ref.commands and stats.send_errors == 0
        # The script reached every branch: rejections, saturation, the wheel speed limit, plain commands.
        assert ref.rejected > 10 and ref.saturated > 50 and ref.commands > ref.saturated + 50
        assert ref.wheel_scaled > 10 if settings.kinematics == "differential" else ref.wheel_scaled == 0
        sent = [10**9 + 1_000 * i for i in range(len(expected_latency))]
        assert list(driver.latency.from_frame_ns) == [
            t - f for t, (f, _) in zip(sent, expected_latency, strict=True) if f > 0
        ]
        assert list(driver.latency.from_arrival_ns) == [
            t - a for t, (_, a) in zip(sent, expected_latency, strict=True) if a > 0
        ]
        driver.close()


class TestProtocols:
    """The seam: [base] protocol picks the driver, [base.<protocol>] its own keys."""

    def test_the_default_protocol_is_the_dbc_one(self) -> None:
        from wmr_hil.drivers.base_driver import base_config, driver_from_settings

        settings, options = base_config({})
        assert settings.protocol == "wmr" and options == NoOptions()
        driver = driver_from_settings(settings, can.Bus(interface="virtual", channel="seam-default"))
        assert type(driver) is CanBase
        driver.close()

    def test_every_registered_protocol_is_a_base_driver(self) -> None:
        from wmr_hil.drivers.base_driver import PROTOCOLS, driver_class

        assert set(PROTOCOLS) == {"wmr", "cia402", "agilex"}
        for name in PROTOCOLS:
            try:
                cls = driver_class(name)
            except ConfigError as err:  # a protocol being written elsewhere: its error names the key
                assert f"[base] protocol {name!r} cannot be loaded" in str(err)
                continue
            assert issubclass(cls, BaseDriver)

    def test_unknown_protocol_names_the_key_and_the_known_ones(self) -> None:
        from wmr_hil.drivers.base_driver import base_config

        with pytest.raises(
            ConfigError, match=r"\[base\] protocol 'ros' is unknown; known: \['agilex', 'cia402', 'wmr'\]"
        ):
            base_config({"base": {"protocol": "ros"}})

    def test_a_protocol_table_must_be_a_table(self) -> None:
        from wmr_hil.drivers.base_driver import base_config

        with pytest.raises(ConfigError, match=r"\[base.agilex\] must be a table"):
            base_config({"base": {"agilex": 3}})

    def test_options_of_another_protocol_are_refused(self) -> None:
        from wmr_hil.drivers.base_driver import driver_from_settings

        bus = can.Bus(interface="virtual", channel="seam-options")

        @dataclass(frozen=True)
        class Other:
            x: int = 1

        with pytest.raises(ConfigError, match=r"\[base.wmr\] given as Other"):
            driver_from_settings(BaseSettings(), bus, options=Other())
        with pytest.raises(can.CanOperationError):  # the bus it was handed is shut down
            bus.send(can.Message(arbitration_id=1))
