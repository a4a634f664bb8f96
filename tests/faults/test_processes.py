"""Process-level faults on loopback: adapter SIGSTOP and kill -9, service SIGSTOP and kill -9
with restart, router restart, an unwritable database (mid-run and at start-up), and two
requests for one actuator from REST and from Zenoh at once.

One router, the simulated plant adapter and ``standstill serve`` (with its REST process)
as real processes (:mod:`tests.faults.procs`); the module shares them and runs its
scenarios in order. Every scenario checks that the check ends with the right outcome and
no offset, that the plant's controller hands the valves back with the true piston still
(the plant's ``stats``: its true position and the hand-back's excursions), and that no
stored result is lost: every check that ended is in the history afterwards.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sqlite3
import subprocess
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

from .conftest import LONG, Recorder
from .procs import Stack, stack, truth

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

PLANT = """
[[actuator]]
aid = "fx-a"
y_m = 0.006
sensor = "incremental"
incremental_offset_m = 0.0031
seed = 41

[[actuator]]
aid = "fx-b"
y_m = -0.009
sensor = "incremental"
incremental_offset_m = -0.0022
seed = 42
"""
OFFSETS = {"fx-a": 0.0031, "fx-b": -0.0022}
AIDS = list(OFFSETS)
MOTION_BOUND_M = 5e-6
GAS_SETTLE_S = 4.0
"""Plant seconds after a hand-back for the gas to reach the wall temperature again."""
SAFE = ("stale", "window revoked", "overload", "disappeared", "went away")


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("faults-procs")
    with stack(tmp, PLANT, settings={"check": "window_timeout_s = 5.0"}, http=True) as s:
        s.wait_service(AIDS)
        s.wait_port(s.http_port or 0, s.service)
        yield s


# ------------------------------------------------------------------ helpers
def _stored_ids(s: Stack) -> set[str]:
    """Every check id in the service's history (its own API, paged)."""
    ids: set[str] = set()
    off = 0
    while True:
        page = s.api("history", {"limit": 500, "offset": off})
        ids |= {r["check_id"] for r in page["items"]}
        off += len(page["items"])
        if not page["items"] or off >= page["total"]:
            return ids


def _wait_stored(s: Stack, cids: set[str], timeout_s: float = 30.0) -> set[str]:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            have = _stored_ids(s)
        except AssertionError:
            have = set()
        missing = cids - have
        if not missing or time.monotonic() > deadline:
            return missing
        time.sleep(0.2)


def _home_ok(s: Stack, aid: str) -> dict[str, Any]:
    """A homing that must end ok with the true offset (the stack has recovered)."""
    cid = s.start_check(aid)
    r = s.wait_result(cid, 60.0)
    assert r["outcome"] == "ok", r["reason"]
    assert abs(r["offset_m"] - OFFSETS[aid]) <= max(r["uncertainty_m"], 0.3e-3) + 1e-12, r
    return r


def _plant_truth(s: Stack, aid: str, cid: str) -> tuple[float, float | None, dict[str, Any]]:
    """Wait for the plant's hand-back of ``cid`` to end; its truth (procs.truth)."""
    st = s.wait_stats(
        aid,
        lambda st: (a := st["checks"].get(cid, {}).get("account")) is not None
        and a.get("released_t") is not None and a.get("handback_end_t") is not None,
        30.0,
    )
    return truth(st, cid)


def _assert_aborted_safely(r: dict[str, Any]) -> None:
    assert r["outcome"] == "aborted", r
    assert r.get("offset_m") is None
    assert any(w in r["reason"] for w in SAFE), r["reason"]


def _utc_s(iso: str) -> float:
    return datetime.strptime(iso, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=UTC).timestamp()


# --------------------------------------------------------------- scenarios
def test_baseline_checks_are_ok_and_stored(env: Stack) -> None:
    for aid in AIDS:
        r = _home_ok(env, aid)
        assert not _wait_stored(env, {r["check_id"]})


