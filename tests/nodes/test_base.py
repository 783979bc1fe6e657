"""``wmr-hil base``'s command input: what each command does to the driver, the counters and the latency log."""

from __future__ import annotations

import io
import logging
from types import SimpleNamespace

import pytest
from wmr_hil.drivers.base_driver import BaseSettings, LoopbackBase

from tests.drivers.conftest import FakeClock
from wmr_hil.command_gate import CommandGate, Verdict
from wmr_hil.messages import VelocityCommand, reason_key
from wmr_hil.nodes import base as base_node
from wmr_hil.nodes.base import CommandInput, main
from wmr_hil.runtime import Counters

FRAME_NS = 1_000_000_000
#: The servo's session (the sender the gate obeys). The gate's bound on a frame's age is opened wide
#: here: these tests pin the driver's side with 1970 stamps; the gate's rule is tests/test_command_gate.py.
SERVO = "servo-zid"


def _input(latency_log: io.StringIO | None = None) -> tuple[CommandInput, LoopbackBase, SimpleNamespace]:
    wall = iter(range(2 * FRAME_NS, 3 * FRAME_NS, 1_000))  # each send 1 us after the previous one
    driver = LoopbackBase(BaseSettings(can="virtual:test"), clock=FakeClock(), wall_ns=lambda: next(wall))
    driver.configure()
    driver.activate()
    node = SimpleNamespace(robot="wmr1", counters=Counters())
    gate = CommandGate(max_age_ns=2**63, holder=SERVO)
    return CommandInput(node, driver, latency_log, gate), driver, node  # type: ignore[arg-type]


def _command(seq: int, v: float = 0.2, w: float = 0.1) -> VelocityCommand:
    return VelocityCommand(FRAME_NS + seq, seq, v, w, FRAME_NS + seq - 500, seq)


def test_commands_drive_count_gaps_and_write_the_latency_log() -> None:
    log_file = io.StringIO()
    commands, driver, node = _input(log_file)
    sent = len(driver.sent)
    commands.apply(sender=SERVO, cmd=_command(1), arrival_ns=2 * FRAME_NS - 300)
    commands.apply(sender=SERVO, cmd=_command(2), arrival_ns=2 * FRAME_NS - 200)
    commands.apply(sender=SERVO, cmd=_command(5, 0.3), arrival_ns=2 * FRAME_NS - 100)  # 3 and 4 never came
    assert commands.skipped == 2 and driver.stats.commands == 3
    assert len(driver.sent) == sent + 3 and driver.sent[-1][2] is True  # each sent at once, enabled
    assert node.counters.received == 0  # counted by __call__, which decoded them
    # sent_ns = 2 s + 1 us per send before (the wall clock above): the log's third column.
    assert log_file.getvalue().splitlines() == [
        f"{FRAME_NS + 1 - 500},{2 * FRAME_NS - 300},{2 * FRAME_NS}",
        f"{FRAME_NS + 2 - 500},{2 * FRAME_NS - 200},{2 * FRAME_NS + 1_000}",
        f"{FRAME_NS + 5 - 500},{2 * FRAME_NS - 100},{2 * FRAME_NS + 2_000}",
    ]
    commands.apply(sender=SERVO, cmd=_command(6))  # handed over in this process: it counts as received here
    assert node.counters.received == 1 and driver.stats.commands == 4


def test_invalid_commands_are_counted_by_reason_and_logged_five_times(caplog) -> None:
    log_file = io.StringIO()
    commands, driver, node = _input(log_file)
    sent = len(driver.sent)
    with caplog.at_level(logging.WARNING, logger="wmr_hil.base"):
        for seq in range(1, 8):  # beyond the protocol's range
            commands.apply(sender=SERVO, cmd=_command(seq, 50.0), arrival_ns=2 * FRAME_NS)
    reason = "command (50 m/s, 0.1 rad/s) is beyond the protocol's range"
    assert dict(commands.rejects.by_reason) == {reason_key(reason): 7}
    assert node.counters.rejected == 7 and driver.stats.rejected == 7
    assert [r.getMessage() for r in caplog.records] == [f"command seq {s} dropped: {reason}" for s in range(1, 6)]
    assert len(driver.sent) == sent and log_file.getvalue() == ""  # nothing reached a motor or the log
    driver.deactivate()
    # a LifecycleError while stopping: dropped too
    commands.apply(sender=SERVO, cmd=_command(8), arrival_ns=2 * FRAME_NS)
    assert node.counters.rejected == 8
    assert commands.rejects.by_reason["command needs the driver active, it is inactive"] == 1


def test_commands_the_gate_refuses_are_counted_and_logged_once_per_episode(caplog) -> None:
    commands, driver, node = _input()
    with caplog.at_level(logging.WARNING, logger="wmr_hil.base"):
        for seq in range(1, 101):
            commands.apply(sender="intruder", cmd=_command(seq), arrival_ns=2 * FRAME_NS)
        quiet = 2 * FRAME_NS + base_node.INTRUDER_QUIET_NS  # no intruder since for INTRUDER_QUIET_NS
        commands.apply(sender=SERVO, cmd=_command(1), arrival_ns=quiet)  # the episode ends
        commands.apply(sender=SERVO, cmd=_command(1), arrival_ns=quiet)  # a replay: a new reason
        commands.apply(sender="intruder", cmd=_command(2), arrival_ns=quiet)  # a second episode
    assert driver.stats.commands == 1 and node.counters.rejected == 102
    assert commands.rejects.by_reason[Verdict.WRONG_SENDER.value] == 101
    assert commands.rejects.by_reason[reason_key(Verdict.NOT_NEWER.value)] == 1
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 3 and all(w.startswith("commands dropped: ") for w in warnings)


