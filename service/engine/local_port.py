""":class:`~service.port.ServicePort` in-process, over a running
:class:`~service.engine.service.StandstillService` (its live data comes from the event bus,
with no round trip through Zenoh)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime
from typing import Any

from ..core.errors import UnknownActuator, UnknownCheck
from ..core.params import ActuatorParams
from ..core.results import CheckResult, iso_utc
from ..port import (
    ActuatorView,
    CheckView,
    HistoryReader,
    LiveSample,
    PortEvent,
    PortMetrics,
    Readiness,
    Unsubscribe,
)
from .events import CheckFinished, CheckQueued, CheckStarted, HealthChanged, LiveUpdate
from .history import History
from .lifecycle import CheckRecord
from .registry import ActuatorStatus
from .schedule import ScheduleDriver
from .scheduler import PlannedCheck
from .service import StandstillService
from .store import CalibrationRecord

__all__ = ["LocalPort", "actuator_view", "check_view"]

log = logging.getLogger(__name__)

_RECORD_WAIT_S = 5.0
"""Longest wait for the history to write a finished check before it is shown."""


def _iso(t: datetime | None) -> str | None:
    return iso_utc(t) if t is not None else None


def actuator_view(st: ActuatorStatus, instance: str | None = None) -> ActuatorView:
    return ActuatorView(
        aid=st.aid,
        present=st.present,
        health=st.health,
        sensor_kind=st.sensor_kind,
        active_check_id=st.active_check,
        last_result=st.latest,
        description=st.description,
        service=instance,
    )


def check_view(rec: CheckRecord, position: int | None = None) -> CheckView:
    return CheckView(
        check_id=rec.check_id,
        aid=rec.aid,
        kind=rec.kind,
        state=rec.state,
        queued_at=iso_utc(rec.queued_at),
        started_at=_iso(rec.started_at),
        ended_at=_iso(rec.ended_at),
        phase=rec.phase,
        position=position,
        result=rec.result,
    )


class LocalPort:
    """The service's port in the same process (module docstring)."""

    def __init__(self, svc: StandstillService) -> None:
        self.svc = svc
        self.instance = svc.settings.instance
        self._lock = threading.Lock()

    def _history(self) -> History | None:
        return next((e for e in self.svc.extensions if isinstance(e, History)), None)

    def _driver(self) -> ScheduleDriver | None:
        return next((e for e in self.svc.extensions if isinstance(e, ScheduleDriver)), None)

    # --------------------------------------------------------------- live
    def list_actuators(self) -> Sequence[ActuatorView]:
        return [actuator_view(st, self.instance) for st in self.svc.actuators().values()]

    def get_actuator(self, aid: str) -> ActuatorView:
        st = self.svc.registry.status(aid)
        if st is None:
            raise UnknownActuator(f"no actuator {aid!r}", aid=aid)
        return actuator_view(st, self.instance)

    def start_check(self, aid: str, kind: str) -> CheckView:
        cid = self.svc.start_check(aid, kind, source="rest")
        view = self.get_check(cid)
        assert view is not None
        return view

    def get_check(self, check_id: str) -> CheckView | None:
        lc = self.svc.lifecycle
        if lc is None:
            return None
        rec = lc.get(check_id)
        if rec is None:
            return None
        h = self._history()
        if rec.result is not None and h is not None:
            # finished: show it once its record (trace, offset, history) can be read
            h.wait_recorded(check_id, _RECORD_WAIT_S)
        return check_view(rec, lc.queue_position(check_id))

    def queue(self) -> Sequence[CheckView]:
        lc = self.svc.lifecycle
        if lc is None:
            return []
        return [check_view(r, i) for i, r in enumerate(lc.queue())]

    def subscribe_live(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[CheckResult], None],
    ) -> Unsubscribe:
        lc = self.svc.lifecycle
        rec = lc.get(check_id) if lc is not None else None
        if rec is None:
            raise UnknownCheck(f"no check {check_id!r} is held")
        ended = threading.Event()
        h = self._history()

        def end(result: CheckResult) -> None:
            # the result once it is in the history, so that what it names can be read
            if h is not None:
                h.when_recorded(check_id, lambda: on_end(result))
            else:
                on_end(result)

        def live(ev: LiveUpdate) -> None:
            if ev.check_id == check_id and not ended.is_set():
                on_sample(ev.to_json())

        def finished(ev: CheckFinished) -> None:
            if ev.result.check_id == check_id and not ended.is_set():
                ended.set()
                end(ev.result)

        bus = self.svc.bus
        un_live = bus.subscribe("live", live)
        un_end = bus.subscribe("check_finished", finished)
        rec = lc.get(check_id) if lc is not None else None
        if rec is not None and rec.result is not None and not ended.is_set():
            ended.set()
            end(rec.result)

        def unsubscribe() -> None:
            un_live()
            un_end()

        return unsubscribe

    def readiness(self) -> Readiness:
        reasons: list[str] = []
        node = self.svc.node
        if node is None:
            reasons.append("the service is not started")
        elif (stalled := node.loop.wedged_for()) is not None:
            reasons.append(f"the real-time loop has not turned for {stalled:.0f} s")
        h = self._history()
        details: dict[str, Any] = {"instance": self.instance}
        own = self.svc.ownership
        if own is not None:  # its fleet: who is there, how many actuators it drives
            details["members"] = own.members()
            details["leases"] = len(own.leases())
        if h is not None:
            reasons += h.problems()
            details["unrecorded"] = h.counts()[1]
            details["spool"] = str(h.spool.path)
        return Readiness(not reasons, reasons, details)

    def metrics(self) -> PortMetrics:
        m = self.svc.metrics()
        h = self._history()
        finished, unrecorded = h.counts() if h is not None else ({}, 0)
        load = m.load
        return PortMetrics(
            active_checks=m.active_checks,
            queued_checks=m.queued_checks,
            actuators_present=m.actuators_present,
            finished=finished or m.finished_total,
            unrecorded=unrecorded,
            dropped_payloads=m.dropped_payloads,
            loop_utilisation=load.utilisation if load is not None else None,
            loop_cost_s_per_sample=load.cost_s_per_sample if load is not None else None,
            loop_lateness_p99_s=load.lateness_p99_s if load is not None else None,
        )

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        return self.svc.actuator_params(aid)

    # ------------------------------------------------------------ history
    @property
    def history(self) -> HistoryReader | None:
        h = self._history()
        return h.store if h is not None else None

    def calibrations(self, aid: str) -> list[CalibrationRecord]:
        h = self._require_history()
        return h.calibrations(aid)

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

    def _require_history(self) -> History:
        h = self._history()
        if h is None:
            from ..core.errors import ServiceUnavailable

            raise ServiceUnavailable("the service keeps no history", code="store_unavailable")
        return h

    def schedule_plan(self) -> list[PlannedCheck] | None:
        d = self._driver()
        return d.plan() if d is not None else None

    def call(self, op: str, args: Mapping[str, Any] | None = None) -> Any:
        """An operation an extension of the service answers (its ``api_ops``, e.g. the
        self-calibration's ``commissioning``), as :meth:`RemotePort.call
        <service.engine.remote_port.RemotePort.call>` asks it over Zenoh.

        Raises
        ------
        ServiceUnavailable
            No extension answers ``op``.
        """
        for ext in self.svc.extensions:
            fn = getattr(ext, "api_ops", {}).get(op)
            if fn is not None:
                return fn(dict(args or {}))
        from ..core.errors import ServiceUnavailable

        raise ServiceUnavailable(f"this service does not answer {op!r}", code="not_available")

    def subscribe_events(self, on_event: Callable[[PortEvent], None]) -> Unsubscribe:
        bus = self.svc.bus

        def health(ev: HealthChanged) -> None:
            on_event(PortEvent("health", ev.aid, health=ev.health))

        def state(ev: CheckQueued | CheckStarted) -> None:
            view = self.get_check(ev.check_id)
            if view is not None:
                on_event(PortEvent("state", ev.aid, check=view))

        def finished(ev: CheckFinished) -> None:
            on_event(PortEvent("result", ev.result.aid, result=ev.result))

        uns = [
            bus.subscribe("health", health),
            bus.subscribe("check_queued", state),
            bus.subscribe("check_started", state),
            bus.subscribe("check_finished", finished),
        ]

        def unsubscribe() -> None:
            for u in uns:
                u()

        return unsubscribe
