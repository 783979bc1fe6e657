"""What every process's ``main`` shares: its exit status on an error, and opening its CAN bus.

Exit status (every verb): 0 done, 1 a failure while running (a device lost for good, the router gone),
2 bad input found before anything moved (a config key, a file, a bus spec, an argument). ``exits_with``
turns a ``WmrError`` into that status with one log line naming the table and key (the error's text),
never a traceback::

    with exits_with(2, log):
        settings = section(BaseSettings, data, "base")
    with exits_with(1, log):
        run(...)

The status reaches the shell through ``wmr-hil``'s ``sys.exit``; a test of a ``main`` catches it with
``pytest.raises(SystemExit)``, as it would argparse's own exit 2 on a bad argument.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import can

from wmr_hil.drivers.can_bus import open_bus
from wmr_hil.errors import ConfigError, WmrError


@contextmanager
def exits_with(status: int, log: logging.Logger, *, config_status: int | None = None) -> Iterator[None]:
    """A ``WmrError`` inside the block is logged and becomes ``SystemExit(status)``; a ``ConfigError``
    becomes ``SystemExit(config_status)`` where one is given (a block that reads its input and then
    runs: bad input is 2, a failure while running 1)."""
    try:
        yield
    except WmrError as err:
        log.error("%s", err)
        if config_status is not None and isinstance(err, ConfigError):
            raise SystemExit(config_status) from err
        raise SystemExit(status) from err


def bus_opener(spec: str, robot: str, session: Any | None) -> Callable[[], can.BusABC]:
    """A function opening the CAN bus ``spec`` (``wmr_hil.drivers.can_bus``), again on every call (a
    driver reopens a lost bus with it). On ``zenoh:NAME`` the frames travel on the process's own Zenoh
    ``session``; it is the process's only CAN bus on that session, so its own frames need not come back."""
    kwargs: dict[str, Any] = {}
    if spec.startswith("zenoh:"):
        kwargs = {"robot": robot, "session": session, "remote_only": True}
    return lambda: open_bus(spec, **kwargs)


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every verb's ``--help``: each option's default after its help, ``(default: ...)``. An option
    without one (None) whose help names its config key ("[grabber.sim] noise ...", "... ([grabber]
    backend)") takes it from ``--config``, else that table's built-in default (deploy/wmr-hil.toml
    shows them), and says so."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        positional = not action.option_strings and action.nargs not in ("?", "*")
        if "%(default)" in text or action.default is argparse.SUPPRESS or positional:
            return text
        if action.dest == "config" or (action.nargs == 0 and action.default in (False, None)):
            return text  # a flag: off unless given
        if action.default is None:
            names_key = text.startswith("[") or "([" in text  # "[grabber.sim] noise ...", "... ([grabber] backend)"
            return f"{text} (default: from --config, else built in)" if names_key else text
        shown = "%(default)r" if isinstance(action.default, str) else "%(default)s"
        return f"{text} (default: {shown})"
