"""One error body for every refusal: ``{"error": {"code", "message", "details"}}``.

Handlers cover the API's own :class:`ApiError`, the service's refusals
(:mod:`service.core.errors`, mapped by type to a status and the API's code), request validation
(422 ``validation_error`` with pydantic's error list as details, each echoed value
clipped to :data:`MAX_ECHO` characters and at most :data:`MAX_ERRORS` errors), and
Starlette's HTTP errors (404 ``not_found`` for unknown routes, 405
``method_not_allowed``). Anything unexpected is the guard's (:mod:`service.api.guard`):
500 ``internal_error`` with an error id, logged once, no traceback sent.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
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
    "echo",
    "validation_details",
    "install_error_handlers",
]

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


MAX_ERRORS = 20
"""Validation errors listed in a 422; the count of the others follows them."""
MAX_ECHO = 200
"""Characters of a request's value a 422 may echo (``input``, each ``loc`` item, ``msg``)."""


def _clip_text(text: str, limit: int = MAX_ECHO) -> str:
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def _plain(value: Any, depth: int = 0) -> Any:
    """``value`` as plain JSON: NaN and infinities by name, bytes and others as text."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if depth > 20:
        return "…"
    if isinstance(value, Mapping):
        return {str(k): _plain(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_plain(v, depth + 1) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return repr(bytes(value[: MAX_ECHO + 1]))
    return str(value)


def echo(value: Any, limit: int = MAX_ECHO) -> Any:
    """What a 422 may say of a request's value: itself if short, else a clipped text."""
    clean = _plain(value)
    try:
        text = json.dumps(clean, allow_nan=False)
    except ValueError:  # e.g. an integer past Python's digit limit
        return "…"
    if len(text) <= limit:
        return clean
    return _clip_text(text, limit)


def validation_details(errors: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Pydantic's errors as a 422's details: short, bounded, always valid JSON."""
    out: list[dict[str, Any]] = []
    for e in errors[:MAX_ERRORS]:
        msg = str(e.get("msg", ""))
        ctx = e.get("ctx")
        if e.get("type") == "json_invalid" and isinstance(ctx, Mapping) and ctx.get("error"):
            msg = f"{msg}: {ctx['error']}"
        item: dict[str, Any] = {
            "loc": [
                x if isinstance(x, int) and not isinstance(x, bool) else _clip_text(str(x), 64)
                for x in e.get("loc", ())
            ][:10],
            "msg": _clip_text(msg),
            "type": str(e.get("type", "")),
        }
        if "input" in e:
            item["input"] = echo(e["input"])
        out.append(item)
    if len(errors) > MAX_ERRORS:
        out.append(
            {
                "loc": [],
                "msg": f"{len(errors) - MAX_ERRORS} more errors not listed",
                "type": "too_many_errors",
            }
        )
    return out


def install_error_handlers(
    app: FastAPI, methods_at: Callable[[str], Sequence[str]] | None = None
) -> None:
    """Register the handlers that give every error the same body.

    Anything no handler takes is the last resort of :class:`~service.api.guard.HttpGuard`
    (500 ``internal_error`` with an error id, logged once).

    Parameters
    ----------
    app
        The app.
    methods_at
        Every method the app serves at a path: a 405's ``Allow`` header names them all
        (Starlette's names those of the first route that matched the path only).
    """

    async def api_error(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ApiError)
        return JSONResponse(
            _body(exc.code, exc.message, exc.details), exc.status, headers=exc.headers
        )

    async def refusal(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StandstillError)
        status, code = refusal_status(exc)
        if status >= 500 and status != 503:
            raise exc  # not a refusal the API knows: the guard's 500, with an error id
        headers = {"Retry-After": "10"} if status == 503 else None
        details = getattr(exc, "details", None) or None
        message = getattr(exc, "message", str(exc))
        return JSONResponse(_body(code, message, details), status, headers=headers)

    async def validation_error(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        details = validation_details(exc.errors())
        return JSONResponse(_body("validation_error", "the request is not valid", details), 422)

    async def http_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = "no such resource"
        headers = dict(exc.headers or {})
        if exc.status_code == 405 and methods_at is not None:
            allowed = methods_at(request.url.path)
            if allowed:
                headers["Allow"] = ", ".join(allowed)
        return JSONResponse(_body(code, message), exc.status_code, headers=headers)

    app.add_exception_handler(ApiError, api_error)
    app.add_exception_handler(StandstillError, refusal)
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(StarletteHTTPException, http_error)
