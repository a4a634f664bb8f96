"""The check history on SQLite: records, queries, retention, crash recovery."""

from __future__ import annotations

import json
import math
import sqlite3
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.core.check import TRACE_FIELDS
from service.engine.store import (
    QUEUED_STOPPED_REASON,
    SCHEMA_VERSION,
    STOPPED_REASON,
    CheckStore,
    Retention,
    StoreError,
    decode_trace,
    downsample_trace,
    encode_trace,
    iso_utc,
    parse_iso,
)

T0 = 1_790_000_000.0  # a fixed Unix time


class Clock:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def result(
    check_id: str,
    aid: str = "press-7",
    kind: str = "homing",
    outcome: str = "ok",
    started: float = T0,
    offset: float | None = 0.0073,
    reason: str = "",
) -> dict[str, Any]:
    return {
        "check_id": check_id,
        "aid": aid,
        "kind": kind,
        "outcome": outcome,
        "reason": reason,
        "y_hat_m": -0.0099,
        "uncertainty_m": 2e-4,
        "sensor_kind": "incremental" if kind == "homing" else "absolute",
        "sensor_value_m": -0.0173,
        "offset_m": offset if kind == "homing" else None,
        "residual_m": None if kind == "homing" else 1e-5,
        "max_abs_force_n": 37.0,
        "max_displacement_m": 0.0,
        "duration_s": 3.1,
        "started_at": iso_utc(started),
        "ended_at": iso_utc(started + 3.1),
    }


def trace(n: int, seed: int = 0) -> dict[str, list[float]]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 1000.0
    cols = {
        f: (np.sin(7 * t + i) + 0.01 * rng.standard_normal(n)) for i, f in enumerate(TRACE_FIELDS)
    }
    cols["t"] = 100.0 + t
    return {k: v.tolist() for k, v in cols.items()}


@pytest.fixture
def db(tmp_path: Path) -> Path:
    return tmp_path / "sub" / "checks.sqlite3"


def test_iso_round_trip() -> None:
    assert iso_utc(T0) == "2026-09-21T14:13:20.000Z"
    assert parse_iso(iso_utc(T0 + 0.25)) == pytest.approx(T0 + 0.25)
    assert parse_iso("2026-09-21T16:13:20+02:00") == pytest.approx(T0)
    assert parse_iso("2026-09-21T14:13:20") == pytest.approx(T0)  # naive is UTC


def test_file_store_is_wal_and_versioned(db: Path) -> None:
    with CheckStore(db, clock=Clock()) as s:
        assert s.recovered == []
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    cols = {r[1] for r in con.execute("PRAGMA table_info(checks)")}
    assert {"record_version", "trace_z", "offset_m"} <= cols
    cal_cols = {r[1] for r in con.execute("PRAGMA table_info(calibrations)")}
    assert {"version", "record_version", "data_json"} <= cal_cols
    con.close()


def test_refuses_a_newer_schema(db: Path) -> None:
    CheckStore(db).close()
    con = sqlite3.connect(db)
    con.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    con.close()
    with pytest.raises(StoreError, match="schema version"):
        CheckStore(db)


def test_start_then_result(db: Path) -> None:
    clock = Clock()
    with CheckStore(db, clock=clock) as s:
        s.record_start("c1", "press-7", "homing", iso_utc(T0))
        rec = s.get("c1")
        assert rec is not None and rec.state == "running" and rec.outcome is None
        assert rec.result is None and rec.started_at == iso_utc(T0)
        with pytest.raises(StoreError, match="already recorded"):
            s.record_start("c1", "press-7", "homing")
        clock.t = T0 + 4
        done = s.record_result(result("c1"), trace(5000))
        assert done is not None and done.state == "finished" and done.outcome == "ok"
        assert done.offset_m == pytest.approx(0.0073)
        assert done.result is not None and done.result["y_hat_m"] == pytest.approx(-0.0099)
        assert done.trace_source_points == 5000
        assert 0 < done.trace_points <= s.trace_max_points
        tr = s.trace("c1")
        assert tr is not None and set(tr) == set(TRACE_FIELDS)
        assert len(tr["t"]) == done.trace_points
        assert s.get("nope") is None and s.trace("nope") is None


