"""What the REST API needs from the diagnostics service: a small Protocol.

The API never touches Zenoh. It talks to a :class:`ServiceFacade`; the Zenoh
service (:class:`service.diag_service.DiagService`) is adapted to it by
:class:`DiagServiceFacade` below, and tests may use an in-memory one. Errors are
typed so that the API maps each to one status code::

    FacadeError
     ├── UnknownActuator       404  actuator_not_found
     ├── UnknownCheck          404  check_not_found
     ├── ActuatorNotPresent    503  actuator_not_present
     ├── ServiceUnavailable    503  service_unavailable
     ├── CheckAlreadyRunning   409  check_already_running
     └── CheckNotApplicable    422  check_not_applicable

Every callback of a listener or a live subscription may come from any thread.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

from ..core.params import ActuatorParams
from ..protocol.handles import undeclare

if TYPE_CHECKING:
    import zenoh

    from ..diag_service import ActuatorStatus as ServiceActuatorStatus
    from ..diag_service import DiagService

__all__ = [
    "HEALTH_NAMES",
    "FacadeError",
    "UnknownActuator",
    "UnknownCheck",
    "ActuatorNotPresent",
    "ServiceUnavailable",
    "CheckAlreadyRunning",
    "CheckNotApplicable",
    "ActuatorStatus",
    "CheckStatus",
    "Readiness",
    "LatencyStats",
    "ServiceMetrics",
    "CheckListener",
    "LiveSample",
    "Unsubscribe",
    "ServiceFacade",
    "DiagServiceFacade",
]

log = logging.getLogger(__name__)

HEALTH_NAMES = ("NORMAL", "FAILURE", "CHECK_FUNCTION", "OFF_SPEC", "MAINTENANCE_REQUIRED")
"""OPC UA ``DeviceHealthEnumeration`` names (NAMUR NE 107), PROTOCOL.md."""

CheckState = Literal["queued", "running", "finished"]
LiveSample = Mapping[str, Any]
"""A ``diag/<aid>/live`` payload: check_id, t, y_hat, criterion, force_n, p_t (+ extras)."""
Unsubscribe = Callable[[], None]


class FacadeError(Exception):
    """Base of the service's refusals; ``code`` is the API's machine-readable code.

    A subclass fixes the HTTP status; ``code`` may be refined per instance
    (``CheckNotApplicable(..., code="wrong_sensor")``).
    """

    code = "service_error"

    def __init__(self, message: str, *, code: str | None = None, **details: Any) -> None:
        super().__init__(message)
        self.message = message
        self.details = details
        if code is not None:
            self.code = code


class UnknownActuator(FacadeError):
    """No actuator of that id has ever been seen."""

    code = "actuator_not_found"


class UnknownCheck(FacadeError):
    """No check of that id is known (to the service; the API also asks the store)."""

    code = "check_not_found"


class ActuatorNotPresent(FacadeError):
    """The actuator is known but its adapter is not there now (no liveliness token)."""

    code = "actuator_not_present"


class ServiceUnavailable(FacadeError):
    """The service cannot take checks now (starting, shutting down, disconnected)."""

    code = "service_unavailable"


class CheckAlreadyRunning(FacadeError):
    """A check of that actuator is queued or running; ``details['check_id']`` names it."""

    code = "check_already_running"


class CheckNotApplicable(FacadeError):
    """The kind does not suit the actuator (homing needs an incremental sensor)."""

    code = "check_not_applicable"


@dataclass(frozen=True)
class ActuatorStatus:
    """One actuator as the service sees it now."""

    aid: str
    present: bool
    health: str
    """One of :data:`HEALTH_NAMES`."""
    health_reason: str = ""
    sensor_kind: str | None = None
    active_check_id: str | None = None
    last_result: Mapping[str, Any] | None = None
    """The latest result object the service holds (None: ask the store)."""
    description: Mapping[str, Any] | None = None
    """The ``plant/<aid>/info`` reply, when the service has it."""


@dataclass(frozen=True)
class CheckStatus:
    """A check the service knows (running, or finished and still held in memory)."""

    check_id: str
    aid: str
    kind: str
    state: CheckState
    started_at: str
    """UTC ISO 8601."""
    phase: str | None = None
    ended_at: str | None = None
    result: Mapping[str, Any] | None = None
    """The PROTOCOL.md result object once finished."""


@dataclass(frozen=True)
class Readiness:
    """Can the service do its job? ``reasons`` say why not."""

    ready: bool
    reasons: Sequence[str] = ()
    details: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class LatencyStats:
    """A histogram of the control loop's latency (pressure sample in → command out)."""

    buckets_s: Sequence[float]
    """Upper bounds, increasing, without +Inf."""
    cumulative_counts: Sequence[int]
    """Samples at or below each bound (same length as ``buckets_s``)."""
    count: int
    sum_s: float


