"""``/api/v1/actuators/{aid}/commissioning``: guide a person through an actuator's
self-calibration.

The service fits each actuator's calibration itself from its checks
(:mod:`service.engine.selfcal`). Commissioning collects the points that make it well
conditioned, the end stops included for an encoder:

1. ``POST …/commissioning`` starts a session (only its points count);
2. ``GET …/commissioning`` says what to do next (``plan.next``) and what is done;
3. move the piston where it says, then ``POST …/commissioning/points`` with ``at``
   (``inside``, ``end_stop_minus``, ``end_stop_plus``): the service runs the check and
   remembers where it was; follow the check at ``/api/v1/checks/{check_id}``. For an
   encoder, when ``plan.next_action`` is ``mark``, move the piston against that end stop and
   ``POST …/commissioning/stops`` with ``at`` (``end_stop_minus``, ``end_stop_plus``): the
   service reads the encoder there (no check runs), and the plan's outer checks, at
   82–92 % of that half-stroke, are anchored at the mark;
4. when the plan is complete the calibration is fitted, versioned, put in force and
   published; ``POST …/commissioning/finish`` fits it from the points so far.

The operation is the service's ``commissioning`` (over Zenoh ``diag/service/<instance>/
api/commissioning``, or in-process): a service without it (no store) gives 404 ``not_available``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body
from pydantic import BaseModel, ConfigDict, Field

from ...core.errors import CheckRefused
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


class CommissioningOut(BaseModel):
    """Where the commissioning and self-calibration of an actuator stand."""

    model_config = ConfigDict(extra="allow")
    aid: str
    session: bool = Field(description="A commissioning session is collecting points.")
    plan: dict[str, Any] = Field(
        description="The four points: `steps` (name, range as fractions of the half-stroke, "
        "end_stop, instruction, check_id, done), `complete`, `next` (what to do now)."
    )
    calibration: dict[str, Any] | None = Field(
        default=None, description="The calibration in force (its version and fit), or null."
    )
    drift: str = Field(default="", description="Why the plant is judged to have drifted.")
    note: str = ""
    check_id: str | None = Field(default=None, description="The check a point started.")


class PointIn(BaseModel):
    """Where the piston is for this point."""

    model_config = ConfigDict(extra="forbid")
    at: Literal["inside", "end_stop_minus", "end_stop_plus"] = Field(
        default="inside",
        description="`end_stop_minus`/`end_stop_plus`: the piston rests against that end stop "
        "(y = ∓half-stroke); `inside`: anywhere else (where the plan says).",
    )


class StopIn(BaseModel):
    """Which end stop the piston rests against now."""

    model_config = ConfigDict(extra="forbid")
    at: Literal["end_stop_minus", "end_stop_plus"] = Field(
        description="The end stop the piston rests against (y = ∓half-stroke)."
    )


def _call(ctx: Any, aid: str, action: str, **args: Any) -> CommissioningOut:
    call = getattr(ctx.port, "call", None)
    if call is None:
        raise ApiError(404, "not_available", "this service port does not answer commissioning")
    try:
        body = call("commissioning", {"aid": aid, "action": action, **args})
    except CheckRefused as exc:
        if exc.code == "not_available":
            raise ApiError(404, exc.code, exc.message) from None
        if exc.code in (
            "calibration_refused", "check_not_usable", "bad_request", "no_position", "moving"
        ):
            raise ApiError(422, exc.code, exc.message) from None
        raise
    return CommissioningOut.model_validate(body)


@router.get(
    "/{aid}/commissioning",
    response_model=CommissioningOut,
    responses=error_responses(401, 404, 503),
    summary="Where commissioning stands and what to do next",
)
def commissioning_status(ctx: CtxDep, aid: AidPath) -> CommissioningOut:
    return _call(ctx, aid, "status")


@router.post(
    "/{aid}/commissioning",
    response_model=CommissioningOut,
    status_code=201,
    dependencies=[WriteAccess],
    responses=error_responses(401, 403, 404, 503),
    summary="Start a commissioning session (only its points count)",
)
def commissioning_start(ctx: CtxDep, aid: AidPath) -> CommissioningOut:
    return _call(ctx, aid, "start")


@router.post(
    "/{aid}/commissioning/points",
    response_model=CommissioningOut,
    status_code=202,
    dependencies=[WriteAccess],
    responses=error_responses(401, 403, 404, 409, 422, 503),
    summary="Run the check of a commissioning point where the piston is now",
)
def commissioning_point(
    ctx: CtxDep,
    aid: AidPath,
    body: Annotated[
        PointIn,
        Body(openapi_examples={"end stop": {"value": {"at": "end_stop_minus"}},
                               "inside": {"value": {"at": "inside"}}}),  # fmt: skip
    ],
) -> CommissioningOut:
    return _call(ctx, aid, "point", at=body.at)


@router.post(
    "/{aid}/commissioning/stops",
    response_model=CommissioningOut,
    dependencies=[WriteAccess],
    responses=error_responses(401, 403, 404, 422, 503),
    summary="Mark an end stop: the encoder's reading with the piston against it",
)
def commissioning_stop(
    ctx: CtxDep,
    aid: AidPath,
    body: Annotated[
        StopIn, Body(openapi_examples={"− end stop": {"value": {"at": "end_stop_minus"}}})
    ],
) -> CommissioningOut:
    return _call(ctx, aid, "mark", at=body.at)


@router.post(
    "/{aid}/commissioning/finish",
    response_model=CommissioningOut,
    dependencies=[WriteAccess],
    responses=error_responses(401, 403, 404, 422, 503),
    summary="Fit the calibration from the session's points now",
)
def commissioning_finish(ctx: CtxDep, aid: AidPath) -> CommissioningOut:
    return _call(ctx, aid, "finish")


@router.delete(
    "/{aid}/commissioning",
    response_model=CommissioningOut,
    dependencies=[WriteAccess],
    responses=error_responses(401, 403, 404, 503),
    summary="End the commissioning session (the calibration in force stays)",
)
def commissioning_cancel(ctx: CtxDep, aid: AidPath) -> CommissioningOut:
    return _call(ctx, aid, "cancel")
