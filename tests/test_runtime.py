"""Node.subscribe_latest: newest samples win, nothing queues up, and close stops its thread."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

from wmr_hil import topics
from wmr_hil.messages import Health
from wmr_hil.runtime import Node
from wmr_hil.transport import ZenohSettings, open_session


def _wait(condition, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_a_slow_callback_skips_to_the_newest_samples_and_close_stops_its_thread(zenoh_router: ZenohSettings) -> None:
    got: list[int] = []
    release = threading.Event()

    def slow(sample) -> None:
        release.wait(5.0)  # the first sample holds the worker while 50 more arrive
        got.append(int(sample.payload.to_bytes()))

    probe = open_session(zenoh_router)
    try:
        with Node("latest", "rt1", zenoh_router, handle_signals=False) as node:
            node.subscribe_latest("wmr/rt1/test/latest", slow, depth=2)
            worker = next(iter(node._workers.values()))
            pub = probe.declare_publisher("wmr/rt1/test/latest")
            assert _wait(lambda: pub.matching_status.matching)
            pub.put(b"0")
            time.sleep(0.2)  # the worker has taken sample 0 and waits in the callback
            for k in range(1, 51):
                pub.put(str(k).encode())
            time.sleep(0.3)
            release.set()
            assert _wait(lambda: len(got) == 3)
            time.sleep(0.2)
            assert got == [0, 49, 50]  # a ring of two: the 48 in between were dropped, not queued
            assert worker.is_alive()
        assert not worker.is_alive()  # close woke it and it returned: no thread left in native code
    finally:
        probe.close()


def test_a_stop_that_hangs_prints_every_threads_stack() -> None:
    """SIGTERM arms a dump of every thread's stack STOP_STACKS_AFTER_S later: a process still stuck then
    shows where (in the journal under systemd) before TimeoutStopSec= kills it."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(
        """
        import signal, time
        from wmr_hil import runtime
        from wmr_hil.transport import ZenohSettings
        runtime.STOP_STACKS_AFTER_S = 0.2
        node = runtime.Node("hung", "t", ZenohSettings())
        node._on_signal(signal.SIGTERM, None)
        assert node.stopping.is_set()
        def stuck_in_shutdown():
            time.sleep(2.0)
        stuck_in_shutdown()
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "most recent call first" in done.stderr and "in stuck_in_shutdown" in done.stderr, done.stderr


def test_close_ends_a_latest_thread_that_never_got_a_sample(zenoh_router: ZenohSettings) -> None:
    """The thread waits in Zenoh's recv(); undeclaring closes the channel, so it returns at once."""
    with Node("latest", "rt1", zenoh_router, handle_signals=False) as node:
        node.subscribe_latest("wmr/rt1/test/idle", lambda sample: None)
        worker = next(iter(node._workers.values()))
        time.sleep(0.1)
        assert worker.is_alive()
        started = time.monotonic()
    assert not worker.is_alive() and time.monotonic() - started < 1.0


# Waits in a loop until its stdin is closed (the flood is over), then ignores the signal before it
# exits: a SIGUSR1 still on its way must not meet the default action (death) during shutdown.
_SIGNAL_FLOOD = """
import signal, sys, threading, time
from wmr_hil.runtime import set_from_signal_handler
ev = threading.Event()
flood_over = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), flood_over.set()), daemon=True).start()
signal.signal(signal.SIGUSR1, lambda *_: set_from_signal_handler(ev))
print("up", flush=True)
end = time.monotonic() + 30.0
while not flood_over.is_set() and time.monotonic() < end:
    ev.wait(0)  # holds the event's lock a good part of the time, as a stop loop's wait does
signal.signal(signal.SIGUSR1, signal.SIG_IGN)
print("done", flush=True)
"""


def test_a_signal_handler_setting_the_stop_event_never_deadlocks_the_main_thread() -> None:
    # Event.set() called by a handler while the main thread is inside Event.wait() waits for the
    # lock that thread holds: under this flood the plain handler hung 4 runs in 5 (measured).
    proc = subprocess.Popen(
        [sys.executable, "-c", _SIGNAL_FLOOD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
        for _ in range(300):
            proc.send_signal(signal.SIGUSR1)
            time.sleep(0.002)
        out, _ = proc.communicate(timeout=20)  # closes stdin: the flood is over
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and "done" in out


def test_episode_log_says_a_condition_once_when_it_starts_and_once_when_it_ends(caplog) -> None:
    import logging

    from wmr_hil.runtime import EpisodeLog

    episode = EpisodeLog(logging.getLogger("test.episode"), "no tracks from cam0")
    with caplog.at_level(logging.INFO, logger="test.episode"):
        assert episode.start("for 0.5 s") and not episode.start() and episode.active
        for _ in range(1000):
            episode.start()
        assert episode.end() and not episode.end() and not episode.active
        assert episode.start()
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "no tracks from cam0 (for 0.5 s)" and lines[1].startswith("over after ")
    assert len(lines) == 3 and episode.episodes == 2


def test_a_lost_router_is_logged_once_and_its_return_once(caplog) -> None:
    import logging

    from tests.conftest import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    client = ZenohSettings(mode="client", connect=(endpoint,), lease_ms=500)
    router = open_session(client.as_router())

    def until(condition, what: str, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, what
            time.sleep(0.05)

    with caplog.at_level(logging.INFO, logger="wmr_hil.rt"), Node("rt", "t9", client, handle_signals=False) as node:
        assert node.check_router() and not node.router_lost
        router.close()
        until(lambda: not node.check_router(), "the router's loss was never seen")
        for _ in range(20):
            node.check_router()
        assert node.router_lost and node.router_losses == 1
        router = open_session(client.as_router())
        until(node.check_router, "the router's return was never seen")
        assert not node.router_lost
        # the episode is counted in Health's silent once the process can publish again (issue 17 item 7)
        got: list[Health] = []
        with open_session(client) as probe:
            key = topics.health("t9", "rt")
            probe.declare_subscriber(key, lambda s: got.append(Health.decode(s.payload.to_bytes())))
            until(lambda: (node.publish_health(), bool(got))[1], "no health after the router came back")
        assert got[-1].silent == 1
    router.close()
    lines = [r.getMessage() for r in caplog.records if r.name == "wmr_hil.rt"]
    assert sum("lost the Zenoh router" in line for line in lines) == 2  # its start and its end, once each
    assert any(line.startswith("over after") for line in lines)