def test_adapter_sigstop(env: Stack, reliability: Recorder) -> None:
    aid, stop_s = "fx-a", 1.0
    cid = env.start_check(aid)
    st0 = env.wait_driving(aid, cid)
    t_stop = env.plant.signal(signal.SIGSTOP)
    try:
        got = env.seen.wait(lambda: cid in env.seen.results, stop_s)
    finally:
        env.plant.signal(signal.SIGCONT)
    r = env.wait_result(cid)
    abort_s = env.seen.result_times[cid] - t_stop
    moved, end_t, acc = _plant_truth(env, aid, cid)
    plant_stop_t = st0["t"]
    reliability(
        group="process", fault="adapter SIGSTOP",
        injected=f"SIGSTOP of the plant adapter process for {stop_s:.1f} s while its homing "
        "drove the chambers, then SIGCONT (real processes on loopback)",
        runs=1, outcome=f"{r['outcome']}: {r['reason'][:120]}",
        expected="aborted stale (no pressure sample for silence_timeout_s = 0.25 s), released; "
        "no offset",
        handback=f"service ended the check {abort_s:.2f} s after the stop (wall); the resumed "
        f"plant at rest {end_t - plant_stop_t:.2f} s (plant time) after it"
        if end_t is not None else f"service ended the check {abort_s:.2f} s after the stop",
        motion_um=moved * 1e6, lost=len(_wait_stored(env, {cid})),
        notes=f"plant release reason: {acc.get('release_reason')!r}",
    )
    assert got, "the service did not end the check while the adapter was stopped"
    _assert_aborted_safely(r)
    assert "stale" in r["reason"]
    assert abort_s < 0.25 + 0.5  # silence timeout plus the host's scheduling slack
    assert moved <= MOTION_BOUND_M
    assert not _wait_stored(env, {cid})


def test_service_sigstop(env: Stack, reliability: Recorder) -> None:
    aid, stop_s = "fx-b", 1.0
    cid = env.start_check(aid)
    st0 = env.wait_driving(aid, cid)
    t0 = time.monotonic()
    env.service.signal(signal.SIGSTOP)
    try:
        st = env.wait_stats(aid, lambda st: st["checks"].get(cid, {}).get("account", {})
                            .get("released_t") is not None, 5.0)
        released_wall = time.monotonic() - t0
    finally:
        left = stop_s - (time.monotonic() - t0)
        if left > 0:
            time.sleep(left)  # the stop lasts stop_s whatever the plant did
        env.service.signal(signal.SIGCONT)
    r = env.wait_result(cid)
    moved, end_t, acc = _plant_truth(env, aid, cid)
    hb = end_t - st0["t"] if end_t is not None else None
    reliability(
        group="process", fault="service SIGSTOP",
        injected=f"SIGSTOP of standstill serve for {stop_s:.1f} s while a homing drove the "
        "chambers, then SIGCONT",
        runs=1, outcome=f"{r['outcome']}: {r['reason'][:120]}",
        expected="the adapter holds at the deadline and takes the valves back after 0.5 s of "
        "silence; the resumed service aborts (window revoked or stale), no offset",
        handback=(f"plant released after {released_wall:.2f} s (wall), at rest "
                  f"{hb:.2f} s after the stop (plant time)") if hb is not None else "n/a",
        motion_um=moved * 1e6, lost=len(_wait_stored(env, {cid})),
        notes=f"plant release reason: {acc.get('release_reason')!r}; "
        f"{st['checks'][cid].get('missed_deadlines')} missed deadlines",
    )
    _assert_aborted_safely(r)
    assert "no command" in str(acc.get("release_reason"))
    assert moved <= MOTION_BOUND_M
    assert not _wait_stored(env, {cid})


