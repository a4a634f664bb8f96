"""One error body for every refusal: ``{"error": {"code", "message", "details"}}``.

Handlers cover the API's own :class:`ApiError`, the service's refusals
(:mod:`service.core.errors`, mapped by type to a status and the API's code), request validation
(422 ``validation_error`` with pydantic's error list as details), Starlette's
HTTP errors (404 ``not_found`` for unknown routes, 405 ``method_not_allowed``)
and anything unexpected (500 ``internal_error``, logged, no traceback sent).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..core.errors import (
    ActuatorAbsent,
    CheckBusy,
    CheckNotApplicable,
    CheckRefused,
    ServiceUnavailable,
    StandstillError,
    UnknownActuator,
    UnknownCheck,
)

__all__ = [
    "ApiError",
    "ErrorBody",
    "ErrorResponse",
    "REFUSAL_STATUS",
    "refusal_status",
    "error_responses",
    "install_error_handlers",
]

log = logging.getLogger(__name__)

REFUSAL_STATUS: dict[type[StandstillError], tuple[int, str | None]] = {
    UnknownActuator: (404, "actuator_not_found"),
    UnknownCheck: (404, "check_not_found"),
    ActuatorAbsent: (503, "actuator_not_present"),
    ServiceUnavailable: (503, None),
    CheckBusy: (409, "check_already_running"),
    CheckNotApplicable: (422, None),
}
"""HTTP status and API code of each service refusal (None: the refusal's own code)."""


def refusal_status(exc: StandstillError) -> tuple[int, str]:
    """(status, code) of a service refusal; 422 with its own code for the others."""
    for t, (status, code) in REFUSAL_STATUS.items():
        if isinstance(exc, t):
            own = getattr(exc, "code", None)
            return status, code or (own if isinstance(own, str) else "service_unavailable")
    own = getattr(exc, "code", None)
    return (422 if isinstance(exc, CheckRefused) else 500), (
        own if isinstance(own, str) else "internal_error"
    )

_HTTP_CODES = {
    400: "bad_request",
    401: "auth_required",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    413: "payload_too_large",
    415: "unsupported_media_type",
    429: "too_many_requests",
}


class ApiError(Exception):
    """A refusal with its status, machine-readable code and message."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        details: Any = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.details = details
        self.headers = dict(headers or {})


class ErrorBody(BaseModel):
    """What went wrong."""

    code: str = Field(description="Stable machine-readable code, e.g. `check_already_running`.")
    message: str = Field(description="For people.")
    details: Any = Field(
        default=None, description="Code-specific details (validation errors, ids)."
    )


class ErrorResponse(BaseModel):
    """Every error response of the API has this body."""

    error: ErrorBody

    model_config = {
        "json_schema_extra": {
            "examples": [
                {
                    "error": {
                        "code": "check_already_running",
                        "message": "a check of press-7 is already running",
                        "details": {"check_id": "3f9c0a1b2d4e"},
                    }
                }
            ]
        }
    }


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries documenting the error body for these statuses."""
    text = {
        401: "Missing or invalid bearer token",
        403: "Token not allowed to do this",
        404: "Not found",
        409: "Conflict",
        422: "Invalid request",
        503: "Not available now",
    }
    return {s: {"model": ErrorResponse, "description": text.get(s, "Error")} for s in statuses}


def _body(code: str, message: str, details: Any = None) -> dict[str, Any]:
    return {"error": {"code": code, "message": message, "details": jsonable_encoder(details)}}


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that give every error the same body."""

    async def api_error(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ApiError)
        return JSONResponse(
            _body(exc.code, exc.message, exc.details), exc.status, headers=exc.headers
        )

    async def refusal(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StandstillError)
        status, code = refusal_status(exc)
        headers = {"Retry-After": "10"} if status == 503 else None
        details = getattr(exc, "details", None) or None
        message = getattr(exc, "message", str(exc))
        return JSONResponse(_body(code, message, details), status, headers=headers)

    async def validation_error(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        errors = [
            {k: v for k, v in e.items() if k in ("loc", "msg", "type", "input")}
            for e in exc.errors()
        ]
        return JSONResponse(_body("validation_error", "the request is not valid", errors), 422)

    async def http_error(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = "no such resource"
        return JSONResponse(_body(code, message), exc.status_code, headers=dict(exc.headers or {}))

    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(_body("internal_error", f"internal error: {type(exc).__name__}"), 500)

    app.add_exception_handler(ApiError, api_error)
    app.add_exception_handler(StandstillError, refusal)
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(Exception, unexpected)
