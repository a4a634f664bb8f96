"""A ``zenoh.Config`` from a JSON5 file plus command-line overrides.

The same options and the same precedence as zenoh-python's
``examples/common/common.py``: the file (or Zenoh's defaults), then
``mode``, ``connect/endpoints``, ``listen/endpoints`` and
``scouting/multicast/enabled``, then any ``KEY:VALUE`` JSON5 insertions.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

__all__ = ["ZenohOptions", "add_zenoh_arguments", "options_from_args", "build_config"]


@dataclass(frozen=True)
class ZenohOptions:
    """Where a Zenoh session connects and listens.

    Parameters
    ----------
    config_file : str or Path, optional
        A Zenoh JSON5 configuration file.
    mode : {"peer", "client", "router"}, optional
        Session mode; the file's (or Zenoh's default, ``peer``) if None.
    connect, listen : sequence of str, optional
        Endpoints such as ``tcp/127.0.0.1:7447``; they replace the file's.
    no_multicast_scouting : bool
        Disable multicast scouting (deterministic plants use explicit endpoints).
    extra : sequence of (key, json5 value)
        Further ``Config.insert_json5`` calls, applied last.
    """

    config_file: str | Path | None = None
    mode: str | None = None
    connect: Sequence[str] | None = None
    listen: Sequence[str] | None = None
    no_multicast_scouting: bool = False
    extra: Sequence[tuple[str, str]] = field(default_factory=tuple)


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``-c/--config``, ``-m/--mode``, ``-e/--connect``, ``-l/--listen``,
    ``--no-multicast-scouting`` and ``--cfg KEY:VALUE`` to ``parser``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The parser (or sub-parser) to extend.
    """
    g = parser.add_argument_group("zenoh")
    g.add_argument("-c", "--config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], help="session mode")
    g.add_argument(
        "-e",
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="endpoint to connect to (repeatable), e.g. tcp/10.0.0.1:7447",
    )
    g.add_argument(
        "-l",
        "--listen",
        metavar="ENDPOINT",
        action="append",
        help="endpoint to listen on (repeatable)",
    )
    g.add_argument(
        "--no-multicast-scouting", action="store_true", help="disable multicast scouting"
    )
    g.add_argument(
        "--cfg",
        metavar="KEY:VALUE",
        action="append",
        default=[],
        help="any Zenoh configuration change, VALUE in JSON5 (repeatable)",
    )


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    """The :class:`ZenohOptions` of parsed :func:`add_zenoh_arguments` options.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments.

    Returns
    -------
    ZenohOptions
    """
    extra: list[tuple[str, str]] = []
    for item in args.cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg expects KEY:VALUE, got {item!r}")
        extra.append((key, value))
    return ZenohOptions(
        config_file=args.config,
        mode=args.mode,
        connect=args.connect,
        listen=args.listen,
        no_multicast_scouting=args.no_multicast_scouting,
        extra=tuple(extra),
    )


def build_config(options: ZenohOptions | None = None) -> zenoh.Config:
    """Build the ``zenoh.Config`` of ``options``.

    Parameters
    ----------
    options : ZenohOptions, optional
        Defaults to Zenoh's own defaults (peer, multicast scouting on).

    Returns
    -------
    zenoh.Config
    """
    o = options or ZenohOptions()
    conf = zenoh.Config.from_file(str(o.config_file)) if o.config_file else zenoh.Config()
    if o.mode is not None:
        conf.insert_json5("mode", json.dumps(o.mode))
    if o.connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(o.connect)))
    if o.listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(o.listen)))
    if o.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(False))
    for key, value in o.extra:
        conf.insert_json5(key, value)
    return conf
