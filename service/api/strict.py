"""Strict requests: JSON bodies of RFC 8259 and nothing more, no unknown query parameter.

Python's :func:`json.loads` takes ``NaN``, ``Infinity`` and ``-Infinity``, turns ``1e309``
into an infinity and an integer of any length into an ``int``. None of these is a value the
API can use, and each used to reach the handlers as a float no JSON encoder can write back.
:class:`StrictJsonRoute` (the ``route_class`` of every router) parses bodies with
:func:`strict_loads` instead; what it refuses becomes FastAPI's ``json_invalid`` 422.

A query parameter the route does not name is refused too (422 ``extra_forbidden``),
after the token is checked: a typo (``limt=5``) must not leave a default silently in
force, as in the settings and the bodies (``extra="forbid"``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Depends, Request, Response
from fastapi.dependencies.models import Dependant
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute

__all__ = ["MAX_INT", "StrictJsonRequest", "StrictJsonRoute", "strict_loads"]

MAX_INT = 2**63 - 1
"""Largest integer magnitude a body may carry (SQLite's and most clients' limit)."""


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON value")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"the number {text[:40]} is out of range")
    return value


def _bounded_int(text: str) -> int:
    if len(text) > 20:  # more digits than any 64-bit integer: refuse before converting
        raise ValueError(f"the integer {text[:40]}… is out of range")
    value = int(text)
    if abs(value) > MAX_INT:
        raise ValueError(f"the integer {text} is out of range")
    return value


def strict_loads(body: bytes | str) -> Any:
    """Parse a JSON document; raise :class:`json.JSONDecodeError` for anything outside JSON.

    Refused besides malformed text: ``NaN`` and the infinities, numbers that overflow a
    double (``1e309``), integers beyond ±(2⁶³ − 1), text that is not UTF-8, nesting too deep
    for the parser.
    """
    try:
        text = body.decode("utf-8") if isinstance(body, bytes) else body
        return json.loads(
            text,
            parse_constant=_no_constant,
            parse_float=_finite_float,
            parse_int=_bounded_int,
        )
    except json.JSONDecodeError:
        raise
    except UnicodeDecodeError as exc:
        raise json.JSONDecodeError("the body is not UTF-8", "", exc.start) from None
    except RecursionError:
        raise json.JSONDecodeError("the document is nested too deeply", "", 0) from None
    except ValueError as exc:
        raise json.JSONDecodeError(str(exc), "", 0) from None


class StrictJsonRequest(Request):
    """A request whose :meth:`json` is :func:`strict_loads`."""

    async def json(self) -> Any:
        """The body parsed strictly (cached, as Starlette's is)."""
        if not hasattr(self, "_json"):
            self._json = strict_loads(await self.body())
        return self._json


def _query_names(dependant: Dependant) -> frozenset[str]:
    names: set[str] = set()
    todo = [dependant]
    while todo:
        d = todo.pop()
        names.update(f.alias for f in d.query_params)
        todo.extend(d.dependencies)
    return frozenset(names)


_NAMES: dict[int, frozenset[str]] = {}


def _no_unknown_query(request: Request) -> None:
    """Refuse a query parameter the matched route does not declare (422)."""
    route = request.scope.get("route")
    if not isinstance(route, APIRoute):
        return
    known = _NAMES.get(id(route))
    if known is None:
        known = _NAMES[id(route)] = _query_names(route.dependant)
    unknown = [k for k in request.query_params if k not in known]
    if unknown:
        raise RequestValidationError(
            [
                {
                    "type": "extra_forbidden",
                    "loc": ("query", name),
                    "msg": "unknown query parameter",
                    "input": request.query_params.get(name),
                }
                for name in unknown
            ]
        )


_NO_UNKNOWN_QUERY = Depends(_no_unknown_query)


class StrictJsonRoute(APIRoute):
    """An :class:`APIRoute` that reads bodies with :class:`StrictJsonRequest` and refuses
    unknown query parameters (its last dependency: after the token checks)."""

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        deps = list(kwargs.pop("dependencies", None) or [])
        if _NO_UNKNOWN_QUERY not in deps:
            deps.append(_NO_UNKNOWN_QUERY)
        super().__init__(path, endpoint, dependencies=deps, **kwargs)

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        """The route's handler, given a :class:`StrictJsonRequest`."""
        handler = super().get_route_handler()

        async def strict(request: Request) -> Response:
            return await handler(StrictJsonRequest(request.scope, request.receive))

        return strict
