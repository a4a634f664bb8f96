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
from fastapi.responses import FileResponse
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
    else:
        log.warning("dashboard files not found; serving the API only")
    return app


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
