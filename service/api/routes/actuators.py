"""``/api/v1/actuators``: list, one, health, history, latest result, offset, start a check."""

from __future__ import annotations

import re
from collections.abc import Mapping
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Path, Query, Response
from pydantic import BeforeValidator

from ...engine.store import parse_iso
from ...port import CoveredList, CoveredPage
from ..deps import CtxDep, ReadAccess, WriteAccess
from ..errors import ApiError, error_responses
from ..schemas import (
    ActuatorList,
    ActuatorOut,
    CheckAccepted,
    CheckPageOut,
    HealthOut,
    OffsetOut,
    ResultOut,
    StartCheckIn,
)
from ..strict import StrictJsonRoute
from ..views import (
    API_PREFIX,
    actuator_out,
    check_from_record,
    check_links,
    fleet_out,
    known_actuator,
)

__all__ = [
    "router",
    "AidPath",
    "KindQuery",
    "LimitQuery",
    "OffsetQuery",
    "OutcomeQuery",
    "TimeQuery",
    "history_page",
    "offset_counts",
]

router = APIRouter(
    route_class=StrictJsonRoute,
    prefix=f"{API_PREFIX}/actuators",
    tags=["actuators"],
    dependencies=[ReadAccess],
)

AidPath = Annotated[
    str,
    Path(
        pattern=r"^[A-Za-z0-9_-]{1,64}$",
        description="Actuator id (PROTOCOL.md).",
        examples=["press-7"],
    ),
]
KindQuery = Annotated[
    Literal["homing", "self_check"] | None, Query(description="Only checks of this kind.")
]
OutcomeQuery = Annotated[
    Literal["ok", "fault", "aborted", "running"] | None,
    Query(description="Only checks with this outcome (`running`: not ended)."),
]
_ISO_DATETIME = re.compile(
    r"\d{4}-\d{2}-\d{2}[Tt ]\d{2}:\d{2}(:\d{2}(\.\d{1,9})?)?([Zz]|[+-]\d{2}:?\d{2})?"
)


def _iso_text(value: Any) -> Any:
    """Only ISO 8601 date-times: pydantic would also take Unix seconds and bare dates."""
    if isinstance(value, str) and not _ISO_DATETIME.fullmatch(value):
        raise ValueError("must be an ISO 8601 date-time, e.g. 2026-11-02T08:00:00Z")
    return value


TimeQuery = Annotated[
    datetime | None,
    BeforeValidator(_iso_text),
    Query(description="ISO 8601 bound on the start time (UTC if no offset)."),
]
LimitQuery = Annotated[int, Query(ge=1, le=500, description="Page size.")]
MAX_OFFSET = 1_000_000_000
OffsetQuery = Annotated[int, Query(ge=0, le=MAX_OFFSET, description="Rows to skip.")]


def _unix(name: str, value: datetime | None) -> float | None:
    """``value`` in Unix seconds (naive is UTC); 422 if it has none."""
    if value is None:
        return None
    try:
        return parse_iso(value.isoformat())
    except (ValueError, OverflowError, OSError):
        raise ApiError(
            422,
            "validation_error",
            f"'{name}' is not a time this service can compare",
            [{"loc": ["query", name], "msg": "out of range", "type": "value_error"}],
        ) from None


def history_page(
    ctx: CtxDep,
    aid: str | None,
    kind: str | None,
    outcome: str | None,
    since: datetime | None,
    until: datetime | None,
    limit: int,
    offset: int,
) -> CheckPageOut:
    """A page of the history (shared with ``GET /checks``)."""
    s = _unix("since", since)
    u = _unix("until", until)
    if s is not None and u is not None and u < s:  # equal: an empty interval, an empty page
        raise ApiError(
            422,
            "validation_error",
            "'until' must not be earlier than 'since'",
            [{"loc": ["query", "until"], "msg": "earlier than since", "type": "value_error"}],
        )
    page = ctx.require_store().history(
        aid, kind=kind, outcome=outcome, since=s, until=u, limit=limit, offset=offset
    )
    return CheckPageOut(
        items=[check_from_record(r) for r in page.items],
        total=page.total,
        limit=page.limit,
        offset=page.offset,
        next_offset=page.next_offset,
        fleet=fleet_out(page.coverage) if isinstance(page, CoveredPage) else None,
    )


@router.get(
    "", response_model=ActuatorList, operation_id="actuators-list", responses=error_responses(401)
)
def list_actuators(ctx: CtxDep) -> ActuatorList:
    """Every actuator the service has seen, and those its history knows."""
    listed = ctx.port.list_actuators()
    seen = {a.aid: a for a in listed}
    items = [actuator_out(ctx, aid, st) for aid, st in sorted(seen.items())]
    store = ctx.store
    if store is not None:
        extra = [aid for aid in store.actuators() if aid not in seen]
        items += [actuator_out(ctx, aid, None) for aid in extra]
    cov = listed.coverage if isinstance(listed, CoveredList) else None
    return ActuatorList(items=items, count=len(items), fleet=fleet_out(cov))


