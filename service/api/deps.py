"""Request dependencies: the app's context and the two authorisation levels."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..port import HistoryReader, ServicePort
from ..settings import Settings
from .auth import TokenRegistry
from .errors import ApiError
from .metrics import HttpCounter

__all__ = ["AppContext", "CtxDep", "ReadAccess", "WriteAccess", "get_ctx"]


@dataclass
class AppContext:
    """Everything a request may need; one per app, on ``app.state.ctx``."""

    settings: Settings
    port: ServicePort
    tokens: TokenRegistry
    http: HttpCounter = field(default_factory=HttpCounter)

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

_bearer = HTTPBearer(
    auto_error=False,
    description="`Authorization: Bearer <token>`; needed to start checks, and to read when "
    "the service is configured so.",
)


def _read_access(
    request: Request,
    ctx: CtxDep,
    _creds: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
) -> None:
    if ctx.settings.http.read_auth:
        ctx.tokens.authorise(request.headers.get("authorization"), "read")


def _write_access(
    request: Request,
    ctx: CtxDep,
    _creds: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)],
) -> None:
    ctx.tokens.authorise(request.headers.get("authorization"), "write")


ReadAccess = Depends(_read_access)
"""Router/route dependency: a read token when ``read_auth`` is set."""
WriteAccess = Depends(_write_access)
"""Route dependency: a write token, always."""
