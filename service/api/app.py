"""The app factory: ``create_app(settings, port)``.

No module-level app or settings, and no lifecycle of the product: the app is
HTTP in front of a :class:`~service.port.ServicePort`. The dashboard (``web/``)
is served at ``/`` from the same app.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import logging
import re
from importlib import resources
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles

from ..port import ServicePort
from ..settings import Settings
from .auth import Scope, TokenRegistry
from .deps import BEARER_SCHEME, AppContext, access_of
from .errors import install_error_handlers
from .guard import HttpGuard
from .routes import actuators, calibrations, checks, commissioning, fleet, system
from .views import API_PREFIX

__all__ = ["DASHBOARD_CSP", "DOCS_CSP", "create_app", "web_directory"]

log = logging.getLogger(__name__)

_DESCRIPTION = """
Diagnostics of pneumatic actuators at standstill: the piston position from the
two chamber pressures, used to **home** incremental encoders and to **check**
absolute position sensors (PROTOCOL.md).

* {reads}
* Every call that starts or changes something needs a write token.
* `/healthz` and `/readyz` are open: the probes.
* Every error has the body `{{"error": {{"code", "message", "details"}}}}`; an
  unexpected one (500 `internal_error`) carries an `error_id` to find it in the log.
* Request bodies are strict JSON (no `NaN`, no infinities, integers within ±(2⁶³ − 1))
  of at most {max_body} bytes (413 `payload_too_large` beyond).
* Health follows NAMUR NE 107 (OPC UA `DeviceHealthEnumeration` names).
"""
_READS_TOKEN = "Every read needs `Authorization: Bearer <token>`, with a read or a write token."
_READS_OPEN = "Reads are open on this service (`anonymous_read`): no token needed to read."


ROUTERS = (
    actuators.router,
    checks.router,
    calibrations.router,
    commissioning.router,
    system.schedule_router,
    fleet.router,
    system.probes,
    system.metrics_router,
)
"""The API's routers, in the order they are included."""


def web_directory(settings: Settings) -> Path | None:
    """Where the dashboard's files are: settings, the installed ``web`` package, the repo."""
    candidates: list[Path] = []
    if settings.http.web_dir is not None:
        candidates.append(settings.http.web_dir)
    with contextlib.suppress(ModuleNotFoundError, TypeError):
        candidates.append(Path(str(resources.files("web"))))
    candidates.append(Path(__file__).resolve().parents[2] / "web")
    for c in candidates:
        if (c / "index.html").is_file():
            return c
    return None


def _operation_id(route: APIRoute) -> str:
    return f"{route.tags[0]}-{route.name}" if route.tags else route.name


