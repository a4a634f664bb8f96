"""``/api/v1/actuators/{aid}/calibrations``: fit, list and revert an actuator's calibration.

A calibration (:mod:`service.core.calibration`) removes the valve ratio error and a common
dead-volume error from the project's estimator. It is fitted from stored, successful,
*uncalibrated* checks:

- with an incremental encoder: checks at two or more positions (their encoder values
  differ by exactly the moves between them);
- with an absolute reference: one check and the reference position.

Every fit and every revert is a new version. The newest version is the one in force; a
revert stores a copy of the version before it, or "none".
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Response
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from ...core.errors import CheckRefused, UnknownCheck
from ...engine.store import CalibrationRecord
from ..deps import CtxDep, ReadAccess, WriteAccess
from ..errors import ApiError, error_responses
from ..strict import StrictJsonRoute
from ..views import API_PREFIX
from .actuators import AidPath

__all__ = ["router"]

router = APIRouter(
    route_class=StrictJsonRoute,
    prefix=f"{API_PREFIX}/actuators",
    tags=["calibrations"],
    dependencies=[ReadAccess],
)

_NOT_FITTED = {"calibration_refused", "check_not_usable", "check_calibrated"}
"""Refusals of a fit (:class:`service.engine.history.CalibrationRefused`): 422."""


CheckId = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


class CalibrationIn(BaseModel):
    """Which stored checks to fit, and how."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    check_ids: list[CheckId] = Field(
        min_length=1,
        max_length=50,
        description="Successful uncalibrated checks of this actuator: two or more at "
        "encoder-known positions, or one with `reference_m`.",
    )
    reference_m: float | None = Field(
        default=None,
        ge=-1.0,
        le=1.0,
        description="Absolute position of the single check (a commissioning reference).",
    )
    fit_dead_volume: bool | None = Field(
        default=None, description="Fit the dead volume too (default: with 3 or more checks)."
    )


class CalibrationOut(BaseModel):
    aid: str
    version: int
    created_at: str
    active: bool
    source_check_ids: list[str]
    data: dict[str, Any] | None = Field(
        description="The fitted calibration (ratio_error, dead_volume_error_m3, offset_m and "
        "their 1-σ, points, condition, residual_rms_m); null after a revert to none."
    )


class CalibrationList(BaseModel):
    aid: str
    items: list[CalibrationOut]


def _out(rec: CalibrationRecord, active: bool) -> CalibrationOut:
    d = rec.data
    return CalibrationOut(
        aid=rec.aid,
        version=rec.version,
        created_at=rec.created_at,
        active=active,
        source_check_ids=list(d.get("source_check_ids", [])),
        data=d.get("calibration"),
    )


@router.get(
    "/{aid}/calibrations",
    response_model=CalibrationList,
    responses=error_responses(401, 404, 503),
    summary="Every calibration version of an actuator, newest (in force) first",
)
def list_calibrations(ctx: CtxDep, aid: AidPath) -> CalibrationList:
    ctx.require_store()
    recs = ctx.port.calibrations(aid)
    return CalibrationList(aid=aid, items=[_out(r, i == 0) for i, r in enumerate(recs)])


@router.post(
    "/{aid}/calibrations",
    response_model=CalibrationOut,
    status_code=201,
    dependencies=[WriteAccess],
    responses=error_responses(401, 403, 404, 422, 503),
    summary="Fit a calibration from stored checks and put it in force",
)
def fit_calibration(
    ctx: CtxDep,
    aid: AidPath,
    response: Response,
    body: Annotated[
        CalibrationIn,
        Body(
            openapi_examples={
                "three positions": {
                    "value": {
                        "check_ids": ["9f2c0d41e7aa4b1c", "1d0e55b2a3f04c8e", "b7a1c3e9d2f64a05"]
                    }
                },
                "absolute reference": {
                    "value": {"check_ids": ["9f2c0d41e7aa4b1c"], "reference_m": -0.0125}
                },
            }
        ),
    ],
) -> CalibrationOut:
    ctx.require_store()
    try:
        added = ctx.port.fit_calibration(
            aid, body.check_ids, body.reference_m, body.fit_dead_volume
        )
    except UnknownCheck as exc:  # the checks are judged first, as they always were
        raise ApiError(404, "unknown_check", str(exc)) from None
    except CheckRefused as exc:
        # by code, not type: over Zenoh (RemotePort) a refusal comes back by its code
        if exc.code == "actuator_not_described":
            raise ApiError(503, exc.code, exc.message) from None
        if exc.code in _NOT_FITTED:
            raise ApiError(422, exc.code, exc.message) from None
        raise
    response.headers["Location"] = f"/api/v1/actuators/{aid}/calibrations"
    return _out(added, True)


@router.post(
    "/{aid}/calibrations/revert",
    response_model=CalibrationOut,
    status_code=201,
    dependencies=[WriteAccess],
    responses=error_responses(401, 403, 404, 503),
    summary="Put the version before the current one back in force (as a new version)",
)
def revert_calibration(ctx: CtxDep, aid: AidPath) -> CalibrationOut:
    ctx.require_store()
    try:
        rec = ctx.port.revert_calibration(aid)
    except CheckRefused as exc:
        if exc.code == "no_calibration":
            raise ApiError(404, "no_calibration", exc.message) from None
        raise
    return _out(rec, True)