def test_result_without_start_is_inserted_and_nan_is_null(db: Path) -> None:
    with CheckStore(db, clock=Clock()) as s:
        r = result("c2", kind="self_check", outcome="aborted", reason="window refused")
        r["y_hat_m"] = math.nan
        rec = s.record_result(r, None)
        assert rec is not None and rec.state == "finished" and rec.outcome == "aborted"
        assert rec.reason == "window refused"
        assert rec.result is not None and rec.result["y_hat_m"] is None
        assert rec.offset_m is None and rec.trace_points == 0
        assert s.trace("c2") is None


def test_nothing_is_lost_on_a_crash_and_running_checks_are_aborted(db: Path) -> None:
    clock = Clock()
    s = CheckStore(db, clock=clock)
    s.record_start("done", "press-7", "homing", iso_utc(T0))
    s.record_result(result("done"), trace(300))
    s.record_start("left", "press-7", "self_check", iso_utc(T0 + 10))
    # No close(): the process dies. A second connection must see every write.
    clock.t = T0 + 60
    s2 = CheckStore(db, clock=clock)
    assert s2.recovered == ["left"]
    left = s2.get("left")
    assert left is not None and left.state == "finished" and left.outcome == "aborted"
    assert left.reason == STOPPED_REASON
    assert left.result is not None and left.result["reason"] == STOPPED_REASON
    assert left.ended_at == iso_utc(T0 + 60)
    done = s2.get("done")
    assert done is not None and done.outcome == "ok" and s2.trace("done") is not None
    s2.close()
    s.close()
    with CheckStore(db, clock=clock) as s3:
        assert s3.recovered == []


def test_a_queued_check_is_never_lost_on_a_crash(db: Path) -> None:
    """Accepted checks waiting for room when the process dies: the next open closes each
    as aborted (never forgotten); those that started, finished or were handed over leave
    no stub."""
    clock = Clock()
    s = CheckStore(db, clock=clock, instance="diag-1")
    for cid in ("waits", "starts", "ends", "leaves"):
        s.record_queued(cid, "press-7", "homing", iso_utc(T0))
    s.record_queued("waits", "press-7", "homing", iso_utc(T0 + 1))  # a new position: once
    s.record_start("starts", "press-7", "homing", iso_utc(T0 + 2))
    s.record_result(result("ends", started=T0 + 3), None)
    s.forget_queued("leaves")
    s.record_queued("ends", "press-7", "homing", iso_utc(T0 + 4))  # late: already recorded
    assert s.queued_ids() == ["waits"]
    clock.t = T0 + 60
    other = CheckStore(db, clock=clock, instance="diag-2")  # not its checks
    assert other.recovered == [] and other.get("waits") is None
    other.close()
    s2 = CheckStore(db, clock=clock, instance="diag-1")  # the process dies; it restarts
    assert s2.recovered == ["waits", "starts"]
    w = s2.get("waits")
    assert w is not None and w.state == "finished" and w.outcome == "aborted"
    assert w.reason == QUEUED_STOPPED_REASON and w.started_at == iso_utc(T0)
    assert w.result is not None and w.result["reason"] == QUEUED_STOPPED_REASON
    assert w.ended_at == iso_utc(T0 + 60) and w.instance == "diag-1"
    st = s2.get("starts")
    assert st is not None and st.reason == STOPPED_REASON
    e = s2.get("ends")
    assert e is not None and e.outcome == "ok"
    assert s2.get("leaves") is None and s2.queued_ids() == []
    s2.close()
    s.close()


