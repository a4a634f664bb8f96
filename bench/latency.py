"""Closed-loop latency over Zenoh: pressure sample published → its valve command at the adapter.

Three measurements in one run, on loopback peers (multicast scouting off):

* **ping-pong:** a bare Zenoh round trip between this process and a pong
  process, shaped like the loop (80-byte JSON at 1 kHz, REAL_TIME; the pong's
  callback queues the sample and a worker thread publishes it back, as the
  service does), no estimator;
* **one actuator:** ``standstill plant`` (a subprocess, one simulated actuator)
  and the service (:class:`~service.diag_service.DiagService`, in this process)
  run a homing check;
* **ten actuators:** the same with ten actuators checking at once.

The adapter measures each command's latency from the publication of the
pressure sample it answers to its arrival in the adapter's callback (one
clock, the adapter's), and counts the commands that arrived after their
deadline ``t + valid_for_s`` (plant time). It prints a table and writes
``bench/out/latency.json``.

    python -m bench.latency [--pings 2000] [--ten 10] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from service.diag_service import DiagService
from service.protocol.zenoh_config import ZenohOptions, build_config
from service.service_settings import ServiceSettings

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(__file__).resolve().parent / "out"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _conf(listen: Sequence[int] = (), connect: Sequence[int] = ()) -> zenoh.Config:
    return build_config(
        ZenohOptions(
            mode="peer",
            listen=[f"tcp/127.0.0.1:{p}" for p in listen],
            connect=[f"tcp/127.0.0.1:{p}" for p in connect],
            no_multicast_scouting=True,
        )
    )


def _summary(lat_s: Sequence[float]) -> dict[str, Any]:
    a = np.asarray(lat_s, dtype=float)
    if a.size == 0:
        return {"n": 0, "median_ms": None, "p99_ms": None, "max_ms": None}
    return {
        "n": int(a.size),
        "median_ms": float(np.median(a) * 1e3),
        "p99_ms": float(np.percentile(a, 99) * 1e3),
        "max_ms": float(a.max() * 1e3),
    }


# --------------------------------------------------------------------- ping-pong
def _pong(port: int) -> int:
    """The pong process: callback → queue → worker thread → publish back."""
    inbox: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
    with zenoh.open(_conf(connect=[port])) as s:
        pub = s.declare_publisher(
            "bench/pong",
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        sub = s.declare_subscriber("bench/ping", lambda smp: inbox.put(smp.payload.to_bytes()))
        ready = s.liveliness().declare_token("bench/pong-ready")
        while True:
            msg = inbox.get()
            if msg is None or msg == b"stop":
                break
            pub.put(msg)
        ready.undeclare()  # type: ignore[no-untyped-call]
        sub.undeclare()  # type: ignore[no-untyped-call]
    return 0


def ping_pong(n: int) -> dict[str, Any]:
    """Round trips of ``n`` pings at 1 kHz to a pong subprocess."""
    port = _free_port()
    got: dict[int, float] = {}
    done = threading.Event()

    def on_pong(smp: zenoh.Sample) -> None:
        k = int(json.loads(smp.payload.to_bytes())["seq"])
        got[k] = time.perf_counter()
        if k == n - 1:
            done.set()

    with zenoh.open(_conf(listen=[port])) as s:
        alive = threading.Event()
        tok = s.liveliness().declare_subscriber(
            "bench/pong-ready", lambda smp: alive.set(), history=True
        )
        sub = s.declare_subscriber("bench/pong", on_pong)
        proc = subprocess.Popen(
            [sys.executable, "-m", "bench.latency", "--pong", str(port)], cwd=ROOT
        )
        try:
            if not alive.wait(30.0):
                raise RuntimeError("pong process did not come up")
            pub = s.declare_publisher(
                "bench/ping",
                priority=zenoh.Priority.REAL_TIME,
                express=True,
                congestion_control=zenoh.CongestionControl.DROP,
            )
            sent: dict[int, float] = {}
            t_next = time.monotonic()
            for k in range(n):
                payload = json.dumps({"t": k * 1e-3, "seq": k, "p_p": 101325.0, "p_n": 101325.0})
                sent[k] = time.perf_counter()
                pub.put(payload)
                t_next += 1e-3
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            done.wait(2.0)
            pub.put(b"stop")
            proc.wait(10.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            sub.undeclare()  # type: ignore[no-untyped-call]
            tok.undeclare()  # type: ignore[no-untyped-call]
    rtt = [got[k] - sent[k] for k in sent if k in got]
    out = _summary(rtt)
    out["lost"] = n - len(rtt)
    return out


# ---------------------------------------------------------------- closed loop
def _plant_toml(n: int, seed: int) -> str:
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(n):
        y = float(rng.uniform(-8e-3, 8e-3))
        off = float(rng.uniform(-10e-3, 10e-3))
        parts.append(
            f'[[actuator]]\naid = "lat-{i}"\ny_m = {y!r}\nincremental_offset_m = {off!r}\n'
            f"seed = {seed + i}\n"
        )
    return "\n".join(parts)


@contextmanager
def _plant(n: int, seed: int, port: int, tmp: Path) -> Iterator[subprocess.Popen[bytes]]:
    cfg = tmp / f"plant-{n}.toml"
    cfg.write_text(_plant_toml(n, seed))
    log = open(tmp / f"plant-{n}.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plant_adapter.cli",
            "--plant",
            str(cfg),
            "-m",
            "peer",
            "--no-multicast-scouting",
            "-e",
            f"tcp/127.0.0.1:{port}",
        ],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()


def closed_loop(n: int, seed: int, tmp: Path) -> dict[str, Any]:
    """``n`` actuators checking at once; the adapter's latency statistics, pooled."""
    port = _free_port()
    settings = ServiceSettings(instance=f"bench-{os.getpid()}")
    aids = [f"lat-{i}" for i in range(n)]
    with DiagService(_conf(listen=[port]), settings) as svc, _plant(n, seed, port, tmp):
        for aid in aids:
            if not svc.wait_actuator(aid, 60.0):
                raise RuntimeError(f"{aid} not discovered")
        ids = {aid: svc.start_check(aid, "homing") for aid in aids}
        results = {aid: svc.wait_result(cid, 120.0) for aid, cid in ids.items()}
        lat: list[float] = []
        missed = received = 0
        adapter: dict[str, Any] = {}
        for aid, cid in ids.items():
            for reply in svc.session.get(f"plant/{aid}/stats?raw=1", timeout=5.0):
                if reply.ok is None:
                    continue
                st = json.loads(reply.ok.payload.to_bytes())
                chk = st["checks"].get(cid, {})
                lat += chk.get("latencies_s", [])
                missed += int(chk.get("missed_deadlines", 0))
                received += int(chk.get("commands_received", 0))
                adapter = {"overruns": st["overruns"], "max_lag_ms": st["max_lag_s"] * 1e3}
    outcomes: dict[str, int] = {}
    lost = superseded = samples = 0
    for r in results.values():
        key = "timeout" if r is None else str(r["outcome"])
        outcomes[key] = outcomes.get(key, 0) + 1
        if r is not None:
            c = r["counters"]
            lost += int(c.get("lost_samples", 0))
            superseded += int(c.get("commands_superseded", 0))
            samples += int(c.get("samples", 0))
    out = _summary(lat)
    out.update(
        missed_deadlines=missed,
        commands_received=received,
        outcomes=outcomes,
        samples=samples,
        lost_samples=lost,
        commands_superseded=superseded,
        **adapter,
        reasons=sorted({r["reason"] for r in results.values() if r is not None and r["reason"]}),
    )
    return out


