"""A scripted :class:`~service.port.ServicePort` for the REST API's tests.

It behaves like the service where the API can see it, with the service's own types
(:class:`~service.port.ActuatorView`, :class:`~service.port.CheckView`,
:class:`~service.core.results.CheckResult`, :class:`~service.core.results.Health`) and
refusals (the :mod:`service.core.errors` types), but runs no check: a test drives each
one with :meth:`FakePort.emit` and ends it with :meth:`FakePort.finish`.

The parts of the service that are not the engine are the real ones, wired the way
:func:`~service.engine.service.build_service` wires them: the event bus, the
:class:`~service.engine.history.History` extension (the SQLite store and the calibration
workflow), the health policy of :mod:`service.engine.health`, and the
:class:`~service.engine.schedule.ScheduleDriver` when the settings have rules. The fake
is synchronous where the service is not: a call returns once the history has written
what it caused, so a test can read it at once. The networked service behind the same
API is tested in ``test_api_live.py``.
"""

from __future__ import annotations

import itertools
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

from service.core.calibration import Calibration
from service.core.check import TRACE_FIELDS
from service.core.errors import (
    ActuatorAbsent,
    CheckBusy,
    CheckNotApplicable,
    CheckRefused,
    ServiceUnavailable,
    UnknownActuator,
    UnknownCheck,
)
from service.core.params import ActuatorParams
from service.core.results import CheckResult, Health, HealthStatus, iso_utc
from service.core.types import CheckKind, Outcome
from service.engine import health as policy
from service.engine.events import (
    CheckFinished,
    CheckQueued,
    CheckStarted,
    EventBus,
    HealthChanged,
    LiveUpdate,
)
from service.engine.history import History
from service.engine.schedule import ScheduleDriver
from service.engine.scheduler import PlannedCheck
from service.engine.selfcal import SelfCalibration
from service.engine.store import CalibrationRecord, CheckStore
from service.port import (
    ActuatorView,
    CheckView,
    HistoryReader,
    LiveSample,
    PortEvent,
    PortMetrics,
    Readiness,
    Unsubscribe,
)
from service.settings import Settings

__all__ = ["FakePort", "make_trace"]

_SENSOR_FOR = {"homing": "incremental", "self_check": "absolute"}


def make_trace(n: int = 300) -> dict[str, list[float]]:
    """A plausible trace: every TRACE_FIELDS column, ``n`` rows."""
    tr: dict[str, list[float]] = {f: [] for f in TRACE_FIELDS}
    for i in range(n):
        t = 10.0 + i * 1e-3
        tr["t"].append(t)
        tr["p_p"].append(2.0e5 + 1e3 * i)
        tr["p_n"].append(2.0e5 - 1e3 * i)
        tr["force_n"].append(7.2e-3 * 2e3 * i)
        tr["p_t"].append(2.0e5)
        tr["p_t_d"].append(2.0e5)
        tr["y_hat"].append(-0.01 * i / n)
        tr["criterion_n"].append(float("nan") if i == 0 else 1.0)
        tr["dforce_dt"].append(0.0)
        tr["dpt_dt"].append(0.0)
        tr["u_p"].append(5.0)
        tr["u_n"].append(5.0)
        tr["position"].append(-0.0173)
        tr["phase"].append(2.0)
    return tr


@dataclass
class _Actuator:
    aid: str
    present: bool
    sensor_kind: str
    health: Health
    active_check: str | None = None
    latest: CheckResult | None = None
    aborts_in_a_row: int = 0
    description: Mapping[str, Any] | None = None


@dataclass
class _Check:
    check_id: str
    aid: str
    kind: CheckKind
    queued_at: datetime
    state: str = "queued"
    started_at: datetime | None = None
    ended_at: datetime | None = None
    phase: str | None = None
    pre_health: Health | None = None
    result: CheckResult | None = None
    subscribers: list[tuple[Callable[[LiveSample], None], Callable[[CheckResult], None]]] = field(
        default_factory=list
    )


def _iso(t: datetime | None) -> str | None:
    return iso_utc(t) if t is not None else None


