"""What the app runs beside the requests: recording checks and the schedule.

* :class:`Recorder` listens to the service (every check, whoever started it)
  and writes starts and results to the :class:`~service.store.CheckStore`.
* :class:`ScheduleDriver` turns the :class:`~service.scheduler.Scheduler`'s due
  checks into :meth:`ServiceFacade.start_check` calls and reports back what
  became of them (refused, busy, aborted: retried with backoff).

Both are synchronous and thread-safe; the app calls :meth:`ScheduleDriver.tick`
from a worker thread, and the service calls the listener from its own threads.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ..scheduler import CompletedAs, DueCheck, PlannedCheck, Scheduler
from ..store import CheckStore, StoreError
from .facade import (
    ActuatorNotPresent,
    CheckAlreadyRunning,
    CheckNotApplicable,
    CheckStatus,
    FacadeError,
    ServiceFacade,
    UnknownActuator,
)

__all__ = ["Recorder", "ScheduleDriver", "DriverEvent"]

log = logging.getLogger(__name__)


class Recorder:
    """A :class:`~service.api.facade.CheckListener` that persists every check.

    ``store`` may be swapped or set to None (app start-up and shut-down); events
    arriving without a store are logged and counted in ``unrecorded``.
    """

    def __init__(self, store: CheckStore | None = None) -> None:
        self.store = store
        self.finished: Counter[tuple[str, str]] = Counter()
        """Checks finished since start, per (kind, outcome)."""
        self.unrecorded = 0
        self._hooks: list[Callable[[Mapping[str, Any]], None]] = []
        self._lock = threading.Lock()

    def counts(self) -> tuple[dict[tuple[str, str], int], int]:
        """(finished checks per (kind, outcome), events not recorded), consistently."""
        with self._lock:
            return dict(self.finished), self.unrecorded

    def on_finished(self, hook: Callable[[Mapping[str, Any]], None]) -> None:
        """Also call ``hook(result)`` after each finished check has been stored."""
        self._hooks.append(hook)

    def check_started(self, status: CheckStatus) -> None:
        """Record the start (state running)."""
        store = self.store
        if store is None:
            self._lost("start", status.check_id)
            return
        try:
            store.record_start(status.check_id, status.aid, status.kind, status.started_at)
        except StoreError as exc:
            log.warning("check %s start not recorded: %s", status.check_id, exc)
        except Exception:
            log.exception("check %s start not recorded", status.check_id)

    def check_finished(
        self, result: Mapping[str, Any], trace: Mapping[str, Sequence[float]] | None
    ) -> None:
        """Record the result and the downsampled trace; count; call the hooks."""
        with self._lock:
            self.finished[(str(result.get("kind")), str(result.get("outcome")))] += 1
        store = self.store
        if store is None:
            self._lost("result", str(result.get("check_id")))
        else:
            try:
                store.record_result(result, trace)
            except Exception:
                log.exception("check %s result not recorded", result.get("check_id"))
        for hook in self._hooks:
            try:
                hook(result)
            except Exception:
                log.exception("result hook failed")

    def _lost(self, what: str, check_id: str) -> None:
        with self._lock:
            self.unrecorded += 1
        log.warning("check %s %s not recorded: the store is closed", check_id, what)


@dataclass(frozen=True)
class DriverEvent:
    """What the driver did with one due check (for logs and tests)."""

    due: DueCheck
    check_id: str | None
    refused: str | None
    """The refusal's code when the service did not start the check."""


class ScheduleDriver:
    """Feeds the scheduler with presence and outcomes; starts its due checks.

    Parameters
    ----------
    scheduler
        The plan (its clock is the driver's clock).
    facade
        The service.
    last_runs
        Per actuator, the end time of its latest check per kind (the store's
        :meth:`~service.store.CheckStore.last_run_times`), so a restart keeps
        the schedule's rhythm.
    stale_after_s
        A started check whose result never arrives is given up after this long
        (and retried).
    """

    def __init__(
        self,
        scheduler: Scheduler,
        facade: ServiceFacade,
        last_runs: Callable[[str], Mapping[str, float]] | None = None,
        stale_after_s: float = 900.0,
    ) -> None:
        self.scheduler = scheduler
        self.facade = facade
        self.last_runs = last_runs
        self.stale_after_s = stale_after_s
        self._lock = threading.Lock()
        self._in_flight: dict[str, tuple[DueCheck, float]] = {}
        self._early: OrderedDict[str, str] = OrderedDict()

    def tick(self) -> list[DriverEvent]:
        """Sync presence, start what is due, give up on stale checks."""
        actuators = self.facade.list_actuators()
        events: list[DriverEvent] = []
        with self._lock:
            self.scheduler.sync(
                [(a.aid, a.sensor_kind) for a in actuators if a.present], self.last_runs
            )
            now = self.scheduler.clock()
            for cid, (due, started) in list(self._in_flight.items()):
                if now - started > self.stale_after_s:
                    log.warning("scheduled check %s on %s never ended; retrying", cid, due.aid)
                    del self._in_flight[cid]
                    self.scheduler.completed(due, "aborted")
            due_now = self.scheduler.due()
        for due in due_now:
            events.append(self._start(due))
        return events

    def _start(self, due: DueCheck) -> DriverEvent:
        outcome: CompletedAs
        try:
            cid = self.facade.start_check(due.aid, due.kind)
        except CheckAlreadyRunning as exc:
            outcome, code = "busy", exc.code
        except (ActuatorNotPresent, UnknownActuator) as exc:
            outcome, code = "absent", exc.code
        except CheckNotApplicable as exc:
            log.warning("schedule %r: %s", due.rule, exc)
            outcome, code = "fault", exc.code  # not retried: wait for the next regular time
        except FacadeError as exc:
            outcome, code = "aborted", exc.code
        except Exception:
            log.exception("scheduled check on %s could not start", due.aid)
            outcome, code = "aborted", "internal_error"
        else:
            log.info("scheduled %s on %s started as %s (%s)", due.kind, due.aid, cid, due.cause)
            with self._lock:
                early = self._early.pop(cid, None)
                if early is not None:
                    self.scheduler.completed(due, _completed_as(early))
                else:
                    self._in_flight[cid] = (due, self.scheduler.clock())
            return DriverEvent(due, cid, None)
        log.info("scheduled %s on %s not started: %s", due.kind, due.aid, code)
        with self._lock:
            self.scheduler.completed(due, outcome)
        return DriverEvent(due, None, code)

    def check_finished(self, result: Mapping[str, Any]) -> None:
        """Tell the scheduler how one of its checks ended (others are ignored)."""
        cid = str(result.get("check_id"))
        outcome = str(result.get("outcome"))
        with self._lock:
            entry = self._in_flight.pop(cid, None)
            if entry is None:
                # The result may beat start_check's return; keep it briefly.
                self._early[cid] = outcome
                while len(self._early) > 256:
                    self._early.popitem(last=False)
                return
            self.scheduler.completed(entry[0], _completed_as(outcome))

    def plan(self) -> list[PlannedCheck]:
        """The scheduler's plan (read under the driver's lock)."""
        with self._lock:
            return self.scheduler.plan()

    def in_flight(self) -> dict[str, DueCheck]:
        """Scheduled checks started and not yet ended, by check id."""
        with self._lock:
            return {cid: due for cid, (due, _) in self._in_flight.items()}


def _completed_as(outcome: str) -> CompletedAs:
    if outcome == "ok":
        return "ok"
    if outcome == "fault":
        return "fault"
    return "aborted"
