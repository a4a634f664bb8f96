"""Several instances, one database file: each store row names its instance, and opening
the file closes only the opener's own checks left running (issue 13)."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import threading
from pathlib import Path

from service.engine.history import Spool
from service.engine.store import SCHEMA_VERSION, STOPPED_REASON, CheckStore

ROOT = Path(__file__).resolve().parents[2]


def _result(cid: str, service: str, **extra: object) -> dict[str, object]:
    return {"check_id": cid, "aid": "press-7", "kind": "homing", "outcome": "ok", "reason": "",
            "started_at": "2026-11-02T08:00:00.000Z", "ended_at": "2026-11-02T08:00:03.000Z",
            "offset_m": 0.001, "service": service, **extra}


def test_the_second_instance_leaves_the_first_ones_live_check_alone(tmp_path: Path) -> None:
    db = tmp_path / "shared.sqlite3"
    a = CheckStore(db, instance="diag-1")
    a.record_start("live-1", "press-7", "homing")
    b = CheckStore(db, instance="diag-2")  # the second instance starts on the same file
    assert b.recovered == []
    rec = b.get("live-1")
    assert rec is not None and rec.state == "running" and rec.instance == "diag-1"
    b.record_start("live-2", "press-8", "homing")
    a.record_result(_result("live-1", "diag-1"))
    assert b.get("live-1") is not None and b.get("live-1").state == "finished"  # type: ignore[union-attr]
    b.close()
    # diag-2 dies with live-2 running; diag-1 restarting leaves it, diag-2 restarting closes it
    a.close()
    a2 = CheckStore(db, instance="diag-1")
    assert a2.recovered == []
    a2.close()
    b2 = CheckStore(db, instance="diag-2")
    assert b2.recovered == ["live-2"]
    left = b2.get("live-2")
    assert left is not None and left.outcome == "aborted" and left.reason == STOPPED_REASON
    assert left.instance == "diag-2"
    b2.close()


def test_a_failover_record_keeps_the_instance_that_ran_the_check(tmp_path: Path) -> None:
    db = tmp_path / "shared.sqlite3"
    a = CheckStore(db, instance="diag-1")
    a.record_start("c1", "press-7", "homing")
    b = CheckStore(db, instance="diag-2")
    # diag-2 took the actuator over and records diag-1's check as aborted (same row)
    b.record_result(_result("c1", "diag-1", outcome="aborted",
                            restore={"kind": "adapter_deadline", "recorded_by": "diag-2"}))
    rec = a.get("c1")
    assert rec is not None and rec.state == "finished" and rec.outcome == "aborted"
    assert rec.instance == "diag-1"
    a.close()
    b.close()
    assert CheckStore(db, instance="diag-1").recovered == []


def test_a_version_1_file_is_migrated_and_its_running_checks_are_closed(tmp_path: Path) -> None:
    db = tmp_path / "old.sqlite3"
    con = sqlite3.connect(db)
    con.executescript(
        """
        CREATE TABLE checks (check_id TEXT PRIMARY KEY, aid TEXT NOT NULL, kind TEXT NOT NULL,
            state TEXT NOT NULL, outcome TEXT, reason TEXT NOT NULL DEFAULT '',
            started_at TEXT NOT NULL, started_ts REAL NOT NULL, ended_at TEXT, ended_ts REAL,
            offset_m REAL, result_json TEXT, trace_z BLOB,
            trace_points INTEGER NOT NULL DEFAULT 0,
            trace_source_points INTEGER NOT NULL DEFAULT 0, record_version INTEGER NOT NULL);
        INSERT INTO checks (check_id, aid, kind, state, started_at, started_ts, record_version)
            VALUES ('old', 'press-7', 'homing', 'running', '2026-01-01T00:00:00.000Z', 1.7e9, 1);
        PRAGMA user_version = 1;
        """
    )
    con.close()
    with CheckStore(db, instance="diag-1") as s:
        assert s.recovered == ["old"]  # nobody recorded who ran it: this instance's to close
        rec = s.get("old")
        assert rec is not None and rec.instance is None and rec.outcome == "aborted"
        s.record_start("new", "press-7", "homing")
        assert s.get("new") is not None and s.get("new").instance == "diag-1"  # type: ignore[union-attr]
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 2
    con.close()


def test_a_spool_held_by_another_process_waits_for_it(tmp_path: Path) -> None:
    """Instances sharing one database share ``<db>.spool``: while one process replays (holds
    :meth:`Spool.locked` from take to drop), another's append waits, so the drop of the
    first cannot remove a record it never replayed."""
    path = tmp_path / "x.sqlite3.spool"
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys; from pathlib import Path; from service.engine.history import Spool\n"
         f"s = Spool(Path({str(path)!r}))\n"
         "s.append({'op': 'result', 'n': 1})\n"
         "with s.locked():\n"
         "    taken = s.take(); print('locked', flush=True); sys.stdin.readline()\n"
         "    s.drop(len(taken))\n"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )
    try:
        assert holder.stdout is not None and holder.stdin is not None
        assert holder.stdout.readline().strip() == "locked"
        done = threading.Event()
        mine = Spool(path)
        t = threading.Thread(target=lambda: (mine.append({"op": "result", "n": 2}), done.set()))
        t.start()
        assert not done.wait(0.5)  # blocked behind the other process's replay
        holder.stdin.write("go\n")
        holder.stdin.flush()
        assert done.wait(10.0)
        t.join()
        assert holder.wait(10.0) == 0
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
        for f in (holder.stdin, holder.stdout):
            if f is not None:
                f.close()
    assert [r["n"] for r in mine.take()] == [2]  # replayed 1 dropped, 2 kept