@dataclass(frozen=True)
class ServiceMetrics:
    """Counters the service keeps (exposed at ``/metrics``)."""

    active_checks: int
    dropped_payloads: Mapping[str, int] = field(default_factory=dict)
    """Per ``"<key>|<reason>"``, payloads received and dropped (PROTOCOL.md)."""
    loop_latency: LatencyStats | None = None
    actuators_present: int = 0


@runtime_checkable
class CheckListener(Protocol):
    """Told when a check starts and ends, whoever started it (API, schedule, Zenoh)."""

    def check_started(self, status: CheckStatus) -> None:
        """A check was accepted (state queued or running)."""
        ...

    def check_finished(
        self, result: Mapping[str, Any], trace: Mapping[str, Sequence[float]] | None
    ) -> None:
        """A check ended, whatever the outcome: its result object and its full trace."""
        ...


@runtime_checkable
class ServiceFacade(Protocol):
    """The diagnostics service, as the REST API uses it."""

    def list_actuators(self) -> Sequence[ActuatorStatus]:
        """Every actuator seen since start, present or not."""
        ...

    def get_actuator(self, aid: str) -> ActuatorStatus:
        """One actuator, or :class:`UnknownActuator`."""
        ...

    def start_check(self, aid: str, kind: str) -> str:
        """Queue a check and return its id.

        Raises :class:`UnknownActuator`, :class:`ActuatorNotPresent`,
        :class:`CheckAlreadyRunning` or :class:`CheckNotApplicable`.
        """
        ...

    def get_check(self, check_id: str) -> CheckStatus | None:
        """A check the service holds in memory, or None."""
        ...

    def get_trace(self, check_id: str) -> Mapping[str, Sequence[float]] | None:
        """The full trace of a check held in memory (None: not held)."""
        ...

    def subscribe_live(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[Mapping[str, Any]], None],
    ) -> Unsubscribe:
        """Receive a running check's live samples, then its result once.

        If the check has already ended, ``on_end`` is called at once. Raises
        :class:`UnknownCheck` if the service does not hold the check.
        """
        ...

    def readiness(self) -> Readiness:
        """Is the service connected and able to run checks?"""
        ...

    def set_calibration(
        self, aid: str, version: int | None, data: Mapping[str, Any] | None
    ) -> None:
        """Apply calibration ``version`` (``data``) to ``aid``'s next checks; None removes it."""
        ...

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        """The parsed description of ``aid``, once fetched."""
        ...

    def metrics(self) -> ServiceMetrics:
        """Counters for ``/metrics``."""
        ...

    def add_listener(self, listener: CheckListener) -> None:
        """Register a listener for every check's start and end."""
        ...


# ------------------------------------------------------------------ adapter
_LIVE_TO_TRACE = (
    ("t", "t"),
    ("y_hat", "y_hat"),
    ("criterion", "criterion_n"),
    ("force_n", "force_n"),
    ("p_t", "p_t"),
    ("p_p", "p_p"),
    ("p_n", "p_n"),
)
"""Live payload field → trace column (the live stream is the trace the API keeps)."""
_KIND_FOR_SENSOR = {"incremental": "homing", "absolute": "self_check"}


