"""The engine's event bus: typed events, hooks as named lists (cf. httpx's ``event_hooks``).

Everything that happens to a check inside the process is published here once,
and whoever needs it (the Zenoh node, the store, the scheduler, an in-process
REST port) subscribes::

    bus.hooks["check_finished"].append(store_writer)

A hook runs in the publisher's thread and must be quick; slow work (SQLite,
the network) goes to a thread of its own. A hook that raises is logged and the
others still run.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ..core.results import CheckResult, Health

__all__ = [
    "CheckQueued",
    "CheckStarted",
    "CheckDriving",
    "LiveUpdate",
    "CheckFinished",
    "HealthChanged",
    "ActuatorChanged",
    "CalibrationChanged",
    "Event",
    "EventBus",
    "HOOK_NAMES",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CheckQueued:
    """A check was accepted and waits for room (``position`` 0 is next)."""

    check_id: str
    aid: str
    kind: str
    queued_at: str
    position: int


@dataclass(frozen=True)
class CheckHandedOver:
    """A queued check left this instance without running here: another instance took it
    under the same id (``to``)."""

    check_id: str
    aid: str
    to: str


@dataclass(frozen=True)
class CheckStarted:
    """The engine took the check (it asks for the window)."""

    check_id: str
    aid: str
    kind: str
    started_at: str


@dataclass(frozen=True)
class CheckDriving:
    """The check sent its first valve command."""

    check_id: str
    aid: str


@dataclass(frozen=True)
class LiveUpdate:
    """One live sample of a running check (``diag/<aid>/live``)."""

    check_id: str
    aid: str
    t: float
    y_hat: float
    criterion: float
    force_n: float
    p_t: float
    phase: str

    def to_json(self) -> dict[str, Any]:
        return {
            "check_id": self.check_id,
            "t": self.t,
            "y_hat": self.y_hat,
            "criterion": self.criterion,
            "force_n": self.force_n,
            "p_t": self.p_t,
            "phase": self.phase,
        }


@dataclass(frozen=True)
class CheckFinished:
    """A check ended, whatever the outcome, with its full trace."""

    result: CheckResult
    trace: Mapping[str, Sequence[float]]


@dataclass(frozen=True)
class HealthChanged:
    aid: str
    health: Health


@dataclass(frozen=True)
class ActuatorChanged:
    """An actuator appeared, went away, or got its description."""

    aid: str
    present: bool
    described: bool


@dataclass(frozen=True)
class CalibrationChanged:
    """A calibration was put in force for an actuator (None: removed), by a fit, a revert or
    the self-calibration (``origin``); ``drift`` says why the plant is judged to have
    changed ('' if not)."""

    aid: str
    version: int | None
    calibration: Mapping[str, Any] | None
    origin: str
    drift: str = ""

    def to_json(self) -> dict[str, Any]:
        return {
            "aid": self.aid,
            "version": self.version,
            "calibration": dict(self.calibration) if self.calibration is not None else None,
            "origin": self.origin,
            "drift": self.drift,
        }


Event = (
    CheckQueued
    | CheckHandedOver
    | CheckStarted
    | CheckDriving
    | LiveUpdate
    | CheckFinished
    | HealthChanged
    | ActuatorChanged
    | CalibrationChanged
)

HOOK_NAMES: dict[type, str] = {
    CheckQueued: "check_queued",
    CheckHandedOver: "check_handed_over",
    CheckStarted: "check_started",
    CheckDriving: "check_driving",
    LiveUpdate: "live",
    CheckFinished: "check_finished",
    HealthChanged: "health",
    ActuatorChanged: "actuator",
    CalibrationChanged: "calibration",
}


class EventBus:
    """Named lists of hooks; :meth:`publish` calls the list of the event's type."""

    def __init__(self) -> None:
        self.hooks: dict[str, list[Callable[[Any], None]]] = {n: [] for n in HOOK_NAMES.values()}
        self._lock = threading.Lock()

    def subscribe(self, name: str, hook: Callable[[Any], None]) -> Callable[[], None]:
        """Add ``hook`` to the list ``name``; return a function that removes it."""
        if name not in self.hooks:
            raise KeyError(f"no event {name!r}; known: {', '.join(self.hooks)}")
        with self._lock:
            self.hooks[name] = [*self.hooks[name], hook]

        def unsubscribe() -> None:
            with self._lock:
                self.hooks[name] = [h for h in self.hooks[name] if h is not hook]

        return unsubscribe

    def publish(self, event: Event) -> None:
        for hook in self.hooks[HOOK_NAMES[type(event)]]:
            try:
                hook(event)
            except Exception:
                log.exception("%s hook %r failed", HOOK_NAMES[type(event)], hook)
