"""``/healthz``, ``/readyz``, ``/metrics`` and ``/api/v1/schedule``."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, Response

from ...engine.store import iso_utc
from ..deps import CtxDep, ReadAccess
from ..errors import error_responses
from ..metrics import CONTENT_TYPE, render_metrics
from ..schemas import LivenessOut, PlannedCheckOut, ReadinessOut, ScheduleOut
from ..strict import StrictJsonRoute
from ..views import API_PREFIX

__all__ = ["probes", "metrics_router", "schedule_router"]

probes = APIRouter(route_class=StrictJsonRoute, tags=["system"])
metrics_router = APIRouter(route_class=StrictJsonRoute, tags=["system"], dependencies=[ReadAccess])
schedule_router = APIRouter(
    route_class=StrictJsonRoute,
    prefix=f"{API_PREFIX}/schedule",
    tags=["schedule"],
    dependencies=[ReadAccess],
)


@probes.get("/healthz", response_model=LivenessOut, operation_id="system-liveness")
def healthz() -> LivenessOut:
    """Liveness: the process serves requests (nothing else is checked)."""
    return LivenessOut()


@probes.get(
    "/readyz",
    response_model=ReadinessOut,
    operation_id="system-readiness",
    responses={503: {"model": ReadinessOut, "description": "Not ready; `reasons` say why."}},
)
def readyz(ctx: CtxDep) -> JSONResponse:
    """Readiness: the service is connected and the history is open (503 otherwise)."""
    r = ctx.port.readiness()
    reasons = list(r.reasons)
    if ctx.store is None and not any("history" in r for r in reasons):
        reasons.append("the check history is not open")
    body = ReadinessOut(ready=not reasons, reasons=reasons, details=dict(r.details))
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if body.ready else 503)


@metrics_router.get(
    "/metrics",
    operation_id="system-metrics",
    response_class=Response,
    responses={
        200: {
            "content": {"text/plain": {"example": "standstill_active_checks 0\n"}},
            "description": "Prometheus text exposition format 0.0.4.",
        },
        **error_responses(401, 503),
    },
)
def metrics(ctx: CtxDep) -> Response:
    """Counters and gauges in the Prometheus text format."""
    store = ctx.store
    stored = store.count_by_outcome() if store is not None else {}
    text = render_metrics(ctx.port.metrics(), stored, ctx.http.items())
    return Response(text, media_type=CONTENT_TYPE)


@schedule_router.get(
    "", response_model=ScheduleOut, operation_id="schedule-get", responses=error_responses(401)
)
def get_schedule(ctx: CtxDep) -> ScheduleOut:
    """The planned checks of the actuators present (empty without schedule rules)."""
    plan = ctx.port.schedule_plan()
    if plan is None:
        return ScheduleOut(items=[])
    return ScheduleOut(
        items=[
            PlannedCheckOut(
                aid=p.aid,
                kind=p.kind,
                rule=p.rule,
                at=iso_utc(p.at) if p.at is not None else None,
                attempt=p.attempt,
                in_flight=p.in_flight,
            )
            for p in plan
        ]
    )
