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

from dataclasses import asdict
from typing import Annotated, Any

from fastapi import APIRouter, Body, Response
from pydantic import BaseModel, ConfigDict, Field

from ...core.calibration import CalibrationPoint, calibrate, calibrate_absolute
from ...core.errors import ParameterError
from ...core.params import CylinderParams
from ...store import CalibrationRecord
from ..deps import CtxDep, ReadAccess, WriteAccess
from ..errors import ApiError, error_responses
from .actuators import AidPath

__all__ = ["router"]

router = APIRouter(prefix="/actuators", tags=["calibrations"], dependencies=[ReadAccess])
KIND = "pycnometer"


class CalibrationIn(BaseModel):
    """Which stored checks to fit, and how."""

    model_config = ConfigDict(extra="forbid")
    check_ids: list[str] = Field(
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


def _cylinder(ctx: CtxDep, aid: str) -> CylinderParams:
    params = ctx.facade.actuator_params(aid)
    if params is None:
        raise ApiError(503, "actuator_not_described", f"no description of {aid} yet")
    return params.cylinder


@router.get(
    "/{aid}/calibrations",
    response_model=CalibrationList,
    summary="Every calibration version of an actuator, newest (in force) first",
)
def list_calibrations(ctx: CtxDep, aid: AidPath) -> CalibrationList:
    recs = ctx.require_store().calibrations(aid, KIND)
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
    store = ctx.require_store()
    points = []
    for cid in body.check_ids:
        rec = store.get(cid)
        if rec is None or rec.aid != aid:
            raise ApiError(404, "unknown_check", f"no check {cid} of {aid}")
        r = rec.result or {}
        if r.get("outcome") != "ok":
            raise ApiError(422, "check_not_usable", f"check {cid} did not end ok")
        if r.get("calibration_version") is not None:
            raise ApiError(
                422,
                "check_calibrated",
                f"check {cid} ran with calibration v{r['calibration_version']}; fit from "
                "uncalibrated checks (revert first)",
            )
        y, u, e = r.get("y_hat_m"), r.get("uncertainty_m"), r.get("sensor_value_m")
        if not all(isinstance(v, (int, float)) for v in (y, u, e)):
            raise ApiError(422, "check_not_usable", f"check {cid} lacks an estimate")
        points.append(CalibrationPoint(float(y), float(u), float(e)))  # type: ignore[arg-type]
    cyl = _cylinder(ctx, aid)
    try:
        if body.reference_m is not None:
            if len(points) != 1:
                raise ParameterError("an absolute reference takes exactly one check")
            p = points[0]
            cal = calibrate_absolute(CalibrationPoint(p.y_hat_m, p.u95_m, body.reference_m), cyl)
        else:
            cal = calibrate(points, cyl, fit_dead_volume=body.fit_dead_volume)
    except ParameterError as exc:
        raise ApiError(422, "calibration_refused", str(exc)) from None
    data = {"calibration": asdict(cal), "source_check_ids": body.check_ids}
    added = store.add_calibration(aid, KIND, data, source_check_id=body.check_ids[0])
    ctx.facade.set_calibration(aid, added.version, asdict(cal))
    response.headers["Location"] = f"/api/v1/actuators/{aid}/calibrations"
    return _out(added, True)


@router.post(
    "/{aid}/calibrations/revert",
    response_model=CalibrationOut,
    status_code=201,
    dependencies=[WriteAccess],
    responses=error_responses(401, 403, 404),
    summary="Put the version before the current one back in force (as a new version)",
)
def revert_calibration(ctx: CtxDep, aid: AidPath) -> CalibrationOut:
    store = ctx.require_store()
    recs = store.calibrations(aid, KIND)
    if not recs:
        raise ApiError(404, "no_calibration", f"{aid} has no calibration to revert")
    prev = recs[1].data if len(recs) > 1 else {"calibration": None, "source_check_ids": []}
    data = {**prev, "reverted_from": recs[0].version}
    rec = store.add_calibration(aid, KIND, data)
    ctx.facade.set_calibration(
        aid, rec.version if data.get("calibration") else None, data.get("calibration")
    )
    return _out(rec, True)