def create_app(settings: Settings, port: ServicePort) -> FastAPI:
    """Build the HTTP app in front of a running service.

    Parameters
    ----------
    settings
        The process's settings (``http`` section; ``store`` for the trace size).
    port
        The service (:class:`~service.port.ServicePort`): in-process, or over Zenoh
        from a REST process of its own. The app owns nothing of the product's
        lifecycle: history, schedules and calibrations are the service's.

    Returns
    -------
    FastAPI
        The app: the API under ``/api/v1``, the probes, ``/metrics``, the dashboard at
        ``/`` and the API docs, behind :class:`~service.api.guard.HttpGuard`.
    """
    h = settings.http
    tokens = TokenRegistry(
        [t.get_secret_value() for t in h.tokens],
        [t.get_secret_value() for t in h.read_tokens],
        h.token_file,
    )
    ctx = AppContext(settings=settings, port=port, tokens=tokens)
    if not tokens.any_configured:
        log.warning(
            "no API token is configured: HTTP %s refused (tokens, token_file, anonymous_read)",
            "writes are" if h.anonymous_read else "reads and writes are",
        )

    app = FastAPI(
        title="standstill",
        version="1",
        summary="Pneumatic piston position at standstill: homing and sensor self-checks.",
        description=_DESCRIPTION.format(
            reads=_READS_OPEN if h.anonymous_read else _READS_TOKEN, max_body=h.max_body_bytes
        ),
        generate_unique_id_function=_operation_id,
        docs_url=None,  # served below from the vendored assets, not from a CDN
        redoc_url=None,
        openapi_tags=[
            {"name": "actuators", "description": "Actuators, their health and history."},
            {"name": "checks", "description": "Checks: state, result, trace, plots, live."},
            {"name": "schedule", "description": "The planned checks."},
            {"name": "system", "description": "Liveness, readiness, metrics."},
        ],
    )
    app.state.ctx = ctx
    install_error_handlers(app, methods_at=lambda path: _methods_at(app, path))
    app.add_middleware(HttpGuard, counter=ctx.http, max_body_bytes=h.max_body_bytes)

    for router in ROUTERS:  # each names its full prefix: route templates are whole paths
        app.include_router(router)
    _document(app, anonymous_read=h.anonymous_read)

    web = web_directory(settings)
    if web is not None:
        index = web / "index.html"
        app.mount("/static", StaticFiles(directory=web / "static"), name="static")

        @app.get("/", include_in_schema=False)
        def dashboard() -> FileResponse:
            return FileResponse(
                index,
                media_type="text/html",
                headers={"Cache-Control": "no-cache", "Content-Security-Policy": DASHBOARD_CSP},
            )

        _add_docs(app, web)
    else:
        log.warning("dashboard files not found; serving the API only (no /docs, no /redoc)")
    return app


def _methods_at(app: FastAPI, path: str) -> list[str]:
    """Every method the app's API routes serve at ``path`` (sorted)."""
    methods: set[str] = set()
    for route in [*app.routes, *(r for router in ROUTERS for r in router.routes)]:
        if isinstance(route, APIRoute) and route.path_regex.match(path):
            methods |= route.methods or set()
    return sorted(methods)


def _document_operation(path: str, op: dict[str, Any], guarded: bool) -> None:
    """One operation's security and error responses (see :func:`_document`)."""
    responses = op.setdefault("responses", {})
    if guarded:
        op["security"] = [{BEARER_SCHEME: []}]
        responses.setdefault("401", _error_ref("Missing or invalid bearer token"))
    else:
        op.pop("security", None)
        responses.pop("401", None)
    if op.get("parameters") or "requestBody" in op:
        # FastAPI's own 422 names its {"detail"} body, which the API never sends
        if "HTTPValidationError" in str(responses.get("422")):
            del responses["422"]
        responses.setdefault("422", _error_ref("Invalid request"))
    if "requestBody" in op:
        responses.setdefault("413", _error_ref("Request body too large"))
    if path.startswith(API_PREFIX + "/"):
        responses.setdefault("503", _error_ref("Not available now"))


def _error_ref(description: str) -> dict[str, Any]:
    return {
        "description": description,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}},
    }


def _document(app: FastAPI, anonymous_read: bool) -> None:
    """Make the OpenAPI document say exactly what is enforced and what may be answered.

    A route that asks for a write token, or for a read token while reads are not
    anonymous, has ``security: [HTTPBearer]`` and a documented 401; any other route has
    neither (FastAPI would put the scheme on every route that names it). Every operation
    with parameters documents its 422, every one with a body its 413, and every one under
    the API prefix its 503 (the service or its history may be out of reach).
    """
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = generate()
        paths = schema.get("paths", {})
        needs: dict[tuple[str, str], Scope | None] = {}
        for route in (r for router in ROUTERS for r in router.routes):
            if isinstance(route, APIRoute) and route.include_in_schema:
                for method in route.methods or ():
                    needs[(route.path_format, method.lower())] = access_of(route)
        for path, ops in paths.items():
            for method, op in ops.items():
                if (path, method) in needs:
                    need = needs[(path, method)]
                elif "security" in op:  # a router of its own: FastAPI saw a token check
                    need = "read" if method in ("get", "head") else "write"
                else:
                    need = None
                _document_operation(
                    path, op, need == "write" or (need == "read" and not anonymous_read)
                )
        components = schema.get("components", {}).get("schemas", {})
        if "HTTPValidationError" not in str(paths):
            components.pop("HTTPValidationError", None)
            components.pop("ValidationError", None)
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _script_hashes(html: str) -> str:
    """CSP sources allowing exactly the inline scripts of ``html`` (by SHA-256)."""
    bodies = re.findall(r"<script>(.*?)</script>", html, flags=re.S)
    digests = (base64.b64encode(hashlib.sha256(b.encode()).digest()).decode() for b in bodies)
    return "".join(f" 'sha256-{d}'" for d in digests)