def test_history_filters_and_pages(db: Path) -> None:
    clock = Clock()
    with CheckStore(db, clock=clock) as s:
        for i in range(12):
            aid = "press-7" if i % 3 else "press-8"
            kind = "homing" if i % 2 else "self_check"
            outcome = "aborted" if i % 4 == 0 else "ok"
            s.record_result(result(f"c{i:02d}", aid, kind, outcome, started=T0 + 60 * i), None)
        s.record_start("run", "press-7", "homing", iso_utc(T0 + 2000))
        page = s.history("press-7", limit=3)
        assert page.total == 9 and [r.check_id for r in page.items] == ["run", "c11", "c10"]
        assert page.next_offset == 3
        last = s.history("press-7", limit=5, offset=5)
        assert len(last.items) == 4 and last.next_offset is None
        ids = [r.check_id for r in s.history("press-7", limit=100).items]
        assert ids == sorted(ids, reverse=True)  # newest first
        homing = s.history("press-7", kind="homing", limit=100)
        assert {r.kind for r in homing.items} == {"homing"}
        aborted = s.history(outcome="aborted", limit=100)
        assert {r.check_id for r in aborted.items} == {"c00", "c04", "c08"}
        assert [r.check_id for r in s.history(outcome="running").items] == ["run"]
        window = s.history(since=T0 + 120, until=T0 + 300, limit=100)
        assert [r.check_id for r in window.items] == ["c04", "c03", "c02"]
        assert s.history("other").total == 0
        assert s.actuators() == ["press-7", "press-8"]
        assert s.count_by_outcome() == {"ok": 9, "aborted": 3, "running": 1}
        with pytest.raises(ValueError):
            s.history(limit=0)


def test_latest_and_latest_offset(db: Path) -> None:
    with CheckStore(db, clock=Clock()) as s:
        s.record_result(result("h1", offset=0.001, started=T0), None)
        s.record_result(result("h2", offset=0.002, started=T0 + 100), None)
        s.record_result(result("h3", outcome="aborted", offset=None, started=T0 + 200), None)
        s.record_result(result("s1", kind="self_check", started=T0 + 300), None)
        latest = s.latest("press-7")
        assert latest is not None and latest.check_id == "s1"
        lh = s.latest("press-7", "homing")
        assert lh is not None and lh.check_id == "h3"
        off = s.latest_offset("press-7")
        assert off is not None and off.check_id == "h2" and off.offset_m == pytest.approx(0.002)
        assert s.latest_offset("other") is None and s.latest("other") is None
        runs = s.last_run_times("press-7")
        assert runs["homing"] == pytest.approx(T0 + 203.1)
        assert runs["self_check"] == pytest.approx(T0 + 303.1)


def test_retention_by_rows_and_by_age(db: Path) -> None:
    clock = Clock(T0 + 10 * 86400)
    ret = Retention(max_age_s=5 * 86400, max_rows_per_actuator=3)
    with CheckStore(db, retention=ret, clock=clock) as s:
        s.record_start("running-old", "press-7", "homing", iso_utc(T0))
        for i in range(6):  # started 0..5 days after T0: the first ones are too old
            s.record_result(result(f"c{i}", started=T0 + i * 86400 + 5 * 86400), None)
        kept = [r.check_id for r in s.history("press-7", limit=100).items]
        # Rows: c3, c4, c5 kept (max 3 finished); the running one is never deleted.
        assert "running-old" in kept
        assert [k for k in kept if k != "running-old"] == ["c5", "c4", "c3"]
        assert s.record_result(result("other", aid="press-8", started=T0), None) is None
        assert s.history("press-8").total == 0  # too old: recorded, then pruned at once
        clock.t += 30 * 86400
        assert s.prune() >= 3
        assert [r.check_id for r in s.history(limit=100).items] == ["running-old"]
    with pytest.raises(ValueError):
        Retention(max_age_s=0)
    with pytest.raises(ValueError):
        Retention(max_rows_per_actuator=0)


def test_calibrations_are_versioned(db: Path) -> None:
    with CheckStore(db, clock=Clock()) as s:
        a = s.add_calibration("press-7", "valve_table", {"u_v": [0, 5, 10]}, "c1")
        b = s.add_calibration("press-7", "valve_table", {"u_v": [0, 4, 10]})
        s.add_calibration("press-8", "valve_table", {"u_v": [1]})
        assert (a.version, b.version) == (1, 2)
        cur = s.calibration("press-7", "valve_table")
        assert cur is not None and cur.version == 2 and cur.data == {"u_v": [0, 4, 10]}
        first = s.calibration("press-7", "valve_table", version=1)
        assert first is not None and first.source_check_id == "c1"
        assert s.calibration("press-7", "other") is None


