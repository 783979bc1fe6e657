"""The hardware parts' lifecycle (wmr_hil/lifecycle.py): order, idempotent close, context manager."""

import pytest

from wmr_hil.errors import LifecycleError
from wmr_hil.lifecycle import HardwarePart, Lifecycle


class Recorder(HardwarePart):
    part_name = "recorder"

    def __init__(self, fail_on: str = "") -> None:
        super().__init__()
        self.calls: list[str] = []
        self.fail_on = fail_on

    def _hook(self, name: str) -> None:
        self.calls.append(name)
        if name == self.fail_on:
            raise OSError(name)

    def _on_configure(self) -> None:
        self._hook("configure")

    def _on_activate(self) -> None:
        self._hook("activate")

    def _on_deactivate(self) -> None:
        self._hook("deactivate")

    def _on_close(self) -> None:
        self._hook("close")


def test_transitions_in_order_and_close_is_idempotent():
    part = Recorder()
    with pytest.raises(LifecycleError, match="activate needs the recorder inactive, it is unconfigured"):
        part.activate()
    part.configure()
    part.activate()
    assert part.active
    part.deactivate()
    part.deactivate()  # nothing to do
    part.activate()
    part.close()
    part.close()
    assert part.state is Lifecycle.CLOSED
    assert part.calls == ["configure", "activate", "deactivate", "activate", "deactivate", "close"]
    with pytest.raises(LifecycleError):
        part.require_active("grab")


def test_context_manager_configures_activates_and_closes():
    with Recorder() as part:
        assert part.active
    assert part.calls == ["configure", "activate", "deactivate", "close"]


def test_a_failing_hook_leaves_the_state():
    part = Recorder(fail_on="activate")
    part.configure()
    with pytest.raises(OSError):
        part.activate()
    assert part.state is Lifecycle.INACTIVE
    part.close()
    assert part.calls == ["configure", "activate", "close"]


def test_an_unconfigured_part_closes_without_releasing():
    part = Recorder()
    part.close()
    assert part.state is Lifecycle.CLOSED and part.calls == []