def test_adapter_kill9_then_recovery(env: Stack, reliability: Recorder) -> None:
    aid = "fx-a"
    cid = env.start_check(aid)
    env.wait_driving(aid, cid)
    t_kill = env.plant.kill()
    r = env.wait_result(cid, 30.0)
    abort_s = env.seen.result_times[cid] - t_kill
    env.plant.start()
    env.wait_service(AIDS)
    again = _home_ok(env, aid)
    reliability(
        group="process", fault="adapter kill -9",
        injected="SIGKILL of the plant adapter process while its homing drove the chambers; "
        "then the adapter restarted",
        runs=1, outcome=f"{r['outcome']}: {r['reason'][:120]}; after the restart a homing "
        f"ended {again['outcome']}",
        expected="aborted stale within silence_timeout_s (0.25 s), released, recorded; the "
        "restarted adapter is found again and served",
        handback=f"the service ended the check {abort_s:.2f} s after the kill (wall); the "
        "simulated plant dies with its adapter",
        motion_um=None, lost=len(_wait_stored(env, {cid, again["check_id"]})),
        notes="a real plant's controller outlives its gateway; the adapter's own silence "
        "hand-back is covered by the service SIGSTOP and kill -9 rows",
    )
    _assert_aborted_safely(r)
    assert "stale" in r["reason"] or "disappeared" in r["reason"]
    assert abort_s < 0.25 + 0.5
    assert not _wait_stored(env, {cid, again["check_id"]})


def test_service_kill9_and_restart(env: Stack, reliability: Recorder) -> None:
    aid = "fx-b"
    before = _stored_ids(env)
    cid = env.start_check(aid)
    st0 = env.wait_driving(aid, cid)
    env.service.kill()
    moved, end_t, acc = _plant_truth(env, aid, cid)
    env.service.start()
    env.wait_service(AIDS)
    rec = env.api("record", {"check_id": cid})
    after = _stored_ids(env)
    again = _home_ok(env, aid)
    hb = end_t - st0["t"] if end_t is not None else None
    reliability(
        group="process", fault="service kill -9 with restart",
        injected="SIGKILL of standstill serve (and its REST process) while a homing drove the "
        "chambers; restarted with the same database",
        runs=1, outcome=f"the killed check reads {rec and rec.get('outcome')!r} after the "
        f"restart ({(rec or {}).get('reason', '')[:80]}); a new homing ended {again['outcome']}",
        expected="the adapter holds, then hands back after 0.5 s of silence; after the restart "
        "the check reads aborted, every result stored before is still there",
        handback=f"plant at rest {hb:.2f} s after the kill (plant time)" if hb else "n/a",
        motion_um=moved * 1e6, lost=len(before - after),
        notes=f"plant release reason: {acc.get('release_reason')!r}; {len(before)} stored "
        "results before the kill, all there after the restart",
    )
    assert "no command" in str(acc.get("release_reason"))
    assert moved <= MOTION_BOUND_M
    assert rec is not None and rec["state"] == "finished" and rec["outcome"] == "aborted", rec
    assert before <= after and cid in after
    assert not _wait_stored(env, {again["check_id"]})


def test_router_restart(env: Stack, reliability: Recorder) -> None:
    aid = "fx-a"
    before = _stored_ids(env)
    cid = env.start_check(aid)
    env.wait_driving(aid, cid)
    t_wall = time.time()
    env.restart_router()
    env.wait_service(AIDS, 60.0)
    assert not _wait_stored(env, {cid}, 30.0), "the check's result was not stored"
    rec = env.api("record", {"check_id": cid})
    moved, end_t, acc = _plant_truth(env, aid, cid)
    ended_s = _utc_s(rec["ended_at"]) - t_wall if rec.get("ended_at") else None
    # the vented gas warms back to the wall over a few thermal time constants (≈ 1 s);
    # a homing started at once ends "model invalid" (honestly): wait for it in plant time
    if end_t is not None:
        env.wait_stats(aid, lambda st: float(st["t"]) >= end_t + GAS_SETTLE_S, 30.0)
    again = _home_ok(env, aid)
    after = _stored_ids(env)
    reliability(
        group="process", fault="router restart",
        injected="SIGKILL of the Zenoh router while a homing drove the chambers, restarted at "
        "once on the same port (the service, the adapter and the observer are its clients)",
        runs=1, outcome=f"{rec['outcome']}: {rec['reason'][:120]}; after the reconnection a "
        f"homing ended {again['outcome']}",
        expected="the service aborts on silence, the adapter hands back on silence; both "
        "reconnect; the result is stored",
        handback=(f"the service ended the check {ended_s:.2f} s after the kill (wall, from "
                  "its ended_at)") if ended_s is not None else "n/a",
        motion_um=moved * 1e6, lost=len(before - after),
        notes=f"plant release reason: {acc.get('release_reason')!r}",
    )
    assert rec["outcome"] == "aborted" and rec.get("offset_m") is None, rec
    assert moved <= MOTION_BOUND_M
    assert before <= after


