""":class:`~service.port.ServicePort` over Zenoh, for a REST process of its own.

The REST API and the dashboard run in a separate process (``standstill web``,
started by ``standstill serve``): a busy web server then never takes the GIL
from the real-time loop. This port talks to the service's API queryables
(:mod:`service.engine.api_server`) and follows its PROTOCOL.md topics:

* actuators, checks, queue, readiness, metrics, history, calibrations, schedule
  — one query each to ``diag/service/<instance>/api/<op>``; reads are cached
  for ``cache_s`` so that a crowd of readers costs the service a few queries
  a second, not one per request;
* live samples — a subscriber on ``diag/<aid>/live`` and ``/result`` while some
  client follows the check, dropped when the last one leaves.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import zenoh

from ..core.errors import (
    CheckRefused,
    ServiceUnavailable,
    UnknownCheck,
    refusal_from_json,
)
from ..core.params import ActuatorParams, actuator_from_description
from ..core.results import HEALTH_NAMES, CheckResult, Health
from ..port import (
    ActuatorView,
    CheckView,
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
from ..protocol.keys import DiagKeys
from ..settings import Settings
from .scheduler import PlannedCheck
from .store import CalibrationRecord, CheckPage, CheckRecord, decode_trace

__all__ = ["RemotePort", "RemoteHistory", "EngineUnreachable"]

log = logging.getLogger(__name__)


class EngineUnreachable(ServiceUnavailable):
    """The service did not answer in time."""

    code = "service_unreachable"


class RemotePort:
    """The service's port over Zenoh (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        An open session that reaches the service.
    settings : Settings
        Its ``instance`` and ``keys`` name the service.
    timeout_s : float
        Query timeout.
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
        self.instance = settings.instance
        self.dkeys: DiagKeys = settings.diag_keys
        self.timeout_s = timeout_s
        self.cache_s = cache_s
        self._cache: dict[tuple[str, str], tuple[float, Any]] = {}
        self._lock = threading.Lock()
        self._params: dict[str, ActuatorParams] = {}
        self._live: dict[str, _LiveFeed] = {}
        self.history_reader = RemoteHistory(self)

    def __enter__(self) -> RemotePort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            feeds, self._live = list(self._live.values()), {}
        for f in feeds:
            f.close()

    # ------------------------------------------------------------ plumbing
    def call(self, op: str, args: Mapping[str, Any] | None = None, cached: bool = False) -> Any:
        """One API operation; its ``ok`` body, or the refusal it answered raised."""
        key = (op, json.dumps(args or {}, sort_keys=True))
        now = time.monotonic()
        if cached:
            with self._lock:
                hit = self._cache.get(key)
            if hit is not None and now - hit[0] < self.cache_s:
                return hit[1]
        raw = self._get(op, args)
        try:
            obj = json.loads(raw)
        except ValueError as exc:
            raise EngineUnreachable(f"{op}: the service answered no JSON: {exc}") from None
        body = obj.get("ok") if isinstance(obj, dict) else None
        if cached:
            with self._lock:
                self._cache[key] = (now, body)
                if len(self._cache) > 1024:
                    self._cache.clear()
        return body

    def _get(self, op: str, args: Mapping[str, Any] | None) -> bytes:
        key = self.dkeys.api(self.instance, op)
        try:
            replies = self.session.get(
                key, payload=encode(dict(args or {})), timeout=self.timeout_s
            )
            for reply in replies:
                if reply.ok is not None:
                    return bytes(reply.ok.payload.to_bytes())
                err = reply.err
                text = err.payload.to_bytes() if err is not None else b"{}"
                try:
                    d = json.loads(text)
                except ValueError:
                    d = {"error": "service_error", "reason": text[:200].decode(errors="replace")}
                if d.get("error") == "unknown_check":
                    raise UnknownCheck(str(d.get("reason", "")))
                raise refusal_from_json(d)
        except zenoh.ZError as exc:
            raise EngineUnreachable(f"{op}: {exc}") from None
        raise EngineUnreachable(
            f"service {self.instance} did not answer {op} within {self.timeout_s:.1f} s"
        )

    # --------------------------------------------------------------- live
    def list_actuators(self) -> Sequence[ActuatorView]:
        return [actuator_view_from_json(d) for d in self.call("actuators", cached=True) or []]

    def get_actuator(self, aid: str) -> ActuatorView:
        return actuator_view_from_json(self.call("actuator", {"aid": aid}, cached=True))

    def start_check(self, aid: str, kind: str) -> CheckView:
        d = self.call("start", {"aid": aid, "kind": kind})
        with self._lock:
            self._cache.clear()
        return check_view_from_json(d)

    def get_check(self, check_id: str) -> CheckView | None:
        d = self.call("check", {"check_id": check_id}, cached=True)
        return check_view_from_json(d) if d is not None else None

    def queue(self) -> Sequence[CheckView]:
        return [check_view_from_json(d) for d in self.call("queue", cached=True) or []]

    def subscribe_live(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[CheckResult], None],
    ) -> Unsubscribe:
        view = self.call("check", {"check_id": check_id})
        if view is None:
            raise UnknownCheck(f"no check {check_id!r} is held")
        v = check_view_from_json(view)
        if v.result is not None:
            on_end(v.result)
            return lambda: None
        with self._lock:
            feed = self._live.get(v.aid)
            if feed is None:
                feed = self._live[v.aid] = _LiveFeed(self.session, self.dkeys, v.aid)
        token = feed.add(check_id, on_sample, on_end)

        def unsubscribe() -> None:
            with self._lock:
                if feed.remove(token) and self._live.get(v.aid) is feed:
                    del self._live[v.aid]
                    feed.close()

        # the result may have come before the subscriber was declared
        again = self.call("check", {"check_id": check_id})
        if again is not None:
            done = check_view_from_json(again).result
            if done is not None:
                feed.end(check_id, done)
        return unsubscribe

    def readiness(self) -> Readiness:
        try:
            d = self.call("readiness", cached=True)
        except (EngineUnreachable, CheckRefused) as exc:
            return Readiness(False, [f"the service {self.instance} is unreachable: {exc}"])
        return Readiness(bool(d["ready"]), list(d.get("reasons", [])), dict(d.get("details", {})))

    def metrics(self) -> PortMetrics:
        d = self.call("metrics", cached=True)
        fin = {(str(k), str(o)): int(n) for k, o, n in d.pop("finished", [])}
        return PortMetrics(finished=fin, **d)

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        with self._lock:
            p = self._params.get(aid)
        if p is not None:
            return p
        try:
            view = self.get_actuator(aid)
        except CheckRefused:
            return None
        if view.description is None:
            return None
        p = actuator_from_description(view.description)
        with self._lock:
            self._params[aid] = p
        return p

    # ------------------------------------------------------------ history
    @property
    def history(self) -> HistoryReader | None:
        return self.history_reader

    def calibrations(self, aid: str) -> list[CalibrationRecord]:
        return [CalibrationRecord(**d) for d in self.call("calibrations", {"aid": aid})]

    def fit_calibration(
        self,
        aid: str,
        check_ids: Sequence[str],
        reference_m: float | None = None,
        fit_dead_volume: bool | None = None,
    ) -> CalibrationRecord:
        d = self.call(
            "calibrate",
            {
                "aid": aid,
                "check_ids": list(check_ids),
                "reference_m": reference_m,
                "fit_dead_volume": fit_dead_volume,
            },
        )
        return CalibrationRecord(**d)

    def revert_calibration(self, aid: str) -> CalibrationRecord:
        return CalibrationRecord(**self.call("revert", {"aid": aid}))

    def schedule_plan(self) -> list[PlannedCheck] | None:
        d = self.call("schedule", cached=True)
        return [PlannedCheck(**p) for p in d] if d is not None else None

    def subscribe_events(self, on_event: Callable[[PortEvent], None]) -> Unsubscribe:
        """Follows ``diag/*/health``, ``/state`` and ``/result`` of the service."""
        k = self.dkeys

        def parse(smp: zenoh.Sample) -> tuple[str, Any] | None:
            try:
                obj = json.loads(smp.payload.to_bytes())
            except ValueError:
                return None
            return (str(smp.key_expr), obj) if isinstance(obj, dict) else None

        def on_health(smp: zenoh.Sample) -> None:
            got = parse(smp)
            if got is None:
                return
            _, o = got
            status = o.get("status")
            if status in HEALTH_NAMES and isinstance(o.get("aid"), str):
                on_event(PortEvent("health", o["aid"], health=Health(
                    status, str(o.get("reason") or ""), o.get("check_id"))))

        def on_state(smp: zenoh.Sample) -> None:
            got = parse(smp)
            if got is None:
                return
            _, o = got
            try:
                view = CheckView(
                    check_id=str(o["check_id"]), aid=str(o["aid"]), kind=str(o["kind"]),
                    state=o["state"], queued_at=str(o.get("time") or ""),
                    position=o.get("position") if isinstance(o.get("position"), int) else None,
                )
            except KeyError:
                return
            on_event(PortEvent("state", view.aid, check=view))

        def on_result(smp: zenoh.Sample) -> None:
            got = parse(smp)
            if got is None:
                return
            try:
                res = CheckResult.from_json(got[1])
            except ValueError:
                return
            on_event(PortEvent("result", res.aid, result=res))

        decls = [
            self.session.declare_subscriber(f"{k.prefix}/*/health", on_health),
            self.session.declare_subscriber(f"{k.prefix}/*/state", on_state),
            self.session.declare_subscriber(f"{k.prefix}/*/result", on_result),
        ]
        return lambda: undeclare(*decls)


