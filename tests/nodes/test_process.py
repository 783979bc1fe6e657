"""exits_with: a WmrError becomes one log line and the verb's exit status; other errors pass through."""

from __future__ import annotations

import logging

import pytest

from wmr_hil.errors import ConfigError, DeviceError
from wmr_hil.nodes.process import exits_with

log = logging.getLogger("wmr_hil.test_process")


def _exit_status(error: BaseException, status: int, **kwargs: int) -> int | str | None:
    with pytest.raises(SystemExit) as exit_, exits_with(status, log, **kwargs):
        raise error
    return exit_.value.code


def test_a_wmr_error_exits_with_the_status_and_one_log_line(caplog: pytest.LogCaptureFixture) -> None:
    assert _exit_status(ConfigError("[base] unknown key 'x'"), 2) == 2
    assert _exit_status(DeviceError("can0 is down"), 1) == 1
    assert [(r.levelno, r.getMessage()) for r in caplog.records] == [
        (logging.ERROR, "[base] unknown key 'x'"),
        (logging.ERROR, "can0 is down"),
    ]
    assert all(r.exc_info is None for r in caplog.records)  # a line, not a traceback


def test_config_status_sets_a_config_error_apart() -> None:
    assert _exit_status(ConfigError("bad"), 1, config_status=2) == 2
    assert _exit_status(DeviceError("lost"), 1, config_status=2) == 1


def test_other_errors_and_a_clean_block_pass_through() -> None:
    with pytest.raises(KeyError), exits_with(2, log):
        raise KeyError("not ours: a bug keeps its traceback")
    with exits_with(2, log):
        done = True
    assert done
