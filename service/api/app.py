"""The app factory: ``create_app(settings, port)``.

No module-level app or settings, and no lifecycle of the product: the app is
HTTP in front of a :class:`~service.port.ServicePort`. The dashboard (``web/``)
is served at ``/`` from the same app.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path

from fastapi import FastAPI, Request, Response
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
from .auth import TokenRegistry
from .deps import AppContext
from .errors import install_error_handlers
from .routes import actuators, calibrations, checks, system
from .views import API_PREFIX

__all__ = ["create_app", "web_directory"]

log = logging.getLogger(__name__)

_DESCRIPTION = """
Diagnostics of pneumatic actuators at standstill: the piston position from the
two chamber pressures, used to **home** incremental encoders and to **check**
absolute position sensors (PROTOCOL.md).

* Reads are open unless the service is configured with `read_auth`.
* Every call that changes something needs `Authorization: Bearer <token>`.
* Every error has the body `{"error": {"code", "message", "details"}}`.
* Health follows NAMUR NE 107 (OPC UA `DeviceHealthEnumeration` names).
"""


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
    """
    h = settings.http
    tokens = TokenRegistry(
        [t.get_secret_value() for t in h.tokens],
        [t.get_secret_value() for t in h.read_tokens],
        h.token_file,
    )
    ctx = AppContext(settings=settings, port=port, tokens=tokens)

    app = FastAPI(
        title="standstill",
        version="1",
        summary="Pneumatic piston position at standstill: homing and sensor self-checks.",
        description=_DESCRIPTION,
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
    install_error_handlers(app)

    @app.middleware("http")
    async def count_requests(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        response = await call_next(request)
        ctx.http.add(request.method, _route_template(request), response.status_code)
        return response

    app.include_router(actuators.router, prefix=API_PREFIX)
    app.include_router(checks.router, prefix=API_PREFIX)
    app.include_router(calibrations.router, prefix=API_PREFIX)
    app.include_router(system.schedule_router, prefix=API_PREFIX)
    app.include_router(system.probes)
    app.include_router(system.metrics_router)

    web = web_directory(settings)
    if web is not None:
        index = web / "index.html"
        app.mount("/static", StaticFiles(directory=web / "static"), name="static")

        @app.get("/", include_in_schema=False)
        def dashboard() -> FileResponse:
            return FileResponse(
                index, media_type="text/html", headers={"Cache-Control": "no-cache"}
            )

        _add_docs(app, web)
    else:
        log.warning("dashboard files not found; serving the API only (no /docs, no /redoc)")
    return app


def _add_docs(app: FastAPI, web: Path) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` from ``web/static/vendor/``: they work offline.

    FastAPI's own pages load their scripts from a CDN (and ReDoc its fonts from Google);
    these use the vendored copies (``VENDORED.md`` beside them), Swagger UI's validator
    badge is off (it would call out too), and a Content-Security-Policy keeps the pages to
    this app (ReDoc's bundle links its maker's logo from a CDN: the browser never asks).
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

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        return _same_origin(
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

    @app.get(oauth2_redirect, include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return _same_origin(
            get_redoc_html(
                openapi_url=openapi_url,
                title=title,
                redoc_js_url="/static/vendor/redoc/redoc.standalone.js",
                redoc_favicon_url=favicon,
                with_google_fonts=False,
            ),
            hide=_REDOC_LOGO,
        )


DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; "
    "worker-src 'self' blob:; frame-ancestors 'self'"
)
"""The docs pages load nothing from anywhere but this app (inline script and style are
FastAPI's page and the bundles' own; ReDoc runs its search in a ``blob:`` worker)."""

_REDOC_LOGO = 'a[href^="https://redocly.com"] img'


def _same_origin(page: HTMLResponse, hide: str | None = None) -> HTMLResponse:
    """``page`` with :data:`DOCS_CSP`; ``hide`` a CSS selector of what it cannot show."""
    body = bytes(page.body).decode()
    if hide is not None:
        body = body.replace("</head>", f"<style>{hide} {{ display: none; }}</style>\n</head>", 1)
    return HTMLResponse(body, headers={"Content-Security-Policy": DOCS_CSP})


def _route_template(request: Request) -> str:
    """The matched route with its parameters put back as ``{name}``; "unmatched" if none.

    Keeps the metric's label set bounded (no actuator or check ids in it).
    """
    if request.scope.get("route") is None:
        return "unmatched"
    params = {str(v): k for k, v in request.path_params.items()}
    return "/".join(
        f"{{{params[seg]}}}" if seg in params else seg for seg in request.url.path.split("/")
    )