class FakePort:
    """A scripted service (module docstring).

    Parameters
    ----------
    settings : Settings
        The store path, schedule rules and instance of the pretended service.
    with_history : bool
        Run the :class:`History` extension (False: ``history`` is None, as while the
        service's store cannot be opened).
    store : CheckStore, optional
        Given to the History (which then leaves it open when the fake closes).
    max_running : int, optional
        Checks running at once; more wait in the queue (default: no limit).
    with_selfcal : bool
        Run the :class:`SelfCalibration` extension after the History, as
        :func:`~service.engine.service.build_service` does (its ``commissioning``
        operation answers :meth:`call`); it sees the fake through :class:`_Engine`.
    """

    def __init__(
        self,
        settings: Settings,
        *,
        with_history: bool = True,
        store: CheckStore | None = None,
        max_running: int | None = None,
        with_selfcal: bool = False,
    ) -> None:
        self.settings = settings
        self.instance = settings.instance
        self.bus = EventBus()
        self.max_running = max_running
        self.ready = True
        self.dropped: dict[str, int] = {}
        self.loop_utilisation: float | None = None
        self.loop_cost_s_per_sample: float | None = None
        self.loop_lateness_p99_s: float | None = None
        self.params: dict[str, ActuatorParams] = {}
        self.positions: dict[str, float] = {}
        """What each actuator's position sensor reads now (commissioning's end-stop marks)."""
        self.calibrations_set: dict[str, tuple[int | None, Calibration | None]] = {}
        """What the calibration workflow put in force, per actuator (version, calibration)."""
        self.started: list[tuple[str, str]] = []
        self._policy = policy.HealthPolicy(settings.health.maintenance_after_aborts)
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._actuators: dict[str, _Actuator] = {}
        self._checks: dict[str, _Check] = {}
        self._queue: deque[str] = deque()
        self._ids = itertools.count(1)
        self._history: History | None = None
        self._driver: ScheduleDriver | None = None
        self.selfcal: SelfCalibration | None = None
        self.extensions: list[Any] = []
        """The service's extensions (``call`` asks their ``api_ops``)."""
        if with_history:
            self._history = History(settings, store)
            self.extensions.append(self._history)
            self._history.attach(self)  # type: ignore[arg-type]  # the parts History uses
            self._history.start()
        if with_selfcal:
            assert self._history is not None, "the self-calibration needs the history"
            self.selfcal = SelfCalibration(settings)
            self.extensions.append(self.selfcal)
            self.selfcal.attach(_Engine(self))  # type: ignore[arg-type]  # the parts it uses
            self.selfcal.start()
        planned = ScheduleDriver.from_settings(settings)
        if planned is not None:
            store_ = self._history.store if self._history is not None else None
            self._driver = ScheduleDriver(
                planned.scheduler,
                start_check=lambda aid, kind: self.start_check(aid, kind).check_id,
                present=lambda: [
                    (a.aid, a.sensor_kind) for a in self.list_actuators() if a.present
                ],
                last_runs=store_.last_run_times if store_ is not None else None,
                tick_s=planned.tick_s,
            )
            self.bus.subscribe("check_finished", self._driver.check_finished)
            self._driver.start()

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Stop the schedule and close the history, as the service does when it stops.

        Checks still running are left as they are: to the store, a crash.
        """
        if self._driver is not None:
            self._driver.close()
            self._driver = None
        if self.selfcal is not None:
            self.selfcal.close()
            self.selfcal = None
        if self._history is not None:
            self._history.close()
            self._history = None

    def __enter__(self) -> FakePort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _flush(self, selfcal: bool = True) -> None:
        if self._history is not None:
            assert self._history.flush(10.0), "the history writer is stuck"
        if selfcal and self.selfcal is not None:
            assert self.selfcal.flush(10.0), "the self-calibration is stuck"

    # ------------------------------------------------------------ scripting
    def add(
        self,
        aid: str,
        sensor_kind: str = "incremental",
        present: bool = True,
        health: HealthStatus = "NORMAL",
        reason: str = "discovered; not checked yet",
    ) -> None:
        """Make an actuator known."""
        with self._lock:
            self._actuators[aid] = _Actuator(aid, present, sensor_kind, Health(health, reason))

    def set_present(self, aid: str, present: bool) -> None:
        with self._lock:
            self._actuators[aid].present = present

    def emit(self, check_id: str, sample: Mapping[str, Any]) -> None:
        """Publish one live sample of a running check."""
        ev = LiveUpdate(
            check_id,
            self._checks[check_id].aid,
            float(sample["t"]),
            float(sample["y_hat"]),
            float(sample["criterion"]),
            float(sample["force_n"]),
            float(sample["p_t"]),
            str(sample.get("phase", "excite")),
        )
        with self._lock:
            self._checks[check_id].phase = ev.phase
            subs = list(self._checks[check_id].subscribers)
        self.bus.publish(ev)
        for on_sample, _ in subs:
            on_sample(ev.to_json())

    def finish(
        self,
        check_id: str,
        outcome: str = "ok",
        reason: str = "",
        trace: dict[str, list[float]] | None = None,
        drove: bool = True,
        **fields: Any,
    ) -> CheckResult:
        """End a running check: its result to the bus (history, schedule) and subscribers.

        Health follows :func:`service.engine.health.after_check`.
        """
        with self._lock:
            chk = self._checks[check_id]
            assert chk.state == "running", chk
            a = self._actuators[chk.aid]
        tr = trace if trace is not None else (make_trace() if outcome != "aborted" else {})
        homing = chk.kind == "homing"
        ended = datetime.now(UTC)
        result = CheckResult(
            check_id=check_id,
            aid=chk.aid,
            kind=chk.kind,
            outcome=Outcome(outcome),
            reason=reason,
            y_hat_m=-0.00993 if outcome != "aborted" else None,
            uncertainty_m=1.95e-4 if outcome != "aborted" else None,
            sensor_kind=a.sensor_kind,
            sensor_value_m=-0.0173,
            offset_m=0.00737 if homing and outcome == "ok" else None,
            residual_m=None if homing else (0.0021 if outcome == "fault" else 1e-5),
            max_abs_force_n=36.9,
            max_displacement_m=0.0,
            duration_s=3.13,
            started_at=iso_utc(chk.started_at or chk.queued_at),
            ended_at=iso_utc(ended),
            service=self.instance,
            counters={"samples": len(tr.get("t", []))},
        )
        if fields:
            result = replace(result, **fields)
        with self._lock:
            health, a.aborts_in_a_row = policy.after_check(
                chk.pre_health or a.health,
                result,
                a.aborts_in_a_row,
                drove=drove,
                interrupted=False,
                policy=self._policy,
            )
            a.health, a.latest, a.active_check = health, result, None
            chk.state, chk.ended_at, chk.result, chk.phase = "finished", ended, result, None
            subs, chk.subscribers = chk.subscribers, []
        self.bus.publish(CheckFinished(result, tr))
        self.bus.publish(HealthChanged(chk.aid, health))
        for _, on_end in subs:
            on_end(result)
        self._pump()
        self._flush()
        return result

    def forget(self, check_id: str) -> None:
        """Drop a finished check from memory (the API must then use the store)."""
        with self._lock:
            self._checks.pop(check_id, None)

    def subscribers(self, check_id: str) -> int:
        with self._lock:
            chk = self._checks.get(check_id)
            return len(chk.subscribers) if chk is not None else 0

    def wait_subscribers(self, check_id: str, n: int, timeout_s: float) -> bool:
        """Wait until ``check_id`` has ``n`` live subscribers."""
        with self._changed:
            return self._changed.wait_for(lambda: self.subscribers(check_id) >= n, timeout_s)

    def wait_started(self, n: int, timeout_s: float) -> bool:
        """Wait until ``n`` checks have been started (by anyone, e.g. the schedule)."""
        done = threading.Event()

        def on_started(_: CheckStarted) -> None:
            if len(self.started) >= n:
                done.set()

        un = self.bus.subscribe("check_started", on_started)
        try:
            return len(self.started) >= n or done.wait(timeout_s)
        finally:
            un()

    # ---------------------------------------- what History and the schedule call
    def set_calibration(self, aid: str, version: int | None, cal: Calibration | None) -> None:
        with self._lock:
            self.calibrations_set[aid] = (version, cal)

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        return self.params.get(aid)

    def calibration(self, aid: str) -> tuple[int, Calibration] | None:
        """The calibration in force (as the service's lifecycle holds it)."""
        with self._lock:
            version, cal = self.calibrations_set.get(aid, (None, None))
        return (version, cal) if version is not None and cal is not None else None

    def set_health(self, aid: str, health: Health) -> bool:
        """Set an actuator's health (True when it changed), as the registry does."""
        with self._lock:
            a = self._actuators.get(aid)
            if a is None or a.health == health:
                return False
            a.health = health
            return True

    # ----------------------------------------------------------- the engine
    def _pump(self) -> None:
        started: list[_Check] = []
        with self._lock:
            while self._queue:
                running = sum(1 for c in self._checks.values() if c.state == "running")
                if self.max_running is not None and running >= self.max_running:
                    break
                chk = self._checks[self._queue.popleft()]
                a = self._actuators[chk.aid]
                chk.state, chk.started_at, chk.phase = "running", datetime.now(UTC), "baseline"
                chk.pre_health = a.health
                # the fake drives the valves at once
                a.health = policy.running(chk.kind, chk.check_id)
                self.started.append((chk.aid, chk.kind))
                started.append(chk)
            queued = [(self._checks[c], i) for i, c in enumerate(self._queue)]
        for chk in started:
            assert chk.started_at is not None
            self.bus.publish(
                CheckStarted(chk.check_id, chk.aid, chk.kind, iso_utc(chk.started_at))
            )
            self.bus.publish(HealthChanged(chk.aid, self._actuators[chk.aid].health))
        if started:
            for chk, pos in queued:
                self.bus.publish(
                    CheckQueued(chk.check_id, chk.aid, chk.kind, iso_utc(chk.queued_at), pos)
                )

    def _view(self, chk: _Check) -> CheckView:
        pos = list(self._queue).index(chk.check_id) if chk.state == "queued" else None
        return CheckView(
            check_id=chk.check_id,
            aid=chk.aid,
            kind=chk.kind,
            state="queued" if chk.state == "queued" else (
                "running" if chk.state == "running" else "finished"
            ),
            queued_at=iso_utc(chk.queued_at),
            started_at=_iso(chk.started_at),
            ended_at=_iso(chk.ended_at),
            phase=chk.phase,
            position=pos,
            result=chk.result,
        )

    # ---------------------------------------------------------- ServicePort
    def list_actuators(self) -> Sequence[ActuatorView]:
        with self._lock:
            return [self._actuator_view(a) for a in self._actuators.values()]

    def _actuator_view(self, a: _Actuator) -> ActuatorView:
        return ActuatorView(
            aid=a.aid,
            present=a.present,
            health=a.health,
            sensor_kind=a.sensor_kind,
            active_check_id=a.active_check,
            last_result=a.latest,
            description=a.description,
            service=self.instance,
        )

    def get_actuator(self, aid: str) -> ActuatorView:
        with self._lock:
            a = self._actuators.get(aid)
            if a is None:
                raise UnknownActuator(f"no actuator {aid!r} has been seen", aid=aid)
            return self._actuator_view(a)

    def start_check(self, aid: str, kind: str) -> CheckView:
        if kind not in _SENSOR_FOR:
            raise CheckNotApplicable(f"kind must be homing or self_check: {kind!r}",
                                     code="bad_kind")  # fmt: skip
        with self._lock:
            a = self._actuators.get(aid)
            if a is None:
                raise UnknownActuator(f"no actuator {aid!r} has been seen", aid=aid)
            if not a.present:
                raise ActuatorAbsent(f"actuator {aid!r} is not present", aid=aid)
            if a.active_check is not None:
                raise CheckBusy(
                    f"check {a.active_check} is already queued or running on {aid!r}",
                    aid=aid,
                    check_id=a.active_check,
                )
            if a.sensor_kind != _SENSOR_FOR[kind]:
                raise CheckNotApplicable(
                    f"{kind} needs an {_SENSOR_FOR[kind]} position sensor", code="wrong_sensor",
                    aid=aid,
                )  # fmt: skip
            if len(self._queue) >= self.settings.engine.max_queued:
                raise ServiceUnavailable("the queue is full", code="queue_full")
            ck: CheckKind = "homing" if kind == "homing" else "self_check"
            chk = _Check(f"chk{next(self._ids):04d}", aid, ck, datetime.now(UTC))
            self._checks[chk.check_id] = chk
            a.active_check = chk.check_id
            self._queue.append(chk.check_id)
            pos = len(self._queue) - 1
        self.bus.publish(CheckQueued(chk.check_id, aid, ck, iso_utc(chk.queued_at), pos))
        self._pump()
        self._flush(selfcal=False)  # the self-calibration may call this (a point's check)
        with self._lock:
            return self._view(chk)

    def get_check(self, check_id: str) -> CheckView | None:
        with self._lock:
            chk = self._checks.get(check_id)
            return self._view(chk) if chk is not None else None

    def queue(self) -> Sequence[CheckView]:
        with self._lock:
            return [self._view(self._checks[c]) for c in self._queue]

    def subscribe_live(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[CheckResult], None],
    ) -> Unsubscribe:
        entry = (on_sample, on_end)
        with self._lock:
            chk = self._checks.get(check_id)
            if chk is None:
                raise UnknownCheck(f"no check {check_id!r} is held")
            result = chk.result
            if result is None:
                chk.subscribers.append(entry)
                self._changed.notify_all()
        if result is not None:
            on_end(result)

        def unsubscribe() -> None:
            with self._lock:
                c = self._checks.get(check_id)
                if c is not None and entry in c.subscribers:
                    c.subscribers.remove(entry)

        return unsubscribe

    def readiness(self) -> Readiness:
        if self.ready:
            return Readiness(True, (), {"session": "open", "instance": self.instance})
        return Readiness(False, ("zenoh session closed",), {"session": "closed"})

    def metrics(self) -> PortMetrics:
        h = self._history
        finished, unrecorded = h.counts() if h is not None else ({}, 0)
        with self._lock:
            return PortMetrics(
                active_checks=sum(1 for c in self._checks.values() if c.state == "running"),
                queued_checks=len(self._queue),
                actuators_present=sum(1 for a in self._actuators.values() if a.present),
                finished=finished,
                unrecorded=unrecorded,
                dropped_payloads=dict(self.dropped),
                loop_utilisation=self.loop_utilisation,
                loop_cost_s_per_sample=self.loop_cost_s_per_sample,
                loop_lateness_p99_s=self.loop_lateness_p99_s,
            )

    @property
    def history(self) -> HistoryReader | None:
        return self._history.store if self._history is not None else None

    def _require_history(self) -> History:
        if self._history is None:
            raise ServiceUnavailable("the service keeps no history", code="store_unavailable")
        return self._history

    def calibrations(self, aid: str) -> list[CalibrationRecord]:
        return self._require_history().calibrations(aid)

    def fit_calibration(
        self,
        aid: str,
        check_ids: Sequence[str],
        reference_m: float | None = None,
        fit_dead_volume: bool | None = None,
    ) -> CalibrationRecord:
        return self._require_history().fit_calibration(
            aid, check_ids, reference_m, fit_dead_volume
        )

    def revert_calibration(self, aid: str) -> CalibrationRecord:
        return self._require_history().revert_calibration(aid)

    def schedule_plan(self) -> list[PlannedCheck] | None:
        return self._driver.plan() if self._driver is not None else None

    def call(self, op: str, args: Mapping[str, Any] | None = None) -> Any:
        """An operation an extension answers (its ``api_ops``), as ``LocalPort.call``.

        Raises
        ------
        ServiceUnavailable
            No extension answers ``op`` (``not_available``).
        """
        for ext in self.extensions:
            fn = getattr(ext, "api_ops", {}).get(op)
            if fn is not None:
                return fn(dict(args or {}))
        raise ServiceUnavailable(f"this service does not answer {op!r}", code="not_available")

    def subscribe_events(self, on_event: Callable[[PortEvent], None]) -> Unsubscribe:
        """Health, check state and results from the fake's bus, as LocalPort tells them."""

        def health(ev: HealthChanged) -> None:
            on_event(PortEvent("health", ev.aid, health=ev.health))

        def state(ev: CheckQueued | CheckStarted) -> None:
            view = self.get_check(ev.check_id)
            if view is not None:
                on_event(PortEvent("state", ev.aid, check=view))

        def finished(ev: CheckFinished) -> None:
            on_event(PortEvent("result", ev.result.aid, result=ev.result))

        uns = [
            self.bus.subscribe("health", health),
            self.bus.subscribe("check_queued", state),
            self.bus.subscribe("check_started", state),
            self.bus.subscribe("check_finished", finished),
        ]

        def unsubscribe() -> None:
            for u in uns:
                u()

        return unsubscribe


