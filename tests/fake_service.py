"""An in-memory :class:`~service.api.facade.ServiceFacade` for API tests.

It behaves like the Zenoh service where the API can see it (refusals, states,
listeners, live subscriptions) but runs nothing: a test drives each check with
:meth:`FakeService.emit` and :meth:`FakeService.finish`. The networked service
itself is tested through the API in ``test_api_live.py``.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from datetime import UTC, datetime
from typing import Any

from service.api.facade import (
    ActuatorNotPresent,
    ActuatorStatus,
    CheckAlreadyRunning,
    CheckListener,
    CheckNotApplicable,
    CheckStatus,
    LatencyStats,
    LiveSample,
    Readiness,
    ServiceMetrics,
    UnknownActuator,
    UnknownCheck,
    Unsubscribe,
)
from service.core.check import TRACE_FIELDS
from service.core.params import ActuatorParams

_SENSOR_FOR = {"homing": "incremental", "self_check": "absolute"}


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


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


class FakeService:
    """Scripted service: actuators are added by the test, checks finished by it."""

    def __init__(self) -> None:
        self.calibrations: dict[str, tuple[int | None, dict[str, Any] | None]] = {}
        self.params: dict[str, ActuatorParams] = {}
        self._lock = threading.Lock()
        self._actuators: dict[str, ActuatorStatus] = {}
        self._checks: dict[str, CheckStatus] = {}
        self._traces: dict[str, dict[str, list[float]]] = {}
        self._subs: dict[str, list[tuple[Callable[[LiveSample], None], Callable[[Any], None]]]] = {}
        self._listeners: list[CheckListener] = []
        self._ids = itertools.count(1)
        self.ready = True
        self.dropped: dict[str, int] = {}
        self.latency: LatencyStats | None = None
        self.started: list[tuple[str, str]] = []

    # ------------------------------------------------------------ scripting
    def add(
        self,
        aid: str,
        sensor_kind: str = "incremental",
        present: bool = True,
        health: str = "NORMAL",
        reason: str = "discovered; not checked yet",
    ) -> None:
        """Make an actuator known."""
        with self._lock:
            self._actuators[aid] = ActuatorStatus(
                aid=aid,
                present=present,
                health=health,
                health_reason=reason,
                sensor_kind=sensor_kind,
            )

    def set_present(self, aid: str, present: bool) -> None:
        with self._lock:
            self._actuators[aid] = replace(self._actuators[aid], present=present)

    def emit(self, check_id: str, sample: Mapping[str, Any]) -> None:
        """Publish one live sample of a running check."""
        with self._lock:
            subs = list(self._subs.get(check_id, []))
            self._checks[check_id] = replace(
                self._checks[check_id], phase=str(sample.get("phase", "excite"))
            )
        for on_sample, _ in subs:
            on_sample(dict(sample))

    def finish(
        self,
        check_id: str,
        outcome: str = "ok",
        reason: str = "",
        trace: dict[str, list[float]] | None = None,
        **fields: Any,
    ) -> dict[str, Any]:
        """End a check: result to the listeners and subscribers; health updated."""
        with self._lock:
            chk = self._checks[check_id]
            a = self._actuators[chk.aid]
        tr = trace if trace is not None else (make_trace() if outcome != "aborted" else {})
        homing = chk.kind == "homing"
        result: dict[str, Any] = {
            "check_id": check_id,
            "aid": chk.aid,
            "kind": chk.kind,
            "outcome": outcome,
            "reason": reason,
            "y_hat_m": -0.00993 if outcome != "aborted" else None,
            "uncertainty_m": 1.95e-4 if outcome != "aborted" else None,
            "sensor_kind": a.sensor_kind,
            "sensor_value_m": -0.0173,
            "offset_m": 0.00737 if homing and outcome == "ok" else None,
            "residual_m": None if homing else (0.0021 if outcome == "fault" else 1e-5),
            "max_abs_force_n": 36.9,
            "max_displacement_m": 0.0,
            "duration_s": 3.13,
            "started_at": chk.started_at,
            "ended_at": _now(),
            "counters": {"samples": len(tr.get("t", []))},
        }
        result.update(fields)
        health = {"ok": "NORMAL", "fault": "FAILURE"}.get(outcome, a.health)
        with self._lock:
            self._checks[check_id] = replace(
                chk, state="finished", ended_at=result["ended_at"], result=result, phase=None
            )
            self._traces[check_id] = tr
            self._actuators[chk.aid] = replace(
                a,
                active_check_id=None,
                last_result=result,
                health=health,
                health_reason=reason or "check passed",
            )
            subs = self._subs.pop(check_id, [])
            listeners = list(self._listeners)
        for listener in listeners:
            listener.check_finished(result, tr or None)
        for _, on_end in subs:
            on_end(result)
        return result

    def forget(self, check_id: str) -> None:
        """Drop a finished check from memory (the API must then use the store)."""
        with self._lock:
            self._checks.pop(check_id, None)
            self._traces.pop(check_id, None)

    # --------------------------------------------------------------- facade
    def list_actuators(self) -> Sequence[ActuatorStatus]:
        with self._lock:
            return list(self._actuators.values())

    def get_actuator(self, aid: str) -> ActuatorStatus:
        with self._lock:
            a = self._actuators.get(aid)
        if a is None:
            raise UnknownActuator(f"no actuator {aid!r} has been seen", aid=aid)
        return a

    def start_check(self, aid: str, kind: str) -> str:
        a = self.get_actuator(aid)
        if not a.present:
            raise ActuatorNotPresent(f"actuator {aid!r} is not present", aid=aid)
        if a.active_check_id is not None:
            raise CheckAlreadyRunning(
                f"check {a.active_check_id} is already running on {aid!r}",
                aid=aid,
                check_id=a.active_check_id,
            )
        if a.sensor_kind != _SENSOR_FOR.get(kind):
            raise CheckNotApplicable(
                f"{kind} needs an {_SENSOR_FOR.get(kind)} sensor", code="wrong_sensor", aid=aid
            )
        check_id = f"chk{next(self._ids):04d}"
        status = CheckStatus(check_id, aid, kind, "running", _now(), phase="baseline")
        with self._lock:
            self._checks[check_id] = status
            self._actuators[aid] = replace(
                a, active_check_id=check_id, health="CHECK_FUNCTION", health_reason="running"
            )
            listeners = list(self._listeners)
            self.started.append((aid, kind))
        for listener in listeners:
            listener.check_started(status)
        return check_id

    def get_check(self, check_id: str) -> CheckStatus | None:
        with self._lock:
            return self._checks.get(check_id)

    def get_trace(self, check_id: str) -> Mapping[str, Sequence[float]] | None:
        with self._lock:
            return self._traces.get(check_id)

    def subscribe_live(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[Mapping[str, Any]], None],
    ) -> Unsubscribe:
        with self._lock:
            chk = self._checks.get(check_id)
            if chk is None:
                raise UnknownCheck(f"no check {check_id!r}")
            if chk.state == "finished":
                result = chk.result
                entry = None
            else:
                entry = (on_sample, on_end)
                self._subs.setdefault(check_id, []).append(entry)
                result = None
        if entry is None:
            assert result is not None
            on_end(result)

        def unsubscribe() -> None:
            with self._lock:
                if entry is not None and entry in self._subs.get(check_id, []):
                    self._subs[check_id].remove(entry)

        return unsubscribe

    def subscribers(self, check_id: str) -> int:
        with self._lock:
            return len(self._subs.get(check_id, []))

    def set_calibration(
        self, aid: str, version: int | None, data: Mapping[str, Any] | None
    ) -> None:
        self.calibrations[aid] = (version, dict(data) if data is not None else None)

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        if aid not in self.params:
            return None
        return self.params[aid]

    def readiness(self) -> Readiness:
        if self.ready:
            return Readiness(True, (), {"session": "open"})
        return Readiness(False, ("zenoh session closed",), {"session": "closed"})

    def metrics(self) -> ServiceMetrics:
        with self._lock:
            active = sum(1 for c in self._checks.values() if c.state != "finished")
            present = sum(1 for a in self._actuators.values() if a.present)
        return ServiceMetrics(
            active_checks=active,
            dropped_payloads=dict(self.dropped),
            loop_latency=self.latency,
            actuators_present=present,
        )

    def add_listener(self, listener: CheckListener) -> None:
        with self._lock:
            self._listeners.append(listener)
