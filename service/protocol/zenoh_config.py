"""A ``zenoh.Config`` from a JSON5 file plus command-line overrides.

The same options and the same precedence as zenoh-python's
``examples/common/common.py``: the file (or Zenoh's defaults), then
``mode``, ``connect/endpoints``, ``listen/endpoints`` and
``scouting/multicast/enabled``, then any ``KEY:VALUE`` JSON5 insertions.

Safer defaults than Zenoh's own (docs/security.md): a session that neither the
file nor the flags give a listen endpoint listens on loopback only
(``tcp/127.0.0.1:0`` for a peer, ``tcp/127.0.0.1:7447`` for a router; a client
never listens) instead of every interface, and multicast scouting is off
unless something turns it on. The admin space is enabled read-only so that
:func:`listening_locators` can say where the session listens.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

__all__ = [
    "ZenohOptions",
    "add_zenoh_arguments",
    "options_from_args",
    "build_config",
    "listening_locators",
    "log_listening",
    "LOOPBACK_LISTEN",
]

log = logging.getLogger(__name__)

#: What a session listens on when nothing says otherwise, per mode (a client never listens).
LOOPBACK_LISTEN: dict[str, list[str]] = {
    "peer": ["tcp/127.0.0.1:0"],
    "router": ["tcp/127.0.0.1:7447"],
}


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
    multicast_scouting : bool, optional
        Turn multicast scouting on or off explicitly (``no_multicast_scouting``
        wins). None leaves it to the file, and off if the file does not say.
    """

    config_file: str | Path | None = None
    mode: str | None = None
    connect: Sequence[str] | None = None
    listen: Sequence[str] | None = None
    no_multicast_scouting: bool = False
    extra: Sequence[tuple[str, str]] = field(default_factory=tuple)
    multicast_scouting: bool | None = None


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
        Defaults to Zenoh's own defaults (peer) with this module's safer ones:
        listening on loopback only and no multicast scouting.

    Returns
    -------
    zenoh.Config

    Notes
    -----
    "Not configured" means: no ``listen`` option and a file whose
    ``listen/endpoints`` equals Zenoh's default (absent, in practice); no
    multicast option and ``scouting/multicast/enabled`` absent from the file.
    ``extra`` insertions come last and may undo either default.
    """
    o = options or ZenohOptions()
    conf = zenoh.Config.from_file(str(o.config_file)) if o.config_file else zenoh.Config()
    if o.mode is not None:
        conf.insert_json5("mode", json.dumps(o.mode))
    if o.connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(o.connect)))
    if o.listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(o.listen)))
    else:
        mode = _json(conf, "mode") or "peer"  # null: Zenoh's default mode
        if _json(conf, "listen/endpoints") == _ZENOH_DEFAULT_LISTEN and mode in LOOPBACK_LISTEN:
            conf.insert_json5("listen/endpoints", json.dumps(LOOPBACK_LISTEN[mode]))
    if o.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(False))
    elif o.multicast_scouting is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(o.multicast_scouting))
    elif _json(conf, "scouting/multicast/enabled") is None:
        # Zenoh's default (on) answers scouts on every interface and, for a peer,
        # connects to whatever peer announces itself there.
        conf.insert_json5("scouting/multicast/enabled", json.dumps(False))
    conf.insert_json5("adminspace/enabled", json.dumps(True))
    for key, value in o.extra:
        conf.insert_json5(key, value)
    return conf


def _json(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


_ZENOH_DEFAULT_LISTEN: Any = _json(zenoh.Config(), "listen/endpoints")


def listening_locators(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The locators ``session`` actually listens on (ports chosen by the OS resolved).

    zenoh-python 1.10's ``SessionInfo`` has the session's id, its routers' and
    peers' ids, transports and links, but not its listeners; they are in the
    session's own admin space, ``@/<zid>/<peer|router|client>`` (its
    ``locators``), which :func:`build_config` enables read-only.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    timeout_s : float
        How long to wait for the admin space's reply.

    Returns
    -------
    list of str
        E.g. ``["tcp/127.0.0.1:40541"]``; empty for a client, or when the admin
        space is disabled.
    """
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/*", timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            doc = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        locators = doc.get("locators") if isinstance(doc, dict) else None
        if isinstance(locators, list):
            return [str(x) for x in locators]
    return []


def log_listening(
    session: zenoh.Session, logger: logging.Logger | None = None, what: str = "zenoh session"
) -> list[str]:
    """Log (INFO) and return where ``session`` listens: :func:`listening_locators`.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    logger : logging.Logger, optional
        Where to log; this module's logger by default.
    what : str
        What the session is, for the message.

    Returns
    -------
    list of str
        The locators.
    """
    lg = logger or log
    locators = listening_locators(session)
    zid = session.info.zid()
    if locators:
        lg.info("%s %s listening on %s", what, zid, ", ".join(locators))
    else:
        lg.info("%s %s listening on nothing (a client, or the admin space is off)", what, zid)
    return locators
