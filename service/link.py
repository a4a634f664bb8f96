"""The narrow I/O seam between a check and one actuator.

A check never touches a network or a simulator directly: it talks to an
:class:`ActuatorLink` (cf. httpx's ``BaseTransport``). The simulated plant
offers an in-process link that runs as fast as the CPU allows
(:class:`plant_adapter.sim.inprocess.SimLink`); the Zenoh link speaks
PROTOCOL.md in real time. The same :func:`service.runner.run_check` drives both.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from .core.types import PositionSample, PressureSample, ValveCommand, WindowState

__all__ = ["ActuatorLink", "BatchingLink", "Event"]

Event = PressureSample | PositionSample | WindowState


@runtime_checkable
class ActuatorLink(Protocol):
    """One actuator as the service sees it (PROTOCOL.md, from the service's side)."""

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


@runtime_checkable
class BatchingLink(Protocol):
    """Optional extension of a real-time link: how many pressure samples wait in its queue.

    When samples pile up (a host stall), :func:`service.runner.run_check` still
    feeds every one of them to the check (the observer and the differentiators
    run on plant time), but sends only the command answering the newest: the
    older ones would reach the valves after their successor anyway.
    """

    def pressure_backlog(self) -> int:
        """Number of pressure samples queued and not yet returned by ``next_event``."""
        ...
