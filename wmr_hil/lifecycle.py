"""One lifecycle for every hardware part (camera, base driver): ros2_control's managed-node states.

::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
         ^                          |  ^                     |
         |                          |  +----deactivate()-----+
         +-------- (never) ---------+
    any state --close()--> CLOSED   (idempotent; from ACTIVE it deactivates first)

``HardwarePart`` does the bookkeeping: the transitions, their order, the lock, idempotent ``close`` and
the context manager (``with part:`` configures and activates, and closes on the way out). A backend
implements the hooks ``_on_configure`` (claim and check its resources), ``_on_activate`` (start the
stream or the drive), ``_on_deactivate`` (stop it: the wheels to zero, the stream paused) and
``_on_close`` (release the resources), each called with the lock held and only in its own transition.
A hook that raises leaves the state unchanged (``_on_close`` aside: a closed part stays closed).
Work that needs the part active calls ``require_active``, which raises ``LifecycleError`` otherwise.
"""

from __future__ import annotations

import threading
from enum import Enum
from types import TracebackType
from typing import Self

from wmr_hil.errors import LifecycleError


class Lifecycle(Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    CLOSED = "closed"


class HardwarePart:
    """The lifecycle of one hardware part; subclasses implement the ``_on_*`` hooks (module docstring)."""

    #: what the part is called in errors ("camera", "driver")
    part_name = "part"

    def __init__(self) -> None:
        self.state = Lifecycle.UNCONFIGURED
        # Re-entrant: a backend's periodic work (under the lock) may deactivate on a fault.
        self._lock = threading.RLock()

    # --- hooks a backend implements ---------------------------------------------------------------------

    def _on_configure(self) -> None:
        """Claim and check the resources (the device opens, the protocol matches)."""

    def _on_activate(self) -> None:
        """Start moving data: a stream, an enabled drive."""

    def _on_deactivate(self) -> None:
        """Stop: the wheels to zero, the stream paused. Must not raise for a lost device."""

    def _on_close(self) -> None:
        """Release the resources; called once."""

    # --- transitions -------------------------------------------------------------------------------------

    def configure(self) -> None:
        with self._lock:
            self._require(Lifecycle.UNCONFIGURED, "configure")
            self._on_configure()
            self.state = Lifecycle.INACTIVE

    def activate(self) -> None:
        with self._lock:
            self._require(Lifecycle.INACTIVE, "activate")
            self._on_activate()
            self.state = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        """ACTIVE -> INACTIVE; nothing to do in any other state."""
        with self._lock:
            if self.state is not Lifecycle.ACTIVE:
                return
            self.state = Lifecycle.INACTIVE
            self._on_deactivate()

    def close(self) -> None:
        """Deactivate if active, then release; idempotent."""
        with self._lock:
            if self.state is Lifecycle.CLOSED:
                return
            configured = self.state is not Lifecycle.UNCONFIGURED
            try:
                self.deactivate()
            finally:
                self.state = Lifecycle.CLOSED
                if configured:
                    self._on_close()

    @property
    def active(self) -> bool:
        return self.state is Lifecycle.ACTIVE

    def require_active(self, what: str) -> None:
        """LifecycleError unless ACTIVE: ``what`` names the refused call."""
        if self.state is not Lifecycle.ACTIVE:
            self._require(Lifecycle.ACTIVE, what)

    def _require(self, state: Lifecycle, what: str) -> None:
        if self.state is not state:
            raise LifecycleError(f"{what} needs the {self.part_name} {state.value}, it is {self.state.value}")

    # --- context manager: configure + activate, close ---------------------------------------------------

    def __enter__(self) -> Self:
        with self._lock:
            if self.state is Lifecycle.UNCONFIGURED:
                self.configure()
            if self.state is Lifecycle.INACTIVE:
                self.activate()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
