"""The service's history: every check in SQLite, and the calibration workflow on top of it.

:class:`History` is an extension of :class:`~service.engine.service.StandstillService`:
it opens the :class:`~service.engine.store.CheckStore` named by the settings,
re-applies the calibrations in force, and records every check from the event
bus on a writer thread of its own (SQLite never runs on the real-time loop or
the event dispatcher). The calibration workflow (fit from stored checks,
version, apply, revert) lives here too, so it works without HTTP.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import math
import os
import queue
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core.calibration import (
    CalibrationPoint,
    calibrate,
    calibrate_absolute,
    calibration_from_dict,
)
from ..core.commissioning import acceptable, point_from_result
from ..core.commissioning import fit as commissioning_fit
from ..core.errors import CheckRefused, ParameterError, UnknownActuator, UnknownCheck
from ..settings import Settings
from .events import CheckFinished, CheckStarted
from .store import (
    CalibrationRecord,
    CheckStore,
    Retention,
    StoreError,
    downsample_trace,
    trace_table,
)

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
        instance=settings.instance,
    )


class Spool:
    """Results the database could not take: append-only JSON lines beside it, fsynced.

    Each :meth:`append` is on disk when it returns; :meth:`take` reads what is there
    (a torn last line — a crash mid-write — is skipped) and :meth:`drop` removes the
    first ``n`` records atomically (rewrite and rename). Instances that share one
    database share its spool: :meth:`locked` also holds an advisory lock on
    ``<spool>.lock`` so that one process's take-replay-drop never drops what another
    appended or replayed (replaying a record twice is harmless: writes are upserts).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.RLock()
        self._depth = 0
        self._fd: int | None = None

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the spool against this process's threads and other processes."""
        with self._lock:
            if self._depth == 0:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                fd = os.open(str(self.path) + ".lock", os.O_RDWR | os.O_CREAT, 0o600)
                fcntl.flock(fd, fcntl.LOCK_EX)
                self._fd = fd
            self._depth += 1
            try:
                yield
            finally:
                self._depth -= 1
                if self._depth == 0 and self._fd is not None:
                    fcntl.flock(self._fd, fcntl.LOCK_UN)
                    os.close(self._fd)
                    self._fd = None

    def append(self, record: dict[str, Any]) -> None:
        line = (json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n").encode()
        with self.locked():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "ab") as f:
                f.write(line)
                f.flush()
                os.fsync(f.fileno())

    def take(self) -> list[dict[str, Any]]:
        with self._lock:  # the caller holds locked() when it drops what it took
            if not self.path.exists():
                return []
            out = []
            for raw in self.path.read_bytes().splitlines():
                try:
                    rec = json.loads(raw)
                except ValueError:
                    continue  # a torn line
                if isinstance(rec, dict):
                    out.append(rec)
            return out

    def drop(self, n: int) -> None:
        with self.locked():
            if not self.path.exists():
                return
            lines = self.path.read_bytes().splitlines(keepends=True)[n:]
            if not lines:
                self.path.unlink()
                return
            tmp = self.path.with_suffix(self.path.suffix + ".tmp")
            with open(tmp, "wb") as f:
                f.writelines(lines)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)

    def __len__(self) -> int:
        with self._lock:
            if not self.path.exists():
                return 0
            return sum(1 for _ in self.path.read_bytes().splitlines())


