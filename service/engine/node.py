"""The service's Zenoh node: discovery, queryables, publications, and the loop's feed.

One session per process. The node

* declares the liveliness token ``diag/service/<instance>``;
* follows actuators with a liveliness subscriber on ``plant/*`` (with history)
  and fetches each one's description from ``plant/<aid>/info`` (the
  :class:`~service.engine.registry.Registry` holds them);
* answers ``diag/<aid>/check`` (``?kind=homing|self_check``) with
  ``{"check_id", "state": "queued", "position"}`` or an error reply
  ``{"error": code, "reason"}``, and ``diag/<aid>/result/latest``;
* publishes ``diag/<aid>/live`` (at most 50 Hz), ``/result``, ``/offset``
  (successful homing only), ``/health`` (on change and every ``interval_s``)
  and ``/state`` (extension: queued with its position, running, finished);
* runs the :class:`~service.engine.realtime.RealTimeLoop` on the same session
  and hands its events to the :class:`~service.engine.lifecycle.Lifecycle`
  through one dispatcher thread (the loop only appends to a queue).

Zenoh callbacks only queue; the control thread handles liveliness, the query
thread answers queries, the heartbeat thread republishes health.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from typing import Any

import zenoh

from ..core.errors import CheckRefused, ParameterError
from ..core.params import actuator_from_description
from ..core.results import Health, iso_utc
from ..core.types import Outcome
from ..protocol.codec import encode
from ..protocol.handles import undeclare
from ..protocol.keys import DiagKeys, PlantKeys
from . import health as policy
from .driver import CheckDriver
from .events import (
    CheckFinished,
    CheckQueued,
    CheckStarted,
    EventBus,
    HealthChanged,
    LiveUpdate,
)
from .lifecycle import Lifecycle
from .realtime import EngineEvent, LoopSettings, RealTimeLoop
from .registry import Registry

__all__ = ["ZenohNode", "LinkError", "fetch_description", "MAX_DESCRIPTION_BYTES"]

log = logging.getLogger(__name__)

_JSON = zenoh.Encoding.APPLICATION_JSON
MAX_DESCRIPTION_BYTES = 4 * 1024 * 1024


class LinkError(RuntimeError):
    """The actuator could not be reached (no reply, timeout)."""


def fetch_description(
    session: zenoh.Session, keys: PlantKeys, aid: str, timeout_s: float = 5.0
) -> dict[str, Any]:
    """Get the actuator description from ``plant/<aid>/info``.

    Raises
    ------
    LinkError
        No reply, or an error reply.
    ParameterError
        The reply is not a JSON object (or is too large).
    """
    errors: list[str] = []
    for reply in session.get(keys.info(aid), timeout=timeout_s):
        ok = reply.ok
        if ok is None:
            err = reply.err
            errors.append(err.payload.to_string()[:200] if err is not None else "error reply")
            continue
        raw = ok.payload.to_bytes()
        if len(raw) > MAX_DESCRIPTION_BYTES:
            raise ParameterError(f"description of {aid} is {len(raw)} bytes, too large")
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise ParameterError(f"description of {aid} is not UTF-8 JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise ParameterError(f"description of {aid} is not a JSON object")
        return obj
    if errors:
        raise LinkError(f"{keys.info(aid)} answered with an error: {errors[0]}")
    raise LinkError(f"no reply from {keys.info(aid)} within {timeout_s:.1f} s")


class ZenohNode:
    """The Zenoh side of one service instance (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        An open session (owned by the caller).
    instance : str
        Instance id.
    plant_keys, diag_keys : PlantKeys, DiagKeys
        Key builders.
    registry, lifecycle, bus
        The engine's parts.
    serve : sequence of str
        Actuator selectors to follow.
    describe : callable
        ``(aid, raw description) → description`` with the settings' overrides merged in.
    describe_timeout_s, health_interval_s : float
        Timeouts.
    loop_settings : LoopSettings
        Knobs of the real-time loop.
    step_hook : callable, optional
        Passed to the loop (tests slow it with it).
    """

    def __init__(
        self,
        session: zenoh.Session,
        instance: str,
        plant_keys: PlantKeys,
        diag_keys: DiagKeys,
        registry: Registry,
        lifecycle: Lifecycle,
        bus: EventBus,
        serve: tuple[str, ...] | list[str] = ("*",),
        describe: Callable[[str, Mapping[str, Any]], dict[str, Any]] = lambda a, d: dict(d),
        describe_timeout_s: float = 5.0,
        health_interval_s: float = 10.0,
        loop_settings: LoopSettings | None = None,
        step_hook: Callable[[CheckDriver], None] | None = None,
    ) -> None:
        self.session = session
        self.instance = instance
        self.pkeys = plant_keys
        self.dkeys = diag_keys
        self.registry = registry
        self.lifecycle = lifecycle
        self.bus = bus
        self.serve = tuple(serve)
        self._describe = describe
        self.describe_timeout_s = describe_timeout_s
        self.health_interval_s = health_interval_s
        self._events: queue.SimpleQueue[EngineEvent | None] = queue.SimpleQueue()
        self.loop = RealTimeLoop(
            session, plant_keys, self._events.put, loop_settings, step_hook=step_hook
        )
        self._ctl: queue.Queue[tuple[str, str] | None] = queue.Queue()
        self._queries: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decls: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self._pubs: dict[tuple[str, str], zenoh.Publisher] = {}
        self._pub_lock = threading.Lock()
        self._unsubscribe: list[Callable[[], None]] = []
        self.api_handlers: dict[str, Callable[[zenoh.Query], None]] = {}
        """Extra queryables ``diag/service/<instance>/api/<op>`` (the service's own API)."""
        self.when_durable: Callable[[str, Callable[[], None]], None] = lambda cid, fn: fn()
        """Calls its function once the result of a check is stored durably (the history's
        :meth:`~service.engine.history.History.when_recorded`): a result is published
        only then, so a crash never leaves a published result the store has not."""
        self.wait_accepted: Callable[[str], bool] = lambda cid: True
        """Returns once an accepted check is recorded (the history sets it)."""
        self.on_appeared: Callable[[str], None] = lambda aid: None
        """Called once the registry holds a newly present actuator (the fleet's ownership
        claims an actuator only then, so a check it accepts is never "unknown")."""
        self.answers: Callable[[str], bool] = lambda aid: True
        """Whether this instance speaks for an actuator (its check and latest-result
        queries, its health); in a fleet, :meth:`~service.engine.ownership.Ownership.answers`:
        the others keep silent, so one get reaches one instance's answer."""

    # ------------------------------------------------------------ lifetime
    def start(self) -> ZenohNode:
        s = self.session
        for name, target in (
            ("diag-dispatch", self._dispatch_loop),
            ("diag-control", self._control_loop),
            ("diag-queries", self._query_loop),
            ("diag-heartbeat", self._heartbeat_loop),
        ):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        self.loop.start()
        bus = self.bus
        self._unsubscribe += [
            bus.subscribe("live", self._on_live),
            bus.subscribe("check_finished", self._on_finished),
            bus.subscribe("health", self._on_health),
            bus.subscribe("check_queued", self._on_queued),
            bus.subscribe("check_started", self._on_started),
        ]
        self._decls.append(
            s.declare_queryable(self.dkeys.check_all(), lambda q: self._queries.put(("check", q)))
        )
        self._decls.append(
            s.declare_queryable(
                self.dkeys.result_latest_all(), lambda q: self._queries.put(("latest", q))
            )
        )
        if self.api_handlers:
            self._decls.append(
                s.declare_queryable(
                    self.dkeys.api_all(self.instance), lambda q: self._queries.put(("api", q))
                )
            )
        for sel in self.serve:
            self._decls.append(
                s.liveliness().declare_subscriber(
                    self.pkeys.tokens(sel), self._on_liveliness, history=True
                )
            )
        self._token = s.liveliness().declare_token(self.dkeys.service_token(self.instance))
        return self

    def close(
        self, timeout_s: float = 10.0, before_undeclare: Callable[[], None] | None = None
    ) -> None:
        """Abort the checks (with restore), stop the loop and threads, undeclare everything.

        ``before_undeclare`` runs once the checks have ended, before the instance's token
        goes (the service withdraws its leases there).
        """
        self.lifecycle.close(timeout_s=timeout_s)
        if before_undeclare is not None:
            try:
                before_undeclare()
            except Exception:
                log.exception("closing the ownership failed")
        self.loop.stop(timeout_s=2.0)
        self._stop.set()
        undeclare(self._token, *self._decls)
        self._token = None
        self._decls = []
        for un in self._unsubscribe:
            un()
        self._unsubscribe = []
        self._ctl.put(None)
        self._queries.put(None)
        self._events.put(None)
        for th in self._threads:
            th.join(2.0)
        self._threads = []
        with self._pub_lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        undeclare(*pubs)

    # ---------------------------------------------------------- dispatch
    def _dispatch_loop(self) -> None:
        get = self._events.get
        while True:
            ev = get()
            if ev is None:
                return
            try:
                self.lifecycle.on_engine_event(ev)
            except Exception:  # the dispatcher must survive anything
                log.exception("engine event %r failed", type(ev).__name__)

    # --------------------------------------------------------- publishing
    def _publisher(self, key: str, kind: str) -> zenoh.Publisher:
        with self._pub_lock:
            pub = self._pubs.get((key, kind))
            if pub is None:
                pub = self.session.declare_publisher(
                    key,
                    encoding=_JSON,
                    priority=zenoh.Priority.DATA,
                    congestion_control=(
                        zenoh.CongestionControl.DROP
                        if kind == "live"
                        else zenoh.CongestionControl.BLOCK
                    ),
                )
                self._pubs[(key, kind)] = pub
            return pub

    def publish(self, key: str, obj: Mapping[str, Any], kind: str = "state") -> None:
        try:
            self._publisher(key, kind).put(encode(obj))
        except (zenoh.ZError, RuntimeError, ValueError) as exc:
            log.warning("could not publish on %s: %s", key, exc)

    def _on_live(self, ev: LiveUpdate) -> None:
        self.publish(self.dkeys.live(ev.aid), ev.to_json(), kind="live")

    def _on_health(self, ev: HealthChanged) -> None:
        if self.answers(ev.aid):
            self.publish(self.dkeys.health(ev.aid), ev.health.to_json(ev.aid))

    def _on_queued(self, ev: CheckQueued) -> None:
        self.publish(
            self.dkeys.state(ev.aid),
            {"check_id": ev.check_id, "aid": ev.aid, "kind": ev.kind, "state": "queued",
             "position": ev.position, "time": ev.queued_at, "service": self.instance},
        )

    def _on_started(self, ev: CheckStarted) -> None:
        self.publish(
            self.dkeys.state(ev.aid),
            {"check_id": ev.check_id, "aid": ev.aid, "kind": ev.kind, "state": "running",
             "position": None, "time": ev.started_at, "service": self.instance},
        )

    def _on_finished(self, ev: CheckFinished) -> None:
        self.when_durable(ev.result.check_id, lambda: self._publish_finished(ev))

    def _publish_finished(self, ev: CheckFinished) -> None:
        r = ev.result
        self.publish(self.dkeys.result(r.aid), r.to_json())
        if r.kind == "homing" and r.outcome is Outcome.OK and r.offset_m is not None:
            self.publish(
                self.dkeys.offset(r.aid),
                {
                    "check_id": r.check_id,
                    "offset_m": r.offset_m,
                    "uncertainty_m": r.uncertainty_m,
                    "sensor_value_m": r.sensor_value_m,
                    "y_hat_m": r.y_hat_m,
                    # added fields (PROTOCOL.md allows them): the same in encoder counts
                    "resolution_m": r.resolution_m,
                    "offset_counts": r.offset_counts,
                    "home_offset_counts": r.home_offset_counts,
                },
            )
        self.publish(
            self.dkeys.state(r.aid),
            {"check_id": r.check_id, "aid": r.aid, "kind": r.kind, "state": "finished",
             "outcome": r.outcome.value, "position": None, "time": r.ended_at,
             "service": r.service or self.instance},
        )

    # --------------------------------------------------------- discovery
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
        self._ctl.put((kind, str(sample.key_expr)))

    def _control_loop(self) -> None:
        while True:
            item = self._ctl.get()
            if item is None:
                return
            try:
                self._on_token(*item)
            except Exception:
                log.exception("liveliness event %r failed", item)

    def _on_token(self, kind: str, key: str) -> None:
        aid = self.pkeys.aid_of_token(key)
        if aid is None:
            log.warning("ignoring liveliness token %r: not <plant>/<aid>", key)
            return
        if kind == "put":
            gen = self.registry.appeared(aid)
            if gen is None:
                return
            self.on_appeared(aid)
            log.info("actuator %s present; fetching its description", aid)
            self._start_fetch(aid, gen)
        else:
            active = self.registry.vanished(aid)
            log.info("actuator %s gone", aid)
            if active is not None:
                self.lifecycle.actuator_gone(
                    aid, active, f"actuator {aid} disappeared: its liveliness token {key} "
                    "was undeclared"
                )
            self.lifecycle.pump()

    def _start_fetch(self, aid: str, gen: int) -> None:
        threading.Thread(
            target=self._fetch, args=(aid, gen), name=f"describe-{aid}", daemon=True
        ).start()

    def refetch_if_needed(self, aid: str) -> None:
        """Retry a description that could not be fetched (called on a check request)."""
        gen = self.registry.refetch(aid)
        if gen is not None:
            self._start_fetch(aid, gen)

    def _fetch(self, aid: str, gen: int) -> None:
        desc: dict[str, Any] | None = None
        params = None
        error: str | None = None
        transient = False
        try:
            raw = fetch_description(self.session, self.pkeys, aid, self.describe_timeout_s)
            desc = self._describe(aid, raw)
            params = actuator_from_description(desc)
            if params.aid != aid:
                raise ParameterError(
                    f"description names actuator {params.aid!r}, token says {aid!r}"
                )
        except ParameterError as exc:
            error = f"bad actuator description: {exc}"
            desc = params = None
        except (LinkError, zenoh.ZError, RuntimeError) as exc:
            error = f"no actuator description: {exc}"
            desc, params, transient = None, None, True
        except Exception as exc:  # noqa: BLE001 - a description must not kill its fetch
            log.exception("actuator %s: its description could not be read", aid)
            error = f"bad actuator description: {type(exc).__name__}: {exc}"[:500]
            desc = params = None
        rec = self.registry.described(aid, gen, desc, params, error, transient)
        if rec is None:
            return
        if error is not None:
            log.warning("actuator %s: %s", aid, error)
        h = policy.after_description(rec.health, error, transient)
        if h is not None:
            if self.registry.set_health(aid, h, time.monotonic()):
                self.bus.publish(HealthChanged(aid, h))
        elif rec.health_sent == float("-inf"):
            if self.registry.set_health(aid, rec.health, time.monotonic()):
                self.bus.publish(HealthChanged(aid, rec.health))
        self.lifecycle.pump()

    # ------------------------------------------------------------ queries
    def _query_loop(self) -> None:
        while True:
            item = self._queries.get()
            if item is None:
                return
            what, q = item
            del item  # the query is finalised when its last reference goes
            try:
                with q:
                    if what == "check":
                        self._answer_check(q)
                    elif what == "latest":
                        self._answer_latest(q)
                    else:
                        self._answer_api(q)
            except Exception:
                log.exception("query %s failed", what)
            del q

    def reply_err(self, q: zenoh.Query, obj: Mapping[str, Any]) -> None:
        q.reply_err(encode(obj), encoding=_JSON)

    def _answer_check(self, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        aid = self.dkeys.aid_of(key, "check")
        if aid is None:
            if self.answers(key):
                self.reply_err(
                    q, {"error": "bad_aid", "reason": f"{key}: a check needs one actuator id"}
                )
            return
        if not self.answers(aid):
            return  # another instance of the fleet answers for it
        kind = q.parameters.get("kind")
        self.refetch_if_needed(aid)
        try:
            rec = self.lifecycle.request(aid, kind if kind is not None else "", source="zenoh")
        except CheckRefused as exc:
            self.reply_err(q, {**exc.to_json(), "aid": aid})
            return
        self.wait_accepted(rec.check_id)
        q.reply(
            key,
            encode(
                {
                    "check_id": rec.check_id,
                    "state": "queued",
                    "aid": aid,
                    "kind": kind,
                    "position": self.lifecycle.queue_position(rec.check_id),
                }
            ),
            encoding=_JSON,
        )

    def _answer_latest(self, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        aid = self.dkeys.aid_of(key, "result/latest")
        if aid is None and not any(c in key for c in "*$"):
            if self.answers(key):  # one key, but not an actuator id: refused as a check is
                self.reply_err(
                    q, {"error": "bad_aid", "reason": f"{key}: not an actuator id"}
                )
            return
        statuses = self.registry.statuses()
        if aid is not None:
            if not self.answers(aid):
                return
            st = statuses.get(aid)
            latest = {aid: st.latest} if st is not None and st.latest is not None else {}
        else:
            ke = zenoh.KeyExpr(key)
            latest = {
                a: st.latest
                for a, st in statuses.items()
                if st.latest is not None and ke.intersects(self.dkeys.result_latest(a))
                and self.answers(a)
            }
        if aid is not None and not latest:
            self.reply_err(
                q, {"error": "no_result", "reason": f"no check has finished on {aid!r} yet",
                    "aid": aid}
            )
            return
        for a, res in latest.items():
            if res is not None:
                q.reply(self.dkeys.result_latest(a), encode(res.to_json()), encoding=_JSON)

    def _answer_api(self, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        # diag/service/<this instance or *>/api/<op>: a wildcard get fans out to the fleet
        head = f"{self.dkeys.prefix}/service/"
        parts = key[len(head):].split("/", 2) if key.startswith(head) else []
        op = parts[2] if len(parts) == 3 and parts[1] == "api" else ""
        handler = self.api_handlers.get(op)
        if handler is None:
            self.reply_err(q, {"error": "unknown_operation", "reason": f"no operation {op!r}",
                               "instance": self.instance})
            return
        handler(q)

    # ----------------------------------------------------------- heartbeat
    def _heartbeat_loop(self) -> None:
        period = self.health_interval_s
        while not self._stop.wait(min(1.0, period / 4.0)):
            stalled = self.loop.wedged_for()
            if stalled is not None:
                self.lifecycle.end_wedged(
                    f"internal error: the real-time loop has not turned for {stalled:.1f} s "
                    "(the adapter took the valves back after its silence bound)"
                )
            now = time.monotonic()
            due: list[tuple[str, Health]] = []
            with self.registry.lock:
                for a in self.registry.records():
                    if a.present and now - a.health_sent >= period and self.answers(a.aid):
                        a.health_sent = now
                        due.append((a.aid, a.health))
            for aid, h in due:
                self.publish(self.dkeys.health(aid), h.to_json(aid))


def now_iso() -> str:
    return iso_utc(datetime.now(UTC))