def _add_docs(app: FastAPI, web: Path) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` from ``web/static/vendor/``: they work offline.

    FastAPI's own pages load their scripts from a CDN (and ReDoc its fonts from Google);
    these use the vendored copies (``VENDORED.md`` beside them), Swagger UI's validator
    badge is off (it would call out too), and a Content-Security-Policy keeps the pages to
    this app (ReDoc's bundle links its maker's logo from a CDN: the browser never asks).
    The pages' own inline scripts are allowed by their hashes only.
    """
    vendor = web / "static" / "vendor"
    if (
        not (vendor / "swagger-ui" / "swagger-ui-bundle.js").is_file()
        or not (vendor / "redoc" / "redoc.standalone.js").is_file()
    ):
        log.warning("the vendored API docs assets are missing under %s; no /docs, /redoc", vendor)
        return
    openapi_url = app.openapi_url or "/openapi.json"
    title = f"{app.title} API"
    favicon = "/static/vendor/swagger-ui/favicon-32x32.png"
    oauth2_redirect = "/docs/oauth2-redirect"
    swagger = _same_origin(
        get_swagger_ui_html(
            openapi_url=openapi_url,
            title=title,
            swagger_js_url="/static/vendor/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url="/static/vendor/swagger-ui/swagger-ui.css",
            swagger_favicon_url=favicon,
            oauth2_redirect_url=oauth2_redirect,
            swagger_ui_parameters={"validatorUrl": None},
        )
    )
    redirect = _same_origin(get_swagger_ui_oauth2_redirect_html())
    redoc_page = _same_origin(
        get_redoc_html(
            openapi_url=openapi_url,
            title=title,
            redoc_js_url="/static/vendor/redoc/redoc.standalone.js",
            redoc_favicon_url=favicon,
            with_google_fonts=False,
        ),
        hide=_REDOC_LOGO,
    )

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return swagger

    @app.get(oauth2_redirect, include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return redirect

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return redoc_page


DASHBOARD_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "font-src 'self'; connect-src 'self'; object-src 'none'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'none'"
)
"""The dashboard loads its scripts, styles and data from this app only; no inline script or
style attribute runs (the page sets styles through the CSSOM), and no site may frame it."""

DOCS_CSP = (
    "default-src 'self'; script-src 'self'{scripts}; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; "
    "worker-src 'self' blob:; object-src 'none'; base-uri 'none'; form-action 'self'; "
    "frame-ancestors 'none'"
)
"""The docs pages load nothing from anywhere but this app. Their inline scripts are
FastAPI's page scripts, allowed by hash (``{scripts}``); inline style is the bundles' own
(styled components); ReDoc runs its search in a ``blob:`` worker."""

_REDOC_LOGO = 'a[href^="https://redocly.com"] img'


def _same_origin(page: HTMLResponse, hide: str | None = None) -> HTMLResponse:
    """``page`` with :data:`DOCS_CSP`; ``hide`` a CSS selector of what it cannot show."""
    body = bytes(page.body).decode()
    if hide is not None:
        body = body.replace("</head>", f"<style>{hide} {{ display: none; }}</style>\n</head>", 1)
    csp = DOCS_CSP.format(scripts=_script_hashes(body))
    return HTMLResponse(body, headers={"Content-Security-Policy": csp})