# -------------------------------------------------------------- database
def _chattr(flag: str, paths: list[Path]) -> None:
    subprocess.run(["chattr", flag, *map(str, paths)], check=True, capture_output=True)


@contextlib.contextmanager
def unwritable(db: Path) -> Iterator[str]:
    """Make the database unwritable, even for root: its files and its directory immutable
    (``chattr +i``; the spool files are made first, so that they stay writable), or, where
    the file system cannot, an exclusive SQLite lock held by another connection."""
    spool = db.with_name(db.name + ".spool")
    for p in (spool, Path(str(spool) + ".lock")):
        p.touch()
    files = [p for p in (db, Path(f"{db}-wal"), Path(f"{db}-shm")) if p.exists()] + [db.parent]
    try:
        _chattr("+i", files)
    except (OSError, subprocess.CalledProcessError):
        con = sqlite3.connect(db, timeout=30.0, isolation_level=None)
        con.execute("BEGIN EXCLUSIVE")
        try:
            yield "an exclusive SQLite lock held by another connection"
        finally:
            con.execute("ROLLBACK")
            con.close()
        return
    try:
        yield "chattr +i on the database files and their directory"
    finally:
        _chattr("-i", files)


def _readiness(s: Stack) -> dict[str, Any]:
    out: dict[str, Any] = s.api("readiness")
    return out


