""":class:`~service.port.ServicePort` of a whole fleet: one URL for every actuator.

The REST process of an instance (``standstill web``) fronts the fleet, not only
its own instance. Everything goes through the instances' API queryables
(:mod:`service.engine.api_server`) over Zenoh:

* **one actuator, one check**: its answering instance — the holder of its lease
  (:mod:`service.engine.ownership`) — serves it. A check request goes to the
  local instance first; one that does not serve the actuator refuses with
  ``not_owner`` and names the one that does, and the request goes there (one
  hop more at most: the views of two instances may differ for a moment);
* **lists, the queue, history, health**: one wildcard get on
  ``diag/service/*/api/<op>`` reaches every instance at once; each replies on
  its own key, so the replies say who answered. The members that did not
  answer within ``fleet.timeout_s`` are named (:class:`~service.port.Coverage`),
  and the merged answer holds what the others said. Every instance's SQLite
  stays its own store: histories are merged newest first, a check stored twice
  (the instance that ran it, and the one that recorded its failover) once;
* **live samples and events** come from ``diag/<aid>/...``, which whoever runs
  the check publishes: the local :class:`~service.engine.remote_port.RemotePort`
  follows them for the whole fleet already.

Reads are cached for ``cache_s`` like the single-instance port's.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import zenoh

from ..core.errors import CheckRefused, ServiceUnavailable, UnknownCheck
from ..core.params import ActuatorParams
from ..core.results import CheckResult
from ..port import (
    ActuatorView,
    CheckView,
    Coverage,
    CoveredList,
    CoveredPage,
    HistoryReader,
    LiveSample,
    PortEvent,
    PortMetrics,
    Readiness,
    Unsubscribe,
    actuator_view_from_json,
    check_view_from_json,
)
from ..protocol.codec import encode
from ..protocol.handles import undeclare
from ..settings import Settings
from .remote_port import EngineUnreachable, RemotePort
from .scheduler import PlannedCheck
from .store import (
    QUEUED_STOPPED_REASON,
    STOPPED_REASON,
    CalibrationRecord,
    CheckPage,
    CheckRecord,
    decode_trace,
)

__all__ = ["FleetPort", "FleetHistory", "merge_pages"]

log = logging.getLogger(__name__)

_KEEP_WHERE = 4096


class FleetPort:
    """The fleet's port (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        An open session that reaches the fleet.
    settings : Settings
        ``instance`` is the local instance (its readiness and metrics are this
        process's); ``keys`` and ``fleet.timeout_s`` as for the fleet.
    timeout_s : float
        Timeout of a query to one instance.
    cache_s : float
        How long a read is reused.
    """

    def __init__(
        self,
        session: zenoh.Session,
        settings: Settings,
        timeout_s: float = 3.0,
        cache_s: float = 0.5,
    ) -> None:
        self.session = session
        self.settings = settings
        self.instance = settings.instance
        self.dkeys = settings.diag_keys
        self.timeout_s = timeout_s
        self.cache_s = cache_s
        self.fanout_timeout_s = settings.fleet.timeout_s
        self.local = RemotePort(session, settings, timeout_s, cache_s)
        self._lock = threading.Lock()
        self._members: set[str] = set()
        self._ports: dict[str, RemotePort] = {settings.instance: self.local}
        self._where: OrderedDict[str, str] = OrderedDict()
        self._cache: dict[tuple[str, str], tuple[float, tuple[dict[str, Any], Coverage]]] = {}
        self._last: Coverage = Coverage((), (), self.fanout_timeout_s)
        self._sub = session.liveliness().declare_subscriber(
            self.dkeys.services(), self._on_member, history=True
        )
        self.history_reader = FleetHistory(self)

    def __enter__(self) -> FleetPort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        undeclare(self._sub)
        with self._lock:
            ports = list(self._ports.values())
        for p in ports:
            p.close()

    # ------------------------------------------------------------ members
    def _on_member(self, smp: zenoh.Sample) -> None:
        inst = self.dkeys.instance_of_token(str(smp.key_expr))
        if inst is None:
            return
        with self._lock:
            if smp.kind == zenoh.SampleKind.PUT:
                self._members.add(inst)
            else:
                self._members.discard(inst)

    def members(self) -> list[str]:
        """The live instances (their ``diag/service/<instance>`` tokens)."""
        with self._lock:
            return sorted(self._members)

    def port_of(self, instance: str) -> RemotePort:
        """The single-instance port of ``instance``."""
        with self._lock:
            p = self._ports.get(instance)
            if p is None:
                s = self.settings.with_changes(instance=instance)
                p = self._ports[instance] = RemotePort(
                    self.session, s, self.timeout_s, self.cache_s
                )
            return p

    def _note(self, check_id: str, instance: str | None) -> None:
        if instance is None:
            return
        with self._lock:
            self._where[check_id] = instance
            self._where.move_to_end(check_id)
            while len(self._where) > _KEEP_WHERE:
                self._where.popitem(last=False)

    # ------------------------------------------------------------ fan-out
    def fanout(
        self, op: str, args: Mapping[str, Any] | None = None, cached: bool = True
    ) -> tuple[dict[str, Any], Coverage]:
        """One API operation on every instance at once: ``({instance: ok body}, coverage)``.

        An instance that answers with a refusal counts as answered (its body is the
        refusal's JSON under ``"error"``); one that does not answer within
        ``fleet.timeout_s`` is in ``coverage.unanswered``.
        """
        ck = (op, json.dumps(dict(args or {}), sort_keys=True))
        now = time.monotonic()
        if cached:
            with self._lock:
                hit = self._cache.get(ck)
            if hit is not None and now - hit[0] < self.cache_s:
                return hit[1]
        bodies: dict[str, Any] = {}
        latency: dict[str, float] = {}
        head = f"{self.dkeys.prefix}/service/"
        t0 = time.monotonic()
        try:
            replies = self.session.get(
                f"{head}*/api/{op}",
                payload=encode(dict(args or {})),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self.fanout_timeout_s,
            )
            for reply in replies:
                if reply.ok is not None:
                    key = str(reply.ok.key_expr)
                    inst = key[len(head):].split("/", 1)[0] if key.startswith(head) else None
                    try:
                        obj = json.loads(reply.ok.payload.to_bytes())
                    except ValueError:
                        continue
                    if inst is not None and isinstance(obj, dict):
                        bodies[inst] = obj.get("ok")
                        latency[inst] = time.monotonic() - t0
                elif reply.err is not None:
                    try:
                        d = json.loads(reply.err.payload.to_bytes())
                    except ValueError:
                        continue
                    inst = d.get("instance") if isinstance(d, dict) else None
                    if isinstance(inst, str):
                        bodies[inst] = {"error": d}
                        latency[inst] = time.monotonic() - t0
        except zenoh.ZError as exc:
            log.warning("fan-out %s failed: %s", op, exc)
        expected = set(self.members()) | {self.instance}
        cov = Coverage(
            answered=tuple(sorted(bodies)),
            unanswered=tuple(sorted(expected - set(bodies))),
            timeout_s=self.fanout_timeout_s,
            latency_s=dict(latency),
        )
        out = (bodies, cov)
        with self._lock:
            self._last = cov
            if cached:
                self._cache[ck] = (now, out)
                if len(self._cache) > 1024:
                    self._cache.clear()
        return out

    @staticmethod
    def _ok(bodies: Mapping[str, Any]) -> dict[str, Any]:
        return {i: b for i, b in bodies.items() if not (isinstance(b, dict) and "error" in b)}

    def fleet(self) -> Coverage:
        """Which instances answer now (a fresh ``readiness`` fan-out)."""
        return self.fanout("readiness", cached=False)[1]

    def _answering(self, aid: str) -> str | None:
        """The instance that answers for ``aid`` (None if no instance claims it)."""
        bodies, _ = self.fanout("actuator", {"aid": aid, "owned": True})
        for inst, body in sorted(self._ok(bodies).items()):
            if isinstance(body, dict):
                return inst
        return None

    # ------------------------------------------------------------- actuators
    def list_actuators(self) -> CoveredList[ActuatorView]:
        bodies, cov = self.fanout("actuators", {"owned": True})
        views: dict[str, ActuatorView] = {}
        for inst, body in sorted(self._ok(bodies).items()):
            for d in body or []:
                try:
                    v = actuator_view_from_json(d)
                except ValueError:
                    continue
                if v.aid not in views or v.active_check_id is not None:
                    views[v.aid] = v
                if v.active_check_id is not None:
                    self._note(v.active_check_id, v.service or inst)
        try:  # what no answering instance covered: the local instance's view of it
            for v in self.local.list_actuators():
                views.setdefault(v.aid, v)
        except (EngineUnreachable, CheckRefused):
            pass
        return CoveredList(sorted(views.values(), key=lambda v: v.aid), coverage=cov)

    def get_actuator(self, aid: str) -> ActuatorView:
        bodies, _ = self.fanout("actuator", {"aid": aid, "owned": True})
        for _inst, body in sorted(self._ok(bodies).items()):
            if isinstance(body, dict):
                v = actuator_view_from_json(body)
                if v.active_check_id is not None:
                    self._note(v.active_check_id, v.service)
                return v
        return self.local.get_actuator(aid)  # nobody answers for it: as the local one sees it

    def start_check(self, aid: str, kind: str) -> CheckView:
        target = self.instance
        for _ in range(3):
            try:
                view = self.port_of(target).start_check(aid, kind)
            except ServiceUnavailable as exc:
                owner = exc.details.get("owner")
                if exc.code != "not_owner" or not isinstance(owner, str) or owner == target:
                    raise
                log.info("check of %s forwarded from %s to %s", aid, target, owner)
                target = owner
                continue
            self._note(view.check_id, target)
            with self._lock:
                self._cache.clear()
            return view
        raise ServiceUnavailable(
            f"no instance took the check of {aid}: ownership is moving", code="not_owner", aid=aid
        )

    def _find_check(self, check_id: str) -> tuple[str, CheckView] | None:
        with self._lock:
            inst = self._where.get(check_id)
        if inst is not None:
            try:
                v = self.port_of(inst).get_check(check_id)
            except (EngineUnreachable, CheckRefused):
                v = None
            if v is not None:
                return inst, v
        bodies, _ = self.fanout("check", {"check_id": check_id})
        found: tuple[str, CheckView] | None = None
        for i, body in sorted(self._ok(bodies).items()):
            if isinstance(body, dict):
                v = check_view_from_json(body)
                # an instance that still runs it beats one that only heard of its end
                if found is None or (found[1].state == "finished" and v.state != "finished"):
                    found = (i, v)
        if found is not None:
            self._note(check_id, found[0])
        return found

    def get_check(self, check_id: str) -> CheckView | None:
        found = self._find_check(check_id)
        return found[1] if found is not None else None

    def queue(self) -> Sequence[CheckView]:
        bodies, _ = self.fanout("queue")
        out = [check_view_from_json(d) for b in self._ok(bodies).values() for d in b or []]
        return sorted(out, key=lambda v: v.queued_at)

    def subscribe_live(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[CheckResult], None],
    ) -> Unsubscribe:
        found = self._find_check(check_id)
        if found is None:
            raise UnknownCheck(f"no instance holds check {check_id!r}")
        return self.port_of(found[0]).subscribe_live(check_id, on_sample, on_end)

    def readiness(self) -> Readiness:
        r = self.local.readiness()
        try:
            cov = self.fanout("readiness")[1]
        except Exception as exc:  # noqa: BLE001 - readiness must answer
            return Readiness(r.ready, r.reasons, {**r.details, "fleet_error": str(exc)})
        fleet = {"answered": list(cov.answered), "unanswered": list(cov.unanswered)}
        return Readiness(r.ready, r.reasons, {**r.details, "fleet": fleet})

    def metrics(self) -> PortMetrics:
        return self.local.metrics()

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        return self.local.actuator_params(aid)

    # ------------------------------------------------------------- history
    @property
    def history(self) -> HistoryReader | None:
        return self.history_reader

    def _owner_port(self, aid: str) -> RemotePort:
        inst = self._answering(aid)
        return self.port_of(inst) if inst is not None else self.local

    def calibrations(self, aid: str) -> list[CalibrationRecord]:
        return self._owner_port(aid).calibrations(aid)

    def fit_calibration(
        self,
        aid: str,
        check_ids: Sequence[str],
        reference_m: float | None = None,
        fit_dead_volume: bool | None = None,
    ) -> CalibrationRecord:
        return self._owner_port(aid).fit_calibration(aid, check_ids, reference_m, fit_dead_volume)

    def revert_calibration(self, aid: str) -> CalibrationRecord:
        return self._owner_port(aid).revert_calibration(aid)

    def schedule_plan(self) -> list[PlannedCheck] | None:
        bodies, _ = self.fanout("schedule")
        plans = [b for b in self._ok(bodies).values() if b is not None]
        if not plans:
            return None
        return [PlannedCheck(**p) for b in plans for p in b]

    def call(self, op: str, args: Mapping[str, Any] | None = None, cached: bool = False) -> Any:
        """One API operation (:meth:`RemotePort.call`): of the instance that answers for
        ``args["aid"]`` when there is one, else of the local instance."""
        aid = (args or {}).get("aid")
        target = self._owner_port(aid) if isinstance(aid, str) else self.local
        return target.call(op, args, cached=cached)

    def subscribe_events(self, on_event: Callable[[PortEvent], None]) -> Unsubscribe:
        """``diag/*/health``, ``/state`` and ``/result``: the whole fleet publishes there."""
        return self.local.subscribe_events(on_event)


def _prefer(a: CheckRecord, b: CheckRecord) -> CheckRecord:
    """Of two stored copies of one check: the finished one; then not the stub a restart
    writes for a check it found running or queued; then the one that ended last (a check taken
    over from a cut-off instance ended there, and then ran here)."""
    if (a.state == "finished") != (b.state == "finished"):
        return a if a.state == "finished" else b
    stubs = (STOPPED_REASON, QUEUED_STOPPED_REASON)
    if (a.reason in stubs) != (b.reason in stubs):
        return b if a.reason in stubs else a
    return b if (b.ended_at or "") > (a.ended_at or "") else a


def merge_pages(
    pages: Iterable[CheckPage], limit: int, offset: int
) -> tuple[list[CheckRecord], int]:
    """Newest first across stores, each check once: ``(page items, total)``.

    Each page must hold the newest ``offset + limit`` rows of its store.
    """
    best: dict[str, CheckRecord] = {}
    total = 0
    dup = 0
    for p in pages:
        total += p.total
        for r in p.items:
            cur = best.get(r.check_id)
            if cur is None:
                best[r.check_id] = r
            else:
                dup += 1
                best[r.check_id] = _prefer(cur, r)
    rows = sorted(best.values(), key=lambda r: (r.started_at, r.check_id), reverse=True)
    return rows[offset : offset + limit], total - dup


class FleetHistory:
    """Every instance's history, merged (a :class:`~service.port.HistoryReader`)."""

    def __init__(self, port: FleetPort) -> None:
        self._port = port

    @staticmethod
    def _records(body: Any) -> CheckRecord | None:
        return CheckRecord(**body) if isinstance(body, dict) else None

    def _all(self, op: str, args: Mapping[str, Any]) -> list[CheckRecord]:
        bodies, _ = self._port.fanout(op, args)
        out = []
        for b in FleetPort._ok(bodies).values():
            r = self._records(b)
            if r is not None:
                out.append(r)
        return out

    def get(self, check_id: str) -> CheckRecord | None:
        recs = self._all("record", {"check_id": check_id})
        if not recs:
            return None
        best = recs[0]
        for r in recs[1:]:
            best = _prefer(best, r)
        return best

    def trace(self, check_id: str) -> dict[str, list[float]] | None:
        rec = self.get(check_id)
        if rec is None:
            return None
        inst = rec.instance or (rec.result or {}).get("service")
        order = [i for i in [inst] if isinstance(i, str)] + self._port.members()
        for i in dict.fromkeys(order):
            try:
                blob = self._port.port_of(i)._get("trace", {"check_id": check_id})
            except CheckRefused:
                continue
            return decode_trace(blob)
        return None

    def history(
        self,
        aid: str | None = None,
        *,
        kind: str | None = None,
        outcome: str | None = None,
        since: float | None = None,
        until: float | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> CoveredPage:
        if limit < 1 or offset < 0:
            raise ValueError("limit must be >= 1 and offset >= 0")
        args = {"aid": aid, "kind": kind, "outcome": outcome, "since": since, "until": until,
                "limit": offset + limit, "offset": 0}
        bodies, cov = self._port.fanout("history", args)
        pages = []
        for b in FleetPort._ok(bodies).values():
            if isinstance(b, dict):
                pages.append(CheckPage(items=[CheckRecord(**r) for r in b["items"]],
                                       total=int(b["total"]), limit=int(b["limit"]),
                                       offset=int(b["offset"])))
        items, total = merge_pages(pages, limit, offset)
        return CoveredPage(items=items, total=total, limit=limit, offset=offset, coverage=cov)

    def _newest(self, op: str, args: Mapping[str, Any]) -> CheckRecord | None:
        recs = [r for r in self._all(op, args) if r.ended_at is not None]
        return max(recs, key=lambda r: (r.ended_at or "", r.check_id)) if recs else None

    def latest(self, aid: str, kind: str | None = None) -> CheckRecord | None:
        return self._newest("latest", {"aid": aid, "kind": kind})

    def latest_offset(self, aid: str) -> CheckRecord | None:
        return self._newest("latest_offset", {"aid": aid})

    def actuators(self) -> list[str]:
        bodies, _ = self._port.fanout("store_actuators")
        return sorted({str(a) for b in FleetPort._ok(bodies).values() for a in b or []})

    def count_by_outcome(self) -> dict[str, int]:
        """The local instance's store (a per-instance metric: each instance is scraped)."""
        return self._port.local.history_reader.count_by_outcome()

