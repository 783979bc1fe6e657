"""``wmr-hil drive``: operator commands to the running motor driver (``wmr-hil base`` or ``wmr-hil robot``).

    wmr-hil drive reset-fault --config /etc/wmr-hil/wmr-hil.toml [--robot wmr1] [--timeout 10]

``reset-fault`` asks the driver for the fault reset of its drives (CiA 402: the 0x80 edge to each
faulted drive, then the walk to operation enabled with 0x60FF written 0 first; wmr_hil/fault_reset.py
says how the request travels). The driver refuses while a non-zero command stands or the robot still
moves: stop the servo first (``wmr-hil station --stop``, or the servo's own stop). It prints the
driver's answer; exit status 0 done, 1 refused, failed or not answered, 2 bad input. Tables: [robot]
name, [zenoh] (ZenohSettings; a station across the network needs its commander identity, as for
``wmr-hil station --stop``).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from wmr_hil.config import RobotSettings, load_toml, section
from wmr_hil.errors import WmrError
from wmr_hil.fault_reset import request_reset
from wmr_hil.nodes.process import DefaultsFormatter, exits_with
from wmr_hil.transport import ZenohSettings, open_session

log = logging.getLogger("wmr_hil.drive")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="wmr-hil drive", description=__doc__.split("\n")[0], formatter_class=DefaultsFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    reset = sub.add_parser(
        "reset-fault",
        help="the drives' fault reset, refused while a non-zero command stands",
        formatter_class=DefaultsFormatter,
    )
    reset.add_argument("--config", type=Path, help="TOML with [robot], [zenoh]")
    reset.add_argument("--robot", help="override [robot] name")
    reset.add_argument(
        "--timeout", type=float, default=10.0, help="seconds to find the driver, and again for its answer"
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with exits_with(2, log):
        data: dict[str, Any] = load_toml(args.config) if args.config else {}
        robot = section(RobotSettings, data, "robot", {"name": args.robot}).name
        settings = section(ZenohSettings, data, "zenoh")
        if not args.timeout > 0:
            raise WmrError(f"--timeout must be > 0, got {args.timeout!r}")
    with exits_with(1, log), open_session(settings, robot) as session:
        reply = request_reset(session, robot, args.timeout)
    print(f"{robot}: fault reset {'done' if reply.done else 'refused'}: {reply.detail}")
    return 0 if reply.done else 1
