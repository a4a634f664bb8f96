"""Service and store objects → wire models; the lookups routes share."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from ..core.check import TRACE_FIELDS
from ..core.errors import UnknownActuator
from ..core.results import CheckResult
from ..engine.store import CheckRecord, trace_table
from ..port import ActuatorView, CheckView, Coverage
from .deps import AppContext
from .errors import ApiError
from .schemas import ActuatorOut, CheckLinks, CheckOut, FleetOut, HealthOut, ResultOut

__all__ = [
    "API_PREFIX",
    "check_links",
    "check_from_view",
    "result_out",
    "check_from_record",
    "find_check",
    "actuator_out",
    "known_actuator",
    "ordered_fields",
    "json_trace",
    "fleet_out",
]

API_PREFIX = "/api/v1"


def check_links(check_id: str) -> CheckLinks:
    """URLs of a check's resources."""
    base = f"{API_PREFIX}/checks/{check_id}"
    return CheckLinks(
        self=base,
        trace=f"{base}/trace",
        trace_csv=f"{base}/trace.csv",
        report_png=f"{base}/report.png",
        live=f"{base}/live",
    )


def _result(result: Mapping[str, Any] | None) -> ResultOut | None:
    if result is None:
        return None
    clean = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in result.items()
    }
    return ResultOut.model_validate(clean)


def result_out(result: CheckResult | None) -> ResultOut | None:
    """The wire model of a typed result."""
    return _result(result.to_json()) if result is not None else None


def check_from_view(s: CheckView, trace_points: int = 0) -> CheckOut:
    """A check the service holds."""
    res = result_out(s.result)
    return CheckOut(
        check_id=s.check_id,
        aid=s.aid,
        kind=s.kind,
        state=s.state,
        phase=s.phase,
        position=s.position,
        outcome=res.outcome if res is not None else None,
        reason=res.reason if res is not None else "",
        queued_at=s.queued_at,
        started_at=s.started_at or s.queued_at,
        ended_at=s.ended_at,
        result=res,
        trace_points=trace_points,
        links=check_links(s.check_id),
    )


def check_from_record(r: CheckRecord) -> CheckOut:
    """A check from the history."""
    return CheckOut(
        check_id=r.check_id,
        aid=r.aid,
        kind=r.kind,
        state=r.state,
        outcome=r.outcome,  # type: ignore[arg-type]
        reason=r.reason,
        started_at=r.started_at,
        ended_at=r.ended_at,
        result=_result(r.result),
        trace_points=r.trace_points,
        links=check_links(r.check_id),
    )


def find_check(ctx: AppContext, check_id: str) -> CheckOut:
    """The service's view while it runs, the store's once finished; 404 if neither."""
    live = ctx.port.get_check(check_id)
    store = ctx.store
    rec = store.get(check_id) if store is not None else None
    if live is not None and (live.state != "finished" or rec is None or rec.state != "finished"):
        return check_from_view(live, rec.trace_points if rec is not None else 0)
    if rec is not None:
        return check_from_record(rec)
    raise ApiError(404, "check_not_found", f"no check {check_id!r}", {"check_id": check_id})


def _status_or_none(ctx: AppContext, aid: str) -> ActuatorView | None:
    try:
        return ctx.port.get_actuator(aid)
    except UnknownActuator:
        return None


def known_actuator(ctx: AppContext, aid: str) -> ActuatorView | None:
    """The service's status of ``aid``, None if only the history knows it; 404 if neither."""
    st = _status_or_none(ctx, aid)
    if st is not None:
        return st
    store = ctx.store
    if store is not None and store.history(aid, limit=1).total > 0:
        return None
    raise ApiError(404, "actuator_not_found", f"no actuator {aid!r}", {"aid": aid})


def actuator_out(ctx: AppContext, aid: str, st: ActuatorView | None) -> ActuatorOut:
    """An actuator, its last result completed from the history if the service has none."""
    last: Mapping[str, Any] | None = (
        st.last_result.to_json() if st is not None and st.last_result is not None else None
    )
    store = ctx.store
    if last is None and store is not None:
        rec = store.latest(aid)
        last = rec.result if rec is not None else None
    if st is not None:
        health = HealthOut.of(st.health.status, st.health.reason, st.health.check_id)
    else:
        health = HealthOut.of("FAILURE", "adapter not present (known from the history only)")
    base = f"{API_PREFIX}/actuators/{aid}"
    active = (
        ctx.port.get_check(st.active_check_id)
        if st is not None and st.active_check_id is not None
        else None
    )
    return ActuatorOut(
        active_check_state=(
            active.state if active is not None and active.state != "finished" else None
        ),
        queue_position=active.position if active is not None else None,
        aid=aid,
        present=st.present if st is not None else False,
        health=health,
        sensor_kind=(st.sensor_kind if st is not None else None)
        or (str(last["sensor_kind"]) if last and last.get("sensor_kind") else None),
        active_check_id=st.active_check_id if st is not None else None,
        last_result=_result(last),
        links={
            "self": base,
            "checks": f"{base}/checks",
            "health": f"{base}/health",
            "offset": f"{base}/offset",
            "latest_result": f"{base}/result/latest",
        },
        service=st.service if st is not None else None,
    )


def fleet_out(cov: Coverage | None) -> FleetOut | None:
    """Who answered a fleet-wide question (None outside a fleet)."""
    if cov is None:
        return None
    return FleetOut(
        answered=list(cov.answered),
        unanswered=list(cov.unanswered),
        timeout_s=cov.timeout_s,
        latency_ms={k: v * 1e3 for k, v in cov.latency_s.items()},
    )


def ordered_fields(trace: Mapping[str, Sequence[float]]) -> list[str]:
    """TRACE_FIELDS first (in their order), then any others alphabetically."""
    known = [f for f in TRACE_FIELDS if f in trace]
    return known + sorted(f for f in trace if f not in TRACE_FIELDS)


def json_trace(trace: Mapping[str, Sequence[float]]) -> dict[str, list[float | None]]:
    """The trace's table (:func:`~service.engine.store.trace_table`), NaN/inf as None."""
    table = trace_table(trace)
    return {
        k: [float(x) if math.isfinite(x) else None for x in table[k]] for k in ordered_fields(table)
    }
