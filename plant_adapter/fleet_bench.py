"""Real-time factor of the simulated plant adapter serving N actuators, over Zenoh.

For each N this starts, on loopback (peers, multicast scouting off):

* the plant adapter, ``standstill plant --count N`` in a subprocess (the
  deployment), every actuator with its own seeded position and offset;
* in this process, an *echo service*: it asks every actuator for a window and,
  once granted, answers each pressure sample with a valve command (a 3 Hz,
  ±0.3 V excitation about the valves' neutral, ``valid_for_s`` 20 ms), as a
  check does; one thread drains a FIFO channel of the samples and publishes,
  as the service's loop does. ``--idle`` sends nothing (the actuators rest,
  vented);
* with ``--load``, a CPU burner process on top (a busy loop at normal priority).

After ``--seconds`` it reads every actuator's ``stats`` (the adapter's
``real_time_factor``, loop timing and CPU, overruns, and per check the late
ticks: pressure samples between the first command and the release with no
unexpired command applied, and with ``--measure-latency`` the command latency
at arrival), releases, and stops the plant. It prints one row per N, with the
echo's own CPU (this process: its loop thread and Zenoh's threads), the floor
under what any Python service answering every sample over zenoh-python costs.

    python -m plant_adapter.fleet_bench [--n 1 10 20 50] [--seconds 10] [--load] [--idle]
        [--measure-latency]

``python -m plant_adapter.sim.plant --fleet 1 10 20 50`` runs the same.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from service.protocol.zenoh_config import ZenohOptions, build_config

__all__ = ["run_row", "main"]

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextmanager
def _process(args: Sequence[str], log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with open(log, "wb") as out:
        proc = subprocess.Popen(list(args), cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(10.0)


class _Echo:
    """The echo service: windows, then one command per pressure sample."""

    def __init__(self, session: zenoh.Session, aids: list[str], send: bool) -> None:
        self.session = session
        self.send = send
        self.granted: set[str] = set()
        self.samples = 0
        self._stop = threading.Event()
        self._pubs = {
            a: session.declare_publisher(
                f"plant/{a}/valves",
                encoding=zenoh.Encoding.APPLICATION_JSON,
                priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.DROP,
                express=True,
            )
            for a in aids
        }
        self._samples = session.declare_subscriber(
            "plant/*/pressure", zenoh.handlers.FifoChannel(1 << 16)
        )
        self._subs = [self._samples, session.declare_subscriber("plant/*/window", self._on_window)]
        self._worker = threading.Thread(target=self._work, daemon=True)
        self._worker.start()

    def _on_window(self, smp: zenoh.Sample) -> None:
        obj = json.loads(smp.payload.to_bytes())
        if obj.get("granted"):
            self.granted.add(str(smp.key_expr).split("/")[1])

    def _work(self) -> None:
        w = 2.0 * math.pi * 3.0
        sub, granted, pubs = self._samples, self.granted, self._pubs
        while not self._stop.is_set():
            smp = sub.try_recv()
            if smp is None:
                time.sleep(1e-4)
                continue
            self.samples += 1
            if not self.send:
                continue
            aid = str(smp.key_expr).split("/")[1]
            if aid not in granted:
                continue
            # the plant writes '{"t":<t>,"seq":<seq>,"p_p":...': t and seq sliced, not parsed
            raw = smp.payload.to_bytes()
            i = raw.index(b',"seq":')
            j = raw.index(b",", i + 7)
            t = raw[5:i].decode()
            du = 0.3 * math.sin(w * float(t))
            pubs[aid].put(
                f'{{"t":{t},"seq":{raw[i + 7 : j].decode()},"u_p":{5.0 + du!r},'
                f'"u_n":{5.0 - du!r},"valid_for_s":0.02}}'
            )

    def request(self, aid: str, check_id: str) -> None:
        self.session.put(
            f"plant/{aid}/window/request",
            json.dumps({"check_id": check_id, "duration_s": 3600.0}),
        )

    def release(self, aid: str, check_id: str, t: float) -> None:
        self.session.put(
            f"plant/{aid}/valves/release",
            json.dumps({"t": t, "check_id": check_id, "reason": "bench over"}),
        )

    def close(self) -> None:
        self._stop.set()
        self._worker.join(2.0)
        for d in (*self._subs, *self._pubs.values()):
            d.undeclare()  # type: ignore[attr-defined]


def _stats(session: zenoh.Session, aid: str) -> dict[str, Any]:
    for r in session.get(f"plant/{aid}/stats", timeout=10.0):
        if r.ok is not None:
            out: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
            return out
    raise RuntimeError(f"no stats from {aid}")


def run_row(
    n: int, seconds: float, load: bool, idle: bool, tmp: Path, measure_latency: bool = False
) -> dict[str, Any]:
    """One row: N actuators for ``seconds`` of wall time."""
    port = _free_port()
    aids = [f"ax-{i}" for i in range(n)] if n > 1 else ["ax"]
    plant_args = [
        sys.executable, "-m", "plant_adapter.cli", "--count", str(n), "--aid", "ax",
        "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "-m", "peer",
        "--report-interval-s", str(max(1.0, seconds / 2.0)),
        *(["--measure-latency"] if measure_latency else []),
    ]  # fmt: skip
    conf = build_config(
        ZenohOptions(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], no_multicast_scouting=True)
    )
    with (
        _process(plant_args, tmp / f"plant-{n}.log") as plant,
        zenoh.open(conf) as session,
    ):
        deadline = time.monotonic() + 60.0
        want = {f"plant/{a}" for a in aids}
        while True:
            have = {
                str(r.ok.key_expr)
                for r in session.liveliness().get("plant/*", timeout=2.0)
                if r.ok is not None
            }
            if want <= have:
                break
            if time.monotonic() > deadline or plant.poll() is not None:
                raise RuntimeError(f"the plant did not start; see {tmp}/plant-{n}.log")
            time.sleep(0.2)
        echo = _Echo(session, aids, send=not idle)
        burner = (
            subprocess.Popen([sys.executable, "-c", f"import time\nt=time.time()+{seconds + 5}\n"
                              "while time.time()<t: pass"])
            if load
            else None
        )  # fmt: skip
        try:
            if not idle:
                for a in aids:
                    echo.request(a, f"bench-{a}")
                t_grant = time.monotonic() + 10.0
                while len(echo.granted) < n and time.monotonic() < t_grant:
                    time.sleep(0.05)
            time.sleep(1.0)  # settle
            cpu0, w0 = _cpu_s(plant.pid), time.monotonic()
            echo_cpu0 = time.process_time()  # this process: the echo and its Zenoh threads
            samples0 = echo.samples
            time.sleep(seconds)
            cpu, wall = _cpu_s(plant.pid) - cpu0, time.monotonic() - w0
            echo_cpu = time.process_time() - echo_cpu0
            samples = echo.samples - samples0
            stats = {a: _stats(session, a) for a in aids}
            for a in aids:
                echo.release(a, f"bench-{a}", stats[a]["t"])
        finally:
            if burner is not None:
                burner.kill()
                burner.wait()
            echo.close()
    st0 = stats[aids[0]]
    late = plant_late = ticks = 0
    lat: list[float] = []
    for a in aids:
        chk = stats[a]["checks"].get(f"bench-{a}", {})
        acc = chk.get("account", {})
        late += int(acc.get("late_ticks", 0))
        plant_late += int(chk.get("late_ticks_plant_behind", 0))
        ticks += int(acc.get("ticks", 0))
        if (m := chk.get("latency", {}).get("median_s")) is not None:
            lat.append(float(m))
    lp = st0["loop"]
    return {
        "n": n,
        "load": load,
        "idle": idle,
        "real_time_factor": st0["real_time_factor"],
        "capacity": lp.get("capacity"),
        "busy_fraction": lp.get("busy_fraction"),
        "tick_median_us": lp.get("tick_us", {}).get("median"),
        "tick_p99_us": lp.get("tick_us", {}).get("p99"),
        "loop_cpu": lp.get("loop_cpu"),
        "latency_median_ms": 1e3 * sorted(lat)[len(lat) // 2] if lat else None,
        "overruns": st0["overruns"],
        "plant_cpu": cpu / wall,
        "echo_cpu": echo_cpu / wall,
        "echo_cpu_per_actuator": echo_cpu / wall / n,
        "samples_per_s": samples / wall,
        "late_ticks": late,
        "late_ticks_plant_behind": plant_late,
        "ticks": ticks,
        "granted": len(echo.granted),
    }


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    """Print the table (module docstring)."""
    ap = argparse.ArgumentParser(prog="python -m plant_adapter.fleet_bench", description=__doc__)
    ap.add_argument("--n", type=int, nargs="+", default=[1, 10, 20, 50])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--load", action="store_true", help="a CPU burner process on top")
    ap.add_argument("--idle", action="store_true", help="no windows, no commands")
    ap.add_argument(
        "--measure-latency", action="store_true", help="the plant times commands at arrival"
    )
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = ap.parse_args(argv)
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory() as d:
        for n in args.n:
            rows.append(
                run_row(n, args.seconds, args.load, args.idle, Path(d), args.measure_latency)
            )
            r = rows[-1]
            lat_ms = r["latency_median_ms"]
            lat_txt = "" if lat_ms is None else f"command latency median {lat_ms:.2f} ms, "
            print(  # noqa: T201 - the bench's output
                f"N={r['n']:3d} {'idle' if r['idle'] else 'checking'}"
                f"{' +load' if r['load'] else ''}: real-time factor "
                f"{_fmt(r['real_time_factor'], '.3f')}, capacity {_fmt(r['capacity'], '.2f')}×, "
                f"tick median {_fmt(r['tick_median_us'], '.0f')} µs p99 "
                f"{_fmt(r['tick_p99_us'], '.0f')} µs, overruns {r['overruns']}, plant CPU "
                f"{r['plant_cpu']:.2f} core (loop {_fmt(r['loop_cpu'], '.2f')}), "
                f"{r['samples_per_s']:.0f} samples/s received, "
                f"echo CPU {r['echo_cpu']:.2f} core ({r['echo_cpu_per_actuator']:.3f} per "
                "actuator), "
                f"{lat_txt}"
                f"late ticks {r['late_ticks']} of {r['ticks']} "
                f"({r['late_ticks_plant_behind']} the plant's own), granted {r['granted']}",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
