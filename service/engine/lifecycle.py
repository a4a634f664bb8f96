"""The check lifecycle: requests, the admission queue, the real-time loop's events, results.

::

    request ─▶ queued ──(room in the loop, description ready)──▶ running ─▶ finished
                 │                                                  │
                 └── refused / actuator gone / shutting down ───────┴──▶ aborted

**Admission control.** The service knows what it can hold: a check is given to
the loop only while

* fewer than ``engine.max_active`` checks are in it, and
* the predicted load stays below ``engine.utilisation_limit``:
  ``cost × Σ sample rates`` over the checks in the loop plus the new one, where
  ``cost`` is the larger of the loop's wall time and its own thread's CPU (its
  wake-ups included) per sample it measures (``LoadReport``; a default until it
  has measured): the loop is the one thread every check needs, and it cannot run
  in parallel; and
* the whole process's CPU (every thread: Zenoh's, the history's) per sample,
  times the same rates, stays below ``utilisation_limit × engine.cpu_cores``
  (the cores the process may use), and
* the loop is keeping real time (its lateness p99 is below a quarter of a
  command deadline), and
* no other check entered the loop in the last ``engine.ramp_s`` (slow start):
  each new check's load is measured before the next one comes, so a burst of
  requests (a whole machine homed at once) ramps up instead of all starting on
  an idle loop's optimistic figures.

The others wait in a FIFO queue whose positions are published; each starts as
soon as there is room. No check is started that the loop cannot keep.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Protocol

from ..core.calibration import Calibration, apply_calibration
from ..core.check import CheckConfig, CheckReport
from ..core.errors import (
    ActuatorAbsent,
    CheckBusy,
    CheckNotApplicable,
    ServiceUnavailable,
    UnknownActuator,
)
from ..core.results import CheckResult, CheckState, Health, iso_utc
from ..core.types import CheckKind
from ..protocol.codec import DropCounter
from ..protocol.keys import AID_RE
from . import health as policy
from .events import (
    CheckDriving,
    CheckFinished,
    CheckQueued,
    CheckStarted,
    EventBus,
    HealthChanged,
    LiveUpdate,
)
from .realtime import (
    CheckJob,
    EngineEvent,
    LiveSample,
    LoadReport,
    SlotDrove,
    SlotFinished,
    SlotStarted,
)
from .registry import Registry

__all__ = ["CheckRecord", "Lifecycle", "LoopPort", "OwnershipGate", "Admission", "CHECK_KINDS"]

log = logging.getLogger(__name__)

CHECK_KINDS: tuple[CheckKind, ...] = ("homing", "self_check")
REQUIRED_SENSOR = {"homing": "incremental", "self_check": "absolute"}


class LoopPort(Protocol):
    """What the lifecycle needs of the real-time loop."""

    def submit(self, job: CheckJob) -> None: ...
    def submit_cancel(self, check_id: str, reason: str, restore: bool = True) -> None: ...


class OwnershipGate(Protocol):
    """Which actuators this instance may take checks of and drive
    (:class:`~service.engine.ownership.Ownership`); called under the registry's lock."""

    def accepts(self, aid: str) -> str | None:
        """None if a check of ``aid`` may be queued here; else the instance to ask."""
        ...

    def drivable(self, aid: str) -> bool:
        """A queued check of ``aid`` may start now."""
        ...


@dataclass(frozen=True)
class Admission:
    """Admission-control settings (``engine`` section)."""

    max_active: int = 24
    utilisation_limit: float = 0.75
    cost_s_per_sample: float = 5e-5
    max_queued: int = 1000
    ramp_s: float = 0.5
    cpu_cores: float = 1.0
    """Cores the whole process may use (its Zenoh threads run beside the loop)."""


@dataclass
class CheckRecord:
    """One check the process knows (guarded by the registry's lock)."""

    check_id: str
    aid: str
    kind: CheckKind
    state: CheckState
    queued_at: datetime
    started_at: datetime | None = None
    ended_at: datetime | None = None
    phase: str | None = None
    drove: bool = False
    interrupted: str | None = None
    calibration_version: int | None = None
    pre_health: Health | None = None
    result: CheckResult | None = None
    sample_rate_hz: float = 1000.0
    source: str = "local"

    def snapshot(self) -> CheckRecord:
        return replace(self)


@dataclass
class _Load:
    cost: float
    """The loop's cost per sample (the worst of the recent reports)."""
    cpu: float = 0.0
    """The whole process's CPU per sample (the worst of the recent reports)."""
    lateness_p99: float = 0.0
    measured: bool = False
    history: deque[float] = field(default_factory=lambda: deque(maxlen=8))
    cpu_history: deque[float] = field(default_factory=lambda: deque(maxlen=8))