def test_memory_store_works_too() -> None:
    with CheckStore(":memory:", clock=Clock()) as s:
        s.record_start("m", "press-7", "homing")
        assert s.get("m") is not None
    with pytest.raises(StoreError, match="closed"):
        s.get("m")


def test_downsample_keeps_rows_whole_and_every_extremum() -> None:
    n = 20_000
    tr = trace(n, seed=3)
    spike_i = 12_345
    tr["force_n"][spike_i] = 500.0  # a one-sample spike must survive
    tr["p_p"][777] = -9.0
    tr["criterion_n"][5] = math.nan  # ignored when looking for extrema
    small = downsample_trace(tr, 2000)
    m = len(small["t"])
    assert 1000 < m <= 2000
    assert all(len(v) == m for v in small.values())
    assert small["t"] == sorted(small["t"])
    assert small["t"][0] == tr["t"][0] and small["t"][-1] == tr["t"][-1]
    for f in TRACE_FIELDS:
        src = np.asarray(tr[f])
        got = np.asarray(small[f])
        assert np.nanmax(got) == np.nanmax(src) and np.nanmin(got) == np.nanmin(src), f
    i = small["t"].index(tr["t"][spike_i])
    assert small["force_n"][i] == 500.0 and small["p_p"][i] == tr["p_p"][spike_i]
    short = trace(100)
    assert downsample_trace(short, 2000) == short
    assert downsample_trace({}, 10) == {}
    with pytest.raises(ValueError):
        downsample_trace(short, 1)


def test_trace_codec_round_trip_with_nan() -> None:
    tr = {"t": [0.0, 1.0], "x": [math.nan, 2.5]}
    back = decode_trace(encode_trace(tr))
    assert back["t"] == [0.0, 1.0] and math.isnan(back["x"][0]) and back["x"][1] == 2.5
    big = trace(5000)
    assert len(encode_trace(big)) < len(repr(big)) / 2  # compressed


@pytest.mark.parametrize("n", [0, 1, 2000, 9001])
def test_the_trace_codec_keeps_every_value_bit_for_bit(n: int) -> None:
    rng = np.random.default_rng(n)
    odd = 'q"\\u'  # a field name JSON must escape
    tr = {"t": np.arange(n) * 1e-3, odd: rng.normal(size=n) * 1e5, "e": rng.normal(size=n)}
    if n:
        tr["e"][::7] = np.nan
        tr["e"][0], tr[odd][-1] = np.inf, -np.inf
    back = decode_trace(encode_trace({k: list(v) for k, v in tr.items()}))
    assert list(back) == list(tr)
    for k, v in tr.items():
        assert np.array_equal(np.asarray(back[k]), v, equal_nan=True), k
    assert decode_trace(encode_trace({})) == {}


def test_the_json_traces_of_older_rows_still_decode() -> None:
    old = zlib.compress(json.dumps({"t": [0.0, 1.0], "x": [None, 2.5]}).encode(), level=6)
    back = decode_trace(old)
    assert back["t"] == [0.0, 1.0] and math.isnan(back["x"][0]) and back["x"][1] == 2.5


def test_a_malformed_trace_is_a_clear_error() -> None:
    good = zlib.decompress(encode_trace({"t": [0.0, 1.0, 2.0]}))
    for blob in (b"", b"not zlib", zlib.compress(b"SSTR"), zlib.compress(good[:-3]),
                 zlib.compress(good[:8] + b"{]" + good[10:]), zlib.compress(b"[1, 2]")):
        with pytest.raises(ValueError, match="not a stored trace"):
            decode_trace(blob)
    with pytest.raises(ValueError, match="equal-length"):
        encode_trace({"t": [0.0, 1.0], "x": [1.0]})
