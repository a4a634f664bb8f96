"""The outermost layer of the app (pure ASGI): body limit, security headers, counts, last resort.

:class:`HttpGuard` wraps every HTTP request, inside Starlette's own error middleware and
outside the routing and the error handlers. It

* refuses a request body over ``max_body_bytes`` with 413 ``payload_too_large`` (from its
  ``Content-Length`` before reading anything, else while reading a chunked body), and
  hands the app the body it read;
* adds the security headers (:data:`SECURITY_HEADERS`, :data:`API_CSP`) to every response
  that does not set its own;
* counts every request once, under bounded labels (:meth:`HttpCounter.add` buckets the
  method and status; the route is the matched template, never the raw path);
* turns an exception no handler took into a 500 ``internal_error`` carrying an error id,
  logged once in one line (the traceback at DEBUG), so nothing reaches uvicorn's logger.
"""

from __future__ import annotations

import contextlib
import json
import logging
import secrets
from collections.abc import Awaitable, Callable

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .metrics import HttpCounter

__all__ = ["API_CSP", "SECURITY_HEADERS", "HttpGuard", "route_template"]

log = logging.getLogger(__name__)

API_CSP = "default-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
"""CSP of every response that names none of its own (JSON, CSV, PNG, static files): a
document from the API loads nothing, runs nothing and is never framed."""

SECURITY_HEADERS: tuple[tuple[str, str], ...] = (
    ("x-content-type-options", "nosniff"),
    ("x-frame-options", "DENY"),
    ("referrer-policy", "no-referrer"),
    ("cross-origin-opener-policy", "same-origin"),
    ("cross-origin-resource-policy", "same-origin"),
)
"""Headers on every response (a route may set its own value first)."""


def route_template(scope: Scope) -> str:
    """The matched route's template (``/api/v1/checks/{check_id}``); "unmatched" if none.

    Read from the route, not the path, so no id (or byte an id may hold) becomes a label.
    """
    route = scope.get("route")
    template = getattr(route, "path_format", None)
    return template if isinstance(template, str) else "unmatched"


def _has_body(scope: Scope) -> bool:
    for name, value in scope.get("headers", ()):
        if name == b"transfer-encoding":
            return True
        if name == b"content-length":
            return value.strip() not in (b"", b"0")
    return False


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            text = value.strip()
            return int(text) if text.isdigit() else None
    return None


def error_json(code: str, message: str, details: object = None) -> bytes:
    """The API's error body, encoded."""
    return json.dumps(
        {"error": {"code": code, "message": message, "details": details}}, allow_nan=False
    ).encode()


class HttpGuard:
    """See the module docstring.

    Parameters
    ----------
    app
        The app inside (FastAPI's exception middleware and router).
    counter
        Where requests are counted.
    max_body_bytes
        Largest request body taken.
    """

    def __init__(self, app: ASGIApp, counter: HttpCounter, max_body_bytes: int) -> None:
        self.app = app
        self.counter = counter
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        started = False

        async def guarded_send(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                started = True
                status = int(message["status"])
                headers = MutableHeaders(scope=message)
                if "content-security-policy" not in headers:
                    headers.append("content-security-policy", API_CSP)
                for name, value in SECURITY_HEADERS:
                    if name not in headers:
                        headers.append(name, value)
            await send(message)

        try:
            body_receive = await self._bounded(scope, receive)
            if body_receive is None:
                await self._reply(
                    guarded_send,
                    413,
                    error_json(
                        "payload_too_large",
                        f"the request body is larger than {self.max_body_bytes} bytes",
                        {"limit_bytes": self.max_body_bytes},
                    ),
                    close=True,
                )
                return
            await self.app(scope, body_receive, guarded_send)
        except Exception as exc:  # the last resort: no handler took it
            error_id = secrets.token_hex(6)
            log.error(
                "internal error %s on %s %s: %s",
                error_id,
                scope.get("method", "?"),
                route_template(scope),
                type(exc).__name__,
            )
            log.debug("internal error %s", error_id, exc_info=exc)
            if not started:
                await self._reply(
                    guarded_send,
                    500,
                    error_json(
                        "internal_error",
                        f"internal error (error id {error_id}); the service's log has it",
                        {"error_id": error_id},
                    ),
                )
            else:  # the response has begun: end it, as short as it is
                with contextlib.suppress(Exception):  # the client may have gone
                    await send({"type": "http.response.body", "body": b"", "more_body": False})
        finally:
            self.counter.add(str(scope.get("method", "")), route_template(scope), status)

    async def _bounded(self, scope: Scope, receive: Receive) -> Receive | None:
        """A receive that replays the whole body read here; None if it is too large."""
        if not _has_body(scope):
            return receive
        declared = _content_length(scope)
        if declared is not None and declared > self.max_body_bytes:
            return None
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                first: Message = message
                break
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > self.max_body_bytes:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                first = {"type": "http.request", "body": b"".join(chunks), "more_body": False}
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return first
            return await receive()

        return replay

    @staticmethod
    async def _reply(
        send: Callable[[Message], Awaitable[None]], status: int, body: bytes, close: bool = False
    ) -> None:
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
        ]
        if close:
            headers.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body, "more_body": False})
