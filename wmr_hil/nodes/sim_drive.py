"""``wmr-hil sim-drive``: simulated CiA 402 wheel drives alone on a CAN bus, no Zenoh (a bench for ``wmr-hil base``).

    wmr-hil sim-drive --can socketcan:vcan0 [--config scenario.toml] [--duration 30]

Two drives (left, right: [sim_base.cia402] left_node, right_node) as ``wmr-hil sim-base --protocol
cia402`` runs them, stepped at [sim_base] step_hz with the measured dt, but without the rest of the
stack: no router, no true pose published. For a real SocketCAN interface and ``candump`` beside it,
or a real host computer talking to the simulated drives. The true pose and the drives' states are
logged at the end and on every state change. Tables: [sim_base] (SimBaseSettings; kinematics is
differential whatever it says) and [sim_base.cia402] (SimCia402Settings).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any

from wmr_hil.config import load_toml
from wmr_hil.drivers.can_bus import open_bus, parse_bus_spec
from wmr_hil.errors import ConfigError
from wmr_hil.nodes.process import exits_with
from wmr_hil.runtime import set_from_signal_handler
from wmr_hil.sim_backends.sim_base import sim_base_settings, sim_options
from wmr_hil.sim_backends.sim_cia402 import SimCia402Base

log = logging.getLogger("wmr_hil.sim_drive")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="wmr-hil sim-drive", description=__doc__.split("\n")[0])
    p.add_argument("--config", type=Path, help="TOML with [sim_base] and [sim_base.cia402]")
    p.add_argument("--can", help="override [sim_base] can: socketcan:vcan0, virtual:X (not zenoh: use sim-base)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    return p.parse_args(argv)


def run(sim: SimCia402Base, step_hz: float, stopping: threading.Event, duration: float | None) -> None:
    """Step the drives at ``step_hz`` with the measured dt until ``stopping`` (or ``duration``)."""
    period = 1.0 / step_hz
    start = last = next_step = time.monotonic()
    states = [d.state for d in sim.drives]
    while not stopping.is_set() and (duration is None or last - start < duration):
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
        if parse_bus_spec(settings.can)[0] == "zenoh":
            raise ConfigError(
                "wmr-hil sim-drive runs without Zenoh: for zenoh:... use wmr-hil sim-base --protocol cia402"
            )
    stopping = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: set_from_signal_handler(stopping))
    with exits_with(1, log), open_bus(settings.can) as bus:
        sim = SimCia402Base(bus, settings, options)
        log.info("simulated CiA 402 drives %s on %s", list(options.nodes), settings.can)
        run(sim, settings.step_hz, stopping, args.duration)
        log.info("drives %s, pose %s, %s", [d.state.value for d in sim.drives], sim.pose, sim.stats)
    return 0