class RemoteHistory:
    """The service's history, read over its API (a :class:`~service.port.HistoryReader`)."""

    def __init__(self, port: RemotePort) -> None:
        self._port = port

    @staticmethod
    def _rec(d: Mapping[str, Any] | None) -> CheckRecord | None:
        return CheckRecord(**d) if d is not None else None

    def get(self, check_id: str) -> CheckRecord | None:
        return self._rec(self._port.call("record", {"check_id": check_id}, cached=True))

    def trace(self, check_id: str) -> dict[str, list[float]] | None:
        try:
            blob = self._port._get("trace", {"check_id": check_id})
        except CheckRefused as exc:
            if exc.code == "no_trace":
                return None
            raise
        return decode_trace(blob)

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
    ) -> CheckPage:
        d = self._port.call(
            "history",
            {"aid": aid, "kind": kind, "outcome": outcome, "since": since, "until": until,
             "limit": limit, "offset": offset},
            cached=True,
        )
        items = [CheckRecord(**r) for r in d["items"]]
        return CheckPage(items=items, total=int(d["total"]), limit=int(d["limit"]),
                         offset=int(d["offset"]))

    def latest(self, aid: str, kind: str | None = None) -> CheckRecord | None:
        return self._rec(self._port.call("latest", {"aid": aid, "kind": kind}, cached=True))

    def latest_offset(self, aid: str) -> CheckRecord | None:
        return self._rec(self._port.call("latest_offset", {"aid": aid}, cached=True))

    def actuators(self) -> list[str]:
        return [str(a) for a in self._port.call("store_actuators", cached=True)]

    def count_by_outcome(self) -> dict[str, int]:
        return {str(k): int(v) for k, v in self._port.call("count_by_outcome", cached=True).items()}