@router.get(
    "/{aid}",
    response_model=ActuatorOut,
    operation_id="actuators-get",
    responses=error_responses(401, 404),
)
def get_actuator(ctx: CtxDep, aid: AidPath) -> ActuatorOut:
    """One actuator: presence, NE 107 health, sensor kind, latest result."""
    return actuator_out(ctx, aid, known_actuator(ctx, aid))


@router.get(
    "/{aid}/health",
    response_model=HealthOut,
    operation_id="actuators-health",
    responses=error_responses(401, 404),
)
def get_health(ctx: CtxDep, aid: AidPath) -> HealthOut:
    """The actuator's health (``diag/<aid>/health``) with its NE 107 letter and colour."""
    return actuator_out(ctx, aid, known_actuator(ctx, aid)).health


@router.get(
    "/{aid}/checks",
    response_model=CheckPageOut,
    operation_id="actuators-history",
    responses=error_responses(401, 404, 422),
)
def get_history(
    ctx: CtxDep,
    aid: AidPath,
    kind: KindQuery = None,
    outcome: OutcomeQuery = None,
    since: TimeQuery = None,
    until: TimeQuery = None,
    limit: LimitQuery = 50,
    offset: OffsetQuery = 0,
) -> CheckPageOut:
    """The actuator's checks, newest first, filtered and paginated."""
    known_actuator(ctx, aid)
    return history_page(ctx, aid, kind, outcome, since, until, limit, offset)


@router.post(
    "/{aid}/checks",
    status_code=202,
    response_model=CheckAccepted,
    operation_id="actuators-start-check",
    dependencies=[WriteAccess],
    responses={
        202: {"description": "Queued; the check runs once the plant grants a window."},
        **error_responses(401, 403, 404, 409, 422, 503),
    },
)
def start_check(
    ctx: CtxDep,
    aid: AidPath,
    body: Annotated[StartCheckIn, Body()],
    response: Response,
) -> CheckAccepted:
    """Start a homing or a self-check (needs a write token).

    409 if a check of this actuator is queued or running, 503 if its adapter is
    not present, 404 if the actuator is unknown, 422 if the kind does not suit it.
    """
    view = ctx.port.start_check(aid, body.kind)
    links = check_links(view.check_id)
    response.headers["Location"] = links.self
    return CheckAccepted(
        check_id=view.check_id,
        aid=aid,
        kind=body.kind,
        state=view.state,
        position=view.position,
        url=links.self,
        links=links,
    )


@router.get(
    "/{aid}/result/latest",
    response_model=ResultOut,
    operation_id="actuators-latest",
    responses=error_responses(401, 404),
)
def latest_result(ctx: CtxDep, aid: AidPath, kind: KindQuery = None) -> ResultOut:
    """The latest result (``diag/<aid>/result/latest``), of one kind if asked."""
    known_actuator(ctx, aid)
    rec = ctx.require_store().latest(aid, kind)
    if rec is None or rec.result is None:
        raise ApiError(404, "no_result", f"{aid} has no finished check yet", {"aid": aid})
    out = check_from_record(rec).result
    assert out is not None
    return out


@router.get(
    "/{aid}/offset",
    response_model=OffsetOut,
    operation_id="actuators-offset",
    responses=error_responses(401, 404),
)
def latest_offset(ctx: CtxDep, aid: AidPath) -> OffsetOut:
    """The offset of the latest successful homing (absolute = sensor value + offset)."""
    known_actuator(ctx, aid)
    rec = ctx.require_store().latest_offset(aid)
    if rec is None or rec.offset_m is None:
        raise ApiError(404, "no_offset", f"{aid} has no successful homing yet", {"aid": aid})
    res = rec.result or {}
    counts = offset_counts(res)
    return OffsetOut(
        aid=aid,
        check_id=rec.check_id,
        offset_m=rec.offset_m,
        uncertainty_m=res.get("uncertainty_m"),
        sensor_value_m=res.get("sensor_value_m"),
        y_hat_m=res.get("y_hat_m"),
        ended_at=rec.ended_at,
        **counts,
    )


def offset_counts(result: Mapping[str, Any]) -> dict[str, Any]:
    """The counts of a stored homing result (computed once, when it ended); empty if none.

    Results recorded before the counts existed have none: they are left out, not guessed.
    """
    res_m = result.get("resolution_m")
    off = result.get("offset_counts")
    home = result.get("home_offset_counts")
    if not isinstance(res_m, (int, float)) or not isinstance(off, int) or res_m <= 0:
        return {}
    u = result.get("uncertainty_m")
    return {
        "resolution_m": float(res_m),
        "offset_counts": off,
        "home_offset_counts": home if isinstance(home, int) else None,
        "uncertainty_counts": float(u) / float(res_m) if isinstance(u, (int, float)) else None,
        "sensor_counts": home - off if isinstance(home, int) else None,
    }