class _Registry:
    def __init__(self, fake: FakePort) -> None:
        self._fake = fake

    def set_health(self, aid: str, health: Health, now: float) -> bool:
        return self._fake.set_health(aid, health)


class _Engine:
    """The parts of :class:`~service.engine.service.StandstillService` an extension uses
    (:class:`SelfCalibration`), over a :class:`FakePort`: no Zenoh node or session, checks
    started on the fake (their id back), health set on the fake's actuators."""

    node = None
    session = None

    def __init__(self, fake: FakePort) -> None:
        self._fake = fake
        self.bus = fake.bus
        self.extensions = fake.extensions
        self.registry = _Registry(fake)

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        return self._fake.actuator_params(aid)

    def calibration(self, aid: str) -> tuple[int, Calibration] | None:
        return self._fake.calibration(aid)

    def set_calibration(self, aid: str, version: int | None, cal: Calibration | None) -> None:
        self._fake.set_calibration(aid, version, cal)

    def start_check(
        self, aid: str, kind: str, source: str = "local", check_id: str | None = None
    ) -> str:
        return self._fake.start_check(aid, kind).check_id

    def read_position(self, aid: str) -> float:
        """The fake's ``positions[aid]`` (a test sets where the piston is)."""
        v = self._fake.positions.get(aid)
        if v is None:
            raise CheckRefused(f"{aid}: 0 position readings within 1.0 s", code="no_position")
        return v