class History:
    """Check history and calibrations of one instance (module docstring).

    When the database cannot be written — at start-up or later — every start and
    result goes to the :class:`Spool` beside it instead, readiness says so and the
    ``unrecorded`` count shows it; a retry every ``retry_s`` replays the spool into
    the database once it takes writes again. No result is ever dropped.
    """

    retry_s = 2.0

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
        path = Path(settings.store.path)
        self.spool = Spool(path.with_name(path.name + ".spool"))
        self.store_error: str | None = None
        """Why the database cannot be written now (None: it can)."""
        self.lost = 0
        """Records neither the database nor the spool could take (the disk is gone)."""
        self._next_retry = 0.0
        self._written = threading.Condition()
        self._recent: OrderedDict[str, None] = OrderedDict()
        self._accepted: OrderedDict[str, None] = OrderedDict()  # queued records written
        self._waiters: dict[str, list[Callable[[], None]]] = {}
        self._closed = False

    # ------------------------------------------------------------ lifetime
    def attach(self, svc: StandstillService) -> None:
        self._svc = svc
        if self.store is None:
            self._try_open()
        else:
            self._opened(self.store)
        self._unsub += [
            svc.bus.subscribe("check_queued", lambda ev: self._writes.put(("queued", ev))),
            svc.bus.subscribe("check_handed_over", lambda ev: self._writes.put(("forget", ev))),
            svc.bus.subscribe("check_started", lambda ev: self._writes.put(("start", ev))),
            svc.bus.subscribe("check_finished", lambda ev: self._writes.put(("result", ev))),
        ]
        self._writer = threading.Thread(target=self._write_loop, name="history", daemon=True)
        self._writer.start()
        node = getattr(svc, "node", None)
        if node is not None:  # results are published once stored (or spooled)
            node.when_durable = self.when_recorded
            node.wait_accepted = self.wait_accepted  # and accepts answered once recorded

    def _try_open(self) -> bool:
        try:
            store = open_store(self.settings)
        except Exception as exc:  # noqa: BLE001 - any failure: run on the spool
            if self.store_error != str(exc):
                log.error("the check history cannot be opened (%s); results go to %s", exc,
                          self.spool.path)
            self.store_error = str(exc)
            return False
        self.store = store
        self._opened(store)
        return True

    def _opened(self, store: CheckStore) -> None:
        self.store_error = None
        if store.recovered:
            log.warning(
                "%d check(s) were running when the service stopped; marked aborted: %s",
                len(store.recovered),
                ", ".join(store.recovered),
            )
        store.prune()

    def start(self) -> None:
        """Re-apply the calibrations in force (the lifecycle exists now)."""
        assert self._svc is not None
        if self.store is None:
            return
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
        """Wait until every queued write is done (and the spool replayed, if it can be)."""
        done = threading.Event()
        self._writes.put(("flush", done))
        return done.wait(timeout_s)

    # -------------------------------------------------------------- writes
    def _write_loop(self) -> None:
        while True:
            try:
                item = self._writes.get(timeout=self.retry_s)
            except queue.Empty:
                self._replay()
                continue
            if item is None:
                self._replay()
                return
            what, ev = item
            if what == "flush":
                self._replay(force=True)
                ev.set()
                continue
            self._replay()
            try:
                self._write(what, ev)
            except Exception as exc:  # noqa: BLE001 - the spool takes it
                if what in ("queued", "forget"):
                    log.warning("history: %s of %s not written (%s)", what, _check_id(ev), exc)
                    continue
                log.error("history %s of %s not written to the database (%s): spooled",
                          what, _check_id(ev), exc)
                self.store_error = str(exc)
                self._spool(what, ev)
            if what == "result":
                self._done(_check_id(ev))

    def _record(self, what: str, ev: Any) -> dict[str, Any]:
        if what == "start":
            return {"op": "start", "check_id": ev.check_id, "aid": ev.aid, "kind": ev.kind,
                    "started_at": ev.started_at}
        table = trace_table(ev.trace) if ev.trace else {}
        if table and len(next(iter(table.values()))) > 0:
            small = downsample_trace(table, self.settings.store.trace_max_points)
            trace = {k: [x if math.isfinite(x) else None for x in map(float, v)]
                     for k, v in small.items()}
        else:
            trace = {}
        return {"op": "result", "result": ev.result.to_json(), "trace": trace}

    def _spool(self, what: str, ev: Any) -> None:
        try:
            self.spool.append(self._record(what, ev))
        except Exception:  # the disk itself is gone
            log.exception("history %s of %s lost: neither the database nor the spool "
                          "could take it", what, _check_id(ev))
            with self._lock:
                self.lost += 1

    def _replay(self, force: bool = False) -> None:
        """Write the spooled records to the database once it takes them (in order)."""
        pending = len(self.spool)
        if not pending:
            return
        now = time.monotonic()
        if now < self._next_retry and not force:
            return
        self._next_retry = now + self.retry_s
        if self.store is None and not self._try_open():
            return
        store = self.store
        assert store is not None
        with self.spool.locked():
            self._replay_locked(store)
        if not len(self.spool):
            self.store_error = None

    def _replay_locked(self, store: CheckStore) -> None:
        done = 0
        for rec in self.spool.take():
            try:
                if rec.get("op") == "start":
                    try:
                        store.record_start(rec["check_id"], rec["aid"], rec["kind"],
                                           rec["started_at"])
                    except StoreError:
                        pass  # already there
                else:
                    trace = {k: [math.nan if x is None else float(x) for x in v]
                             for k, v in (rec.get("trace") or {}).items()}
                    store.record_result(rec["result"], trace or None)
            except Exception as exc:  # noqa: BLE001 - still not writable: retry later
                self.store_error = str(exc)
                break
            done += 1
        if done:
            self.spool.drop(done)
            log.warning("replayed %d spooled history record(s) into the database", done)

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

    def _accepted_written(self, check_id: str) -> None:
        with self._written:
            self._accepted[check_id] = None
            while len(self._accepted) > RECENT_RECORDED:
                self._accepted.popitem(last=False)
            self._written.notify_all()

    def wait_accepted(self, check_id: str, timeout_s: float = 2.0) -> bool:
        """Wait until the record of the just accepted check ``check_id`` is written (or
        could not be): an accept is answered once a crash can no longer lose the check."""
        with self._written:
            return self._written.wait_for(
                lambda: self._closed or check_id in self._accepted or check_id in self._recent,
                timeout_s,
            )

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
        if what == "result":
            r0 = ev.result
            with self._lock:
                self.finished[(r0.kind, r0.outcome.value)] += 1
        if what in ("queued", "forget"):
            # a queued check's record guards against a crash before it starts; with the
            # database away it is not spooled (its start and result are)
            try:
                if store is not None and not len(self.spool):
                    if what == "queued":
                        store.record_queued(ev.check_id, ev.aid, ev.kind, ev.queued_at)
                    else:
                        store.forget_queued(ev.check_id)
            finally:
                if what == "queued":
                    self._accepted_written(ev.check_id)
            return
        if store is None or len(self.spool):
            self._spool(what, ev)  # keep the order: behind what is spooled already
            return
        if what == "start":
            assert isinstance(ev, CheckStarted)
            store.record_start(ev.check_id, ev.aid, ev.kind, ev.started_at)
            return
        assert isinstance(ev, CheckFinished)
        store.record_result(ev.result.to_json(), ev.trace)
        for hook in self.hooks["recorded"]:
            try:
                hook(ev)
            except Exception:
                log.exception("recorded hook failed")

    def counts(self) -> tuple[dict[tuple[str, str], int], int]:
        """(checks finished per (kind, outcome), records not in the database now)."""
        with self._lock:
            return dict(self.finished), self.unrecorded + self.lost + len(self.spool)

    def problems(self) -> list[str]:
        """Why the history is not whole now (for readiness)."""
        out = []
        n = len(self.spool)
        if n:
            out.append(f"{n} history record(s) wait in the spool {self.spool.path}: "
                       f"the database cannot be written ({self.store_error})")
        elif self.store is None:
            out.append(f"the check history is not open ({self.store_error})")
        if self.lost:
            out.append(f"{self.lost} history record(s) were lost (no database, no spool)")
        return out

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
        *,
        full: bool = False,
        end_stops: Mapping[str, int] | None = None,
        origin: str = "rest",
        stop_encoders: Mapping[str, float] | None = None,
    ) -> CalibrationRecord:
        """Fit a calibration from stored uncalibrated ok checks of ``aid`` and put it in force.

        With ``full`` (the self-calibration, :mod:`service.engine.selfcal`): the full model
        with the description's priors (:func:`service.core.commissioning.fit`), from ok
        checks calibrated or not (each carries its raw volume ratio), ``end_stops`` saying
        which checks were at an end stop (−1, +1) or anchored at its mark (``stop_encoders``:
        the encoder read at that stop), and only if the fit is good enough
        (:func:`~service.core.commissioning.acceptable`).

        Raises
        ------
        UnknownCheck
            A check id is not a stored check of ``aid``.
        CalibrationRefused
            A check is not usable, or the fit is ill-conditioned.
        """
        if full:
            return self._fit_full(aid, check_ids, end_stops or {}, origin, stop_encoders or {})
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
            b = r.get("budget")
            sd = b.get("sigma_fit_m") if isinstance(b, dict) else None
            points.append(
                CalibrationPoint(
                    float(y),  # type: ignore[arg-type]
                    float(u),  # type: ignore[arg-type]
                    float(e),  # type: ignore[arg-type]
                    sigma_m=float(sd) if isinstance(sd, (int, float)) and sd > 0 else None,
                )
            )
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

    def _fit_full(
        self,
        aid: str,
        check_ids: Sequence[str],
        end_stops: Mapping[str, int],
        origin: str,
        stop_encoders: Mapping[str, float],
    ) -> CalibrationRecord:
        svc, store = self._require()
        params = svc.actuator_params(aid)
        if params is None:
            raise UnknownActuator(f"no description of {aid} yet", code="actuator_not_described")
        points = []
        for cid in check_ids:
            rec = store.get(cid)
            if rec is None or rec.aid != aid:
                raise UnknownCheck(f"no check {cid} of {aid}")
            mark = stop_encoders.get(cid)
            p = point_from_result(
                rec.result or {},
                end_stop=int(end_stops.get(cid, 0)),
                stop_encoder_m=float(mark) if mark is not None else None,
            )
            if p is None:
                raise CalibrationRefused(
                    f"check {cid} did not end ok with a raw volume ratio", code="check_not_usable"
                )
            points.append(p)
        try:
            cal = commissioning_fit(params, points)
        except ParameterError as exc:
            raise CalibrationRefused(str(exc)) from None
        ok, why = acceptable(cal, params, points)
        if not ok:
            raise CalibrationRefused(why)
        data = {
            "calibration": asdict(cal),
            "source_check_ids": list(check_ids),
            "end_stops": {k: int(v) for k, v in end_stops.items() if v},
            "stop_encoders": {
                k: float(v) for k, v in stop_encoders.items() if end_stops.get(k)
            },
            "origin": origin,
        }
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
