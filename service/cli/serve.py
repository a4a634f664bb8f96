"""``standstill serve``: the diagnostics service over Zenoh, with its REST API and dashboard.

The service (real-time engine, history, calibrations, schedules) runs in this
process; the REST API and the dashboard are HTTP in front of it. Settings come
from ``--settings FILE.toml`` and ``STANDSTILL_*`` variables (``standstill
settings`` lists them all); Zenoh flags are zenoh-python's and override the
``[zenoh]`` section.

::

    standstill serve -e tcp/10.0.0.5:7447 --settings /etc/standstill/service.toml
    standstill serve --no-http --check press-7:homing
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import gc
import logging
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, MutableMapping
from types import FrameType
from typing import Any

from pydantic import BaseModel, ValidationError

from ..core.errors import CheckRefused
from ..protocol.zenoh_config import add_zenoh_arguments
from ..settings import Settings

__all__ = [
    "add_serve_parser",
    "add_web_parser",
    "add_settings_parser",
    "cmd_serve",
    "load_settings",
    "settings_from_args",
    "use_zenoh_runtime",
]

log = logging.getLogger(__name__)


def load_settings(path: str | None, **values: Any) -> Settings:
    """``Settings.load`` with a readable error (``ValueError``)."""
    try:
        return Settings.load(path, **values)
    except ValidationError as exc:
        lines = [
            f"  {'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        ]
        raise ValueError("invalid settings:\n" + "\n".join(lines)) from None


def settings_from_args(args: argparse.Namespace) -> Settings:
    """The settings file, the environment, then the command-line flags."""
    s = load_settings(getattr(args, "settings", None))
    changes: dict[str, Any] = {}
    z: dict[str, Any] = {}
    if getattr(args, "config", None):
        z["config_file"] = args.config
    if getattr(args, "mode", None):
        z["mode"] = args.mode
    if getattr(args, "connect", None):
        z["connect"] = list(args.connect)
    if getattr(args, "listen", None):
        z["listen"] = list(args.listen)
    if getattr(args, "no_multicast_scouting", False):
        z["multicast_scouting"] = False
    if z:
        changes["zenoh"] = z
    if getattr(args, "instance", None):
        changes["instance"] = args.instance
    if getattr(args, "no_http", False):
        changes["http"] = {"enabled": False}
    if getattr(args, "http_port", None) is not None:
        changes.setdefault("http", {})["port"] = args.http_port
    try:
        return s.with_changes(**changes) if changes else s
    except ValidationError as exc:
        raise ValueError(str(exc)) from None


def add_serve_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``standstill serve``."""
    p: argparse.ArgumentParser = sub.add_parser(
        "serve",
        help="run the diagnostics service over Zenoh (with REST and the dashboard)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_zenoh_arguments(p)
    p.add_argument("--settings", metavar="FILE.toml", help="the service's settings")
    p.add_argument("--instance", help="instance id (overrides the settings)")
    p.add_argument("--http-port", type=int, help="REST and dashboard port (overrides)")
    p.add_argument("--no-http", action="store_true", help="no REST API and dashboard")
    p.add_argument(
        "--check",
        metavar="AID:KIND",
        action="append",
        default=[],
        help="start a check once the actuator is described (repeatable)",
    )
    p.add_argument(
        "--wait-s", type=float, default=30.0, help="how long --check waits for its actuator"
    )
    p.set_defaults(func=cmd_serve)
    return p


def add_web_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``standstill web`` (the REST API and dashboard in front of a running service)."""
    p: argparse.ArgumentParser = sub.add_parser(
        "web",
        help="serve the REST API and dashboard of a running service (over Zenoh)",
    )
    add_zenoh_arguments(p)
    p.add_argument("--settings", metavar="FILE.toml", help="the service's settings")
    p.add_argument("--instance", help="the service instance to front (default: the settings')")
    p.add_argument("--http-port", type=int, help="REST and dashboard port (overrides)")
    p.set_defaults(func=cmd_web)
    return p


def add_settings_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``standstill settings`` (every setting, its default and its meaning)."""
    p: argparse.ArgumentParser = sub.add_parser(
        "settings", help="print every setting with its default and description"
    )
    p.add_argument("--settings", metavar="FILE.toml", help="show this file's values instead")
    p.set_defaults(func=cmd_settings)
    return p


def cmd_settings(args: argparse.Namespace) -> int:
    try:
        s = load_settings(args.settings)
    except (OSError, ValueError) as exc:
        print(f"standstill settings: {exc}")  # noqa: T201
        return 2
    for line in describe_settings(s):
        print(line)  # noqa: T201
    return 0


def describe_settings(s: Settings) -> list[str]:
    """``section.field = value  # description`` for every setting."""
    out: list[str] = []
    for name, field in type(s).model_fields.items():
        value = getattr(s, name)
        if isinstance(value, BaseModel):  # a section (not hasattr: deprecated on instances)
            out.append(f"[{name}]  # {(type(value).__doc__ or '').strip().splitlines()[0]}")
            for sub_name, sub_field in type(value).model_fields.items():
                v = getattr(value, sub_name)
                if isinstance(v, list) and v and hasattr(v[0], "get_secret_value"):
                    v = ["***"] * len(v)
                out.append(f"{sub_name} = {v!r}  # {sub_field.description or ''}")
        else:
            out.append(f"{name} = {value!r}  # {field.description or ''}")
    return out


def _start_requested(
    start: Callable[[str, str], str],
    wait: Callable[[str, float], bool],
    requests: list[str],
    wait_s: float,
) -> None:
    for item in requests:
        aid, _, kind = item.partition(":")
        if not wait(aid, wait_s):
            log.error("--check %s: actuator %s not found within %.0f s", item, aid, wait_s)
            continue
        try:
            start(aid, kind or "homing")
        except CheckRefused as exc:
            log.error("--check %s refused: %s", item, exc.message)


def _run_until_signal(body: Callable[[threading.Event], None]) -> None:
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        body(stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def use_zenoh_runtime(settings: Settings, environ: MutableMapping[str, str]) -> str | None:
    """Set ``ZENOH_RUNTIME`` (read once, when the process's Zenoh starts) to the engine's
    ``zenoh_runtime`` unless ``environ`` already names one; returns the one in force."""
    runtime = settings.engine.zenoh_runtime
    if runtime and "ZENOH_RUNTIME" not in environ:
        environ["ZENOH_RUNTIME"] = runtime
    return environ.get("ZENOH_RUNTIME")


def cmd_serve(args: argparse.Namespace) -> int:
    """Run the service until SIGINT or SIGTERM; then abort checks (restored), release, close."""
    from ..engine.service import build_service
    from ..protocol.zenoh_config import listening_locators

    try:
        settings = settings_from_args(args)
    except (OSError, ValueError) as exc:
        log.error("standstill serve: %s", exc)
        return 2

    use_zenoh_runtime(settings, os.environ)
    if hasattr(signal, "SIGUSR1"):
        # `kill -USR1 <pid>`: every thread's stack into the log (a wedged check, on site)
        faulthandler.register(signal.SIGUSR1, all_threads=True)

    def body(stop: threading.Event) -> None:
        with contextlib.ExitStack() as stack:
            svc = stack.enter_context(build_service(settings))
            # everything built so far lives as long as the process: out of the collector's
            # sight, so a full collection scans only what checks make (docs/performance.md)
            gc.collect()
            gc.freeze()
            locators = listening_locators(svc.session)
            if settings.http.enabled:
                web = stack.enter_context(WebProcess(args, settings, locators))
                log.info("REST API and dashboard on %s/ (process %d)", web.url, web.pid)
            if args.check:
                threading.Thread(
                    target=_start_requested,
                    args=(svc.start_check, svc.wait_actuator, args.check, args.wait_s),
                    name="serve-checks",
                    daemon=True,
                ).start()
            stop.wait()
            log.info("stopping: aborting active checks, restoring and releasing their valves")

    _run_until_signal(body)
    return 0


class WebProcess:
    """``standstill web`` as a child process, in front of this service; restarted if it dies.

    It is a Zenoh client of this service's own session (its loopback locators), so
    that the web server's work never competes with the real-time loop for the GIL.
    A service that listens nowhere (a client of the plant's routers) gives it its own
    Zenoh configuration instead: the REST process is then a client of the same
    routers, with the service's identity.
    """

    def __init__(self, args: argparse.Namespace, settings: Settings, locators: list[str]) -> None:
        loopback = [loc for loc in locators if "127.0.0.1" in loc or "[::1]" in loc] or locators
        self.cmd = [
            sys.executable, "-m", "service.cli", "web", "--instance", settings.instance,
            "-m", "client", "--no-multicast-scouting",
        ]  # fmt: skip
        if loopback:
            for loc in loopback:
                self.cmd += ["-e", loc]
        else:
            z = settings.zenoh
            if z.config_file is None and not z.connect:
                raise RuntimeError(
                    "the service listens nowhere and connects nowhere; its REST process "
                    "cannot reach it"
                )
            if z.config_file is not None:
                self.cmd += ["-c", str(z.config_file)]
            for ep in z.connect or []:
                self.cmd += ["-e", ep]
            for kv in getattr(args, "cfg", None) or []:
                self.cmd += ["--cfg", kv]
        if getattr(args, "settings", None):
            self.cmd += ["--settings", args.settings]
        self.cmd += ["--http-port", str(settings.http.port)]
        self.url = f"http://{settings.http.host}:{settings.http.port}"
        self._proc: subprocess.Popen[bytes] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._supervise, name="web-supervisor", daemon=True)
        self.restarts = 0

    @property
    def pid(self) -> int:
        return self._proc.pid if self._proc is not None else -1

    def __enter__(self) -> WebProcess:
        self._proc = subprocess.Popen(self.cmd)
        self._thread.start()
        return self

    def _supervise(self) -> None:
        delay = 1.0
        while not self._stop.is_set():
            proc = self._proc
            if proc is not None and proc.poll() is not None and not self._stop.is_set():
                log.error("the REST process exited with %s; restarting in %.0f s",
                          proc.returncode, delay)
                if self._stop.wait(delay):
                    return
                self._proc = subprocess.Popen(self.cmd)
                self.restarts += 1
                delay = min(delay * 2.0, 30.0)
            self._stop.wait(0.5)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def cmd_web(args: argparse.Namespace) -> int:
    """The REST API and dashboard alone, in front of a service over Zenoh: for every
    actuator of its fleet (:class:`~service.engine.fleet_port.FleetPort`)."""
    from ..engine.fleet_port import FleetPort
    from ..engine.service import zenoh_options
    from ..protocol.zenoh_config import build_config

    try:
        settings = settings_from_args(args)
    except (OSError, ValueError) as exc:
        log.error("standstill web: %s", exc)
        return 2

    def body(stop: threading.Event) -> None:
        import zenoh

        from ..api.app import create_app
        from ..api.server import HttpServer

        with contextlib.ExitStack() as stack:
            session = stack.enter_context(zenoh.open(build_config(zenoh_options(settings))))
            port = stack.enter_context(FleetPort(session, settings))
            http = stack.enter_context(
                HttpServer(create_app(settings, port), settings.http.host, settings.http.port)
            )
            log.info("REST API and dashboard of %s on %s/", settings.instance, http.url)
            if settings.opcua.enabled:  # here, never in the real-time engine's process
                from ..opcua import OpcUaServer

                stack.enter_context(OpcUaServer(settings, port))
            stop.wait()

    _run_until_signal(body)
    return 0