def _readyz(s: Stack) -> int:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{s.http_port}/readyz", timeout=10) as r:
            return int(r.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


def test_unwritable_database_mid_run(env: Stack, reliability: Recorder) -> None:
    before = _stored_ids(env)
    n = 3 if LONG else 1
    cids: list[str] = []
    with unwritable(env.db) as how:
        for i in range(n):
            aid = AIDS[i % 2]
            r = _home_ok(env, aid)
            cids.append(r["check_id"])
        deadline = time.monotonic() + 40.0
        while True:
            ready = _readiness(env)
            if ready["details"].get("unrecorded", 0) >= n or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        readyz = _readyz(env)
        stored_meanwhile = set(cids) & _stored_ids(env)
    missing = _wait_stored(env, set(cids), 60.0)
    after_ready = _readiness(env)
    after = _stored_ids(env)
    reliability(
        group="database", fault="unwritable database (mid-run)",
        injected=f"{how} while {n} homing(s) ran and ended; then made writable again",
        runs=n, outcome=f"results spooled ({ready['details'].get('unrecorded')} unrecorded, "
        f"/readyz {readyz}: {'; '.join(ready['reasons'])[:100]}); replayed once writable",
        expected="every result goes to the fsynced spool, readiness says so, the metric counts "
        "it; replayed into the database once it takes writes; nothing lost",
        handback="n/a (the checks end normally)", motion_um=None,
        lost=len(missing) + len(before - after),
    )
    assert not ready["ready"] and ready["details"]["unrecorded"] >= n, ready
    assert readyz == 503
    assert not stored_meanwhile
    assert not missing and before <= after
    assert after_ready["ready"], after_ready


def test_unwritable_database_at_start_up(env: Stack, reliability: Recorder) -> None:
    before = _stored_ids(env)
    env.service.stop()
    with unwritable(env.db) as how:
        env.service.start()
        env.wait_service(AIDS)
        r = _home_ok(env, "fx-a")
        ready = _readiness(env)
        deadline = time.monotonic() + 40.0
        while ready["details"].get("unrecorded", 0) < 1 and time.monotonic() < deadline:
            time.sleep(0.2)
            ready = _readiness(env)
    missing = _wait_stored(env, {r["check_id"]}, 60.0)
    after = _stored_ids(env)
    reliability(
        group="database", fault="unwritable database at start-up",
        injected=f"standstill serve restarted with {how}; a homing run; then made writable",
        runs=1, outcome=f"the service ran (Zenoh side included) on the spool, not ready "
        f"({'; '.join(ready['reasons'])[:100]}); the homing ended {r['outcome']}, replayed",
        expected="the service runs on the spool with readiness saying so; nothing lost",
        handback="n/a", motion_um=None, lost=len(missing) + len(before - after),
    )
    assert not ready["ready"] and ready["details"]["unrecorded"] >= 1, ready
    assert not missing and before <= after


# ----------------------------------------------------------- concurrency
def test_rest_and_zenoh_ask_for_one_actuator_at_once(env: Stack, reliability: Recorder) -> None:
    rounds = 6 if LONG else 3
    aid = "fx-b"
    accepted: list[str] = []
    refused: list[str] = []
    for _ in range(rounds):
        go = threading.Barrier(2)
        got: dict[str, Any] = {}

        def rest(go: threading.Barrier = go, got: dict[str, Any] = got) -> None:
            req = urllib.request.Request(
                f"http://127.0.0.1:{env.http_port}/api/v1/actuators/{aid}/checks",
                data=json.dumps({"kind": "homing"}).encode(), method="POST",
                headers={"Authorization": f"Bearer {env.token}",
                         "Content-Type": "application/json"},
            )
            go.wait()
            try:
                with urllib.request.urlopen(req, timeout=20) as resp:
                    got["rest"] = (resp.status, json.loads(resp.read()))
            except urllib.error.HTTPError as exc:
                got["rest"] = (exc.code, json.loads(exc.read()))

        def zen(go: threading.Barrier = go, got: dict[str, Any] = got) -> None:
            go.wait()
            got["zenoh"] = env.gets(f"diag/{aid}/check?kind=homing", timeout_s=20.0)

        ths = [threading.Thread(target=f) for f in (rest, zen)]
        for th in ths:
            th.start()
        for th in ths:
            th.join(30)
        code, body = got["rest"]
        zr = got["zenoh"]
        assert len(zr) == 1, zr
        ids = []
        if code == 202:
            ids.append(body["check_id"])
        else:
            assert code == 409 and body["error"]["code"] == "check_already_running", (code, body)
            refused.append("rest")
        if zr[0][0] == "ok":
            ids.append(zr[0][1]["check_id"])
        else:
            assert zr[0][1]["error"] == "busy", zr
            refused.append("zenoh")
        assert len(ids) == 1, (code, body, zr)  # exactly one of the two is accepted
        accepted += ids
        r = env.wait_result(ids[0], 60.0)
        assert r["outcome"] == "ok", r["reason"]
    st = env.stats(aid)
    second = int(st["received"].get("second_source", 0))
    missing = _wait_stored(env, set(accepted))
    reliability(
        group="concurrency", fault="REST and Zenoh ask for one actuator at once",
        injected=f"{rounds} rounds of a REST POST /api/v1/actuators/{aid}/checks and a Zenoh "
        f"get diag/{aid}/check?kind=homing released together by a barrier",
        runs=rounds, outcome=f"{len(accepted)} accepted, {len(refused)} refused busy "
        f"(REST {refused.count('rest')}, Zenoh {refused.count('zenoh')}); every accepted one "
        f"ended ok; valve commands from a second source at the plant: {second}",
        expected="exactly one accepted per round, the other refused busy (409 / busy); one "
        "driver at the plant",
        handback="n/a (normal endings)", motion_um=None, lost=len(missing),
    )
    assert len(accepted) == rounds and second == 0 and not missing