@pytest.mark.parametrize("payload", [b"", b"junk" * 20])
def test_undecodable_samples_are_rejected_before_the_driver(payload: bytes) -> None:
    commands, driver, node = _input()
    commands(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload)))  # type: ignore[arg-type]
    assert (node.counters.received, node.counters.rejected, driver.stats.commands) == (1, 1, 0)
    good = _command(1).encode()
    source = SimpleNamespace(source_id=SimpleNamespace(zid=SERVO))
    commands(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: good), source_info=source))  # type: ignore[arg-type]
    assert (node.counters.received, node.counters.rejected, driver.stats.commands) == (2, 1, 1)
    assert driver.latency.summary()["samples"] == 1


def test_a_command_whose_frame_was_not_sent_writes_no_latency_line(monkeypatch) -> None:
    """The log's line is this command's own send time or nothing: a failed send (counted in the
    driver's stats) must not repeat the previous command's latency."""
    from wmr_hil.errors import DeviceError

    log_file = io.StringIO()
    commands, driver, _ = _input(log_file)
    commands.apply(sender=SERVO, cmd=_command(1), arrival_ns=2 * FRAME_NS - 300)

    def broken(*_args) -> None:
        raise DeviceError("bus gone")

    monkeypatch.setattr(driver, "_write_axes", broken)
    commands.apply(sender=SERVO, cmd=_command(2), arrival_ns=2 * FRAME_NS - 200)
    assert driver.stats.send_errors == 1 and driver.stats.commands == 2
    assert log_file.getvalue().splitlines() == [f"{FRAME_NS + 1 - 500},{2 * FRAME_NS - 300},{2 * FRAME_NS}"]


@pytest.mark.parametrize(
    ("toml", "argv", "message"),
    [
        ("[base]\nv_maxx = 1.0\n", [], "v_maxx"),  # an unknown key
        ("[base]\nv_max = -1.0\n", [], "v_max"),  # outside its bounds
        ("", ["--can", "can0"], "CAN bus 'can0' must be one of"),  # a malformed bus spec
        # the protocol seam: an unknown protocol names the key and the known ones ...
        (
            '[base]\nprotocol = "canopen"\n',
            [],
            "[base] protocol 'canopen' is unknown; known: ['agilex', 'cia402', 'wmr']",
        ),
        # ... a protocol's table takes only its own keys, and a table of no protocol is refused
        ("[base.wmr]\nrate = 3\n", [], "[base.wmr] has unknown keys ['rate']"),
        ("[base.ros]\nx = 1\n", [], "[base] has tables ['ros'] of no protocol"),
    ],
)
def test_bad_input_exits_2_before_anything_opens(tmp_path, caplog, toml: str, argv: list[str], message: str) -> None:
    config = tmp_path / "base.toml"
    config.write_text(toml)
    with caplog.at_level(logging.ERROR, logger="wmr_hil.base"), pytest.raises(SystemExit) as exit_:
        main(["--config", str(config), *argv])
    assert exit_.value.code == 2
    assert message in caplog.text and "Traceback" not in caplog.text


def test_a_device_missing_at_run_time_exits_1(monkeypatch, caplog) -> None:
    class NoZenoh:  # the node opens no session: the bus fails first
        session = None

        def __init__(self, *args: object) -> None:
            pass

        def __enter__(self) -> NoZenoh:
            return self

        def __exit__(self, *exc: object) -> None:
            pass

    monkeypatch.setattr(base_node, "Node", NoZenoh)
    with caplog.at_level(logging.ERROR, logger="wmr_hil.base"), pytest.raises(SystemExit) as exit_:
        main(["--can", "slcan:/dev/ttyNOPE@500000"])
    assert exit_.value.code == 1
    assert "no serial device /dev/ttyNOPE" in caplog.text


def test_a_protocol_whose_module_cannot_be_imported_exits_2(tmp_path, monkeypatch, caplog) -> None:
    """A registered protocol whose module (or its library, canopen) is missing is bad input, found
    before anything opens: one line naming the key and the module, no traceback."""
    from wmr_hil.drivers import base_driver

    monkeypatch.setitem(base_driver.PROTOCOLS, "cia402", "wmr_hil.drivers.no_such_module:Cia402Base")
    config = tmp_path / "base.toml"
    config.write_text('[base]\nprotocol = "cia402"\n')
    with caplog.at_level(logging.ERROR, logger="wmr_hil.base"), pytest.raises(SystemExit) as exit_:
        main(["--config", str(config)])
    assert exit_.value.code == 2
    assert "[base] protocol 'cia402' cannot be loaded (wmr_hil.drivers.no_such_module:Cia402Base)" in caplog.text
    assert "Traceback" not in caplog.text
