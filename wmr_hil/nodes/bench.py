"""``wmr-hil bench``: the CAN bench test (``--can SPEC``) or the speed benchmarks (``perf``).

wmr-hil bench --can socketcan:vcan0          driver + simulated base on vcan0, checked on the wire
wmr-hil bench --can socketcan:can0 --no-sim-base    the same against the real base
wmr-hil bench --can zenoh:can0               where SocketCAN is missing (CAN frames over Zenoh)
wmr-hil bench --can socketcan:vcan0 --protocol agilex    the same on the AgileX protocol
wmr-hil bench perf [--json FILE]             timing figures: median, p99, min-max (from a checkout)
wmr-hil bench faults [--quick] [--json FILE] [--payloads N]  faults injected into the running stack, the wire watched

The CAN bench is part of the package (``wmr_hil.nodes.can_bench``): it runs on the robot. The speed
benchmarks are the checkout's ``bench/`` folder, which is not installed: ``perf`` finds it beside the
package (an editable install) or in the working directory, and says so where neither has it.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path

import wmr_hil
from wmr_hil.errors import ConfigError
from wmr_hil.nodes.process import DefaultsFormatter, exits_with

log = logging.getLogger("wmr_hil.bench")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wmr-hil bench", description=__doc__.splitlines()[0], formatter_class=DefaultsFormatter
    )
    parser.add_argument("what", nargs="?", default="perf", choices=("perf", "can", "faults"), help="which bench")
    parser.add_argument("--can", help="CAN bench on this bus (socketcan:vcan0, socketcan:can0, zenoh:can0)")
    parser.add_argument("--no-sim-base", action="store_true", help="a real base answers on the bus")
    parser.add_argument("--protocol", default="wmr", help="CAN bench: the base's protocol, wmr, agilex or cia402")
    parser.add_argument("--keep", help="folder for the processes' logs and the candump log")
    parser.add_argument("--json", help="perf: write the figures as JSON to this file")
    parser.add_argument("--quick", action="store_true", help="perf: fewer samples; faults: the CI subset")
    parser.add_argument("--repeat", type=int, default=1, help="faults: trials of each fault")
    parser.add_argument("--only", help="faults: those whose name contains one of these (comma-separated)")
    parser.add_argument("--payloads", type=int, help="faults: bad payloads per topic (default 2000; the issue: 100000)")
    args = parser.parse_args(argv)
    if args.what == "faults":
        from wmr_hil.nodes.fault_bench import run_fault_bench

        with exits_with(2, log):
            if args.repeat < 1:
                raise ConfigError(f"--repeat must be >= 1, got {args.repeat}")
            if args.payloads is not None and args.payloads < 2:
                raise ConfigError(f"--payloads must be >= 2 (random and mutated ones), got {args.payloads}")
        return run_fault_bench(
            quick=args.quick,
            repeat=args.repeat,
            json_path=args.json,
            keep=args.keep,
            only=args.only,
            payloads=args.payloads,
        )
    if args.can or args.what == "can":
        from wmr_hil.nodes.can_bench import run_can_bench

        with exits_with(1, log, config_status=2):  # a bus spec it cannot parse 2, a bus lost while running 1
            spec = args.can or "socketcan:vcan0"
            return run_can_bench(spec, sim_base=not args.no_sim_base, keep=args.keep, protocol=args.protocol)
    run_all = _perf_runner()
    with exits_with(2, log):
        if run_all is None:
            raise ConfigError(
                "the speed benchmarks are the checkout's bench/ folder, which is not installed; "
                "run it from a checkout of wmr-hil"
            )
    results = run_all(quick=args.quick)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
        print(f"figures written to {args.json}", file=sys.stderr)
    return 0


def _perf_runner() -> Callable[..., dict] | None:
    """``bench.perf.run_all`` from the checkout holding this package, or from the working directory."""
    for root in (Path(wmr_hil.__file__).resolve().parent.parent, Path.cwd()):
        if (root / "bench" / "perf.py").is_file():
            if str(root) not in sys.path:
                sys.path.insert(0, str(root))
            return importlib.import_module("bench.perf").run_all
    return None