class Lifecycle:
    """Requests, queue, admission and results of every check (module docstring).

    Parameters
    ----------
    registry : Registry
        The actuators.
    loop : LoopPort
        The real-time loop.
    bus : EventBus
        Where the lifecycle's events go.
    instance : str
        This service instance's id (written into results).
    check_config : CheckConfig
        Settings of every check (calibrations are applied per actuator).
    run : mapping
        ``window_timeout_s``, ``silence_timeout_s``, ``window_duration_s``.
    admission : Admission
        Admission control.
    health : HealthPolicy
        The health policy's settings.
    keep_finished : int
        Finished checks kept in memory (the store keeps them all).
    """

    def __init__(
        self,
        registry: Registry,
        loop: LoopPort,
        bus: EventBus,
        instance: str,
        check_config: CheckConfig,
        run: Mapping[str, float],
        admission: Admission | None = None,
        health: policy.HealthPolicy | None = None,
        keep_finished: int = 512,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.registry = registry
        self._lock = registry.lock
        self.loop = loop
        self.bus = bus
        self.instance = instance
        self.check_config = check_config
        self.run = dict(run)
        self.admission = admission or Admission()
        self.health_policy = health or policy.HealthPolicy()
        self.keep_finished = keep_finished
        self.clock = clock
        self.drops = DropCounter()
        """Every payload dropped by any check's channels, per key and reason."""
        self._checks: dict[str, CheckRecord] = {}
        self._finished: deque[str] = deque()
        self._queue: deque[str] = deque()
        self._in_loop: dict[str, CheckRecord] = {}
        self._calibrations: dict[str, tuple[int, Calibration]] = {}
        self._load = _Load(self.admission.cost_s_per_sample)
        self._last_admit = -math.inf
        self._closing = False
        self._wedged = False
        self.last_load: LoadReport | None = None
        self.started_total = 0
        self.finished_total: dict[tuple[str, str], int] = {}
        self.gate: OwnershipGate | None = None
        """Set by the service when it runs in a fleet: checks wait for the lease."""

    # --------------------------------------------------------- requests
    def request(
        self, aid: str, kind: str, source: str = "local", check_id: str | None = None
    ) -> CheckRecord:
        """Accept a check (queued) or refuse it.

        ``check_id`` keeps the id of a check taken over from another instance (its
        queue was handed over, or it went away); a new id is made otherwise.

        Raises
        ------
        CheckRefused
            One subclass per reason (:mod:`service.core.errors`); ``not_owner`` (with
            ``owner``) when another instance of the fleet serves the actuator.
        """
        if kind not in CHECK_KINDS:
            raise CheckNotApplicable(
                f"kind must be 'homing' or 'self_check', got {kind!r}", code="bad_kind"
            )
        ck: CheckKind = "homing" if kind == "homing" else "self_check"
        if not isinstance(aid, str) or not AID_RE.match(aid):
            raise CheckNotApplicable(f"not an actuator id: {aid!r}", code="bad_aid")
        with self._lock:
            if self._closing:
                raise ServiceUnavailable("the service is shutting down", code="shutting_down")
            a = self.registry.get(aid)
            if a is None:
                raise UnknownActuator(f"no actuator {aid!r} has been seen", aid=aid)
            if not a.present:
                raise ActuatorAbsent(
                    f"actuator {aid!r} is not present (no liveliness)", aid=aid
                )
            if self.gate is not None:
                other = self.gate.accepts(aid)
                if other is not None:
                    raise ServiceUnavailable(
                        f"actuator {aid!r} is served by instance {other}",
                        code="not_owner",
                        aid=aid,
                        owner=other,
                    )
            if a.active_check is not None:
                raise CheckBusy(
                    f"check {a.active_check} is already queued or running on {aid!r}",
                    aid=aid,
                    check_id=a.active_check,
                )
            if a.description_error is not None and not a.transient_error:
                raise CheckNotApplicable(a.description_error, code="bad_description", aid=aid)
            if a.params is not None:
                sensor = a.params.position_sensor.kind
                if sensor != REQUIRED_SENSOR[ck]:
                    raise CheckNotApplicable(
                        f"{kind} needs an {REQUIRED_SENSOR[ck]} position sensor; {aid!r} has "
                        f"an {sensor} one",
                        code="wrong_sensor",
                        aid=aid,
                    )
            if len(self._queue) >= self.admission.max_queued:
                raise ServiceUnavailable(
                    f"{len(self._queue)} checks are already waiting", code="queue_full"
                )
            if check_id is not None and (not AID_RE.match(check_id) or check_id in self._checks):
                raise CheckNotApplicable(f"check id {check_id!r} is taken or invalid",
                                         code="bad_check_id")
            rec = CheckRecord(
                check_id=check_id or uuid.uuid4().hex[:16],
                aid=aid,
                kind=ck,
                state="queued",
                queued_at=datetime.now(UTC),
                source=source,
            )
            self._checks[rec.check_id] = rec
            a.active_check = rec.check_id
            self._queue.append(rec.check_id)
            position = len(self._queue) - 1
            snap = rec.snapshot()
        log.info("check %s (%s) queued on %s at position %d", rec.check_id, kind, aid, position)
        self.bus.publish(
            CheckQueued(rec.check_id, aid, ck, iso_utc(rec.queued_at), position)
        )
        self.pump()
        return snap

    def set_calibration(self, aid: str, version: int | None, cal: Calibration | None) -> None:
        """Apply ``cal`` (``version``) to the checks of ``aid`` from the next one; None removes."""
        with self._lock:
            if cal is None or version is None:
                self._calibrations.pop(aid, None)
            else:
                self._calibrations[aid] = (version, cal)

    def calibration(self, aid: str) -> tuple[int, Calibration] | None:
        with self._lock:
            return self._calibrations.get(aid)

    # --------------------------------------------------------- admission
    def _per_sample_cost(self) -> float:
        ld = self._load
        return ld.cost if ld.measured else max(ld.cost, self.admission.cost_s_per_sample)

    def _room(self) -> bool:
        adm = self.admission
        if len(self._in_loop) >= adm.max_active or self._wedged:
            return False
        if self._in_loop and self.clock() - self._last_admit < adm.ramp_s:
            return False  # slow start (module docstring); the next LoadReport pumps again
        rate = sum(r.sample_rate_hz for r in self._in_loop.values()) + 1000.0
        return True if not self._in_loop else (
            self._per_sample_cost() * rate <= adm.utilisation_limit
            and self._load.cpu * rate <= adm.utilisation_limit * adm.cpu_cores
            and self._load.lateness_p99 < 0.005
        )

    def pump(self) -> None:
        """Start queued checks while there is room (call after anything changes)."""
        finished: list[tuple[CheckRecord, str, bool]] = []
        started: list[CheckRecord] = []
        moved = False
        with self._lock:
            for cid in list(self._queue):
                rec = self._checks[cid]
                a = self.registry.get(rec.aid)
                if a is None or not a.present:
                    self._queue.remove(cid)
                    finished.append((rec, f"actuator {rec.aid} went away while queued", True))
                    continue
                if not a.fetched:
                    continue  # its description is on the way
                if self.gate is not None and not self.gate.drivable(rec.aid):
                    continue  # the lease is not ours alone yet (another instance, settling)
                if a.params is None:
                    self._queue.remove(cid)
                    finished.append((rec, f"cannot run: {a.description_error}", True))
                    continue
                sensor = a.params.position_sensor.kind
                if sensor != REQUIRED_SENSOR[rec.kind]:
                    self._queue.remove(cid)
                    finished.append(
                        (rec, f"cannot run: {rec.kind} needs an {REQUIRED_SENSOR[rec.kind]} "
                         f"position sensor, not {sensor}", True)
                    )
                    continue
                if not self._room():
                    break
                self._queue.remove(cid)
                moved = True
                params, config = a.params, self.check_config
                cal = self._calibrations.get(rec.aid)
                if cal is not None and config.estimator == "pycnometer":
                    params, config = apply_calibration(params, config, cal[1])
                    rec.calibration_version = cal[0]
                rec.state = "running"
                rec.started_at = datetime.now(UTC)
                rec.pre_health = a.health
                rec.sample_rate_hz = params.sample_rate_hz
                self._in_loop[cid] = rec
                self._last_admit = self.clock()
                self.started_total += 1
                job = CheckJob(
                    check_id=cid,
                    aid=rec.aid,
                    kind=rec.kind,
                    params=params,
                    config=config,
                    window_timeout_s=self.run.get("window_timeout_s", 5.0),
                    silence_timeout_s=self.run.get("silence_timeout_s", 0.25),
                    window_duration_s=self.run.get("window_duration_s", 20.0),
                )
                started.append(rec.snapshot())
                self.loop.submit(job)
            queued = [(self._checks[c], i) for i, c in enumerate(self._queue)]
        for rec in started:
            assert rec.started_at is not None
            self.bus.publish(CheckStarted(rec.check_id, rec.aid, rec.kind, iso_utc(rec.started_at)))
        if moved or finished:
            for rec, pos in queued:
                self.bus.publish(
                    CheckQueued(rec.check_id, rec.aid, rec.kind, iso_utc(rec.queued_at), pos)
                )
        for rec, reason, refused in finished:
            self._finish_unrun(rec, reason, refused)

    def queue(self) -> list[CheckRecord]:
        """The checks waiting for room, in order."""
        with self._lock:
            return [self._checks[c].snapshot() for c in self._queue]

    def queue_position(self, check_id: str) -> int | None:
        with self._lock:
            try:
                return list(self._queue).index(check_id)
            except ValueError:
                return None

    # ------------------------------------------------------ engine events
    def on_engine_event(self, ev: EngineEvent) -> None:
        """An event of the real-time loop (called from the dispatcher thread)."""
        if isinstance(ev, LiveSample):
            with self._lock:
                rec = self._checks.get(ev.check_id)
                if rec is not None:
                    rec.phase = ev.phase
            self.bus.publish(
                LiveUpdate(
                    ev.check_id, ev.aid, ev.t, ev.y_hat, ev.criterion, ev.force_n, ev.p_t, ev.phase
                )
            )
        elif isinstance(ev, SlotDrove):
            with self._lock:
                rec = self._checks.get(ev.check_id)
                if rec is None:
                    return
                rec.drove = True
                kind = rec.kind
            self.bus.publish(CheckDriving(ev.check_id, ev.aid))
            self._set_health(ev.aid, policy.running(kind, ev.check_id))
        elif isinstance(ev, SlotFinished):
            self._finish(ev)
            self.pump()
        elif isinstance(ev, LoadReport):
            self.last_load = ev
            self._wedged = False  # it turns
            ld = self._load
            cost = max(ev.cost_s_per_sample, ev.loop_cpu_s_per_sample)
            if ev.samples_per_s > 200.0 and cost > 0.0:
                ld.history.append(cost)
                ld.cost = max(ld.history)
                ld.cpu_history.append(ev.cpu_s_per_sample)
                ld.cpu = max(ld.cpu_history)
                ld.measured = True
            ld.lateness_p99 = ev.lateness_p99_s if ev.active else 0.0
            self.pump()
        elif isinstance(ev, SlotStarted):
            pass

    def _set_health(self, aid: str, h: Health) -> None:
        if self.registry.set_health(aid, h, time.monotonic()):
            self.bus.publish(HealthChanged(aid, h))

    def _finish(self, ev: SlotFinished) -> None:
        ended = datetime.now(UTC)
        report = ev.report
        counters = dict(report.counters)
        for k, v in ev.link.items():
            counters[f"link_{k}"] = v
        for k, n in ev.dropped.items():
            key, _, why = k.partition("|")
            self.drops.add(key, why, n)
        with self._lock:
            rec = self._checks.get(ev.check_id)
            if rec is None or rec.state == "finished":
                log.error("loop finished unknown or ended check %s", ev.check_id)
                return
            self._in_loop.pop(ev.check_id, None)
            a = self.registry.get(rec.aid)
            resolution = (
                a.params.position_sensor.resolution_m
                if a is not None and a.params is not None
                else None
            )
        try:
            result = CheckResult.from_report(
                report,
                rec.started_at or ended,
                ended,
                service=self.instance,
                calibrated=rec.calibration_version is not None,
                calibration_version=rec.calibration_version,
                dropped=dict(ev.dropped),
            )
            # a homing's offset also in encoder counts (CiA 402 home offset), once, here
            result = replace(result, counters=counters).with_counts(resolution)
        except Exception as exc:  # noqa: BLE001 - a check always ends, and is never ok unread
            log.exception("check %s: its result could not be built", ev.check_id)
            reason = f"internal error: its result could not be built ({type(exc).__name__})"
            self._finish_unrun(rec, reason, refused=not rec.drove)
            return
        self._record_end(rec, result, report)

    def end_wedged(self, reason: str) -> None:
        """End every check in the loop, which has stopped turning (``reason``): aborted,
        never ok; what the loop may still say of them later is ignored."""
        with self._lock:
            recs = list(self._in_loop.values())
            self._in_loop.clear()
            self._wedged = True  # nothing more goes in until the loop reports again
        for rec in recs:
            log.error("check %s ended: %s", rec.check_id, reason)
            self._finish_unrun(rec, reason, refused=not rec.drove)

    def _finish_unrun(self, rec: CheckRecord, reason: str, refused: bool) -> None:
        """End a check the loop has no word on that can be used (it never reached the
        loop, the loop stopped turning, or its report could not be made a result)."""
        now = datetime.now(UTC)
        with self._lock:
            a = self.registry.get(rec.aid)
            sensor = (
                a.params.position_sensor.kind
                if a is not None and a.params is not None
                else "?"
            )
        report = CheckReport.aborted(rec.check_id, rec.aid, rec.kind, sensor, reason, refused)
        result = CheckResult.from_report(
            report, rec.started_at or rec.queued_at, now, service=self.instance
        )
        self._record_end(rec, result, report)

    def _record_end(self, rec: CheckRecord, result: CheckResult, report: CheckReport) -> None:
        with self._lock:
            rec.state = "finished"
            rec.ended_at = datetime.now(UTC)
            rec.result = result
            rec.phase = None
            a = self.registry.get(rec.aid)
            health: Health | None = None
            if a is not None:
                if a.active_check == rec.check_id:
                    a.active_check = None
                a.latest = result
                before = rec.pre_health or a.health
                health, a.aborts_in_a_row = policy.after_check(
                    before,
                    result,
                    a.aborts_in_a_row,
                    drove=rec.drove,
                    interrupted=rec.interrupted is not None,
                    policy=self.health_policy,
                )
            key = (result.kind, result.outcome.value)
            self.finished_total[key] = self.finished_total.get(key, 0) + 1
            self._finished.append(rec.check_id)
            while len(self._finished) > self.keep_finished:
                self._checks.pop(self._finished.popleft(), None)
            self.registry.changed.notify_all()
        log.info(
            "check %s on %s: %s %s", result.check_id, result.aid, result.outcome.value,
            result.reason,
        )
        self.bus.publish(CheckFinished(result, report.trace))
        if health is not None:
            self._set_health(rec.aid, health)

    # ------------------------------------------------------------ cancel
    def cancel(self, check_id: str, reason: str, restore: bool = True) -> bool:
        """Abort a queued or running check; False if it is not active."""
        with self._lock:
            rec = self._checks.get(check_id)
            if rec is None or rec.state == "finished":
                return False
            rec.interrupted = reason
            if rec.state == "queued":
                self._queue.remove(check_id)
                queued = True
            else:
                queued = False
        if queued:
            self._finish_unrun(rec, reason, True)
            self.pump()
        else:
            self.loop.submit_cancel(check_id, reason, restore)
        return True

    def forget(self, check_id: str) -> CheckRecord | None:
        """Drop a queued check without a result (it is handed over to another instance
        under the same id); the record, or None if it is not queued."""
        with self._lock:
            rec = self._checks.get(check_id)
            if rec is None or rec.state != "queued" or check_id not in self._queue:
                return None
            self._queue.remove(check_id)
            del self._checks[check_id]
            a = self.registry.get(rec.aid)
            if a is not None and a.active_check == check_id:
                a.active_check = None
            self.registry.changed.notify_all()
        self.pump()
        return rec

    def end_forgotten(self, rec: CheckRecord, reason: str) -> None:
        """End a check :meth:`forget` dropped whose hand-over failed (aborted, with reason)."""
        with self._lock:
            self._checks[rec.check_id] = rec
        self._finish_unrun(rec, reason, True)

    def actuator_gone(self, aid: str, check_id: str, reason: str) -> None:
        """The adapter of ``aid`` went away: its data is gone, release at once."""
        self.cancel(check_id, reason, restore=False)

    def close(self, reason: str = "service shutting down", timeout_s: float = 10.0) -> None:
        """Refuse new checks, end the queued ones, abort the running ones (with restore)."""
        with self._lock:
            self._closing = True
            queued = list(self._queue)
            running = list(self._in_loop)
        for cid in queued:
            self.cancel(cid, reason)
        for cid in running:
            self.cancel(cid, reason, restore=True)
        self.registry.wait_for(lambda: not self._in_loop, timeout_s)

    # ------------------------------------------------------------- reads
    def get(self, check_id: str) -> CheckRecord | None:
        with self._lock:
            rec = self._checks.get(check_id)
            return rec.snapshot() if rec is not None else None

    def active(self) -> list[CheckRecord]:
        with self._lock:
            return [r.snapshot() for r in self._checks.values() if r.state != "finished"]

    def running_count(self) -> int:
        with self._lock:
            return len(self._in_loop)

    def wait_result(self, check_id: str, timeout_s: float) -> CheckResult | None:
        """Wait for the result of ``check_id``; None on timeout."""
        def done() -> bool:
            rec = self._checks.get(check_id)
            return rec is not None and rec.result is not None

        if not self.registry.wait_for(done, timeout_s):
            return None
        with self._lock:
            rec = self._checks.get(check_id)
            return rec.result if rec is not None else None
