"""``/api/v1/checks``: one check, its trace (JSON, CSV), its report PNG, its live stream."""

from __future__ import annotations

import asyncio
import csv
import io
import json
import math
from collections import deque
from collections.abc import AsyncIterator, Mapping, Sequence
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import Response, StreamingResponse
from starlette.concurrency import run_in_threadpool

from ...core.check import CheckReport
from ...core.errors import UnknownCheck
from ...core.results import CheckResult
from ...core.types import Outcome
from ...engine.store import downsample_trace, trace_table
from ...port import LiveSample
from ..deps import AppContext, CtxDep, ReadAccess
from ..errors import ApiError, error_responses
from ..schemas import CheckOut, CheckPageOut, TraceOut
from ..strict import StrictJsonRoute
from ..views import API_PREFIX, find_check, json_trace, ordered_fields
from .actuators import (
    KindQuery,
    LimitQuery,
    OffsetQuery,
    OutcomeQuery,
    TimeQuery,
    history_page,
)

__all__ = ["router", "report_from", "trace_csv"]

router = APIRouter(
    route_class=StrictJsonRoute,
    prefix=f"{API_PREFIX}/checks",
    tags=["checks"],
    dependencies=[ReadAccess],
)

CheckIdPath = Annotated[
    str,
    Path(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="Check id.", examples=["3f9c0a1b2d4e"]),
]
_SSE_PING_S = 15.0


def _trace_of(ctx: AppContext, check_id: str) -> tuple[Mapping[str, Sequence[float]], str]:
    """(trace, source): the full one while the service holds it, else the stored one."""
    find_check(ctx, check_id)  # 404 if unknown
    store = ctx.store
    try:
        stored = store.trace(check_id) if store is not None else None
    except ValueError as exc:  # a damaged row: the result itself stays readable
        raise ApiError(
            500, "trace_unreadable", f"the stored trace of check {check_id!r} cannot be read: "
            f"{exc}", {"check_id": check_id},
        ) from exc
    if stored:
        return stored, "store"
    raise ApiError(404, "no_trace", f"check {check_id!r} has no trace", {"check_id": check_id})


def trace_csv(trace: Mapping[str, Sequence[float]]) -> str:
    """CSV text: a header of field names, one row per sample; NaN is an empty cell."""
    table = trace_table(trace)
    fields = ordered_fields(table)
    n = len(table[fields[0]]) if fields else 0
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(fields)
    cols = [table[f] for f in fields]
    for i in range(n):
        w.writerow(["" if not math.isfinite(c[i]) else repr(float(c[i])) for c in cols])
    return buf.getvalue()


def _opt_float(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def report_from(result: Mapping[str, Any], trace: Mapping[str, Sequence[float]]) -> CheckReport:
    """A :class:`CheckReport` rebuilt from a result object and a trace (for the plots)."""
    from ...core.check import TRACE_FIELDS

    table = trace_table(trace)
    n = len(next(iter(table.values()))) if table else 0
    full = {f: [float(x) for x in table.get(f, [math.nan] * n)] for f in TRACE_FIELDS}
    counters = result.get("counters")
    return CheckReport(
        check_id=str(result.get("check_id", "")),
        aid=str(result.get("aid", "")),
        kind="homing" if result.get("kind") == "homing" else "self_check",
        outcome=Outcome(str(result.get("outcome", "aborted"))),
        reason=str(result.get("reason") or ""),
        y_hat_m=_opt_float(result.get("y_hat_m")),
        uncertainty_m=_opt_float(result.get("uncertainty_m")),
        sensor_kind=str(result.get("sensor_kind") or ""),
        sensor_value_m=_opt_float(result.get("sensor_value_m")),
        offset_m=_opt_float(result.get("offset_m")),
        residual_m=_opt_float(result.get("residual_m")),
        max_abs_force_n=_opt_float(result.get("max_abs_force_n")) or 0.0,
        max_displacement_m=_opt_float(result.get("max_displacement_m")) or 0.0,
        duration_s=_opt_float(result.get("duration_s")) or 0.0,
        converged_at_s=_opt_float(result.get("converged_at_s")),
        counters=dict(counters) if isinstance(counters, Mapping) else {},
        trace=full,
    )


@router.get(
    "", response_model=CheckPageOut, operation_id="checks-list", responses=error_responses(401, 422)
)
def list_checks(
    ctx: CtxDep,
    aid: Annotated[
        str | None, Query(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="Only this actuator.")
    ] = None,
    kind: KindQuery = None,
    outcome: OutcomeQuery = None,
    since: TimeQuery = None,
    until: TimeQuery = None,
    limit: LimitQuery = 50,
    offset: OffsetQuery = 0,
) -> CheckPageOut:
    """Checks of every actuator (or one), newest first, filtered and paginated."""
    return history_page(ctx, aid, kind, outcome, since, until, limit, offset)


@router.get(
    "/{check_id}",
    response_model=CheckOut,
    operation_id="checks-get",
    responses=error_responses(401, 404),
)
def get_check(ctx: CtxDep, check_id: CheckIdPath) -> CheckOut:
    """A check: its state while it runs, its result once finished."""
    return find_check(ctx, check_id)


@router.get(
    "/{check_id}/trace",
    response_model=TraceOut,
    operation_id="checks-trace",
    responses=error_responses(401, 404),
)
def get_trace(
    ctx: CtxDep,
    check_id: CheckIdPath,
    max_points: Annotated[
        int | None,
        Query(
            ge=0,
            le=1_000_000,
            description="Downsample to at most this many rows, keeping each column's "
            "extrema (default: the service's `trace_max_points`; 0: every row).",
        ),
    ] = None,
) -> TraceOut:
    """The check's trace as JSON columns (the dashboard redraws its plots from it)."""
    trace, source = _trace_of(ctx, check_id)
    limit = ctx.settings.store.trace_max_points if max_points is None else max_points
    if limit:
        trace = downsample_trace(trace, max(limit, 2))
    body = json_trace(trace)
    n = min((len(v) for v in body.values()), default=0)
    return TraceOut(
        check_id=check_id,
        source="memory" if source == "memory" else "store",
        points=n,
        fields=list(body),
        trace=body,
    )


@router.get(
    "/{check_id}/trace.csv",
    operation_id="checks-trace-csv",
    response_class=Response,
    responses={
        200: {
            "content": {"text/csv": {"example": "t,p_p,p_n\n0.001,101300.0,101300.0\n"}},
            "description": "One row per (kept) sample.",
        },
        **error_responses(401, 404),
    },
)
def get_trace_csv(ctx: CtxDep, check_id: CheckIdPath) -> Response:
    """The check's trace as CSV (SI units, plant time)."""
    trace, _ = _trace_of(ctx, check_id)
    return Response(
        trace_csv(trace),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="check-{check_id}.csv"'},
    )


@router.get(
    "/{check_id}/report.png",
    operation_id="checks-report-png",
    response_class=Response,
    responses={
        200: {
            "content": {"image/png": {}},
            "description": "Estimate, pressures, force, observability criterion against time.",
        },
        **error_responses(401, 404, 409, 503),
    },
)
async def get_report_png(ctx: CtxDep, check_id: CheckIdPath) -> Response:
    """The check's plots as a PNG (only once it has finished)."""
    png = ctx.reports.cached(check_id)
    if png is None:
        report = await run_in_threadpool(_finished_report, ctx, check_id)
        png = await ctx.reports.png(check_id, lambda: _render(report))
    return Response(
        png,
        media_type="image/png",
        headers={"Content-Disposition": f'inline; filename="check-{check_id}.png"'},
    )


def _render(report: CheckReport) -> bytes:
    from ...plots import render_check_png  # matplotlib: imported on the first report

    return render_check_png(report)


def _finished_report(ctx: AppContext, check_id: str) -> CheckReport:
    """The report of a finished check, to plot; 404 if unknown, 409 if not finished."""
    chk = find_check(ctx, check_id)
    if chk.state != "finished" or chk.result is None:
        raise ApiError(
            409,
            "check_not_finished",
            f"check {check_id!r} has not finished",
            {"check_id": check_id, "state": chk.state},
        )
    trace, _ = _trace_of(ctx, check_id)
    return report_from(chk.result.model_dump(), trace)


def _sse(event: str, data: Any) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, allow_nan=False)}\n\n".encode()


