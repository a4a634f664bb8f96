"""Request dependencies: the app's context and the two authorisation levels."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, Request, Security
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..port import HistoryReader, ServicePort
from ..settings import Settings
from .auth import Scope, TokenRegistry
from .errors import ApiError
from .metrics import HttpCounter
from .reports import ReportRenderer

__all__ = [
    "BEARER_SCHEME",
    "AppContext",
    "CtxDep",
    "ReadAccess",
    "WriteAccess",
    "access_of",
    "get_ctx",
]


@dataclass
class AppContext:
    """Everything a request may need; one per app, on ``app.state.ctx``."""

    settings: Settings
    port: ServicePort
    tokens: TokenRegistry
    http: HttpCounter = field(default_factory=HttpCounter)
    reports: ReportRenderer = field(default_factory=ReportRenderer)

    @property
    def store(self) -> HistoryReader | None:
        """The check history, or None while it is not open."""
        return self.port.history

    def require_store(self) -> HistoryReader:
        """The open history, or a 503."""
        store = self.port.history
        if store is None:
            raise ApiError(503, "store_unavailable", "the check history is not open")
        return store


def get_ctx(request: Request) -> AppContext:
    """The app's context."""
    ctx = request.app.state.ctx
    assert isinstance(ctx, AppContext)
    return ctx


CtxDep = Annotated[AppContext, Depends(get_ctx)]

BEARER_SCHEME = "HTTPBearer"
"""The OpenAPI security scheme's name (FastAPI's, from :class:`HTTPBearer`)."""

_bearer = HTTPBearer(
    auto_error=False,
    description="`Authorization: Bearer <token>`: a write token to start or change anything; "
    "a read or write token to read, unless the service allows anonymous reads.",
)


def _read_access(
    request: Request,
    ctx: CtxDep,
    _creds: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
) -> None:
    if ctx.settings.http.anonymous_read:
        return
    route = request.scope.get("route")
    if isinstance(route, APIRoute) and _needs_write(route):
        return  # the route's write check is the stricter one, and says more
    ctx.tokens.authorise(request.headers.get("authorization"), "read")


_WRITES: dict[int, bool] = {}


def _needs_write(route: APIRoute) -> bool:
    key = id(route)  # routes are not hashable; the API's live as long as the process
    if key not in _WRITES:
        _WRITES[key] = access_of(route) == "write"
    return _WRITES[key]


def _write_access(
    request: Request,
    ctx: CtxDep,
    _creds: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
) -> None:
    ctx.tokens.authorise(request.headers.get("authorization"), "write")


ReadAccess = Depends(_read_access)
"""Router/route dependency: a read (or write) token, unless ``anonymous_read`` is set."""
WriteAccess = Depends(_write_access)
"""Route dependency: a write token, always."""


def access_of(route: APIRoute) -> Scope | None:
    """The token a route asks for: ``write``, ``read``, or None (an open route).

    ``read`` is what ``anonymous_read`` waives; ``write`` is never waived.
    """
    calls: set[Any] = set()
    todo = [route.dependant]
    while todo:
        d = todo.pop()
        calls.add(d.call)
        todo.extend(d.dependencies)
    if _write_access in calls:
        return "write"
    if _read_access in calls:
        return "read"
    return None
