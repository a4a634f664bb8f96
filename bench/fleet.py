"""A whole machine at once: N actuators homed together by one service, over Zenoh.

For each N (default 1, 10, 20, 50) this starts, on loopback:

* a simulated plant process (``standstill plant``) with N actuators, each with
  its own true position (±20 mm), encoder power-up offset and valve gain errors
  (seeded);
* the service process (``standstill serve --no-http``) — its CPU is read from
  ``/proc`` over the window from the first request to the last result;
* in this process, a client that asks for every homing at once with gets on
  ``diag/<aid>/check`` (PROTOCOL.md) and collects ``diag/<aid>/result``.

Beside each row, a bare Zenoh ping-pong between two processes (80-byte JSON at
1 kHz, a FIFO channel and a put back) gives the transport's own round trip on
the same host at the same time.

Each row reports: checks ok / queued at the request / aborted and why; the
offset error against the truth (p95, max); max |F − F0|; the true piston
displacement (the plant's own, not the sensor's); late commands (plant ticks
between the service's first command and its release with no unexpired command
applied), and in brackets how many of them the plant's own lag made (the service had
less than 5 ms to answer any sample whose command could have covered the tick: the
simulator publishing a run of samples at once as it catches up after a stall of its
own, which a real plant's time does not do); the command latency (publication of a
pressure sample → arrival of its command at the adapter, timed in a callback as the
ping-pong does; median, p99) beside the ping-pong's; the service CPU per checked
actuator; the plant's real-time factor (its slowest 1 s window).

    python -m bench.fleet [--n 1 10 20 50] [--seed 1] [--quick]

Prints a table, writes ``bench/out/fleet.json`` and ``bench/out/fleet.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(__file__).resolve().parent / "out"
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _conf(listen: Sequence[int] = (), connect: Sequence[int] = ()) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in listen]))
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{p}" for p in connect]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (and its threads) so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds so far of each of a process's threads, by thread name."""
    out: dict[str, float] = {}
    for t in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (t / "comm").read_text().strip()
            f = (t / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the thread ended
        name = name.rstrip("0123456789-") or name  # Zenoh's workers: one row per kind
        out[name] = out.get(name, 0.0) + (int(f[11]) + int(f[12])) / CLK_TCK
    return out


def _pct(a: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(a, float), q)) if len(a) else None


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------- ping-pong
PONG = """
import sys, zenoh, json
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("connect/endpoints", json.dumps(["tcp/127.0.0.1:" + sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(c) as s:
    pub = s.declare_publisher("bench/pong", priority=zenoh.Priority.REAL_TIME, express=True,
                              congestion_control=zenoh.CongestionControl.DROP)
    sub = s.declare_subscriber("bench/ping", zenoh.handlers.FifoChannel(4096))
    tok = s.liveliness().declare_token("bench/pong-ready")
    while True:
        smp = sub.recv()
        b = smp.payload.to_bytes()
        if b == b"stop":
            break
        d = json.loads(b)
        pub.put(json.dumps({"t": d["t"], "seq": d["seq"], "u_p": 5.0, "u_n": 5.0,
                            "valid_for_s": 0.02}).encode())
"""


