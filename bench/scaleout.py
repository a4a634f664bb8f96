"""Scale-out on this host: 1, 2 and 3 service instances sharing one simulated plant.

For each instance count ``k`` a :class:`bench.cluster.Cluster` runs in real processes
on loopback (``k`` instances, ``min(k, 2)`` linked routers, one plant of ``--n``
actuators; ``diag-1`` also runs its REST process). Each row reports:

* **homed at once**: the largest batch of homings asked for at the same moment
  that all ran at once (``engine.max_active`` high enough) and all ended ok, from
  a ladder of batch sizes; and the whole plant (``--n`` actuators) asked for at
  once, admission-controlled, with how many ended ok and the wall time;
* **re-claim after SIGKILL** (median, max over ``--kills`` kills, each while the
  victim drives a check): from the signal to the moment every actuator the victim
  held is leased by a survivor and usable (its lease declared, plus
  ``fleet.settle_s``). With one instance there is no survivor: the instance is
  restarted at once (as systemd would) and the time is until it serves again;
* **lost to failover**: the checks running on the victim at the kill, each of
  which must end ``aborted`` with the failover reason, recorded by the new
  holder (queued ones are taken over, not lost);
* **REST fan-out latency**: ``GET /api/v1/fleet`` on ``diag-1`` (a fresh fan-out
  of every instance's readiness), and the fan-out of the fleet's actuators and
  health itself (``diag/service/*/api/actuators``, uncached), p50 and p99.

Musts, checked and printed: re-claim ≤ 3 s, no valve command from a second
driver at any actuator (the plant's ``received.second_source``), no stored
result lost (every check accepted is in the fleet's history, finished).

    python -m bench.scaleout [--instances 1 2 3] [--n 12] [--kills 10] [--quick]

Prints a table and writes ``bench/out/scaleout.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from service.engine.fleet_port import FleetPort
from service.settings import Settings

from .cluster import Cluster

OUT = Path(__file__).resolve().parent / "out"
SETTLE_S = 1.0
RECLAIM_LIMIT_S = 3.0


def _pct(a: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(a, float), q)) if a else None


def _latency(fn: Any, n: int) -> dict[str, float | None]:
    lat = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        lat.append(time.perf_counter() - t0)
    return {"p50_ms": (_pct(lat, 50) or 0.0) * 1e3, "p99_ms": (_pct(lat, 99) or 0.0) * 1e3,
            "n": float(n)}


def _wait_http(url: str, timeout_s: float) -> None:
    """Until ``url`` answers (a killed instance's REST process restarts with it)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            urllib.request.urlopen(url, timeout=5).read()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _results(c: Cluster, ids: dict[str, str], timeout_s: float) -> dict[str, dict[str, Any]]:
    c.wait_results(ids.values(), timeout_s)
    with c.seen.cond:
        return {a: c.seen.results[cid] for a, cid in ids.items() if cid in c.seen.results}


def at_once(
    c: Cluster, ladder: list[int], accepted: list[str]
) -> tuple[int, list[dict[str, Any]]]:
    """The largest batch of the ladder whose homings, asked for at once, all ended ok."""
    best, steps = 0, []
    for m in ladder:
        if m > len(c.aids):
            break
        ids = c.home(c.aids[:m])
        accepted += ids.values()
        res = _results(c, ids, 120.0)
        ok = sum(1 for r in res.values() if r["outcome"] == "ok")
        steps.append({"batch": m, "ok": ok, "reasons": sorted({
            r["reason"].split(":")[0] for r in res.values() if r["outcome"] != "ok"})})
        if ok < m:
            break
        best = m
    return best, steps


def kill_round(c: Cluster, port: FleetPort, victim: str, k: int) -> dict[str, Any]:
    """SIGKILL ``victim`` while it drives; re-claim time, the checks it was running (with
    one instance: the time until the restarted instance serves again)."""
    held = [a for a, h in c.sole_holders().items() if h == victim]
    ids = c.home(held)
    if not c.seen.wait(lambda: bool(c.running_on(victim)), 60.0):
        raise RuntimeError(f"{victim} never drove a check")
    running = {st["check_id"]: st["aid"] for st in c.running_on(victim)}
    t_kill = c.kill_instance(victim)
    if k == 1:
        c.instances[victim].start()  # systemd would restart it (RestartSec=0 here)

    def served() -> bool:
        hs = c.sole_holders()
        return all(hs.get(a) is not None and (k == 1 or hs[a] != victim) for a in held)

    if not c.seen.wait(lambda: served() and all(
            any(put and t >= t_kill and aid == a for t, aid, _, put in c.seen.lease_events)
            for a in held), 60.0):
        raise RuntimeError(f"{victim}'s actuators were not leased again")
    with c.seen.cond:
        firsts = {}
        for t, aid, _inst, put in c.seen.lease_events:
            if put and t >= t_kill and aid in held and aid not in firsts:
                firsts[aid] = t - t_kill
    reclaim = max(firsts.values()) + SETTLE_S
    recorded = 0
    if k > 1:
        c.wait_results(running, 10.0)
        with c.seen.cond:
            for cid in running:
                r = c.seen.results.get(cid)
                if r is not None and r["outcome"] == "aborted" and "went away" in r["reason"]:
                    recorded += 1
    # the rest of the batch ends (taken over, or aborted by the kill) before the next round
    c.seen.wait(lambda: set(ids.values()) - set(running) <= set(c.seen.results), 90.0)
    if k > 1:
        c.instances[victim].start()
    c.wait_ready(90.0)
    if k == 1:  # the restarted instance closed its own running checks at start-up
        for cid in running:
            rec = port.history_reader.get(cid)
            if rec is not None and rec.state == "finished" and rec.outcome == "aborted":
                recorded += 1
    return {"victim": victim, "reclaim_s": reclaim, "lease_s": max(firsts.values()),
            "running": len(running), "recorded": recorded, "ids": list(ids.values())}


def run(k: int, n: int, kills: int, ladder: list[int], seed: int) -> dict[str, Any]:
    """One row of the table."""
    max_active = max(ladder)
    settings = {"engine": f"max_active = {max_active}", "fleet": f"settle_s = {SETTLE_S}",
                "check": "window_timeout_s = 5.0"}
    with tempfile.TemporaryDirectory() as d, Cluster(
        Path(d), n, instances=k, routers=min(k, 2), seed=seed, settings=settings,
        http_instance="diag-1",
    ) as c:
        t0 = time.monotonic()
        c.wait_ready(120.0)
        ready_s = time.monotonic() - t0
        assert c.session is not None
        port = FleetPort(c.session, Settings(instance="diag-1", fleet={"timeout_s": 3.0}))  # type: ignore[arg-type]
        accepted: list[str] = []
        best, steps = at_once(c, ladder, accepted)
        t1 = time.monotonic()
        ids = c.home(c.aids)
        res = _results(c, ids, 600.0)
        batch = {"n": n, "ok": sum(1 for r in res.values() if r["outcome"] == "ok"),
                 "wall_s": time.monotonic() - t1}
        accepted += list(ids.values())
        rounds = []
        victims = sorted(c.instances)
        for i in range(kills):
            victim = victims[(i + 1) % len(victims)] if k > 1 else victims[0]
            r = kill_round(c, port, victim, k)
            accepted += r.pop("ids")
            rounds.append(r)
        try:
            base = f"http://127.0.0.1:{c.http_port}/api/v1"
            _wait_http(f"{base}/fleet", 60.0)  # diag-1's REST process may be restarting
            rest = _latency(lambda: urllib.request.urlopen(f"{base}/fleet", timeout=10).read(),
                            200)
            fan = _latency(lambda: port.fanout("actuators", {"owned": True}, cached=False), 200)
            page = port.history_reader.history(limit=500)
            stored = {r.check_id: r.state for r in page.items}
            missing = [cid for cid in accepted if stored.get(cid) != "finished"]
            missing_states: dict[str, int] = {}
            for cid in missing:
                key = stored.get(cid) or "absent"
                missing_states[key] = missing_states.get(key, 0) + 1
        finally:
            port.close()
        second = c.second_source()
    rec = [r["reclaim_s"] for r in rounds] if k > 1 else []
    restart = [r["reclaim_s"] for r in rounds] if k == 1 else []
    return {
        "instances": k,
        "actuators": n,
        "ready_s": ready_s,
        "at_once_ok": best,
        "ladder": steps,
        "batch": batch,
        "reclaim_median_s": statistics.median(rec) if rec else None,
        "reclaim_max_s": max(rec) if rec else None,
        "restart_median_s": statistics.median(restart) if restart else None,
        "restart_max_s": max(restart) if restart else None,
        "kills": len(rounds),
        "lost_to_failover": sum(r["running"] for r in rounds),
        "lost_recorded": sum(r["recorded"] for r in rounds),
        "rounds": rounds,
        "rest_fleet_ms": rest,
        "fanout_actuators_ms": fan,
        "second_source_commands": sum(second.values()),
        "stored_results_missing": len(missing),
        "stored_results_missing_by_state": missing_states,
        "accepted": len(accepted),
        "must": {
            "reclaim_le_3s": not rec or max(rec) <= RECLAIM_LIMIT_S,
            "lost_all_recorded": sum(r["recorded"] for r in rounds)
            == sum(r["running"] for r in rounds),
            "driven_twice_0": sum(second.values()) == 0,
            "stored_lost_0": not missing,
        },
    }


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "—" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.scaleout", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instances", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--n", type=int, default=12, help="actuators of the plant")
    ap.add_argument("--kills", type=int, default=10, help="SIGKILLs per instance count")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="3 kills, a short ladder")
    a = ap.parse_args(argv)
    kills = 3 if a.quick else a.kills
    ladder = [2, 4, 6] if a.quick else [2, 4, 6, 8, 10, 12]
    rows = []
    for k in a.instances:
        print(f"-- {k} instance(s): {a.n} actuators, {kills} kills", flush=True)
        rows.append(run(k, a.n, kills, ladder, a.seed))
        OUT.mkdir(exist_ok=True)  # after every row: a long run keeps what it measured
        (OUT / "scaleout.json").write_text(json.dumps(rows, indent=2))
    head = (f"{'inst':>4} {'at once ok':>10} {'batch ok':>9} {'batch s':>8} "
            f"{'reclaim med':>11} {'max':>6} {'lost':>5} {'recorded':>8} "
            f"{'REST fleet p50/p99 ms':>22} {'fan-out p50/p99 ms':>19} {'2nd src':>7} "
            f"{'missing':>7}")
    print(head)
    for r in rows:
        rest, fan = r["rest_fleet_ms"], r["fanout_actuators_ms"]
        if r["instances"] > 1:
            rec = f"{_fmt(r['reclaim_median_s']):>11} {_fmt(r['reclaim_max_s']):>6}"
        else:  # no survivor: the restarted instance serves again
            rec = f"{'restart ' + _fmt(r['restart_median_s']):>11} {_fmt(r['restart_max_s']):>6}"
        print(f"{r['instances']:>4} {r['at_once_ok']:>10} "
              f"{r['batch']['ok']:>4}/{r['batch']['n']:<4} {r['batch']['wall_s']:>8.1f} {rec} "
              f"{r['lost_to_failover']:>5} {r['lost_recorded']:>8} "
              f"{_fmt(rest['p50_ms'], '.1f'):>10}/{_fmt(rest['p99_ms'], '.1f'):<11} "
              f"{_fmt(fan['p50_ms'], '.1f'):>9}/{_fmt(fan['p99_ms'], '.1f'):<9} "
              f"{r['second_source_commands']:>7} {r['stored_results_missing']:>7}")
    musts = {k: all(r["must"][k] for r in rows) for k in rows[0]["must"]}
    print("musts:", ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in musts.items()))
    print(f"wrote {OUT / 'scaleout.json'}")
    return 0 if all(musts.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
