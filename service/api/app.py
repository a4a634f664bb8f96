"""The app factory: ``create_app(settings, facade)``.

No module-level app or settings: the factory builds the context (tokens,
recorder, scheduler), and the lifespan opens the check history, registers the
recorder with the service, runs the schedule loop, and closes what it opened.
The dashboard (``web/``) is served at ``/`` from the same app.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from importlib import resources
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request, Response
from fastapi.responses import FileResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles

from ..scheduler import Scheduler
from ..settings import StandstillSettings
from ..store import CheckStore
from .auth import TokenRegistry
from .background import Recorder, ScheduleDriver
from .deps import AppContext
from .errors import install_error_handlers
from .facade import ServiceFacade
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


def web_directory(settings: StandstillSettings) -> Path | None:
    """Where the dashboard's files are: settings, the installed ``web`` package, the repo."""
    candidates: list[Path] = []
    if settings.web_dir is not None:
        candidates.append(settings.web_dir)
    with contextlib.suppress(ModuleNotFoundError, TypeError):
        candidates.append(Path(str(resources.files("web"))))
    candidates.append(Path(__file__).resolve().parents[2] / "web")
    for c in candidates:
        if (c / "index.html").is_file():
            return c
    return None


def _operation_id(route: APIRoute) -> str:
    return f"{route.tags[0]}-{route.name}" if route.tags else route.name


def create_app(
    settings: StandstillSettings,
    facade: ServiceFacade,
    *,
    store: CheckStore | None = None,
    clock: Callable[[], float] = time.time,
) -> FastAPI:
    """Build the HTTP app around a running service.

    Parameters
    ----------
    settings
        The process's settings.
    facade
        The diagnostics service (:class:`~service.api.facade.ServiceFacade`).
    store
        An open check history to use instead of opening ``settings.db_path``
        (the app then leaves it open at shutdown).
    clock
        Unix seconds for the store and the schedule (tests pass a fake).
    """
    tokens = TokenRegistry(
        [t.get_secret_value() for t in settings.tokens],
        [t.get_secret_value() for t in settings.read_tokens],
        settings.token_file,
    )
    recorder = Recorder(store)
    ctx = AppContext(
        settings=settings, facade=facade, tokens=tokens, recorder=recorder, store=store
    )
    registered = False
    rules = settings.schedule_rules()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        nonlocal registered
        opened: CheckStore | None = None
        if ctx.store is None:
            opened = CheckStore(
                settings.db_path,
                retention=settings.retention(),
                trace_max_points=settings.trace_max_points,
                clock=clock,
            )
            if opened.recovered:
                log.warning(
                    "%d check(s) were running when the service stopped; marked aborted: %s",
                    len(opened.recovered),
                    ", ".join(opened.recovered),
                )
            ctx.store = opened
            opened.prune()
        recorder.store = ctx.store
        for aid, rec in ctx.store.latest_calibrations("pycnometer").items():
            cal = rec.data.get("calibration")
            try:
                facade.set_calibration(aid, rec.version if cal else None, cal)
            except ValueError as exc:  # a record this version cannot read: say so, go on
                log.error("calibration v%d of %s not applied: %s", rec.version, aid, exc)
        task: asyncio.Task[None] | None = None
        if rules:
            scheduler = Scheduler(
                rules,
                seed=settings.schedule_seed,
                clock=clock,
                backoff=settings.backoff(),
                max_in_flight=settings.max_scheduled_in_flight,
                prefix=settings.plant_prefix,
            )
            store_now = ctx.store
            ctx.scheduler = scheduler
            ctx.driver = ScheduleDriver(scheduler, facade, last_runs=store_now.last_run_times)
            task = asyncio.create_task(_schedule_loop(ctx.driver, settings.schedule_tick_s))
        if not registered:
            facade.add_listener(recorder)
            recorder.on_finished(_notify_driver(ctx))
            registered = True
        try:
            yield
        finally:
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            ctx.driver = None
            ctx.scheduler = None
            if opened is not None:
                recorder.store = None
                ctx.store = None
                opened.close()

    app = FastAPI(
        title="standstill",
        version="1",
        summary="Pneumatic piston position at standstill: homing and sensor self-checks.",
        description=_DESCRIPTION,
        lifespan=lifespan,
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


def _notify_driver(ctx: AppContext) -> Callable[[Any], None]:
    def hook(result: Any) -> None:
        if ctx.driver is not None:
            ctx.driver.check_finished(result)

    return hook


async def _schedule_loop(driver: ScheduleDriver, tick_s: float) -> None:
    """Tick the driver in a worker thread, forever (until cancelled)."""
    while True:
        try:
            await asyncio.to_thread(driver.tick)
        except Exception:
            log.exception("schedule tick failed")
        await asyncio.sleep(tick_s)
