"""No result lost, ever: an unwritable database sends results to a durable spool, readiness
says so, and the spool is replayed into the database once it takes writes again."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

import pytest

from service.core.check import CheckReport
from service.core.results import CheckResult
from service.core.types import Outcome
from service.engine.events import CheckFinished, CheckStarted, EventBus
from service.engine.history import History, Spool
from service.engine.store import CheckStore
from service.settings import Settings

T0 = "2026-12-15T08:00:00.000Z"


class _Svc:
    """What History needs of the service: a bus and set_calibration."""

    def __init__(self) -> None:
        self.bus = EventBus()
        self.calibrations: dict[str, Any] = {}

    def set_calibration(self, aid: str, version: int | None, cal: object) -> None:
        self.calibrations[aid] = (version, cal)


def _finished(i: int) -> CheckFinished:
    rep = CheckReport.aborted(f"c{i:03d}", "press-7", "homing", "incremental", "test")
    rep.outcome = Outcome.OK
    rep.reason = ""
    rep.y_hat_m, rep.uncertainty_m, rep.offset_m, rep.sensor_value_m = 0.01, 1e-4, 0.002, 0.008
    from datetime import UTC, datetime

    now = datetime(2026, 12, 15, 8, 0, i, tzinfo=UTC)
    res = CheckResult.from_report(rep, now, now)
    return CheckFinished(res, {"t": [0.0, 0.001, 0.002], "y_hat": [0.0, 0.005, 0.01]})


def _history(path: Path) -> tuple[History, _Svc]:
    h = History(Settings.model_validate({"store": {"path": str(path)}}))
    h.retry_s = 0.05
    svc = _Svc()
    h.attach(svc)  # type: ignore[arg-type]
    h.start()
    return h, svc


def _publish(svc: _Svc, i: int) -> None:
    svc.bus.publish(CheckStarted(f"c{i:03d}", "press-7", "homing", T0))
    svc.bus.publish(_finished(i))


def test_a_database_failing_mid_run_spools_then_replays(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "h.sqlite3"
    h, svc = _history(db)
    _publish(svc, 1)
    assert h.flush()
    assert h.store is not None and h.store.get("c001") is not None

    real = CheckStore.record_result

    def broken(self: CheckStore, *a: Any, **k: Any) -> Any:
        raise sqlite3.OperationalError("attempt to write a readonly database")

    monkeypatch.setattr(CheckStore, "record_result", broken)
    for i in range(2, 6):
        _publish(svc, i)
    assert h.flush()
    assert h.store.get("c005") is None or h.store.get("c005").state == "running"  # type: ignore[union-attr]
    assert len(h.spool) >= 4  # every result at least, on disk
    lines = [json.loads(x) for x in h.spool.path.read_text().splitlines()]
    assert {r["result"]["check_id"] for r in lines if r["op"] == "result"} >= {
        "c002", "c003", "c004", "c005"
    }
    assert h.problems() and "spool" in h.problems()[0]
    assert h.counts()[1] >= 4  # the metric counts what is unrecorded

    monkeypatch.setattr(CheckStore, "record_result", real)  # the database is back
    assert h.flush()
    assert len(h.spool) == 0 and not h.spool.path.exists()
    for i in range(1, 6):
        rec = h.store.get(f"c{i:03d}")
        assert rec is not None and rec.state == "finished" and rec.outcome == "ok"
        assert h.store.trace(f"c{i:03d}") is not None
    assert h.problems() == [] and h.counts()[1] == 0
    h.close()


def test_an_unwritable_database_at_start_up_runs_on_the_spool(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the database directory should be")
    h, svc = _history(blocker / "h.sqlite3")  # cannot be created, even as root
    assert h.store is None and h.store_error
    # the spool cannot go beside it either: readiness and the lost count say so
    _publish(svc, 1)
    assert h.flush()
    assert h.problems()
    h.close()


def test_the_spool_survives_a_restart_and_is_replayed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "h.sqlite3"
    h, svc = _history(db)
    monkeypatch.setattr(
        CheckStore,
        "record_result",
        lambda self, *a, **k: (_ for _ in ()).throw(sqlite3.OperationalError("disk I/O error")),
    )
    _publish(svc, 7)
    assert h.flush()
    h.close()
    assert len(Spool(db.with_name(db.name + ".spool"))) >= 1
    monkeypatch.undo()
    h2, _ = _history(db)
    assert h2.flush()
    assert h2.store is not None
    rec = h2.store.get("c007")
    assert rec is not None and rec.state == "finished"
    assert len(h2.spool) == 0
    h2.close()


def test_a_torn_last_spool_line_is_skipped(tmp_path: Path) -> None:
    sp = Spool(tmp_path / "x.spool")
    sp.append({"op": "start", "check_id": "a"})
    with open(sp.path, "ab") as f:
        f.write(b'{"op": "res')  # a crash mid-write
    assert [r["check_id"] for r in sp.take()] == ["a"]


def test_a_corrupt_database_at_start_up_spools_until_it_is_replaced(tmp_path: Path) -> None:
    db = tmp_path / "h.sqlite3"
    db.write_bytes(b"this is not a database" * 100)
    h, svc = _history(db)
    assert h.store is None and h.store_error
    _publish(svc, 3)
    assert h.flush()
    assert len(h.spool) == 2 and h.lost == 0  # the start and the result, on disk
    assert any("spool" in p for p in h.problems())
    db.unlink()  # an operator moves the bad file away
    assert h.flush()
    assert h.store is not None and len(h.spool) == 0
    rec = h.store.get("c003")
    assert rec is not None and rec.state == "finished"
    assert h.problems() == []
    h.close()
