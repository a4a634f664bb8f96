"""The History extension without a network: bus → SQLite on its own thread, and the waits
that let a reader see a finished check's record (``wait_recorded``, ``when_recorded``)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.core.results import CheckResult
from service.core.types import Outcome
from service.engine.events import (
    CheckFinished,
    CheckHandedOver,
    CheckQueued,
    CheckStarted,
    EventBus,
)
from service.engine.history import History
from service.settings import Settings

from ..support.fake_service import make_trace


class _Svc:
    """The parts of the service History uses."""

    def __init__(self) -> None:
        self.bus = EventBus()
        self.calibrations: dict[str, Any] = {}

    def set_calibration(self, aid: str, version: int | None, cal: Any) -> None:
        self.calibrations[aid] = (version, cal)

    def actuator_params(self, aid: str) -> None:
        return None


def _result(cid: str, outcome: str = "ok") -> CheckResult:
    return CheckResult(
        check_id=cid, aid="a", kind="homing", outcome=Outcome(outcome), reason="",
        y_hat_m=-0.004, uncertainty_m=1e-4, sensor_kind="incremental", sensor_value_m=-0.007,
        offset_m=0.003 if outcome == "ok" else None, residual_m=None, max_abs_force_n=20.0,
        max_displacement_m=0.0, duration_s=2.0, started_at="2026-12-15T08:00:00.000Z",
        ended_at="2026-12-15T08:00:02.000Z",
    )  # fmt: skip


@pytest.fixture
def history(tmp_path: Path) -> Iterator[tuple[History, _Svc]]:
    svc = _Svc()
    h = History(Settings(store={"path": tmp_path / "h.sqlite3"}))
    h.attach(svc)  # type: ignore[arg-type]
    h.start()
    try:
        yield h, svc
    finally:
        h.close()


def test_checks_are_recorded_from_the_bus(history: tuple[History, _Svc]) -> None:
    h, svc = history
    svc.bus.publish(CheckStarted("c1", "a", "homing", "2026-12-15T08:00:00.000Z"))
    assert h.flush()
    store = h.store
    assert store is not None
    rec = store.get("c1")
    assert rec is not None and rec.state == "running"
    svc.bus.publish(CheckFinished(_result("c1"), make_trace(50)))
    assert h.wait_recorded("c1", 10.0)
    rec = store.get("c1")
    assert rec is not None and rec.state == "finished" and rec.outcome == "ok"
    assert rec.offset_m == pytest.approx(0.003) and rec.trace_points == 50
    assert h.counts() == ({("homing", "ok"): 1}, 0)


def test_queued_checks_are_recorded_until_they_start_or_leave(
    history: tuple[History, _Svc],
) -> None:
    h, svc = history
    t = "2026-12-15T08:00:00.000Z"
    for cid in ("q1", "q2", "q3"):
        svc.bus.publish(CheckQueued(cid, "a", "homing", t, 0))
    # an accept is answered once its record is written (a crash cannot lose it then)
    assert h.wait_accepted("q3", 10.0) and not h.wait_accepted("never", 0.05)
    assert h.flush()
    store = h.store
    assert store is not None and store.queued_ids() == ["q1", "q2", "q3"]
    svc.bus.publish(CheckStarted("q1", "a", "homing", t))
    svc.bus.publish(CheckHandedOver("q2", "a", "diag-2"))
    assert h.flush()
    assert store.queued_ids() == ["q3"]
    assert store.get("q1") is not None and store.get("q2") is None


def test_a_reader_is_told_once_the_record_is_written(history: tuple[History, _Svc]) -> None:
    h, svc = history
    store = h.store
    assert store is not None
    seen: list[str | None] = []
    done = threading.Event()
    gate = threading.Event()
    h.hooks["recorded"].append(lambda ev: gate.wait(10.0))  # hold the writer after it wrote

    def tell() -> None:
        rec = store.get("c2")
        seen.append(rec.state if rec is not None else None)
        done.set()

    svc.bus.publish(CheckFinished(_result("c2", "aborted"), {}))
    h.when_recorded("c2", tell)  # registered while the write is held up
    assert not h.wait_recorded("c2", 0.05) and not done.is_set()
    gate.set()
    assert done.wait(10.0) and seen == ["finished"]
    assert h.wait_recorded("c2", 0.0)
    # once written, at once
    h.when_recorded("c2", lambda: seen.append("again"))
    assert seen == ["finished", "again"]


def test_closing_wakes_whoever_still_waits(tmp_path: Path) -> None:
    svc = _Svc()
    h = History(Settings(store={"path": tmp_path / "h.sqlite3"}))
    h.attach(svc)  # type: ignore[arg-type]
    called: list[int] = []
    h.when_recorded("never-finished", lambda: called.append(1))
    h.close()
    assert called == [1] and h.wait_recorded("never-finished", 0.0)
    h.when_recorded("later", lambda: called.append(2))
    assert called == [1, 2]
