"""``standstill demo``: a simulated plant, the service, REST and the dashboard, on loopback.

It runs:

* a plant adapter process (``standstill plant``) with four simulated actuators:
  - ``cyl-home``, an incremental encoder to home;
  - ``cyl-healthy``, a healthy absolute sensor;
  - ``cyl-drifted``, an absolute sensor 1.5 mm off;
  - ``cyl-busy``, whose plant controller keeps the window busy;
* the diagnostics service (:func:`service.engine.service.build_service`): one
  peer-to-peer Zenoh session on loopback, with multicast scouting off;
* the REST API and the dashboard on http://127.0.0.1:8080, with the check history in
  SQLite under ``--data``.

Then it homes ``cyl-home`` at start-up and self-checks the others, all at once (the
engine runs them together), printing progress and a table of the results. It leaves
everything up until Ctrl-C (``--exit`` stops after the table).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

__all__ = ["add_demo_parser", "cmd_demo"]

log = logging.getLogger(__name__)

PLANT_TOML = """\
prefix = "plant"
position_rate_hz = 100.0

[defaults]
window_policy = "always"

[[actuator]]
aid = "cyl-home"
y_m = -0.012
sensor = "incremental"
incremental_offset_m = 0.00842
seed = 11

[[actuator]]
aid = "cyl-healthy"
y_m = 0.006
sensor = "absolute"
seed = 12

[[actuator]]
aid = "cyl-drifted"
y_m = 0.015
sensor = "absolute"
absolute_bias_m = 0.0015
seed = 13

[[actuator]]
aid = "cyl-busy"
y_m = -0.004
sensor = "absolute"
window_policy = "busy"
busy_s = 3600.0
seed = 14
"""

PLAN = (
    ("cyl-home", "homing"),
    ("cyl-healthy", "self_check"),
    ("cyl-drifted", "self_check"),
    ("cyl-busy", "self_check"),
)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def add_demo_parser(sub: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        "demo",
        help="simulated plant + service + REST + dashboard on loopback, with checks",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--data", default="data", help="directory for the SQLite history")
    p.add_argument("--http-port", type=int, default=8080, help="REST and dashboard port (0: any)")
    p.add_argument(
        "--token", default="", help="bearer token to read and start checks (default: random)"
    )
    p.add_argument("--exit", action="store_true", help="stop after the table instead of serving")
    p.add_argument("-v", "--verbose", action="store_true", help="log the service's INFO lines")
    p.set_defaults(func=cmd_demo)
    return p


def _mm(v: Any) -> str:
    return "—" if v is None else f"{float(v) * 1e3:+.3f}"


def cmd_demo(args: argparse.Namespace) -> int:
    from pydantic import SecretStr

    from plant_adapter.sim.characterise import describe
    from plant_adapter.sim.config import reference_bench

    from ..api.app import create_app
    from ..api.server import HttpServer
    from ..core.errors import CheckRefused
    from ..engine.local_port import LocalPort
    from ..engine.service import build_service
    from ..settings import Settings
    from .serve import use_zenoh_runtime

    if not args.verbose:
        logging.getLogger().setLevel(logging.WARNING)  # the table is the demo's output
    data = Path(args.data)
    data.mkdir(parents=True, exist_ok=True)
    toml = data / "demo-plant.toml"
    toml.write_text(PLANT_TOML)
    describe(reference_bench())  # characterise the valves once, before the clock matters
    zport = _free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    token = args.token or secrets.token_urlsafe(12)
    http_port = args.http_port
    if http_port:
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", http_port))
            except OSError:
                http_port = _free_port()
    plant_cmd = [
        sys.executable, "-m", "service.cli", "plant", "--plant", str(toml),
        "-l", endpoint, "--no-multicast-scouting",
    ]  # fmt: skip
    print(f"starting the simulated plant (4 actuators) on {endpoint} ...", flush=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    plant = subprocess.Popen(
        plant_cmd, env=env, stdout=subprocess.DEVNULL, stderr=open(data / "plant.log", "w")
    )  # noqa: SIM115
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        settings = Settings.model_validate(
            {
                "instance": "demo",
                "zenoh": {"mode": "peer", "connect": [endpoint], "listen": ["tcp/127.0.0.1:0"]},
                "http": {"port": http_port, "tokens": [SecretStr(token)]},
                "store": {"path": data / "standstill.sqlite3"},
            }
        )
        use_zenoh_runtime(settings, os.environ)  # as `standstill serve` does
        with contextlib.ExitStack() as stack:
            svc = stack.enter_context(build_service(settings))
            http = stack.enter_context(
                HttpServer(create_app(settings, LocalPort(svc)), "127.0.0.1", http_port)
            )
            print(
                f"dashboard and REST API: {http.url}/   "
                f"(token to read and to start checks: {token})"
            )
            for aid, _ in PLAN:
                if not svc.wait_actuator(aid, timeout_s=30.0):
                    print(f"actuator {aid} did not appear; see {data / 'plant.log'}")
                    return 1
            print("all 4 actuators present; running the start-up homing and the self-checks")
            started: list[tuple[str, str, str, float]] = []
            for aid, kind in PLAN:
                try:
                    started.append((aid, kind, svc.start_check(aid, kind), time.monotonic()))
                except CheckRefused as exc:
                    print(f"  {aid:<12} {kind:<10} refused: {exc.message}")
            results = []
            for aid, kind, cid, t0 in started:
                print(f"  {aid:<12} {kind:<10} check {cid} ...", end="", flush=True)
                res = None
                while res is None and not stop.is_set():
                    res = svc.wait_result(cid, timeout_s=1.0)
                    if res is None:
                        print(".", end="", flush=True)
                if res is None:
                    break
                print(f" {res.outcome.value} after {time.monotonic() - t0:.1f} s")
                results.append(res)
            print()
            hdr = (
                f"{'actuator':<12} {'kind':<10} {'outcome':<8} {'estimate (mm)':>16} "
                f"{'offset/residual':>16} {'max|F| (N)':>10}  reason"
            )
            print(hdr)
            print("-" * len(hdr))
            for r in results:
                comp = r.offset_m if r.offset_m is not None else r.residual_m
                est = _mm(r.y_hat_m)
                if r.uncertainty_m is not None:
                    est += f"±{r.uncertainty_m * 1e3:.3f}"
                print(
                    f"{r.aid:<12} {r.kind:<10} {r.outcome.value:<8} {est:>16} "
                    f"{_mm(comp):>16} {r.max_abs_force_n or 0.0:>10.1f}  {r.reason}"
                )
            print()
            if args.exit:
                return 0
            print(f"dashboard: {http.url}/  (enter the token above)  — Ctrl-C to stop", flush=True)
            stop.wait()
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        plant.terminate()
        try:
            plant.wait(timeout=10)
        except subprocess.TimeoutExpired:
            plant.kill()
    return 0
