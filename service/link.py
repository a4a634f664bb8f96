"""The narrow I/O seam between a check and one actuator (cf. httpx's ``BaseTransport``).

A check never touches a network or a simulator: one
:class:`~service.engine.driver.CheckDriver` drives it through a
:class:`PollingLink`, whoever owns the clock:

* over Zenoh, in real time: :class:`service.engine.zenoh_link.ZenohChannels`,
  stepped by the real-time loop against the wall clock;
* in-process, as fast as the CPU allows: any :class:`ActuatorLink` (the simulated
  plant's :class:`plant_adapter.sim.inprocess.SimLink`) through :class:`LinkPoller`,
  stepped by :func:`service.runner.run_check` in plant time.

:class:`ActuatorLink` is the simple, blocking form a simulator or a test implements;
:class:`LinkPoller` turns it into the polling form.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

from .core.types import PositionSample, PressureSample, ValveCommand, WindowState
from .protocol.codec import DropCounter

__all__ = ["ActuatorLink", "PollingLink", "LinkPoller", "Event", "SideEvent"]

Event = PressureSample | PositionSample | WindowState
SideEvent = PositionSample | WindowState


@runtime_checkable
class PollingLink(Protocol):
    """One actuator for one check, polled: what a :class:`CheckDriver` needs."""

    drops: DropCounter
    """Payloads dropped, per key and reason."""

    def open(self, check_id: str, duration_s: float) -> None:
        """Subscribe to the actuator and ask for a window (``plant/<aid>/window/request``)."""
        ...

    def drain(self) -> tuple[list[PressureSample], list[SideEvent]]:
        """Everything that arrived since the last call: pressure samples and the position
        and window events, each in plant-time order."""
        ...

    def send_valves(self, cmd: ValveCommand) -> None:
        """Publish a valve command (``plant/<aid>/valves``)."""
        ...

    def release(self, t: float, check_id: str, reason: str) -> None:
        """Hand the valves back (``plant/<aid>/valves/release``)."""
        ...

    def close(self) -> None:
        """Undeclare what :meth:`open` declared."""
        ...


@runtime_checkable
class ActuatorLink(Protocol):
    """One actuator as a simulator or a test offers it: blocking, one event at a time."""

    def describe(self) -> Mapping[str, Any]:
        """The actuator description (``plant/<aid>/info``)."""
        ...

    def request_window(self, check_id: str, duration_s: float) -> None:
        """Ask the plant for a standstill window (``plant/<aid>/window/request``)."""
        ...

    def next_event(self, timeout_s: float) -> Event | None:
        """The next sample or window state, or None if nothing came within ``timeout_s``."""
        ...

    def send_valves(self, cmd: ValveCommand) -> None:
        """Publish a valve command (``plant/<aid>/valves``)."""
        ...

    def release(self, check_id: str, reason: str) -> None:
        """Hand the valves back (``plant/<aid>/valves/release``)."""
        ...


class LinkPoller:
    """A :class:`PollingLink` over an :class:`ActuatorLink`, in plant time.

    Each :meth:`drain` returns the next event (or nothing when the link is silent
    for ``timeout_s``). :meth:`clock`
    is the plant time of the newest event — the clock of an in-process run — plus
    the wall time since, while the link is silent (so silence still times out).
    """

    def __init__(
        self,
        link: ActuatorLink,
        timeout_s: float = 0.25,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        self.link = link
        self.timeout_s = timeout_s
        self.drops = DropCounter()
        self._wall = wall
        self._t = 0.0
        self._silent_since: float | None = None
        self._peeked: list[Event] = []
        self._started = False
        self.max_step_s = 0.02
        """The clock advances at most this much per event."""

    def clock(self) -> float:
        if self._silent_since is None:
            return self._t
        return self._t + (self._wall() - self._silent_since)

    def open(self, check_id: str, duration_s: float) -> None:
        self.link.request_window(check_id, duration_s)
        ev = self.link.next_event(self.timeout_s)  # the plant's clock, before the driver's
        if ev is not None:
            self._t = ev.t
            self._started = True
            self._peeked.append(ev)

    def drain(self) -> tuple[list[PressureSample], list[SideEvent]]:
        ev = self._peeked.pop() if self._peeked else self.link.next_event(self.timeout_s)
        if ev is None:
            if self._silent_since is None:
                self._silent_since = self._wall()
            return [], []
        self._silent_since = None
        if ev.t > self._t:
            # a lone event far ahead (forged, or a wrong clock) must not move the clock
            self._t = min(ev.t, self._t + self.max_step_s) if self._started else ev.t
            self._started = True
        if isinstance(ev, PressureSample):
            return [ev], []
        return [], [ev]

    def send_valves(self, cmd: ValveCommand) -> None:
        self.link.send_valves(cmd)

    def release(self, t: float, check_id: str, reason: str) -> None:
        self.link.release(check_id, reason)

    def close(self) -> None:
        return None
