"""The ``standstill`` command line: one sub-command per room.

* ``serve`` — the service (engine + REST in a process of its own), ``serve.py``;
* ``web`` — the REST API and dashboard alone, against a running service, ``serve.py``;
* ``demo`` — simulated plant + service + REST + dashboard on loopback, ``demo.py``;
* ``check --sim``, ``sim-demo`` — in-process checks on the simulator, ``sim.py``;
* ``plant`` — the simulated plant adapter (``plant_adapter.cli``);
* ``characterise`` — valve tables from characterisation runs, ``characterise.py``;
* ``router`` — a Zenoh router (``service.router``), when present;
* ``settings`` — print every setting with its default and description;
* ``status``, ``run``, ``history`` — a terminal client of a running service's REST API,
  ``client.py``.

Only ``demo`` and ``sim.py`` compose the service with the simulator.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import sys
from pathlib import Path

__all__ = ["main"]


def _plant(args: argparse.Namespace) -> int:
    from plant_adapter.cli import main as plant_main

    rc: int = plant_main(list(args.rest))
    return rc


def build_parser() -> argparse.ArgumentParser:
    from .characterise import add_characterise_parser
    from .client import add_client_parsers
    from .demo import add_demo_parser
    from .serve import add_serve_parser, add_settings_parser, add_web_parser
    from .sim import add_sim_parsers

    ap = argparse.ArgumentParser(prog="standstill", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_serve_parser(sub)
    add_web_parser(sub)
    add_demo_parser(sub)
    add_sim_parsers(sub)
    # the simulated plant's parser is its own (imported only when used: it is heavy)
    pl = sub.add_parser(
        "plant",
        help="serve simulated actuators over Zenoh (the plant adapter; see plant --help)",
        add_help=False,
        prefix_chars="\0",
    )
    pl.add_argument("rest", nargs=argparse.REMAINDER)
    pl.set_defaults(func=_plant)
    add_characterise_parser(sub)
    add_settings_parser(sub)
    add_client_parsers(sub)
    with contextlib.suppress(ImportError):  # the router command, where installed
        importlib.import_module("service.router").add_router_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    args = build_parser().parse_args(argv)
    if getattr(args, "plot", None):
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
    rc: int = args.func(args)
    return rc


if __name__ == "__main__":
    sys.exit(main())