def ping_pong(seconds: float) -> dict[str, Any]:
    """Round trips at 1 kHz to a pong process for ``seconds``."""
    port = _free_port()
    sent: dict[int, float] = {}
    rtt: list[float] = []
    lock = threading.Lock()

    def on_pong(smp: zenoh.Sample) -> None:
        now = time.perf_counter()
        k = int(json.loads(smp.payload.to_bytes())["seq"])
        with lock:
            t0 = sent.pop(k, None)
        if t0 is not None:
            rtt.append(now - t0)

    with zenoh.open(_conf(listen=[port])) as s:
        alive = threading.Event()
        tok = s.liveliness().declare_subscriber(
            "bench/pong-ready", lambda smp: alive.set(), history=True
        )
        sub = s.declare_subscriber("bench/pong", on_pong)
        pub = s.declare_publisher(
            "bench/ping", priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        pong = subprocess.Popen([sys.executable, "-c", PONG, str(port)])
        try:
            if not alive.wait(20):
                raise RuntimeError("the pong process did not come up")
            time.sleep(0.3)
            t_start = time.perf_counter()
            k = 0
            while (now := time.perf_counter()) - t_start < seconds:
                due = t_start + k * 1e-3
                if due > now:
                    time.sleep(due - now)
                with lock:
                    sent[k] = time.perf_counter()
                pub.put(f'{{"t":{k * 1e-3!r},"seq":{k},"p_p":300000.0,"p_n":300000.0}}')
                k += 1
            time.sleep(0.2)
            pub.put(b"stop")
            pong.wait(10)
        finally:
            _stop(pong, signal.SIGKILL)
            sub.undeclare()  # type: ignore[no-untyped-call]
            tok.undeclare()  # type: ignore[no-untyped-call]
    return {
        "n": len(rtt),
        "median_ms": (_pct(rtt, 50) or 0.0) * 1e3,
        "p99_ms": (_pct(rtt, 99) or 0.0) * 1e3,
        "lost": k - len(rtt),
    }


# -------------------------------------------------------------------- fleet
def plant_toml(n: int, seed: int) -> tuple[str, list[dict[str, Any]]]:
    """The plant file of ``n`` actuators and their truths."""
    rng = np.random.default_rng(seed)
    truth = []
    lines = ['prefix = "plant"', "position_rate_hz = 100.0", ""]
    for i in range(n):
        aid = f"ax-{i:02d}"
        y = float(rng.uniform(-0.020, 0.020))
        off = float(rng.uniform(-0.030, 0.030))
        gp, gn = (float(g) for g in rng.uniform(-0.02, 0.02, 2))
        truth.append({"aid": aid, "y_m": y, "offset_m": off, "gain_p": gp, "gain_n": gn})
        lines += [
            "[[actuator]]",
            f'aid = "{aid}"',
            f"y_m = {y!r}",
            'sensor = "incremental"',
            f"incremental_offset_m = {off!r}",
            f"seed = {seed * 1000 + i}",
            "[actuator.changes]",
            f"valve_p = {{ gain_error = {gp!r} }}",
            f"valve_n = {{ gain_error = {gn!r} }}",
            "",
        ]
    return "\n".join(lines), truth


@contextmanager
def processes(n: int, seed: int, tmp: Path) -> Iterator[tuple[int, subprocess.Popen[bytes],
                                                              subprocess.Popen[bytes]]]:
    """The plant (listening) and the service (connecting), both on loopback."""
    toml, _ = plant_toml(n, seed)
    (tmp / "plant.toml").write_text(toml)
    port = _free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    plant = subprocess.Popen(
        [sys.executable, "-m", "plant_adapter.cli", "--plant", str(tmp / "plant.toml"),
         "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "-m", "peer",
         "--measure-latency", "--report-interval-s", "1"],
        cwd=ROOT, env=env, stdout=open(tmp / "plant.log", "wb"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    service = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--no-http", "--instance", "bench",
         "-e", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "-m", "peer"],
        cwd=ROOT, env={**env, "STANDSTILL_STORE__PATH": str(tmp / "bench.sqlite3")},
        stdout=open(tmp / "service.log", "wb"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        yield port, plant, service
    finally:
        _stop(service)
        _stop(plant)


def run_fleet(
    n: int, seed: int, timeout_s: float, profile: Path | None = None
) -> dict[str, Any]:
    """Home ``n`` actuators at once; the row of the table. With ``profile``, py-spy
    samples the service over the checks (collapsed stacks written there)."""
    _, truth = plant_toml(n, seed)
    by_aid = {t["aid"]: t for t in truth}
    keep = os.environ.get("BENCH_KEEP")  # a directory: keep the processes' logs there
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(keep) / f"n{n}" if keep else Path(d)
        tmp.mkdir(parents=True, exist_ok=True)
        with processes(n, seed, tmp) as (port, plant, service):
            results: dict[str, dict[str, Any]] = {}
            done = threading.Event()
            lock = threading.Lock()

            def on_result(smp: zenoh.Sample) -> None:
                r = json.loads(smp.payload.to_bytes())
                with lock:
                    if r.get("check_id") in wanted and r["check_id"] not in results:
                        results[r["check_id"]] = r
                        if len(results) == n:
                            done.set()

            wanted: set[str] = set()
            with zenoh.open(_conf(connect=[port])) as s:
                ready = threading.Event()
                seen: set[str] = set()

                def on_token(smp: zenoh.Sample) -> None:
                    seen.add(str(smp.key_expr))
                    if "diag/service/bench" in seen:
                        ready.set()

                tok = s.liveliness().declare_subscriber(
                    "diag/service/*", on_token, history=True
                )
                sub = s.declare_subscriber("diag/*/result", on_result)
                if not ready.wait(60):
                    raise RuntimeError(f"the service did not start; see {tmp}/service.log")
                _wait_actuators(s, [t["aid"] for t in truth], 60.0)
                time.sleep(1.0)  # the service has seen the tokens and fetched descriptions
                spy = None
                if profile is not None:
                    spy = subprocess.Popen(
                        [str(Path(sys.executable).with_name("py-spy")), "record", "--pid",
                         str(service.pid), "--rate", "500", "--format", "raw", "--threads",
                         "--nonblocking", "--output", str(profile)],
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                    )
                    time.sleep(1.0)  # attached
                cpu0, t0 = _cpu_s(service.pid), time.monotonic()
                threads0 = _thread_cpu_s(service.pid)
                queued = 0
                refused: list[str] = []
                for t in truth:
                    reply = _get_one(s, f"diag/{t['aid']}/check?kind=homing")
                    if "check_id" in reply:
                        with lock:
                            wanted.add(reply["check_id"])
                        if (reply.get("position") or 0) > 0:
                            queued += 1
                    else:
                        refused.append(f"{t['aid']}: {reply}")
                expected = len(wanted)
                while not done.is_set() and time.monotonic() - t0 < timeout_s:
                    with lock:
                        if len(results) >= expected:
                            break
                    time.sleep(0.05)
                wall = time.monotonic() - t0
                cpu = _cpu_s(service.pid) - cpu0
                threads = {
                    k: round((v - threads0.get(k, 0.0)) / wall, 4)
                    for k, v in _thread_cpu_s(service.pid).items()
                    if v - threads0.get(k, 0.0) > 0
                }
                if spy is not None:
                    _stop(spy)
                time.sleep(1.0)  # the plant integrates on after every release
                stats = {t["aid"]: _get_one(s, f"plant/{t['aid']}/stats?raw=1") for t in truth}
                sub.undeclare()  # type: ignore[no-untyped-call]
                tok.undeclare()  # type: ignore[no-untyped-call]
    row = _row(n, by_aid, list(results.values()), stats, queued, refused, wall, cpu)
    row["service_cpu_core_by_thread"] = dict(sorted(threads.items(), key=lambda kv: -kv[1]))
    # accepted checks whose result never came within the timeout (their ids, to find in
    # the service's log: keep it with BENCH_KEEP=<dir>)
    row["missing_results"] = sorted(wanted - set(results))
    if row["missing_results"]:
        print(f"N = {n}: no result within {timeout_s:.0f} s for {row['missing_results']}"
              + (f" (logs in {keep}/n{n})" if keep else " (BENCH_KEEP=<dir> keeps the logs)"))
    return row


def _wait_actuators(s: zenoh.Session, aids: list[str], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    want = {f"plant/{a}" for a in aids}
    while time.monotonic() < deadline:
        have = {str(r.ok.key_expr) for r in s.liveliness().get("plant/*", timeout=2.0)
                if r.ok is not None}
        if want <= have:
            return
        time.sleep(0.5)
    raise RuntimeError(f"actuators missing: {sorted(want - have)}")


def _get_one(s: zenoh.Session, selector: str) -> dict[str, Any]:
    for r in s.get(selector, timeout=10.0):
        if r.ok is not None:
            out: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
            return out
        if r.err is not None:
            return {"error": r.err.payload.to_string()}
    return {"error": "no reply"}


def _row(
    n: int,
    truth: dict[str, dict[str, Any]],
    results: list[dict[str, Any]],
    stats: dict[str, dict[str, Any]],
    queued: int,
    refused: list[str],
    wall: float,
    cpu: float,
) -> dict[str, Any]:
    ok = [r for r in results if r["outcome"] == "ok"]
    aborted = [r for r in results if r["outcome"] == "aborted"]
    errs = [abs(r["offset_m"] - truth[r["aid"]]["offset_m"]) for r in ok]
    wrong_ok = [
        r["check_id"] for r in ok
        if abs(r["offset_m"] - truth[r["aid"]]["offset_m"]) > 2.0 * (r["uncertainty_m"] or 0.0)
    ]  # fmt: skip
    lat: list[float] = []
    late = 0
    plant_late = 0
    missed = 0
    disp: list[float] = []
    moved: dict[str, Any] = {}
    rtf: list[float] = []
    for aid, st in stats.items():
        if "error" in st:
            continue
        for c in st.get("checks", {}).values():
            lat += c.get("latencies_s", [])
            late += int(c.get("late_ticks", c.get("missed_deadlines", 0)))
            plant_late += int(c.get("late_ticks_plant_behind", 0))
            missed += int(c.get("missed_deadlines", 0))
        if "true_y_m" in st:
            d = abs(float(st["true_y_m"]) - truth[aid]["y_m"])
            disp.append(d)
            if d > 5e-6:  # the plant's whole account of an actuator that moved
                moved[aid] = {"displacement_um": d * 1e6, "stats": st}
        # the plant's slowest 1 s window of the run (the last one is idle, after the checks)
        low = st.get("loop", {}).get("real_time_factor_min", st.get("real_time_factor"))
        if low is not None:
            rtf.append(float(low))
    # How many ran at once: each check's run from its admission for its duration.
    spans = []
    for r in results:
        if r.get("started_at") and r.get("duration_s"):
            t0 = datetime.fromisoformat(str(r["started_at"]).replace("Z", "+00:00")).timestamp()
            spans.append((t0, t0 + float(r["duration_s"])))
    edges = sorted([(a, 1) for a, _ in spans] + [(b, -1) for _, b in spans])
    at_once = peak = 0
    for _, d in edges:
        at_once += d
        peak = max(peak, at_once)
    run_s = sum(b - a for a, b in spans)
    reasons: dict[str, int] = {}
    for r in aborted:
        key = str(r.get("reason", "")).split(":")[0][:40]
        reasons[key] = reasons.get(key, 0) + 1
    return {
        "n": n,
        "results": len(results),
        "ok": len(ok),
        "queued": queued,
        "aborted": len(aborted),
        "abort_reasons": reasons,
        "aborted_checks": [
            {"aid": r["aid"], "check_id": r["check_id"], "reason": r.get("reason", "")}
            for r in aborted
        ],
        "refused": refused,
        "ok_but_wrong": wrong_ok,
        "offset_err_p95_mm": (_pct(errs, 95) or 0.0) * 1e3 if errs else None,
        "offset_err_max_mm": max(errs) * 1e3 if errs else None,
        "max_abs_force_n": max((r.get("max_abs_force_n") or 0.0) for r in results)
        if results else None,
        "max_displacement_um": max(disp) * 1e6 if disp else None,
        "sensor_displacement_um": max(
            (r.get("max_displacement_m") or 0.0) for r in results
        ) * 1e6 if results else None,
        "moved": moved,
        "late_commands": late,
        # of them, those the service had < 5 ms to answer (the simulator catching up)
        "late_commands_plant_behind": plant_late,
        "missed_deadlines": missed,
        "latency_median_ms": (_pct(lat, 50) or 0.0) * 1e3 if lat else None,
        "latency_p99_ms": (_pct(lat, 99) or 0.0) * 1e3 if lat else None,
        "wall_s": wall,
        "service_cpu_core": cpu / wall if wall > 0 else None,
        "service_cpu_per_actuator": cpu / wall / max(len(results), 1) if wall > 0 else None,
        "peak_at_once": peak,
        "check_s_total": run_s,
        # what one running check costs: the engine's CPU over the checks' summed run time
        "service_cpu_per_running_check": cpu / run_s if run_s > 0 else None,
        "plant_rtf": min(rtf) if rtf else None,
        "latencies_s": lat,
    }


def _f(v: Any, spec: str = ".2f") -> str:
    return "—" if v is None else format(v, spec)


def table(rows: list[dict[str, Any]]) -> str:
    hdr = (
        f"{'N':>3} {'ok':>4} {'queued':>6} {'abort':>5} {'offset p95/max mm':>18} "
        f"{'max|F-F0|':>9} {'disp µm':>8} {'late (plant)':>12} {'lat med/p99 ms':>15} "
        f"{'ping med/p99':>13} {'CPU/act':>8} {'at once':>7} {'CPU/run':>7} {'RTF':>5}"
    )
    lines = [hdr, "-" * len(hdr)]
    for r in rows:
        pp = r.get("ping", {})
        lines.append(
            f"{r['n']:>3} {r['ok']:>4} {r['queued']:>6} {r['aborted']:>5} "
            f"{_f(r['offset_err_p95_mm'], '.3f'):>8}/{_f(r['offset_err_max_mm'], '.3f'):<9} "
            f"{_f(r['max_abs_force_n'], '.0f'):>9} {_f(r['max_displacement_um'], '.1f'):>8} "
            f"{r['late_commands']:>5} ({r.get('late_commands_plant_behind', 0):>4}) "
            f"{_f(r['latency_median_ms']):>6}/{_f(r['latency_p99_ms']):<8} "
            f"{_f(pp.get('median_ms')):>5}/{_f(pp.get('p99_ms')):<7} "
            f"{_f(r['service_cpu_per_actuator'], '.3f'):>8} {r['peak_at_once']:>7} "
            f"{_f(r['service_cpu_per_running_check'], '.3f'):>7} {_f(r['plant_rtf'], '.2f'):>5}"
        )
        if r["abort_reasons"]:
            lines.append(f"    aborted: {r['abort_reasons']}")
        if r["ok_but_wrong"]:
            lines.append(f"    OK BUT WRONG (error > 2·u95): {r['ok_but_wrong']}")
        if r["refused"]:
            lines.append(f"    refused: {r['refused'][:3]}")
    return "\n".join(lines)


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    ns = [r["n"] for r in rows]
    data = [np.asarray(r["latencies_s"]) * 1e3 for r in rows]
    ax[0].boxplot([d if d.size else np.zeros(1) for d in data], showfliers=False)
    ax[0].set_xticks(range(1, len(ns) + 1), [str(n) for n in ns])
    ax[0].plot(range(1, len(ns) + 1), [r.get("ping", {}).get("median_ms", np.nan)
                                        for r in rows], "r^", label="ping-pong median")
    ax[0].set(xlabel="actuators at once", ylabel="command latency, ms", title="Latency")
    ax[0].legend()
    x = np.arange(len(ns))
    ax[1].bar(x - 0.2, [r["service_cpu_per_actuator"] or 0 for r in rows], 0.4,
              label="per actuator (CPU/wall/N)")
    ax[1].bar(x + 0.2, [r["service_cpu_per_running_check"] or 0 for r in rows], 0.4,
              label="per running check")
    ticks = [f"{r['n']}\n({r['peak_at_once']} at once)" for r in rows]
    ax[1].set_xticks(x, ticks)
    ax[1].axhline(0.05, color="r", ls="--", label="0.05 core")
    ax[1].set(xlabel="actuators at once", ylabel="core per actuator", title="Service CPU")
    ax[1].legend()
    ax[2].bar([str(n) for n in ns], [r["offset_err_max_mm"] or 0 for r in rows], label="max")
    ax[2].bar([str(n) for n in ns], [r["offset_err_p95_mm"] or 0 for r in rows], label="p95")
    ax[2].set(xlabel="actuators at once", ylabel="offset error, mm", title="Homing error")
    ax[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def profile_table(path: Path, top: int = 25) -> str:
    """py-spy's collapsed stacks (``--format raw``) summed by function: the share of the
    service's samples spent in each (own time) and under it (inclusive), per thread."""
    own: dict[str, int] = {}
    incl: dict[str, int] = {}
    threads: dict[str, int] = {}
    total = 0
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        k = int(count)
        frames = stack.split(";")
        total += k
        threads[frames[0]] = threads.get(frames[0], 0) + k
        names = [f.split(" (")[0] + " (" + f.split(" (")[-1].split(":")[0].rsplit("/", 1)[-1]
                 + ")" if " (" in f else f for f in frames[1:]]
        if names:
            own[names[-1]] = own.get(names[-1], 0) + k
        for name in set(names):
            incl[name] = incl.get(name, 0) + k
    if not total:
        return "(no samples)"
    out = [f"{total} samples; by thread: " + ", ".join(
        f"{t} {c / total:.0%}" for t, c in sorted(threads.items(), key=lambda x: -x[1])[:6])]
    out.append(f"{'own %':>6} {'incl %':>6}  function")
    for name, c in sorted(own.items(), key=lambda x: -x[1])[:top]:
        out.append(f"{100 * c / total:6.1f} {100 * incl[name] / total:6.1f}  {name}")
    return "\n".join(out)


def add_run_arguments(ap: argparse.ArgumentParser, n: list[int]) -> None:
    """The options every fleet-style benchmark takes (``n``: the default rows)."""
    ap.add_argument("--n", type=int, nargs="+", default=n)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--ping-s", type=float, default=3.0, help="ping-pong duration per row")
    ap.add_argument("--timeout-s", type=float, default=180.0)


def run_rows(args: argparse.Namespace, name: str) -> list[dict[str, Any]]:
    """Each row of ``args.n`` with its ping-pong, printed as it ends; then the table,
    ``bench/out/<name>.json`` and ``<name>.png``."""
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in args.n:
        row = run_fleet(n, args.seed, args.timeout_s)
        row["ping"] = ping_pong(args.ping_s)
        rows.append(row)
        print(table([row]).splitlines()[-1 - bool(row["abort_reasons"])], flush=True)
    print()
    print(table(rows))
    (OUT / f"{name}.json").write_text(
        json.dumps([{k: v for k, v in r.items() if k != "latencies_s"} for r in rows], indent=2)
    )
    figure(rows, OUT / f"{name}.png")
    print(f"\nwrote {OUT / f'{name}.json'} and {OUT / f'{name}.png'}")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_arguments(ap, [1, 10, 20, 50])
    ap.add_argument("--profile", action="store_true",
                    help="sample the service with py-spy (its own run: py-spy costs CPU) and "
                    "print where its time goes; writes bench/out/fleet_profile_<n>.txt")
    args = ap.parse_args(argv)
    if args.profile:
        if not Path(sys.executable).with_name("py-spy").exists():
            ap.error("--profile needs py-spy beside this Python: pip install py-spy")
        OUT.mkdir(parents=True, exist_ok=True)
        for n in args.n:
            path = OUT / f"fleet_profile_{n}.txt"
            row = run_fleet(n, args.seed, args.timeout_s, profile=path)
            print(f"N = {n}: {row['ok']} ok, service CPU {row['service_cpu_per_actuator']} "
                  "core per actuator (with py-spy attached)")
            print(profile_table(path))
        return 0
    run_rows(args, "fleet")
    return 0


if __name__ == "__main__":
    sys.exit(main())
