"""The networked diagnostics service: one process, one Zenoh session, many actuators.

:class:`DiagService` speaks PROTOCOL.md's service side:

* declares the liveliness token ``diag/service/<instance>``;
* follows actuators coming and going with a liveliness subscriber on ``plant/*``
  (with history), fetches each one's description from ``plant/<aid>/info``
  and caches its parsed parameters (with the settings' overrides merged in);
* serves ``diag/<aid>/check`` (``?kind=homing|self_check``): it answers
  ``{"check_id", "state": "queued"}`` or an error reply saying why not, and runs
  the check in its own worker thread through a :class:`~service.transport.zenoh_link.ZenohLink`
  and :func:`service.runner.run_check`; checks on different actuators are independent;
* publishes ``diag/<aid>/live`` (at most 50 Hz), ``diag/<aid>/result``,
  ``diag/<aid>/offset`` (successful homing only) and ``diag/<aid>/health``
  (on every change and at least every ``health_interval_s``), and serves
  ``diag/<aid>/result/latest``.

Health (OPC UA ``DeviceHealthEnumeration`` / NAMUR NE 107), per actuator:

========================  ==========================================================
``NORMAL``                discovered and not yet checked, or the last check was ok
``CHECK_FUNCTION``        a check is driving the valves (from its first command)
``FAILURE``               a self-check found the absolute sensor wrong (fault): the
                          sensor's claim of y is off by more than the 95 % uncertainty
                          plus the tolerance, so its signal is invalid now (NE 107 F),
                          not merely degrading (M)
``MAINTENANCE_REQUIRED``  the check cannot be run on this actuator: its description is
                          invalid, or ``maintenance_after_aborts`` checks in a row
                          aborted after driving the valves (force bound, motion,
                          no convergence ...: the stated parameters need attention)
``OFF_SPEC``              not used by this service
========================  ==========================================================

An aborted check leaves the status as it was before the check (it measured
nothing), with the abort in the reason. An actuator whose liveliness token
disappears mid-check aborts that check (the valves are released). On
:meth:`DiagService.close` active checks are aborted and released, tokens and
declarations undeclared, and the session closed.

Threads: Zenoh callbacks only put into queues. A control thread handles
liveliness changes, a query thread answers the queryables, a heartbeat thread
republishes health, and each check has a worker thread.
"""

from __future__ import annotations

import contextlib
import inspect
import json
import logging
import math
import queue
import sys
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal

import zenoh

from .core.calibration import Calibration, apply_calibration, calibration_from_dict
from .core.check import CheckConfig, CheckReport, StandstillCheck
from .core.errors import ParameterError
from .core.params import ActuatorParams, actuator_from_description
from .core.types import CheckKind, Outcome
from .protocol import DropCounter, encode
from .protocol.handles import undeclare
from .protocol.keys import AID_RE
from .runner import run_check
from .service_settings import ServiceSettings
from .transport.zenoh_link import LinkError, ZenohLink, fetch_description

__all__ = [
    "DiagService",
    "CheckRefused",
    "HealthStatus",
    "Health",
    "ActuatorStatus",
    "CHECK_KINDS",
    "report_to_result",
]

log = logging.getLogger(__name__)

HealthStatus = Literal["NORMAL", "FAILURE", "CHECK_FUNCTION", "OFF_SPEC", "MAINTENANCE_REQUIRED"]
CHECK_KINDS: tuple[CheckKind, ...] = ("homing", "self_check")
_REQUIRED_SENSOR = {"homing": "incremental", "self_check": "absolute"}