def _clean(sample: Mapping[str, Any]) -> dict[str, Any]:
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in sample.items()
    }


@router.get(
    "/{check_id}/live",
    operation_id="checks-live",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {
                "text/event-stream": {
                    "example": 'event: status\ndata: {"check_id": "3f9c0a1b2d4e", '
                    '"state": "running"}\n\nevent: samples\ndata: [{"t": 12.001, '
                    '"y_hat": -0.0099, "criterion": 0.8, "force_n": 3.2, "p_t": 250000.0}]'
                    '\n\nevent: result\ndata: {"outcome": "ok"}\n\n'
                }
            },
            "description": "Server-sent events: `status` once, `samples` (batches of "
            "`diag/<aid>/live` payloads) while the check runs, `result` at its end.",
        },
        **error_responses(401, 404),
    },
)
async def live(ctx: CtxDep, check_id: CheckIdPath, request: Request) -> StreamingResponse:
    """Follow a check live (SSE). A finished check sends its status and result at once."""
    chk = await asyncio.to_thread(find_check, ctx, check_id)
    loop = asyncio.get_running_loop()
    buf: deque[LiveSample] = deque(maxlen=5000)
    ended: list[Mapping[str, Any]] = []
    wake = asyncio.Event()

    def poke() -> None:
        loop.call_soon_threadsafe(wake.set)

    def on_sample(s: LiveSample) -> None:
        buf.append(s)
        poke()

    def on_end(result: CheckResult) -> None:
        ended.append(result.to_json())
        poke()

    unsubscribe = None
    if chk.state != "finished":
        try:
            unsubscribe = ctx.port.subscribe_live(check_id, on_sample, on_end)
        except UnknownCheck:
            chk = await asyncio.to_thread(find_check, ctx, check_id)
    period = 1.0 / ctx.settings.http.sse_batch_hz

    async def stream() -> AsyncIterator[bytes]:
        try:
            yield b"retry: 2000\n\n"
            yield _sse("status", chk.model_dump(mode="json"))
            if chk.state == "finished" and unsubscribe is None:
                yield _sse("result", chk.result.model_dump(mode="json") if chk.result else None)
                return
            while True:
                try:
                    await asyncio.wait_for(wake.wait(), timeout=_SSE_PING_S)
                except TimeoutError:
                    yield b": ping\n\n"
                    continue
                wake.clear()
                done = bool(ended)  # before the drain: every sample precedes the end
                batch = [_clean(buf.popleft()) for _ in range(len(buf))]
                if batch:
                    yield _sse("samples", batch)
                if done:
                    yield _sse("result", _clean(ended[0]))
                    return
                if await request.is_disconnected():
                    return
                await asyncio.sleep(period)
        finally:
            if unsubscribe is not None:
                unsubscribe()

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
