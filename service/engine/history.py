"""The service's history: every check in SQLite, and the calibration workflow on top of it.

:class:`History` is an extension of :class:`~service.engine.service.StandstillService`:
it opens the :class:`~service.engine.store.CheckStore` named by the settings,
re-applies the calibrations in force, and records every check from the event
bus on a writer thread of its own (SQLite never runs on the real-time loop or
the event dispatcher). The calibration workflow (fit from stored checks,
version, apply, revert) lives here too, so it works without HTTP.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from ..core.calibration import (
    CalibrationPoint,
    calibrate,
    calibrate_absolute,
    calibration_from_dict,
)
from ..core.errors import CheckRefused, ParameterError, UnknownActuator, UnknownCheck
from ..settings import Settings
from .events import CheckFinished, CheckStarted
from .store import CalibrationRecord, CheckStore, Retention

if TYPE_CHECKING:
    from .service import StandstillService

__all__ = ["History", "CalibrationRefused", "CALIBRATION_KIND"]

log = logging.getLogger(__name__)

CALIBRATION_KIND = "pycnometer"
RECENT_RECORDED = 4096
"""Ids of the latest results written that :meth:`History.wait_recorded` remembers (more
than the lifecycle keeps finished checks in memory)."""


class CalibrationRefused(CheckRefused):
    """A calibration cannot be fitted from what was given (``code`` says why)."""

    code = "calibration_refused"


def open_store(settings: Settings) -> CheckStore:
    """The check store of ``settings.store``."""
    st = settings.store
    return CheckStore(
        st.path,
        retention=Retention(
            max_age_s=st.retention_days * 86400.0 if st.retention_days is not None else None,
            max_rows_per_actuator=st.retention_max_checks,
        ),
        trace_max_points=st.trace_max_points,
    )


class History:
    """Check history and calibrations of one instance (module docstring)."""

    def __init__(self, settings: Settings, store: CheckStore | None = None) -> None:
        self.settings = settings
        self._given = store
        self.store: CheckStore | None = store
        self._svc: StandstillService | None = None
        self._writes: queue.Queue[tuple[str, Any] | None] = queue.Queue()
        self._writer: threading.Thread | None = None
        self._unsub: list[Any] = []
        self._lock = threading.Lock()
        self.finished: Counter[tuple[str, str]] = Counter()
        self.unrecorded = 0
        self.hooks: dict[str, list[Any]] = {"recorded": []}
        """``recorded``: called with each stored :class:`CheckFinished` (scheduler, tests)."""
        self._written = threading.Condition()
        self._recent: OrderedDict[str, None] = OrderedDict()
        self._waiters: dict[str, list[Callable[[], None]]] = {}
        self._closed = False

    # ------------------------------------------------------------ lifetime
    def attach(self, svc: StandstillService) -> None:
        self._svc = svc
        if self.store is None:
            self.store = open_store(self.settings)
        store = self.store
        if store.recovered:
            log.warning(
                "%d check(s) were running when the service stopped; marked aborted: %s",
                len(store.recovered),
                ", ".join(store.recovered),
            )
        store.prune()
        self._unsub += [
            svc.bus.subscribe("check_started", lambda ev: self._writes.put(("start", ev))),
            svc.bus.subscribe("check_finished", lambda ev: self._writes.put(("result", ev))),
        ]
        self._writer = threading.Thread(target=self._write_loop, name="history", daemon=True)
        self._writer.start()

    def start(self) -> None:
        """Re-apply the calibrations in force (the lifecycle exists now)."""
        assert self._svc is not None and self.store is not None
        for aid, rec in self.store.latest_calibrations(CALIBRATION_KIND).items():
            cal = rec.data.get("calibration")
            try:
                self._svc.set_calibration(
                    aid, rec.version if cal else None, calibration_from_dict(cal) if cal else None
                )
            except ParameterError as exc:  # a record this version cannot read: say so, go on
                log.error("calibration v%d of %s not applied: %s", rec.version, aid, exc)

    def close(self) -> None:
        for un in self._unsub:
            un()
        self._unsub = []
        self._writes.put(None)
        if self._writer is not None:
            self._writer.join(10.0)
            self._writer = None
        with self._written:
            self._closed = True
            waiters, self._waiters = self._waiters, {}
            self._written.notify_all()
        for fns in waiters.values():
            for fn in fns:
                fn()
        if self.store is not None and self._given is None:
            self.store.close()
            self.store = None

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until every queued write is done."""
        done = threading.Event()
        self._writes.put(("flush", done))
        return done.wait(timeout_s)

    # -------------------------------------------------------------- writes
    def _write_loop(self) -> None:
        while True:
            item = self._writes.get()
            if item is None:
                return
            what, ev = item
            if what == "flush":
                ev.set()
                continue
            try:
                self._write(what, ev)
            except Exception:
                log.exception("history %s of %s not recorded", what, _check_id(ev))
                with self._lock:
                    self.unrecorded += 1
            if what == "result":
                self._done(_check_id(ev))

    def _done(self, check_id: str) -> None:
        """The result of ``check_id`` is written (or could not be): wake who waits for it."""
        with self._written:
            self._recent[check_id] = None
            while len(self._recent) > RECENT_RECORDED:
                self._recent.popitem(last=False)
            fns = self._waiters.pop(check_id, [])
            self._written.notify_all()
        for fn in fns:
            try:
                fn()
            except Exception:
                log.exception("a wait for the record of %s failed", check_id)

    def wait_recorded(self, check_id: str, timeout_s: float) -> bool:
        """Wait until the result of the finished check ``check_id`` is in the store.

        Results are written on the history's own thread, after the check's end was
        published; whoever reads the store because a check has finished (the REST API
        after ``diag/<aid>/result``) waits here first. Only for a check that has
        finished (or is about to): False after ``timeout_s`` otherwise.
        """
        with self._written:
            return self._written.wait_for(
                lambda: self._closed or check_id in self._recent, timeout_s
            )

    def when_recorded(self, check_id: str, fn: Callable[[], None]) -> None:
        """Call ``fn`` once the result of the finished check ``check_id`` is in the store
        (at once if it is; from the history's thread otherwise)."""
        with self._written:
            if not (self._closed or check_id in self._recent):
                self._waiters.setdefault(check_id, []).append(fn)
                return
        fn()

    def _write(self, what: str, ev: Any) -> None:
        store = self.store
        if store is None:
            with self._lock:
                self.unrecorded += 1
            return
        if what == "start":
            assert isinstance(ev, CheckStarted)
            store.record_start(ev.check_id, ev.aid, ev.kind, ev.started_at)
            return
        assert isinstance(ev, CheckFinished)
        r = ev.result
        with self._lock:
            self.finished[(r.kind, r.outcome.value)] += 1
        store.record_result(r.to_json(), ev.trace)
        for hook in self.hooks["recorded"]:
            try:
                hook(ev)
            except Exception:
                log.exception("recorded hook failed")

    def counts(self) -> tuple[dict[tuple[str, str], int], int]:
        with self._lock:
            return dict(self.finished), self.unrecorded

    # -------------------------------------------------------- calibration
    def _require(self) -> tuple[StandstillService, CheckStore]:
        if self._svc is None or self.store is None:
            raise CheckRefused("the history is not open", code="store_unavailable")
        return self._svc, self.store

    def calibrations(self, aid: str) -> list[CalibrationRecord]:
        """Every calibration version of ``aid``, newest (in force) first."""
        return self._require()[1].calibrations(aid, CALIBRATION_KIND)

    def fit_calibration(
        self,
        aid: str,
        check_ids: Sequence[str],
        reference_m: float | None = None,
        fit_dead_volume: bool | None = None,
    ) -> CalibrationRecord:
        """Fit a calibration from stored uncalibrated ok checks of ``aid`` and put it in force.

        Raises
        ------
        UnknownCheck
            A check id is not a stored check of ``aid``.
        CalibrationRefused
            A check is not usable, or the fit is ill-conditioned.
        """
        svc, store = self._require()
        points = []
        for cid in check_ids:
            rec = store.get(cid)
            if rec is None or rec.aid != aid:
                raise UnknownCheck(f"no check {cid} of {aid}")
            r = rec.result or {}
            if r.get("outcome") != "ok":
                raise CalibrationRefused(f"check {cid} did not end ok", code="check_not_usable")
            if r.get("calibration_version") is not None:
                raise CalibrationRefused(
                    f"check {cid} ran with calibration v{r['calibration_version']}; fit from "
                    "uncalibrated checks (revert first)",
                    code="check_calibrated",
                )
            y, u, e = r.get("y_hat_m"), r.get("uncertainty_m"), r.get("sensor_value_m")
            if not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in (y, u, e)
            ):
                raise CalibrationRefused(
                    f"check {cid} lacks an estimate", code="check_not_usable"
                )
            points.append(CalibrationPoint(float(y), float(u), float(e)))  # type: ignore[arg-type]
        params = svc.actuator_params(aid)
        if params is None:
            raise UnknownActuator(f"no description of {aid} yet", code="actuator_not_described")
        try:
            if reference_m is not None:
                if len(points) != 1:
                    raise ParameterError("an absolute reference takes exactly one check")
                p = points[0]
                cal = calibrate_absolute(
                    CalibrationPoint(p.y_hat_m, p.u95_m, reference_m), params.cylinder
                )
            else:
                cal = calibrate(points, params.cylinder, fit_dead_volume=fit_dead_volume)
        except ParameterError as exc:
            raise CalibrationRefused(str(exc)) from None
        data = {"calibration": asdict(cal), "source_check_ids": list(check_ids)}
        added = store.add_calibration(
            aid, CALIBRATION_KIND, data, source_check_id=check_ids[0] if check_ids else None
        )
        svc.set_calibration(aid, added.version, cal)
        return added

    def revert_calibration(self, aid: str) -> CalibrationRecord:
        """Put the version before the current one back in force (as a new version)."""
        svc, store = self._require()
        recs = store.calibrations(aid, CALIBRATION_KIND)
        if not recs:
            raise CalibrationRefused(f"{aid} has no calibration to revert", code="no_calibration")
        prev = recs[1].data if len(recs) > 1 else {"calibration": None, "source_check_ids": []}
        data = {**prev, "reverted_from": recs[0].version}
        rec = store.add_calibration(aid, CALIBRATION_KIND, data)
        cal = data.get("calibration")
        svc.set_calibration(
            aid, rec.version if cal else None, calibration_from_dict(cal) if cal else None
        )
        return rec


def _check_id(ev: Any) -> str:
    if isinstance(ev, CheckFinished):
        return ev.result.check_id
    return str(getattr(ev, "check_id", "?"))