@dataclass
class _Tracked:
    check_id: str
    aid: str
    kind: str
    started_at: str
    phase: str | None = None
    result: Mapping[str, Any] | None = None
    trace: dict[str, list[float]] = field(default_factory=dict)
    subscribers: list[tuple[Callable[[LiveSample], None], Callable[[Mapping[str, Any]], None]]] = (
        field(default_factory=list)
    )
    announced: bool = False

    def status(self) -> CheckStatus:
        res = self.result
        return CheckStatus(
            check_id=self.check_id,
            aid=self.aid,
            kind=self.kind,
            state="finished" if res is not None else "running",
            started_at=self.started_at,
            phase=None if res is not None else self.phase,
            ended_at=str(res.get("ended_at")) if res is not None else None,
            result=res,
        )


class DiagServiceFacade:
    """:class:`ServiceFacade` over the Zenoh :class:`~service.diag_service.DiagService`.

    Mapping:

    * actuators — ``DiagService.actuators()`` (presence from liveliness, health,
      sensor kind once the description is parsed, latest result);
    * ``start_check`` — ``DiagService.start_check``; its ``CheckRefused`` codes
      map to the typed errors (``unknown_actuator`` → 404, ``absent`` → 503,
      ``busy`` → 409, ``wrong_sensor``/``bad_description``/``bad_kind``/``bad_aid``
      → 422, ``shutting_down`` and anything else → 503);
    * live samples — a subscriber on ``<diag>/*/live`` on the service's own
      session (PROTOCOL.md's live stream, at most 50 Hz); they are also kept as
      the check's trace (``t``, ``y_hat``, ``criterion_n``, ``force_n``,
      ``p_t``, and ``p_p``/``p_n`` when the service sends them);
    * results — ``DiagService.add_result_listener`` (a listener call that also
      passes the check's full trace replaces the live-sample trace); a check started by someone
      else (a Zenoh get on ``diag/<aid>/check``) is announced when its first live
      sample or its result arrives;
    * readiness — the session is open; metrics — the service's drop counters.

    Zenoh callbacks and the service's threads only queue; one dispatcher thread
    updates the state and calls listeners and subscribers, in arrival order.
    """

    def __init__(self, svc: DiagService, keep_finished: int = 64) -> None:
        self.svc = svc
        self.keep_finished = keep_finished
        self._lock = threading.Lock()
        self._checks: dict[str, _Tracked] = {}
        self._finished: deque[str] = deque()
        self._listeners: list[CheckListener] = []
        self._events: queue.Queue[tuple[str, Any] | None] = queue.Queue()
        self._closed = False
        prefix = svc.dkeys.prefix
        self._live_prefix, self._live_suffix = prefix + "/", "/live"
        self._sub = svc.session.declare_subscriber(f"{prefix}/*/live", self._on_live_sample)
        svc.add_result_listener(self._on_result)
        self._thread = threading.Thread(target=self._dispatch, name="api-facade", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop listening (the service itself is not closed)."""
        if self._closed:
            return
        self._closed = True
        self.svc.remove_result_listener(self._on_result)
        undeclare(self._sub)
        self._events.put(None)
        self._thread.join(5.0)

    def __enter__(self) -> DiagServiceFacade:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------- inputs
    def _on_live_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            obj = json.loads(bytes(sample.payload.to_bytes()))
        except ValueError:
            return
        if isinstance(obj, dict) and key.startswith(self._live_prefix):
            self._events.put(("live", (key[len(self._live_prefix) : -len(self._live_suffix)], obj)))

    def _on_result(
        self, result: Mapping[str, Any], trace: Mapping[str, Sequence[float]] | None = None
    ) -> None:
        """The service's result listener; a full trace, when given, replaces the live one."""
        full = {k: list(v) for k, v in trace.items()} if trace else None
        self._events.put(("result", (dict(result), full)))

    def _dispatch(self) -> None:
        while True:
            item = self._events.get()
            if item is None:
                return
            try:
                what, body = item
                if what == "live":
                    self._handle_live(*body)
                elif what == "result":
                    self._handle_result(*body)
                elif what == "started":
                    self._announce(body)
            except Exception:
                log.exception("facade event %s failed", item[0])

    def _track(self, check_id: str, aid: str, kind: str | None, started_at: str) -> _Tracked:
        with self._lock:
            t = self._checks.get(check_id)
            if t is None:
                if kind is None:
                    st = self.svc.actuators().get(aid)
                    sensor = st.sensor_kind if st is not None else None
                    kind = _KIND_FOR_SENSOR.get(sensor or "", "?")
                t = _Tracked(check_id, aid, kind, started_at)
                self._checks[check_id] = t
            return t

    def _announce(self, t: _Tracked) -> None:
        with self._lock:
            if t.announced:
                return
            t.announced = True
            listeners = list(self._listeners)
            status = t.status()
        running = CheckStatus(status.check_id, status.aid, status.kind, "running", t.started_at)
        for listener in listeners:
            try:
                listener.check_started(running)
            except Exception:
                log.exception("check listener failed")

    def _handle_live(self, aid: str, obj: Mapping[str, Any]) -> None:
        check_id = obj.get("check_id")
        if not isinstance(check_id, str):
            return
        t = self._track(check_id, aid, None, _now_iso())
        self._announce(t)
        with self._lock:
            if t.result is not None:
                return
            phase = obj.get("phase")
            t.phase = phase if isinstance(phase, str) else t.phase
            for src, col in _LIVE_TO_TRACE:
                if src in obj:
                    v = obj.get(src)
                    t.trace.setdefault(col, []).append(
                        float(v) if isinstance(v, (int, float)) else math.nan
                    )
            subs = list(t.subscribers)
        for on_sample, _ in subs:
            try:
                on_sample(obj)
            except Exception:
                log.exception("live subscriber failed")

    def _handle_result(
        self, result: Mapping[str, Any], full: dict[str, list[float]] | None
    ) -> None:
        check_id = str(result.get("check_id"))
        t = self._track(
            check_id,
            str(result.get("aid")),
            str(result.get("kind")),
            str(result.get("started_at") or _now_iso()),
        )
        self._announce(t)
        with self._lock:
            t.result = result
            t.phase = None
            subs, t.subscribers = t.subscribers, []
            listeners = list(self._listeners)
            if full:
                t.trace = full
            trace = {k: list(v) for k, v in t.trace.items()}
            self._finished.append(check_id)
            while len(self._finished) > self.keep_finished:
                self._checks.pop(self._finished.popleft(), None)
        for listener in listeners:
            try:
                listener.check_finished(result, trace or None)
            except Exception:
                log.exception("check listener failed")
        for _, on_end in subs:
            try:
                on_end(result)
            except Exception:
                log.exception("live subscriber failed")

    # -------------------------------------------------------------- facade
    def _status(self, st: ServiceActuatorStatus) -> ActuatorStatus:
        return ActuatorStatus(
            aid=st.aid,
            present=st.present,
            health=st.health.status,
            health_reason=st.health.reason,
            sensor_kind=st.sensor_kind,
            active_check_id=st.active_check,
            last_result=st.latest_result,
        )

    def list_actuators(self) -> Sequence[ActuatorStatus]:
        """Every actuator the service has seen."""
        return [self._status(st) for _, st in sorted(self.svc.actuators().items())]

    def get_actuator(self, aid: str) -> ActuatorStatus:
        """One actuator, or :class:`UnknownActuator`."""
        st = self.svc.actuators().get(aid)
        if st is None:
            raise UnknownActuator(f"no actuator {aid!r} has been seen", aid=aid)
        return self._status(st)

    def start_check(self, aid: str, kind: str) -> str:
        """``DiagService.start_check`` with its refusals typed."""
        from ..diag_service import CheckRefused

        try:
            check_id = str(self.svc.start_check(aid, kind))
        except CheckRefused as exc:
            raise _refusal(exc.code, exc.reason, aid, self.svc) from None
        t = self._track(check_id, aid, kind, _now_iso())
        self._events.put(("started", t))
        return check_id

    def get_check(self, check_id: str) -> CheckStatus | None:
        """A check followed since start, or one the service still holds the result of."""
        with self._lock:
            t = self._checks.get(check_id)
            if t is not None:
                return t.status()
        res = self.svc.result(check_id)
        if res is None:
            return None
        return CheckStatus(
            check_id=check_id,
            aid=str(res.get("aid")),
            kind=str(res.get("kind")),
            state="finished",
            started_at=str(res.get("started_at")),
            ended_at=str(res.get("ended_at")),
            result=res,
        )

    def get_trace(self, check_id: str) -> Mapping[str, Sequence[float]] | None:
        """The live samples of a check seen by this facade."""
        with self._lock:
            t = self._checks.get(check_id)
            return {k: list(v) for k, v in t.trace.items()} if t is not None and t.trace else None

    def subscribe_live(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[Mapping[str, Any]], None],
    ) -> Unsubscribe:
        """Follow a running check; a finished one calls ``on_end`` at once."""
        entry = (on_sample, on_end)
        with self._lock:
            t = self._checks.get(check_id)
            done = t.result if t is not None else None
            if t is not None and done is None:
                t.subscribers.append(entry)
        if t is None:
            res = self.svc.result(check_id)
            if res is None:
                raise UnknownCheck(f"no check {check_id!r}", check_id=check_id)
            on_end(res)
        elif done is not None:
            on_end(done)

        def unsubscribe() -> None:
            with self._lock:
                if t is not None and entry in t.subscribers:
                    t.subscribers.remove(entry)

        return unsubscribe

    def set_calibration(
        self, aid: str, version: int | None, data: Mapping[str, Any] | None
    ) -> None:
        """Hand a stored calibration to the service (it validates the record)."""
        self.svc.set_calibration(aid, version, data)

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        return self.svc.actuator_params(aid)

    def readiness(self) -> Readiness:
        """Ready while the service's Zenoh session is open."""
        try:
            _ = self.svc.session
        except RuntimeError as exc:
            return Readiness(False, (f"zenoh session: {exc}",))
        acts = self.svc.actuators()
        return Readiness(
            True,
            (),
            {
                "instance": self.svc.settings.instance,
                "actuators_known": len(acts),
                "actuators_present": sum(1 for a in acts.values() if a.present),
            },
        )

    def metrics(self) -> ServiceMetrics:
        """Active checks, actuators present, payloads dropped by the service's links."""
        acts = self.svc.actuators()
        return ServiceMetrics(
            active_checks=sum(1 for a in acts.values() if a.active_check is not None),
            dropped_payloads=dict(self.svc.drops.snapshot()),
            actuators_present=sum(1 for a in acts.values() if a.present),
        )

    def add_listener(self, listener: CheckListener) -> None:
        """Register a listener for every check's start and end."""
        with self._lock:
            self._listeners.append(listener)


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _refusal(code: str, reason: str, aid: str, svc: DiagService) -> FacadeError:
    if code == "unknown_actuator":
        return UnknownActuator(reason, aid=aid)
    if code == "absent":
        return ActuatorNotPresent(reason, aid=aid)
    if code == "busy":
        st = svc.actuators().get(aid)
        active = st.active_check if st is not None else None
        return CheckAlreadyRunning(reason, aid=aid, check_id=active)
    if code in ("wrong_sensor", "bad_description", "bad_kind", "bad_aid"):
        return CheckNotApplicable(reason, code=code, aid=aid)
    return ServiceUnavailable(reason, code=code, aid=aid)