class CheckRefused(Exception):
    """A check could not be started.

    Parameters
    ----------
    code : str
        Machine-readable reason: ``bad_kind``, ``bad_aid``, ``unknown_actuator``,
        ``absent``, ``busy``, ``bad_description``, ``wrong_sensor``, ``shutting_down``.
    reason : str
        The reason in words.
    """

    def __init__(self, code: str, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


@dataclass(frozen=True)
class Health:
    """One ``diag/<aid>/health`` message."""

    status: HealthStatus
    reason: str
    check_id: str | None = None

    def payload(self, aid: str) -> dict[str, Any]:
        """The PROTOCOL.md payload (plus ``aid`` and ``time``)."""
        return {
            "status": self.status,
            "reason": self.reason,
            "check_id": self.check_id,
            "aid": aid,
            "time": _iso(datetime.now(UTC)),
        }


@dataclass(frozen=True)
class ActuatorStatus:
    """A snapshot of one actuator as the service knows it."""

    aid: str
    present: bool
    described: bool
    description_error: str | None
    sensor_kind: str | None
    health: Health
    active_check: str | None
    latest_result: dict[str, Any] | None


@dataclass
class _Active:
    check_id: str
    kind: CheckKind
    link: ZenohLink
    started_at: datetime
    pre_health: Health
    thread: threading.Thread | None = None
    drove: bool = False
    last_live_t: float = -math.inf
    calibration_version: int | None = None


@dataclass
class _Actuator:
    aid: str
    present: bool = False
    generation: int = 0
    description: dict[str, Any] | None = None
    params: ActuatorParams | None = None
    description_error: str | None = None
    transient_error: bool = False
    fetched: threading.Event = field(default_factory=threading.Event)
    health: Health = field(default_factory=lambda: Health("NORMAL", "discovered; not checked yet"))
    health_sent: float = -math.inf
    active: _Active | None = None
    latest: dict[str, Any] | None = None
    aborts_in_a_row: int = 0


def _takes_trace(fn: Callable[..., None]) -> bool:
    """A result listener with a second positional parameter also gets the full trace."""
    try:
        params = [
            p
            for p in inspect.signature(fn).parameters.values()
            if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.VAR_POSITIONAL)
        ]
    except (TypeError, ValueError):
        return False
    return len(params) >= 2 or any(p.kind is p.VAR_POSITIONAL for p in params)


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _finite(v: float | None) -> float | None:
    return v if v is not None and math.isfinite(v) else None


