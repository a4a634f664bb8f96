"""The actuators the service knows: presence (liveliness), descriptions, health, latest result.

Pure state with a lock and a condition: the Zenoh node feeds it
(:meth:`Registry.appeared`, :meth:`vanished`, :meth:`described`), the check
lifecycle reads it, and callers may wait on it (:meth:`wait_actuator`). It
imports no I/O library, so it is tested without a network.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..core.params import ActuatorParams
from ..core.results import CheckResult, Health
from .health import INITIAL

__all__ = ["ActuatorRecord", "ActuatorStatus", "Registry"]


@dataclass
class ActuatorRecord:
    """One actuator's mutable record (guarded by the registry's lock)."""

    aid: str
    present: bool = False
    generation: int = 0
    """Counts appearances; a description fetched for an older one is discarded."""
    description: dict[str, Any] | None = None
    params: ActuatorParams | None = None
    description_error: str | None = None
    transient_error: bool = False
    fetched: bool = False
    health: Health = INITIAL
    health_sent: float = -math.inf
    """Monotonic time health was last published (-inf: never)."""
    active_check: str | None = None
    """The check queued or running on this actuator."""
    latest: CheckResult | None = None
    aborts_in_a_row: int = 0
    fetch_started: float = -math.inf


@dataclass(frozen=True)
class ActuatorStatus:
    """A snapshot of one actuator."""

    aid: str
    present: bool
    described: bool
    description_error: str | None
    sensor_kind: str | None
    health: Health
    active_check: str | None
    latest: CheckResult | None
    description: dict[str, Any] | None = field(default=None, repr=False)


class Registry:
    """Every actuator seen since start (module docstring)."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self.changed = threading.Condition(self._lock)
        self._by_aid: dict[str, ActuatorRecord] = {}

    @property
    def lock(self) -> threading.RLock:
        return self._lock

    # ------------------------------------------------------------- reads
    def get(self, aid: str) -> ActuatorRecord | None:
        """The live record (hold :attr:`lock` while reading several fields)."""
        with self._lock:
            return self._by_aid.get(aid)

    def status(self, aid: str) -> ActuatorStatus | None:
        with self._lock:
            r = self._by_aid.get(aid)
            return _status(r) if r is not None else None

    def statuses(self) -> dict[str, ActuatorStatus]:
        with self._lock:
            return {aid: _status(r) for aid, r in sorted(self._by_aid.items())}

    def records(self) -> list[ActuatorRecord]:
        with self._lock:
            return list(self._by_aid.values())

    def wait_actuator(
        self, aid: str, timeout_s: float, present: bool = True, described: bool = True
    ) -> bool:
        """Wait until ``aid`` is present (and described), or absent if ``present`` is False."""
        deadline = time.monotonic() + timeout_s

        def ok() -> bool:
            a = self._by_aid.get(aid)
            if not present:
                return a is None or not a.present
            if a is None or not a.present:
                return False
            return (not described) or a.fetched

        with self.changed:
            while not ok():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.changed.wait(left)
            return True

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``predicate()`` (called under the lock) is true."""
        with self.changed:
            return self.changed.wait_for(predicate, timeout_s)

    # ------------------------------------------------------------ writes
    def appeared(self, aid: str) -> int | None:
        """The liveliness token of ``aid`` was declared; the generation to describe, or
        None when it was already present."""
        with self.changed:
            a = self._by_aid.get(aid)
            if a is None:
                a = self._by_aid[aid] = ActuatorRecord(aid)
            if a.present:
                return None
            a.present = True
            a.generation += 1
            a.description = a.params = a.description_error = None
            a.fetched = False
            a.fetch_started = time.monotonic()
            self.changed.notify_all()
            return a.generation

    def vanished(self, aid: str) -> str | None:
        """The token was undeclared; the check queued or running on it (to abort), if any."""
        with self.changed:
            a = self._by_aid.get(aid)
            if a is None or not a.present:
                return None
            a.present = False
            self.changed.notify_all()
            return a.active_check

    def refetch(self, aid: str) -> int | None:
        """Start a new description fetch after a transient failure; its generation."""
        with self.changed:
            a = self._by_aid.get(aid)
            if a is None or not a.present or not a.fetched or a.params is not None:
                return None
            a.fetched = False
            a.description_error = None
            a.fetch_started = time.monotonic()
            return a.generation

    def described(
        self,
        aid: str,
        generation: int,
        description: dict[str, Any] | None,
        params: ActuatorParams | None,
        error: str | None,
        transient: bool,
    ) -> ActuatorRecord | None:
        """A description fetch ended; the record, or None when it is outdated."""
        with self.changed:
            a = self._by_aid.get(aid)
            if a is None or a.generation != generation or not a.present:
                return None
            a.description, a.params, a.description_error = description, params, error
            a.transient_error = transient
            a.fetched = True
            self.changed.notify_all()
            return a

    def set_health(self, aid: str, health: Health, now: float) -> bool:
        """Set the health; True when it changed or was never published."""
        with self._lock:
            a = self._by_aid.get(aid)
            if a is None:
                return False
            if health == a.health and a.health_sent > -math.inf:
                return False
            a.health = health
            a.health_sent = now
            return True

    def adopt(
        self, aid: str, health: Health | None = None, latest: CheckResult | None = None
    ) -> None:
        """What another instance of the fleet published about ``aid``: its health, or a
        result newer than the one held (so this instance is up to date if it takes over)."""
        with self.changed:
            a = self._by_aid.get(aid)
            if a is None:
                return
            if health is not None:
                a.health = health
            if latest is not None and (a.latest is None or latest.ended_at >= a.latest.ended_at):
                a.latest = latest
            self.changed.notify_all()

    def notify(self) -> None:
        with self.changed:
            self.changed.notify_all()


def _status(r: ActuatorRecord) -> ActuatorStatus:
    return ActuatorStatus(
        aid=r.aid,
        present=r.present,
        described=r.params is not None,
        description_error=r.description_error,
        sensor_kind=r.params.position_sensor.kind if r.params is not None else None,
        health=r.health,
        active_check=r.active_check,
        latest=r.latest,
        description=r.description,
    )
