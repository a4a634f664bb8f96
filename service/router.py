"""``standstill router``: a Zenoh router until SIGINT or SIGTERM.

The recommended deployment (docs/operations.md) puts one router between the
service instances and the plant adapters, all of them its clients, with TLS,
mutual authentication and access control by certificate common name::

    standstill router -c /etc/standstill/zenoh/router.json5

It is an eclipse-zenoh session in router mode: ``zenohd -c router.json5``
does the same with the same file. The Zenoh options are those of the other
commands (``-c/--config``, ``-m``, ``-e/--connect``, ``-l/--listen``,
``--no-multicast-scouting``, ``--cfg KEY:VALUE``); without a listen endpoint
it listens on ``tcp/127.0.0.1:7447`` only. It logs where it listens and every
link that opens or closes, with the certificate's common name when there is
one.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from dataclasses import replace
from types import FrameType
from typing import Any

import zenoh

from .protocol.zenoh_config import (
    ZenohOptions,
    add_zenoh_arguments,
    build_config,
    log_listening,
    options_from_args,
)

__all__ = ["Router", "add_router_parser", "cmd_router", "router_config"]

log = logging.getLogger(__name__)


def router_config(options: ZenohOptions) -> zenoh.Config:
    """The ``zenoh.Config`` of a router: ``options`` in router mode.

    Parameters
    ----------
    options : ZenohOptions
        Session options; ``mode`` must be None or ``"router"``.

    Returns
    -------
    zenoh.Config

    Raises
    ------
    ValueError
        If ``options.mode`` asks for another mode.
    """
    if options.mode not in (None, "router"):
        raise ValueError(f"a router runs in router mode, not {options.mode!r}")
    return build_config(replace(options, mode="router"))


def _on_link(event: zenoh.LinkEvent) -> None:
    link = event.link
    cn = link.auth_identifier
    who = f" CN={cn}" if cn else " (no certificate)"
    if event.kind == zenoh.SampleKind.PUT:
        log.info("link up %s <- %s%s zid=%s", link.src, link.dst, who, link.zid)
    else:
        log.info("link down %s <- %s%s zid=%s", link.src, link.dst, who, link.zid)


class Router:
    """A router session that logs where it listens and every link that opens or closes.

    Parameters
    ----------
    options : ZenohOptions
        As for :func:`router_config`.

    Attributes
    ----------
    session : zenoh.Session
        The open router session.
    locators : list of str
        Where it listens (:func:`~service.protocol.zenoh_config.listening_locators`).
    """

    def __init__(self, options: ZenohOptions) -> None:
        self.session = zenoh.open(router_config(options))
        try:
            self._links = self.session.info.declare_link_events_listener(_on_link, history=True)
            self.locators = log_listening(self.session, log, "zenoh router")
        except Exception:
            self.session.close()  # type: ignore[no-untyped-call]
            raise

    def close(self) -> None:
        """Stop logging links and close the session (every client is disconnected)."""
        self._links.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def add_router_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``standstill router`` on an ``add_subparsers()`` object.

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
        "router",
        help="run a Zenoh router (TLS + access control with deploy/zenoh/router.json5)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_router)
    return p


def cmd_router(args: argparse.Namespace) -> int:
    """Run the router until SIGINT or SIGTERM.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments.

    Returns
    -------
    int
        0 after a signal; 2 if the configuration is unusable or the router
        cannot start (e.g. a certificate file is missing, a port is taken).
    """
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            router = Router(options_from_args(args))
        except (OSError, ValueError, zenoh.ZError) as exc:
            log.error("standstill router: %s", exc)
            return 2
        with router:
            stop.wait()
            log.info("stopping the router")
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m service.router``: the ``router`` sub-command on its own."""
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    ap = argparse.ArgumentParser(prog="standstill")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_router_parser(sub)
    args = ap.parse_args(["router", *(sys.argv[1:] if argv is None else argv)])
    rc: int = args.func(args)
    return rc


if __name__ == "__main__":
    sys.exit(main())