def report_to_result(
    report: CheckReport,
    started_at: datetime,
    ended_at: datetime,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The PROTOCOL.md result object of a check report.

    Parameters
    ----------
    report : CheckReport
        What the check found.
    started_at, ended_at : datetime
        Wall-clock start and end (written as UTC ISO 8601).
    extra : mapping, optional
        Extension fields added to the object.

    Returns
    -------
    dict
        JSON-ready; non-finite numbers become null.
    """
    incremental = report.sensor_kind == "incremental"
    out: dict[str, Any] = {
        "check_id": report.check_id,
        "aid": report.aid,
        "kind": report.kind,
        "outcome": report.outcome.value,
        "reason": report.reason,
        "y_hat_m": _finite(report.y_hat_m),
        "uncertainty_m": _finite(report.uncertainty_m),
        "sensor_kind": report.sensor_kind,
        "sensor_value_m": _finite(report.sensor_value_m),
        "offset_m": _finite(report.offset_m) if incremental else None,
        "residual_m": None if incremental else _finite(report.residual_m),
        "max_abs_force_n": _finite(report.max_abs_force_n),
        "max_displacement_m": _finite(report.max_displacement_m),
        "duration_s": _finite(report.duration_s),
        "started_at": _iso(started_at),
        "ended_at": _iso(ended_at),
        "converged_at_s": _finite(report.converged_at_s),
        "counters": dict(report.counters),
    }
    if extra:
        out.update(extra)
    return out


ResultListener = Callable[..., None]
"""Called with the result object, and also with the full trace if it takes two arguments."""


class DiagService:
    """The diagnostics service over one Zenoh session (module docstring).

    Parameters
    ----------
    zenoh_config : zenoh.Config
        Session configuration (see :mod:`service.protocol.zenoh_config`).
    settings : ServiceSettings, optional
        Prefixes, served actuators, overrides, check defaults.
    check_config : CheckConfig, optional
        Overrides ``settings.check_config()`` (tests, benchmarks).

    Examples
    --------
    ::

        with DiagService(build_config(opts), settings) as svc:
            check_id = svc.start_check("press-7", "homing")
            result = svc.wait_result(check_id, timeout_s=30)
    """

    def __init__(
        self,
        zenoh_config: zenoh.Config,
        settings: ServiceSettings | None = None,
        check_config: CheckConfig | None = None,
    ) -> None:
        self.settings = settings or ServiceSettings()
        self._zconf = zenoh_config
        self.config = check_config or self.settings.check_config()
        self.pkeys = self.settings.plant_keys
        self.dkeys = self.settings.diag_keys
        self._session: zenoh.Session | None = None
        self._stack = contextlib.ExitStack()
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._actuators: dict[str, _Actuator] = {}
        self._results: dict[str, dict[str, Any]] = {}
        self._listeners: list[ResultListener] = []
        self._ctl: queue.Queue[tuple[str, str] | None] = queue.Queue()
        self._queries: queue.Queue[tuple[str, zenoh.Query] | None] = queue.Queue()
        self._stop = threading.Event()
        self._closing = False
        self._threads: list[threading.Thread] = []
        self._decls: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self._pubs: dict[tuple[str, str], zenoh.Publisher] = {}
        self._calibrations: dict[str, tuple[int, Calibration]] = {}
        self.drops = DropCounter()
        """Every payload dropped by any of the service's links, per key and reason."""

    # ------------------------------------------------------------- lifetime
    @property
    def session(self) -> zenoh.Session:
        """The open session (raises if the service is not started)."""
        if self._session is None:
            raise RuntimeError("the service is not started")
        return self._session

    def start(self) -> DiagService:
        """Open the session, declare the token, queryables and subscribers, start the threads."""
        if self._session is not None:
            return self
        self._stack = contextlib.ExitStack()
        if self.settings.switch_interval_s is not None:
            self._stack.callback(sys.setswitchinterval, sys.getswitchinterval())
            sys.setswitchinterval(self.settings.switch_interval_s)
        self._session = self._stack.enter_context(zenoh.open(self._zconf))
        try:
            s = self._session
            for name, target in (
                ("diag-control", self._control_loop),
                ("diag-queries", self._query_loop),
                ("diag-heartbeat", self._heartbeat_loop),
            ):
                th = threading.Thread(target=target, name=name, daemon=True)
                th.start()
                self._threads.append(th)
            self._decls.append(
                s.declare_queryable(
                    self.dkeys.check_all(), lambda q: self._queries.put(("check", q))
                )
            )
            self._decls.append(
                s.declare_queryable(
                    self.dkeys.result_latest_all(), lambda q: self._queries.put(("latest", q))
                )
            )
            for sel in self.settings.serve:
                self._decls.append(
                    s.liveliness().declare_subscriber(
                        self.pkeys.tokens(sel), self._on_liveliness, history=True
                    )
                )
            self._token = s.liveliness().declare_token(
                self.dkeys.service_token(self.settings.instance)
            )
        except Exception:
            self.close()
            raise
        log.info("diagnostics service %s started", self.settings.instance)
        return self

    def close(self, timeout_s: float = 10.0) -> None:
        """Abort active checks (their valves are released), undeclare everything, close.

        Parameters
        ----------
        timeout_s : float, s
            How long to wait for the check workers to finish.
        """
        with self._lock:
            if self._closing and self._session is None:
                return
            self._closing = True
            workers = []
            for a in self._actuators.values():
                if a.active is not None:
                    a.active.link.interrupt("service shutting down")
                    if a.active.thread is not None:
                        workers.append(a.active.thread)
        deadline = time.monotonic() + timeout_s
        for th in workers:
            th.join(max(0.0, deadline - time.monotonic()))
        self._stop.set()
        undeclare(self._token, *self._decls)
        self._token = None
        self._decls = []
        self._ctl.put(None)
        self._queries.put(None)
        for th in self._threads:
            th.join(2.0)
        self._threads = []
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        undeclare(*pubs)
        self._session = None
        self._stack.close()  # closes the session
        log.info("diagnostics service %s closed", self.settings.instance)

    def __enter__(self) -> DiagService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------- public API
    def add_result_listener(self, listener: ResultListener) -> None:
        """Call ``listener(result)`` (in the check's worker thread) after every check."""
        with self._lock:
            self._listeners.append(listener)

    def remove_result_listener(self, listener: ResultListener) -> None:
        """Stop calling ``listener``."""
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def actuators(self) -> dict[str, ActuatorStatus]:
        """A snapshot of every actuator seen since the start."""
        with self._lock:
            return {aid: self._status(a) for aid, a in self._actuators.items()}

    def _status(self, a: _Actuator) -> ActuatorStatus:
        return ActuatorStatus(
            aid=a.aid,
            present=a.present,
            described=a.params is not None,
            description_error=a.description_error,
            sensor_kind=a.params.position_sensor.kind if a.params is not None else None,
            health=a.health,
            active_check=a.active.check_id if a.active is not None else None,
            latest_result=a.latest,
        )

    def latest_result(self, aid: str) -> dict[str, Any] | None:
        """The latest result of ``aid`` or None."""
        with self._lock:
            a = self._actuators.get(aid)
            return a.latest if a is not None else None

    def result(self, check_id: str) -> dict[str, Any] | None:
        """The result of a finished check, or None."""
        with self._lock:
            return self._results.get(check_id)

    def wait_result(self, check_id: str, timeout_s: float) -> dict[str, Any] | None:
        """Wait for the result of ``check_id``; None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while check_id not in self._results:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._changed.wait(left)
            return self._results[check_id]

    def wait_actuator(
        self, aid: str, timeout_s: float, present: bool = True, described: bool = True
    ) -> bool:
        """Wait until ``aid`` is present (and described), or absent if ``present`` is False."""
        deadline = time.monotonic() + timeout_s

        def ok() -> bool:
            a = self._actuators.get(aid)
            if not present:
                return a is None or not a.present
            if a is None or not a.present:
                return False
            return (not described) or a.params is not None

        with self._changed:
            while not ok():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
            return True

    def start_check(self, aid: str, kind: str) -> str:
        """Start a check; return its id.

        Parameters
        ----------
        aid : str
            Actuator id.
        kind : {"homing", "self_check"}
            Homing needs an incremental position sensor, a self-check an absolute one.

        Returns
        -------
        str
            The check id; the result arrives on ``diag/<aid>/result`` and :meth:`wait_result`.

        Raises
        ------
        CheckRefused
            Why the check cannot start.
        """
        if kind not in CHECK_KINDS:
            raise CheckRefused("bad_kind", f"kind must be 'homing' or 'self_check', got {kind!r}")
        ck: CheckKind = "homing" if kind == "homing" else "self_check"
        if not isinstance(aid, str) or not AID_RE.match(aid):
            raise CheckRefused("bad_aid", f"not an actuator id: {aid!r}")
        with self._lock:
            if self._closing or self._session is None:
                raise CheckRefused("shutting_down", "the service is shutting down")
            a = self._actuators.get(aid)
            if a is None:
                raise CheckRefused("unknown_actuator", f"no actuator {aid!r} has been seen")
            if not a.present:
                raise CheckRefused("absent", f"actuator {aid!r} is not present (no liveliness)")
            if a.active is not None:
                raise CheckRefused(
                    "busy", f"check {a.active.check_id} is already running on {aid!r}"
                )
            if a.description_error is not None and not a.transient_error:
                raise CheckRefused("bad_description", a.description_error)
            if a.fetched.is_set() and a.params is None:  # the last fetch timed out: retry
                a.fetched.clear()
                a.description_error = None
                threading.Thread(
                    target=self._fetch,
                    args=(a, a.generation),
                    name=f"describe-{aid}",
                    daemon=True,
                ).start()
            if a.params is not None:
                sensor = a.params.position_sensor.kind
                if sensor != _REQUIRED_SENSOR[ck]:
                    raise CheckRefused(
                        "wrong_sensor",
                        f"{kind} needs an {_REQUIRED_SENSOR[ck]} position sensor; {aid!r} has "
                        f"an {sensor} one",
                    )
            check_id = uuid.uuid4().hex[:16]
            link = ZenohLink(
                self.session,
                aid,
                self.pkeys,
                description=a.description,
                queue_limit=self.settings.queue_limit,
                drops=DropCounter(),
                describe_timeout_s=self.settings.describe_timeout_s,
            )
            active = _Active(check_id, ck, link, datetime.now(UTC), a.health)
            a.active = active
            th = threading.Thread(
                target=self._run, args=(a, active), name=f"check-{aid}", daemon=True
            )
            active.thread = th
            th.start()
        log.info("check %s (%s) queued on %s", check_id, kind, aid)
        return check_id

    # --------------------------------------------------------- publishing
    def _publisher(self, key: str, kind: str) -> zenoh.Publisher:
        with self._lock:
            pub = self._pubs.get((key, kind))
            if pub is None:
                if kind == "live":
                    pub = self.session.declare_publisher(
                        key,
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        priority=zenoh.Priority.DATA,
                        congestion_control=zenoh.CongestionControl.DROP,
                    )
                else:
                    pub = self.session.declare_publisher(
                        key,
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        priority=zenoh.Priority.DATA,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                    )
                self._pubs[(key, kind)] = pub
            return pub

    def _publish(self, key: str, obj: Mapping[str, Any], kind: str = "state") -> None:
        try:
            self._publisher(key, kind).put(encode(obj))
        except (zenoh.ZError, RuntimeError) as exc:
            log.warning("could not publish on %s: %s", key, exc)

    def _set_health(self, a: _Actuator, health: Health) -> None:
        with self._lock:
            if health == a.health and a.health_sent > -math.inf:
                return
            a.health = health
            a.health_sent = time.monotonic()
        self._publish(self.dkeys.health(a.aid), health.payload(a.aid))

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
            except Exception:  # the loop must survive anything
                log.exception("liveliness event %r failed", item)

    def _on_token(self, kind: str, key: str) -> None:
        aid = self.pkeys.aid_of_token(key)
        if aid is None:
            log.warning("ignoring liveliness token %r: not <plant>/<aid>", key)
            return
        with self._changed:
            a = self._actuators.get(aid)
            if kind == "put":
                if a is None:
                    a = self._actuators[aid] = _Actuator(aid)
                if a.present:
                    return
                a.present = True
                a.generation += 1
                a.description = a.params = a.description_error = None
                a.fetched.clear()
                gen = a.generation
                self._changed.notify_all()
            else:
                if a is None or not a.present:
                    return
                a.present = False
                self._changed.notify_all()
                if a.active is not None:
                    a.active.link.interrupt(
                        f"actuator {aid} disappeared: its liveliness token {key} was undeclared"
                    )
                log.info("actuator %s gone", aid)
                return
        log.info("actuator %s present; fetching its description", aid)
        threading.Thread(
            target=self._fetch, args=(a, gen), name=f"describe-{aid}", daemon=True
        ).start()

    def _fetch(self, a: _Actuator, gen: int) -> None:
        desc: dict[str, Any] | None = None
        params: ActuatorParams | None = None
        error: str | None = None
        transient = False
        try:
            raw = fetch_description(
                self.session, self.pkeys, a.aid, self.settings.describe_timeout_s
            )
            desc = self.settings.description_for(a.aid, raw)
            params = actuator_from_description(desc)
            if params.aid != a.aid:
                raise ParameterError(
                    f"description names actuator {params.aid!r}, token says {a.aid!r}"
                )
        except ParameterError as exc:
            error = f"bad actuator description: {exc}"
            desc = params = None
        except (LinkError, zenoh.ZError, RuntimeError) as exc:
            error = f"no actuator description: {exc}"
            desc, params, transient = None, None, True
        with self._changed:
            if a.generation != gen or not a.present:
                return
            a.description, a.params, a.description_error = desc, params, error
            a.transient_error = transient
            a.fetched.set()
            self._changed.notify_all()
        if error is not None and not transient:
            log.warning("actuator %s: %s", a.aid, error)
            self._set_health(a, Health("MAINTENANCE_REQUIRED", error))
        elif error is not None:
            log.warning("actuator %s: %s (retried at the next check request)", a.aid, error)
        elif a.health.status == "MAINTENANCE_REQUIRED" and a.health.reason.startswith(
            "bad actuator description"
        ):
            self._set_health(a, Health("NORMAL", "description fixed; not checked yet"))
        elif a.health_sent == -math.inf:
            self._set_health(a, a.health)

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
                    else:
                        self._answer_latest(q)
            except Exception:
                log.exception("query %s failed", what)
            del q

    def _reply_err(self, q: zenoh.Query, code: str, reason: str, aid: str | None) -> None:
        q.reply_err(
            encode({"error": code, "reason": reason, "aid": aid}),
            encoding=zenoh.Encoding.APPLICATION_JSON,
        )

    def _answer_check(self, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        aid = self.dkeys.aid_of(key, "check")
        if aid is None:
            self._reply_err(q, "bad_aid", f"{key}: a check needs one concrete actuator id", None)
            return
        kind = q.parameters.get("kind")
        try:
            check_id = self.start_check(aid, kind if kind is not None else "")
        except CheckRefused as exc:
            self._reply_err(q, exc.code, exc.reason, aid)
            return
        q.reply(
            key,
            encode({"check_id": check_id, "state": "queued", "aid": aid, "kind": kind}),
            encoding=zenoh.Encoding.APPLICATION_JSON,
        )

    def _answer_latest(self, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        aid = self.dkeys.aid_of(key, "result/latest")
        with self._lock:
            if aid is not None:
                a = self._actuators.get(aid)
                latest = {aid: a.latest} if a is not None and a.latest is not None else {}
            else:
                ke = zenoh.KeyExpr(key)
                latest = {
                    x.aid: x.latest
                    for x in self._actuators.values()
                    if x.latest is not None and ke.intersects(self.dkeys.result_latest(x.aid))
                }
        if aid is not None and not latest:
            self._reply_err(q, "no_result", f"no check has finished on {aid!r} yet", aid)
            return
        for a_id, res in latest.items():
            q.reply(
                self.dkeys.result_latest(a_id),
                encode(res),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )

    # ----------------------------------------------------------- heartbeat
    def _heartbeat_loop(self) -> None:
        period = self.settings.health_interval_s
        while not self._stop.wait(min(1.0, period / 4.0)):
            now = time.monotonic()
            with self._lock:
                due = [
                    a
                    for a in self._actuators.values()
                    if a.present and now - a.health_sent >= period
                ]
            for a in due:
                with self._lock:
                    a.health_sent = now
                    h = a.health
                self._publish(self.dkeys.health(a.aid), h.payload(a.aid))

    # -------------------------------------------------------- calibration
    def set_calibration(
        self, aid: str, version: int | None, data: Mapping[str, Any] | None
    ) -> None:
        """Apply a stored calibration (``data`` as in :class:`Calibration`) to the checks of
        ``aid`` from the next one on; ``None`` removes it."""
        with self._lock:
            if data is None or version is None:
                self._calibrations.pop(aid, None)
            else:
                self._calibrations[aid] = (version, calibration_from_dict(data))

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        """The parsed (and overridden) description of ``aid``, once fetched."""
        with self._lock:
            a = self._actuators.get(aid)
            return a.params if a is not None else None

    def calibration(self, aid: str) -> tuple[int, Calibration] | None:
        with self._lock:
            return self._calibrations.get(aid)

    # ------------------------------------------------------------- checks
    def _params_for(self, a: _Actuator) -> ActuatorParams:
        if not a.fetched.wait(self.settings.describe_timeout_s + 1.0):
            raise LinkError(f"no description of {a.aid} yet")
        with self._lock:
            if a.params is None:
                raise ParameterError(a.description_error or "no description")
            return a.params

    def _run(self, a: _Actuator, active: _Active) -> None:
        aid, check_id, kind, link = a.aid, active.check_id, active.kind, active.link
        report: CheckReport | None = None
        sensor = "?"
        try:
            params = self._params_for(a)
            sensor = params.position_sensor.kind
            if sensor != _REQUIRED_SENSOR[kind]:
                raise ParameterError(
                    f"{kind} needs an {_REQUIRED_SENSOR[kind]} position sensor, not {sensor}"
                )
            config = self.config
            cal = self.calibration(aid)
            if cal is not None and config.estimator == "pycnometer":
                params, config = apply_calibration(params, config, cal[1])
                active.calibration_version = cal[0]
            with link:
                report = run_check(
                    link,
                    config,
                    kind,
                    check_id,
                    self.settings.run,
                    params,
                    on_step=lambda c: self._on_step(a, active, c),
                    cancel=link.interrupted,
                )
        except (ParameterError, LinkError) as exc:
            report = CheckReport.aborted(check_id, aid, kind, sensor, f"cannot run: {exc}")
        except Exception as exc:
            log.exception("check %s on %s failed", check_id, aid)
            report = CheckReport.aborted(check_id, aid, kind, sensor, f"internal error: {exc}")
        finally:
            if report is None:
                report = CheckReport.aborted(check_id, aid, kind, sensor, "check did not run")
            self._finish(a, active, report)

    def _on_step(self, a: _Actuator, active: _Active, check: StandstillCheck) -> None:
        if not active.drove and check.counters.get("commands", 0) > 0:
            active.drove = True
            label = "homing" if active.kind == "homing" else "self-check"
            self._set_health(
                a,
                Health(
                    "CHECK_FUNCTION",
                    f"{label} running: the check drives the valves",
                    active.check_id,
                ),
            )
        tr = check.trace
        ts = tr.get("t")
        if not ts:
            return
        t = ts[-1]
        if t - active.last_live_t < 1.0 / self.settings.live_rate_hz:
            return
        active.last_live_t = t
        live = {
            "check_id": active.check_id,
            "t": t,
            "y_hat": _finite(tr["y_hat"][-1]),
            "criterion": _finite(tr["criterion_n"][-1]),
            "force_n": _finite(tr["force_n"][-1]),
            "p_t": _finite(tr["p_t"][-1]),
            "phase": check.phase.value,
        }
        self._publish(self.dkeys.live(a.aid), live, kind="live")

    def _finish(self, a: _Actuator, active: _Active, report: CheckReport) -> None:
        ended = datetime.now(UTC)
        link = active.link
        counters = dict(report.counters)
        for k, v in link.counters.items():
            counters[f"link_{k}"] = v
        dropped = link.drop_counts()
        for k, n in dropped.items():
            key, _, why = k.partition("|")
            self.drops.add(key, why, n)
        report.counters = counters
        result = report_to_result(
            report,
            active.started_at,
            ended,
            extra={
                "dropped": dropped,
                "service": self.settings.instance,
                "calibration_version": active.calibration_version,
            },
        )
        interrupted = link.interrupted() is not None
        with self._changed:
            a.active = None
            a.latest = result
            self._results[active.check_id] = result
            health = self._health_after(a, active, report, interrupted)
            listeners = list(self._listeners)
        self._publish(self.dkeys.result(a.aid), result)
        if report.kind == "homing" and report.outcome is Outcome.OK and report.offset_m is not None:
            self._publish(
                self.dkeys.offset(a.aid),
                {
                    "check_id": report.check_id,
                    "offset_m": _finite(report.offset_m),
                    "uncertainty_m": _finite(report.uncertainty_m),
                    "sensor_value_m": _finite(report.sensor_value_m),
                    "y_hat_m": _finite(report.y_hat_m),
                },
            )
        self._set_health(a, health)
        with self._changed:
            self._changed.notify_all()
        log.info(
            "check %s on %s: %s %s", report.check_id, a.aid, report.outcome.value, report.reason
        )
        for fn in listeners:
            try:
                if _takes_trace(fn):
                    fn(result, report.trace)
                else:
                    fn(result)
            except Exception:
                log.exception("result listener %r failed", fn)

    def _health_after(
        self, a: _Actuator, active: _Active, report: CheckReport, interrupted: bool
    ) -> Health:
        cid = report.check_id
        if report.outcome is Outcome.OK:
            a.aborts_in_a_row = 0
            if report.offset_m is not None:
                u = report.uncertainty_m or 0.0
                why = f"homed: offset {report.offset_m * 1e3:+.3f} mm ± {u * 1e3:.3f} mm"
            else:
                r = report.residual_m or 0.0
                why = f"self-check passed: residual {r * 1e3:+.3f} mm"
            return Health("NORMAL", why, cid)
        if report.outcome is Outcome.FAULT:
            a.aborts_in_a_row = 0
            return Health("FAILURE", f"self-check fault: {report.reason}", cid)
        pre = active.pre_health
        if active.drove and not interrupted:
            a.aborts_in_a_row += 1
            n = a.aborts_in_a_row
            if n >= self.settings.maintenance_after_aborts:
                return Health(
                    "MAINTENANCE_REQUIRED",
                    f"{n} checks in a row aborted after driving the valves; last: {report.reason}",
                    cid,
                )
        base = pre.reason.split("; last check aborted:")[0]
        return Health(pre.status, f"{base}; last check aborted: {report.reason}", pre.check_id)


def result_json(result: Mapping[str, Any]) -> str:
    """A result as indented JSON text (for logs and the command line)."""
    return json.dumps(result, indent=2, allow_nan=False)
