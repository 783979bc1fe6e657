"""``wmr-hil sim-drive``: simulated CiA 402 wheel drives alone on a CAN bus (a bench for ``wmr-hil base``).

    wmr-hil sim-drive --can socketcan:vcan0 [--config scenario.toml] [--duration 30]

Two drives (left, right: [sim_base.cia402] left_node, right_node) as ``wmr-hil sim-base --protocol
cia402`` runs them, stepped at [sim_base] step_hz with the measured dt, but without the rest of the
stack: no true pose published. For a real SocketCAN interface and ``candump`` beside it, or a real
host computer talking to the simulated drives; on ``zenoh:NAME`` (the bench on a host without
SocketCAN) it opens a Zenoh session of [robot] and [zenoh] only to carry the bus. The true pose and
the drives' states are logged at the end and on every state change. Tables: [sim_base]
(SimBaseSettings; kinematics is differential whatever it says) and [sim_base.cia402]
(SimCia402Settings).

What a bench does to a drive from outside, by signal (``kill -USR1 <pid>``), as nothing on the bus can:

    SIGUSR1   the left drive faults (``SimCia402Drive.inject_fault``: EMCY 0x2310 over-current, then FAULT)
    SIGUSR2   the right drive falls off the bus (``silence``: no heartbeat, no TPDO, no SDO answer)
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any

from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.drivers.can_bus import parse_bus_spec
from wmr_hil.nodes.process import DefaultsFormatter, bus_opener, exits_with
from wmr_hil.runtime import Node, set_from_signal_handler
from wmr_hil.sim_backends.sim_base import sim_base_settings, sim_options
from wmr_hil.sim_backends.sim_cia402 import SimCia402Base
from wmr_hil.transport import ZenohSettings

log = logging.getLogger("wmr_hil.sim_drive")
PROCESS = "sim-drive"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="wmr-hil sim-drive", description=__doc__.split("\n")[0], formatter_class=DefaultsFormatter
    )
    p.add_argument(
        "--config", type=Path, help="TOML with [sim_base] and [sim_base.cia402] ([robot], [zenoh] on zenoh:)"
    )
    p.add_argument("--can", help="override [sim_base] can: socketcan:vcan0, virtual:X, zenoh:can0")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    return p.parse_args(argv)


class Injections:
    """What the signals asked for, taken by the stepping loop between two steps (a handler must not
    touch the drives mid-step)."""

    def __init__(self) -> None:
        self.fault = threading.Event()
        self.silence = threading.Event()

    def install(self) -> None:
        signal.signal(signal.SIGUSR1, lambda *_: set_from_signal_handler(self.fault))
        signal.signal(signal.SIGUSR2, lambda *_: set_from_signal_handler(self.silence))

    def apply(self, sim: SimCia402Base) -> None:
        if self.fault.is_set():
            self.fault.clear()
            log.warning("SIGUSR1: drive %d faults (EMCY 0x2310 over-current)", sim.left.id)
            sim.left.inject_fault(0x2310)
        if self.silence.is_set():
            self.silence.clear()
            if sim.right.online:
                log.warning("SIGUSR2: drive %d falls off the bus", sim.right.id)
                sim.right.silence()


def run(
    sim: SimCia402Base,
    step_hz: float,
    stopping: threading.Event,
    duration: float | None,
    injections: Injections | None = None,
) -> None:
    """Step the drives at ``step_hz`` with the measured dt until ``stopping`` (or ``duration``)."""
    period = 1.0 / step_hz
    start = last = next_step = time.monotonic()
    states = [d.state for d in sim.drives]
    while not stopping.is_set() and (duration is None or last - start < duration):
        if injections is not None:
            injections.apply(sim)
        now = time.monotonic()
        sim.step(now - last)
        last = now
        now_states = [d.state for d in sim.drives]
        if now_states != states:
            log.info("drives %s at t = %.3f s, pose %s", [s.value for s in now_states], sim.t, sim.pose)
            states = now_states
        next_step = max(next_step + period, now)
        stopping.wait(max(0.0, next_step - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with exits_with(2, log):
        data: dict[str, Any] = load_toml(args.config) if args.config else {}
        settings = sim_base_settings(data, {"can": args.can, "kinematics": "differential"})
        options = sim_options("cia402", data)
        over_zenoh = parse_bus_spec(settings.can)[0] == "zenoh"
        robot = section(RobotSettings, data, "robot").name
        zenoh_settings = section(ZenohSettings, data, "zenoh") if over_zenoh else None
    stopping = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: set_from_signal_handler(stopping))
    injections = Injections()
    injections.install()
    with exits_with(1, log), contextlib.ExitStack() as stack:
        session = None
        if zenoh_settings is not None:  # waits for the router as every process of the robot does
            node = stack.enter_context(Node(PROCESS, robot, zenoh_settings, handle_signals=False, stopping=stopping))
            session = node.session
        bus = stack.enter_context(bus_opener(settings.can, robot, session)())
        sim = SimCia402Base(bus, settings, options)
        log.info("simulated CiA 402 drives %s on %s", list(options.nodes), settings.can)
        run(sim, settings.step_hz, stopping, args.duration, injections)
        log.info("drives %s, pose %s, %s", [d.state.value for d in sim.drives], sim.pose, sim.stats)
    return 0
