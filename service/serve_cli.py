"""``standstill serve``: the networked diagnostics service until SIGINT or SIGTERM.

Zenoh options follow zenoh-python's examples (``-c/--config FILE.json5``,
``-m/--mode``, ``-e/--connect``, ``-l/--listen``, ``--no-multicast-scouting``,
``--cfg KEY:VALUE``); the service's own settings come from ``--settings
FILE.toml`` (:mod:`service.service_settings`: prefixes, which actuators to serve,
description overrides, check defaults).

A check is started with a Zenoh get, e.g. with zenoh-python's ``z_get.py``::

    python z_get.py -s 'diag/press-7/check?kind=homing'

or with ``--check AID:KIND`` at start-up (repeatable); the results appear on
``diag/<aid>/result`` and in the log.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Mapping
from types import FrameType
from typing import Any

from .diag_service import CheckRefused, DiagService
from .protocol.zenoh_config import add_zenoh_arguments, build_config, options_from_args
from .service_settings import load_settings

__all__ = ["add_serve_parser", "cmd_serve"]

log = logging.getLogger(__name__)


def add_serve_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``standstill serve`` on an ``add_subparsers()`` object.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The sub-command registry of the ``standstill`` parser.

    Returns
    -------
    argparse.ArgumentParser
        The new sub-parser.
    """
    p: argparse.ArgumentParser = sub.add_parser(
        "serve",
        help="run the diagnostics service over Zenoh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_zenoh_arguments(p)
    p.add_argument("--settings", metavar="FILE.toml", help="service settings")
    p.add_argument("--instance", help="instance id (overrides the settings)")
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
    p.add_argument(
        "--api-settings",
        metavar="FILE.toml",
        help="REST API, history and schedule settings (StandstillSettings; STANDSTILL_* "
        "environment variables apply too)",
    )
    p.add_argument("--no-http", action="store_true", help="serve Zenoh only, no REST/dashboard")
    p.set_defaults(func=cmd_serve)
    return p


def _log_result(result: Mapping[str, Any]) -> None:
    comp = (
        result.get("offset_m") if result.get("offset_m") is not None else result.get("residual_m")
    )
    log.info(
        "result %s %s %s: %s%s y_hat=%s offset/residual=%s",
        result.get("aid"),
        result.get("kind"),
        result.get("check_id"),
        result.get("outcome"),
        f" ({result.get('reason')})" if result.get("reason") else "",
        result.get("y_hat_m"),
        comp,
    )


def _start_requested(svc: DiagService, requests: list[str], wait_s: float) -> None:
    for item in requests:
        aid, _, kind = item.partition(":")
        if not svc.wait_actuator(aid, wait_s):
            log.error("--check %s: actuator %s not found within %.0f s", item, aid, wait_s)
            continue
        try:
            svc.start_check(aid, kind or "homing")
        except CheckRefused as exc:
            log.error("--check %s refused: %s", item, exc.reason)


def cmd_serve(args: argparse.Namespace) -> int:
    """Run the service until SIGINT or SIGTERM; then abort checks, release, close.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments.

    Returns
    -------
    int
        Exit status.
    """
    try:
        settings = load_settings(args.settings)
        if args.instance:
            from dataclasses import replace

            settings = replace(settings, instance=args.instance)
        conf = build_config(options_from_args(args))
    except (OSError, ValueError) as exc:
        log.error("standstill serve: %s", exc)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with contextlib.ExitStack() as stack:
            svc = stack.enter_context(DiagService(conf, settings))
            svc.add_result_listener(_log_result)
            if not args.no_http:
                from service.api.app import create_app
                from service.api.facade import DiagServiceFacade
                from service.api.server import HttpServer
                from service.settings import StandstillSettings

                api = (
                    StandstillSettings.load(args.api_settings)
                    if args.api_settings
                    else StandstillSettings()
                )
                facade = stack.enter_context(DiagServiceFacade(svc))
                http = stack.enter_context(HttpServer(create_app(api, facade), api.host, api.port))
                log.info("REST API and dashboard on %s/", http.url)
            if args.check:
                threading.Thread(
                    target=_start_requested,
                    args=(svc, args.check, args.wait_s),
                    name="serve-checks",
                    daemon=True,
                ).start()
            stop.wait()
            log.info("stopping: aborting active checks and releasing their valves")
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m service.serve_cli``: the ``serve`` sub-command on its own."""
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    ap = argparse.ArgumentParser(prog="standstill")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_serve_parser(sub)
    args = ap.parse_args(["serve", *(sys.argv[1:] if argv is None else argv)])
    rc: int = args.func(args)
    return rc


if __name__ == "__main__":
    sys.exit(main())
