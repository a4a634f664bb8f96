"""Merging the fleet's histories (:func:`service.engine.fleet_port.merge_pages`): newest
first across stores, each check once, the best account of a check stored twice."""

from __future__ import annotations

from typing import Any

from service.engine.fleet_port import merge_pages
from service.engine.store import QUEUED_STOPPED_REASON, STOPPED_REASON, CheckPage, CheckRecord


def rec(cid: str, started: str, *, state: str = "finished", outcome: str | None = "ok",
        reason: str = "", ended: str | None = None, instance: str = "diag-1",
        result: dict[str, Any] | None = None) -> CheckRecord:
    return CheckRecord(cid, "ax-00", "homing", state, outcome, reason,  # type: ignore[arg-type]
                       started, ended or (started if state == "finished" else None), None,
                       result, 0, 0, 1, instance)


def page(*items: CheckRecord, total: int | None = None) -> CheckPage:
    return CheckPage(list(items), total if total is not None else len(items), 50, 0)


def test_pages_interleave_newest_first_and_paginate() -> None:
    a = page(rec("a3", "2026-01-01T00:00:05Z"), rec("a1", "2026-01-01T00:00:01Z"))
    b = page(rec("b4", "2026-01-01T00:00:06Z"), rec("b2", "2026-01-01T00:00:02Z"))
    items, total = merge_pages([a, b], limit=3, offset=0)
    assert [r.check_id for r in items] == ["b4", "a3", "b2"] and total == 4
    items, total = merge_pages([a, b], limit=3, offset=3)
    assert [r.check_id for r in items] == ["a1"]


def test_a_check_stored_twice_is_shown_once_with_its_best_account() -> None:
    started = "2026-01-01T00:00:05Z"
    # the failover record (by another instance) beats the restart's stub of the dead one
    stub = rec("c", started, outcome="aborted", reason=STOPPED_REASON, instance="diag-2",
               ended="2026-01-01T00:01:00Z")
    failover = rec("c", started, outcome="aborted", reason="instance diag-2 went away …",
                   instance="diag-2", ended="2026-01-01T00:00:07Z",
                   result={"restore": {"recorded_by": "diag-1"}})
    for order in ([stub, failover], [failover, stub]):
        items, total = merge_pages([page(order[0]), page(order[1])], limit=10, offset=0)
        assert len(items) == 1 and items[0].reason.startswith("instance diag-2 went away")
        assert total == 1
    # finished beats running (a live copy that ended elsewhere)
    running = rec("d", started, state="running", outcome=None)
    done = rec("d", started, outcome="aborted", reason="actuator disappeared",
               ended="2026-01-01T00:00:09Z")
    items, _ = merge_pages([page(running), page(done)], limit=10, offset=0)
    assert items == [done]
    # two finished accounts: the later one (it ran again where it was taken over)
    cut_off = rec("e", started, outcome="aborted", reason="actuator disappeared",
                  ended="2026-01-01T00:00:06Z", instance="diag-2")
    ran = rec("e", started, outcome="ok", ended="2026-01-01T00:00:12Z", instance="diag-2")
    items, _ = merge_pages([page(ran), page(cut_off)], limit=10, offset=0)
    assert items == [ran]
    # a queued check handed over and run elsewhere beats the stub its old holder's restart
    # wrote (had the hand-over not reached its store)
    q_stub = rec("f", started, outcome="aborted", reason=QUEUED_STOPPED_REASON,
                 instance="diag-2", ended="2026-01-01T00:02:00Z")
    q_ran = rec("f", started, outcome="ok", ended="2026-01-01T00:00:20Z", instance="diag-1")
    for order in ([q_stub, q_ran], [q_ran, q_stub]):
        items, _ = merge_pages([page(order[0]), page(order[1])], limit=10, offset=0)
        assert items == [q_ran]
