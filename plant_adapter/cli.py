"""``standstill plant``: serve simulated actuators over Zenoh (PROTOCOL.md's adapter side).

Actuators come from a TOML file (``--plant FILE.toml``) or from flags (one
actuator, or ``--count N`` copies with seeded random positions and offsets).

.. code-block:: toml

    prefix = "plant"                 # PROTOCOL.md plant prefix
    position_rate_hz = 100.0         # >= 50 Hz
    max_lag_s = 0.5                  # rebase the plant clock beyond this lag
    idle_mode = "vent"               # the plant controller's resting state: vent | hold
    idle_integration_dt_s = 1e-3     # plant substep while the vented plant rests
    active_integration_dt_s = 2e-4   # ... from a window request to the end of the hand-back
    declare_load = true              # window messages carry load_n (false: an old adapter)
    report_interval_s = 10.0         # real-time log line and real_time_factor window
    measure_latency = false          # time each valve command at its arrival (stats latency)

    [defaults]                       # applied to every [[actuator]]
    window_policy = "always"         # always | never | busy

    [[actuator]]
    aid = "press-7"
    y_m = -0.010                     # true piston position
    sensor = "incremental"           # incremental | absolute
    incremental_offset_m = 0.0073    # encoder power-up offset
    absolute_bias_m = 0.0            # absolute sensor bias (a fault beyond tolerance)
    window_policy = "busy"
    busy_s = 2.0
    seed = 7
    [actuator.changes]               # PlantConfig.with_changes, nested tables or a__b keys
    valve_p = { gain_error = 0.03 }

    [[actuator]]
    aid = "lift-1"                   # a vertical axis: a 500 N weight pulls towards -y ...
    load_n = -500.0
    idle_mode = "hold"               # ... and the controller rests it pressurised, F0 = +500 N
    rest_mean_pa = 3.0e5             # mean chamber pressure of that resting state
    # rest_force_n = 96.0            # or any F0 that friction alone holds (no load)
    # declare_load = false           # this one plays an old adapter
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import threading
import tomllib
from collections.abc import Mapping
from types import FrameType
from typing import Any

import numpy as np
import zenoh

from service.protocol.zenoh_config import (
    add_zenoh_arguments,
    build_config,
    log_listening,
    options_from_args,
)

from .sim.adapter_core import LinkSettings
from .zenoh_adapter import ActuatorSpec, AdapterSettings, PlantAdapter

__all__ = ["add_plant_parser", "cmd_plant", "settings_from_toml", "settings_from_args"]

log = logging.getLogger(__name__)

_SPEC_KEYS = {f.name for f in dataclasses.fields(ActuatorSpec)} - {"y0_m"} | {"y_m"}


def _flatten(changes: Mapping[str, Any], head: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in changes.items():
        key = f"{head}__{k}" if head else k
        if isinstance(v, Mapping):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _spec(d: Mapping[str, Any], defaults: Mapping[str, Any], index: int) -> ActuatorSpec:
    merged = {**defaults, **d}
    extra = set(merged) - _SPEC_KEYS
    if extra:
        raise ValueError(f"actuator #{index}: unknown key(s) {', '.join(sorted(extra))}")
    if "aid" not in merged:
        raise ValueError(f"actuator #{index}: 'aid' is required")
    kw: dict[str, Any] = {k: v for k, v in merged.items() if k not in ("y_m", "changes")}
    kw["y0_m"] = float(merged.get("y_m", 0.0))
    for k in ("incremental_offset_m", "absolute_bias_m", "busy_s"):
        if k in kw:
            kw[k] = float(kw[k])
    for k in ("load_n", "rest_force_n", "rest_mean_pa"):
        if k in kw:
            kw[k] = float(kw[k])
    if "declare_load" in kw and not isinstance(kw["declare_load"], bool):
        raise ValueError(f"actuator #{index}: declare_load must be true or false")
    kw.setdefault("seed", index)
    if "changes" in merged:
        ch = merged["changes"]
        if not isinstance(ch, Mapping):
            raise ValueError(f"actuator #{index}: 'changes' must be a table")
        kw["changes"] = _flatten(ch)
    return ActuatorSpec(**kw)


def settings_from_toml(doc: Mapping[str, Any]) -> AdapterSettings:
    """:class:`AdapterSettings` from a parsed plant TOML document (module docstring).

    Parameters
    ----------
    doc : mapping
        The document.

    Returns
    -------
    AdapterSettings
    """
    top = {
        "prefix",
        "position_rate_hz",
        "max_lag_s",
        "idle_mode",
        "idle_integration_dt_s",
        "active_integration_dt_s",
        "declare_load",
        "report_interval_s",
        "measure_latency",
        "defaults",
        "actuator",
    }
    extra = set(doc) - top
    if extra:
        raise ValueError(f"unknown plant setting(s) {', '.join(sorted(extra))}")
    defaults = doc.get("defaults", {})
    acts = doc.get("actuator", [])
    measure = doc.get("measure_latency", False)
    if not isinstance(measure, bool):
        raise ValueError("measure_latency must be true or false")
    if not isinstance(defaults, Mapping) or not isinstance(acts, list):
        raise ValueError("[defaults] must be a table and [[actuator]] an array of tables")
    link = LinkSettings(
        position_rate_hz=float(doc.get("position_rate_hz", 100.0)),
        idle_mode=doc.get("idle_mode", "vent"),
        idle_integration_dt_s=float(doc.get("idle_integration_dt_s", 1e-3)),
        active_integration_dt_s=float(doc.get("active_integration_dt_s", 2e-4)),
        declare_load=bool(doc.get("declare_load", True)),
    )
    return AdapterSettings(
        actuators=tuple(_spec(a, defaults, i) for i, a in enumerate(acts)),
        prefix=str(doc.get("prefix", "plant")),
        link=link,
        max_lag_s=float(doc.get("max_lag_s", 0.5)),
        report_interval_s=float(doc.get("report_interval_s", 10.0)),
        measure_latency=measure,
    )


def settings_from_args(args: argparse.Namespace) -> AdapterSettings:
    """:class:`AdapterSettings` from the flags (no ``--plant`` file).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed ``standstill plant`` arguments.

    Returns
    -------
    AdapterSettings
    """
    specs = []
    rng = np.random.default_rng(args.seed)
    for i in range(args.count):
        if args.count == 1:
            aid, y_mm, off_mm = args.aid, args.y_mm, args.encoder_offset_mm
        else:
            aid = f"{args.aid}-{i}"
            y_mm = float(rng.uniform(-20.0, 20.0))
            off_mm = float(rng.uniform(-10.0, 10.0))
        specs.append(
            ActuatorSpec(
                aid=aid,
                y0_m=y_mm * 1e-3,
                sensor=args.sensor,
                incremental_offset_m=off_mm * 1e-3,
                absolute_bias_m=args.bias_mm * 1e-3,
                window_policy=args.window_policy,
                busy_s=args.busy_s,
                seed=args.seed + i,
                load_n=args.load_n,
                idle_mode=args.idle_mode,
                rest_force_n=args.rest_force_n,
                rest_mean_pa=args.rest_mean_bar * 1e5,
                declare_load=not args.no_load_declaration,
            )
        )
    return AdapterSettings(
        actuators=tuple(specs),
        prefix=args.prefix,
        report_interval_s=10.0 if args.report_interval_s is None else args.report_interval_s,
        measure_latency=args.measure_latency,
    )


def add_plant_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``standstill plant`` on an ``add_subparsers()`` object.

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
        "plant",
        help="serve simulated actuators over Zenoh (the plant adapter)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_zenoh_arguments(p)
    p.add_argument("--plant", metavar="FILE.toml", help="actuators and adapter settings")
    p.add_argument("--prefix", default="plant", help="plant key prefix (without --plant)")
    p.add_argument("--aid", default="press-7", help="actuator id (prefix with --count > 1)")
    p.add_argument("--count", type=int, default=1, help="number of simulated actuators")
    p.add_argument("--y-mm", type=float, default=-10.0, help="true piston position (mm)")
    p.add_argument("--sensor", choices=["incremental", "absolute"], default="incremental")
    p.add_argument(
        "--encoder-offset-mm",
        type=float,
        default=7.3,
        help="incremental encoder power-up offset (mm)",
    )
    p.add_argument("--bias-mm", type=float, default=0.0, help="absolute sensor bias (mm)")
    p.add_argument("--window-policy", choices=["always", "never", "busy"], default="always")
    p.add_argument("--busy-s", type=float, default=2.0, help="grant delay of the busy policy")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument(
        "--load-n",
        type=float,
        default=0.0,
        help="external axial force on each piston, N, positive towards +y (a weight W: -W)",
    )
    p.add_argument(
        "--idle-mode",
        choices=["vent", "hold"],
        default="vent",
        help="the plant controller's resting state: vented, or pressurised (F0 = -load, "
        "or --rest-force-n)",
    )
    p.add_argument("--rest-force-n", type=float, default=None, help="F0 of a pressurised rest, N")
    p.add_argument(
        "--rest-mean-bar", type=float, default=3.0, help="mean pressure of a pressurised rest"
    )
    p.add_argument(
        "--no-load-declaration",
        action="store_true",
        help="play an old adapter: no load_n in the window messages",
    )
    p.add_argument(
        "--report-interval-s",
        type=float,
        default=None,
        help="seconds between the real-time log lines and real_time_factor windows (default: "
        "the plant file's, else 10)",
    )
    p.add_argument(
        "--measure-latency",
        action="store_true",
        help="time each valve command at its arrival, in a callback beside the FIFO channel "
        "(stats: latency; latency_drain is when the loop takes it); costs a GIL hand-over "
        "per command",
    )
    p.add_argument(
        "--switch-interval-s",
        type=float,
        default=2e-4,
        help="sys.setswitchinterval of the adapter process (0: leave CPython's 5 ms): the "
        "simulation loop is CPU-bound between ticks and the command callbacks must get "
        "the GIL promptly to take effect (and be time-stamped) on arrival",
    )
    p.set_defaults(func=cmd_plant)
    return p


def cmd_plant(args: argparse.Namespace) -> int:
    """Run the adapter until SIGINT or SIGTERM.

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
        if args.plant:
            with open(args.plant, "rb") as f:
                settings = settings_from_toml(tomllib.load(f))
            over: dict[str, Any] = {}  # flags given with a plant file win over it
            if args.measure_latency:
                over["measure_latency"] = True
            if args.report_interval_s is not None:
                over["report_interval_s"] = args.report_interval_s
            settings = dataclasses.replace(settings, **over)
        else:
            settings = settings_from_args(args)
        conf = build_config(options_from_args(args))
    except (OSError, ValueError, tomllib.TOMLDecodeError) as exc:
        log.error("standstill plant: %s", exc)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    old_switch = sys.getswitchinterval()
    if args.switch_interval_s > 0:
        sys.setswitchinterval(args.switch_interval_s)
    try:
        with zenoh.open(conf) as session, PlantAdapter(session, settings) as adapter:
            log_listening(session, log, "standstill plant")
            adapter.run(stop)
    finally:
        sys.setswitchinterval(old_switch)
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m plant_adapter.cli``: the ``plant`` sub-command on its own."""
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    ap = argparse.ArgumentParser(prog="standstill")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_plant_parser(sub)
    args = ap.parse_args(["plant", *(sys.argv[1:] if argv is None else argv)])
    rc: int = args.func(args)
    return rc


if __name__ == "__main__":
    sys.exit(main())