def _fmt(v: Any, spec: str = ".2f") -> str:
    return "—" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench.latency",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--pings", type=int, default=2000, help="ping-pong round trips (1 kHz)")
    ap.add_argument("--ten", type=int, default=10, help="actuators checking at once")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--pong", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.pong:
        return _pong(args.pong)
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = {
            "ping-pong (bare zenoh RTT)": ping_pong(args.pings),
            "1 actuator checking": closed_loop(1, args.seed, tmp),
            f"{args.ten} actuators checking at once": closed_loop(args.ten, args.seed, tmp),
        }
    host = {"cpus": os.cpu_count(), "python": sys.version.split()[0]}
    (OUT / "latency.json").write_text(json.dumps({"host": host, "rows": rows}, indent=2))
    print(f"{'':34} {'n':>6} {'median':>8} {'p99':>8} {'max':>8} {'missed':>7}  outcomes")
    for name, r in rows.items():
        oc = ", ".join(f"{k} {v}" for k, v in sorted(r.get("outcomes", {}).items()))
        missed = r.get("missed_deadlines", r.get("lost"))
        print(
            f"{name:34} {r['n']:>6} {_fmt(r['median_ms']):>6}ms {_fmt(r['p99_ms']):>6}ms "
            f"{_fmt(r['max_ms'], '.1f'):>6}ms {_fmt(missed, 'd'):>7}  {oc}"
        )
    print("ping-pong 'missed' is lost pongs; closed loop: commands after t + valid_for_s.")
    print(f"wrote {OUT / 'latency.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
