"""The schedule, driven: due checks started on the service, outcomes fed back.

:class:`ScheduleDriver` is an extension of the service: a thread ticks the
:class:`~service.engine.scheduler.Scheduler` every ``schedule.tick_s``, syncs it
with the actuators present, starts what is due with
:meth:`StandstillService.start_check`, and tells it how each of its checks
ended (refused, busy, aborted: retried with backoff).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ..core.errors import (
    ActuatorAbsent,
    CheckBusy,
    CheckNotApplicable,
    CheckRefused,
    UnknownActuator,
)
from ..settings import Settings
from .events import CheckFinished
from .scheduler import Backoff, CompletedAs, DueCheck, PlannedCheck, Scheduler, ScheduleRule

if TYPE_CHECKING:
    from .service import StandstillService

__all__ = ["ScheduleDriver", "DriverEvent", "rules_of"]

log = logging.getLogger(__name__)


def rules_of(settings: Settings) -> list[ScheduleRule]:
    """The scheduler's rules of ``settings.schedule``."""
    return [r.to_rule() for r in settings.schedule.rules]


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
    scheduler : Scheduler
        The plan (its clock is the driver's clock).
    start_check : callable
        ``(aid, kind) → check_id``, raising :class:`~service.core.errors.CheckRefused`.
    present : callable
        ``() → [(aid, sensor_kind)]`` of the actuators present now.
    last_runs : callable, optional
        Per actuator, the end time of its latest check per kind, so a restart keeps
        the schedule's rhythm.
    stale_after_s : float
        A started check whose result never arrives is given up after this long.
    tick_s : float
        Period of the driver's thread.
    """

    def __init__(
        self,
        scheduler: Scheduler,
        start_check: Callable[[str, str], str] | None = None,
        present: Callable[[], list[tuple[str, str | None]]] | None = None,
        last_runs: Callable[[str], Mapping[str, float]] | None = None,
        stale_after_s: float = 900.0,
        tick_s: float = 1.0,
    ) -> None:
        self.scheduler = scheduler
        self._start_check = start_check
        self._present = present
        self.last_runs = last_runs
        self.stale_after_s = stale_after_s
        self.tick_s = tick_s
        self._lock = threading.Lock()
        self._in_flight: dict[str, tuple[DueCheck, float]] = {}
        self._early: OrderedDict[str, str] = OrderedDict()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unsub: list[Any] = []

    @classmethod
    def from_settings(cls, settings: Settings) -> ScheduleDriver | None:
        """The driver of ``settings.schedule``, or None when there are no rules."""
        rules = rules_of(settings)
        if not rules:
            return None
        sch = settings.schedule
        return cls(
            Scheduler(
                rules,
                seed=sch.seed,
                clock=time.time,
                backoff=Backoff(base_s=sch.retry_base_s, max_s=sch.retry_max_s),
                max_in_flight=sch.max_in_flight,
                prefix=settings.keys.plant,
            ),
            tick_s=sch.tick_s,
        )

    # ------------------------------------------------------- as extension
    def attach(self, svc: StandstillService) -> None:
        self._start_check = lambda aid, kind: svc.start_check(aid, kind, source="schedule")
        # in a fleet, each instance schedules the actuators it speaks for
        self._present = lambda: [
            (a.aid, a.sensor_kind)
            for a in svc.actuators().values()
            if a.present and svc.serves(a.aid)
        ]
        history = next((e for e in svc.extensions if hasattr(e, "store")), None)
        store = getattr(history, "store", None)
        if store is not None and self.last_runs is None:
            self.last_runs = store.last_run_times
        self._unsub.append(
            svc.bus.subscribe("check_finished", lambda ev: self.check_finished(ev))
        )

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="schedule", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        for un in self._unsub:
            un()
        self._unsub = []
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self.tick_s):
            try:
                self.tick()
            except Exception:
                log.exception("schedule tick failed")

    # ------------------------------------------------------------ ticking
    def tick(self) -> list[DriverEvent]:
        """Sync presence, start what is due, give up on stale checks."""
        assert self._present is not None
        present = self._present()
        events: list[DriverEvent] = []
        with self._lock:
            self.scheduler.sync(present, self.last_runs)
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
        assert self._start_check is not None
        outcome: CompletedAs
        try:
            cid = self._start_check(due.aid, due.kind)
        except CheckBusy as exc:
            outcome, code = "busy", exc.code
        except (ActuatorAbsent, UnknownActuator) as exc:
            outcome, code = "absent", exc.code
        except CheckNotApplicable as exc:
            log.warning("schedule %r: %s", due.rule, exc)
            outcome, code = "fault", exc.code  # not retried: wait for the next regular time
        except CheckRefused as exc:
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

    def check_finished(self, ev: CheckFinished | Mapping[str, Any]) -> None:
        """Tell the scheduler how one of its checks ended (others are ignored)."""
        if isinstance(ev, CheckFinished):
            cid, outcome = ev.result.check_id, ev.result.outcome.value
        else:
            cid, outcome = str(ev.get("check_id")), str(ev.get("outcome"))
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