class _LiveFeed:
    """``diag/<aid>/live`` and ``/result`` subscribers shared by a check's followers."""

    def __init__(self, session: zenoh.Session, keys: DiagKeys, aid: str) -> None:
        self._lock = threading.Lock()
        self._subs: dict[int, tuple[str, Callable[[LiveSample], None],
                                    Callable[[CheckResult], None]]] = {}
        self._n = 0
        self._ended: set[str] = set()
        self._decls = [
            session.declare_subscriber(keys.live(aid), self._on_live),
            session.declare_subscriber(keys.result(aid), self._on_result),
        ]

    def add(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[CheckResult], None],
    ) -> int:
        with self._lock:
            self._n += 1
            self._subs[self._n] = (check_id, on_sample, on_end)
            return self._n

    def remove(self, token: int) -> bool:
        """Drop a follower; True when none is left."""
        with self._lock:
            self._subs.pop(token, None)
            return not self._subs

    def close(self) -> None:
        undeclare(*self._decls)
        self._decls = []

    def _on_live(self, sample: zenoh.Sample) -> None:
        try:
            obj = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if not isinstance(obj, dict):
            return
        cid = obj.get("check_id")
        with self._lock:
            targets = [s for c, s, _ in self._subs.values() if c == cid]
        for fn in targets:
            try:
                fn(obj)
            except Exception:
                log.exception("live follower failed")

    def _on_result(self, sample: zenoh.Sample) -> None:
        try:
            res = CheckResult.from_json(json.loads(sample.payload.to_bytes()))
        except ValueError:
            return
        self.end(res.check_id, res)

    def end(self, check_id: str, result: CheckResult) -> None:
        with self._lock:
            if check_id in self._ended:
                return
            self._ended.add(check_id)
            targets = [e for c, _, e in self._subs.values() if c == check_id]
        for fn in targets:
            try:
                fn(result)
            except Exception:
                log.exception("live follower failed")
