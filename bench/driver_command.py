"""The motor driver's ``command()`` per call: the working tree's driver against another revision's.

    python -m bench.driver_command [--before REV] [--rounds N] [--commands N] [--json out.json]

Two figures per drive kind, each a distribution of single calls (median, p99, in us): the whole
``CanBase.command`` on a python-can virtual bus (validation, limits, ramp, the frame packed and sent,
the latency record), and the driver's own Python alone (the same driver with a backend that writes
nothing). ``--before`` loads drivers/base_driver.py as it was at REV (``git show``) beside the
installed one, and the rounds alternate which goes first, so both see the same machine; the medians
of every round are printed, then the median over the rounds. The commands are a servo's: mostly
inside the limits, one in five beyond v_max or w_max, at the real clock.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import ModuleType
from typing import Any

import can
import numpy as np
import wmr_hil.drivers.base_driver as current

from bench.stats import summarize_ns

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("synchro", "differential")


def _module_at(rev: str) -> ModuleType:
    """drivers/base_driver.py at ``rev``, imported as a module of its own."""
    source = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:drivers/base_driver.py"], capture_output=True, text=True, check=True
    ).stdout
    name = f"base_driver_at_{rev.replace('~', '_').replace('^', '_')}"
    spec = importlib.util.spec_from_loader(name, loader=None)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is made
    exec(compile(source, f"{rev}:drivers/base_driver.py", "exec"), module.__dict__)
    return module


def _commands(n: int) -> list[tuple[float, float]]:
    rng = np.random.default_rng(0)
    v = rng.uniform(-0.8, 0.8, n)
    w = rng.uniform(-1.5, 1.5, n)
    beyond = rng.random(n) < 0.2
    v[beyond] *= 1.6
    w[beyond] *= 1.6
    return list(zip(v.tolist(), w.tolist(), strict=True))


def _null_backend(module: ModuleType) -> type:
    """The module's driver with a backend that writes and reads nothing: the driver's own Python."""

    class NullBase(module.LoopbackBase):  # type: ignore[name-defined, misc]
        def _write_axes(self, a: float, b: float, enable: bool) -> None:
            pass

    return NullBase


def _time_commands(driver: Any, commands: list[tuple[float, float]]) -> np.ndarray:
    clock = time.perf_counter_ns
    samples = np.empty(len(commands), dtype=np.int64)
    command = driver.command
    for i, (v, w) in enumerate(commands):
        t0 = clock()
        command(v, w, frame_stamp_ns=1, arrival_ns=1)
        samples[i] = clock() - t0
        if i % 64 == 0:
            driver.update()
    return samples


def _one(module: ModuleType, kind: str, backend: str, commands: list[tuple[float, float]]) -> float:
    settings = replace(module.BaseSettings(can="virtual:bench"), kinematics=kind)
    channel = f"driver-command-{time.monotonic_ns()}"
    drain = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        if backend == "can":
            driver = module.CanBase(can.Bus(interface="virtual", channel=channel), settings)
        else:
            driver = _null_backend(module)(settings)
        try:
            driver.configure()
            driver.activate()
            for v, w in commands[:200]:  # warm up
                driver.command(v, w)
            samples = _time_commands(driver, commands)
        finally:
            driver.close()
    finally:
        drain.shutdown()
    return summarize_ns(samples)["median_us"]


def run(before: str | None, rounds: int = 7, n: int = 2000) -> dict[str, Any]:
    variants: dict[str, ModuleType] = {"after": current}
    if before is not None:
        variants = {"before": _module_at(before), "after": current}
    commands = _commands(n)
    medians: dict[str, list[float]] = {}
    for r in range(rounds):
        order = list(variants) if r % 2 == 0 else list(reversed(variants))
        for kind in KINDS:
            for backend in ("can", "null"):
                for name in order:
                    key = f"{kind} {backend} {name}"
                    medians.setdefault(key, []).append(_one(variants[name], kind, backend, commands))
    out: dict[str, Any] = {"before": before, "rounds": rounds, "commands": n, "load": os.getloadavg()[0]}
    for kind in KINDS:
        for backend, label in (("can", "command() on a virtual bus"), ("null", "the driver's own Python")):
            for name in variants:
                values = medians[f"{kind} {backend} {name}"]
                out[f"{kind}_{backend}_{name}_us"] = values
                rounds_text = ", ".join(f"{x:.1f}" for x in values)
                print(
                    f"{kind:<12} {label:<28} {name:<6} median {float(np.median(values)):6.2f} us"
                    f"   (rounds: {rounds_text})"
                )
    print(f"load average before: {out['load']:.2f}")
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--before", help="a git revision whose drivers/base_driver.py to time beside the current one")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--commands", type=int, default=2000)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    result = run(args.before, args.rounds, args.commands)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
