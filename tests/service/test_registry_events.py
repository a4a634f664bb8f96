"""The engine's pure parts: the actuator registry and the event bus."""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from service.core.params import ActuatorParams, actuator_from_description
from service.core.results import Health
from service.engine.events import (
    HOOK_NAMES,
    ActuatorChanged,
    CalibrationChanged,
    CheckDriving,
    CheckFinished,
    CheckHandedOver,
    CheckQueued,
    CheckStarted,
    EventBus,
    HealthChanged,
    LiveUpdate,
)
from service.engine.health import INITIAL
from service.engine.registry import Registry


@pytest.fixture(scope="module")
def params() -> ActuatorParams:
    return actuator_from_description(describe(reference_bench()))


# ---------------------------------------------------------------- registry
def test_appearance_description_and_disappearance(params: ActuatorParams) -> None:
    reg = Registry()
    assert reg.get("a") is None and reg.status("a") is None and reg.statuses() == {}
    gen = reg.appeared("a")
    assert gen == 1 and reg.appeared("a") is None  # already present: nothing to fetch
    st = reg.status("a")
    assert st is not None and st.present and not st.described and st.sensor_kind is None
    assert st.health == INITIAL and st.active_check is None and st.latest is None
    rec = reg.described("a", gen, {"aid": "a"}, params, None, False)
    assert rec is not None and rec.fetched and rec.params is params
    st = reg.status("a")
    assert st is not None and st.described and st.sensor_kind == "incremental"
    assert st.description == {"aid": "a"}
    reg.get("a").active_check = "c-1"  # type: ignore[union-attr]
    assert reg.vanished("a") == "c-1"  # the check to abort
    assert reg.vanished("a") is None and reg.vanished("never") is None
    st = reg.status("a")
    assert st is not None and not st.present and st.described  # known, not present
    # it comes back: a new generation, described afresh
    assert reg.appeared("a") == 2
    st = reg.status("a")
    assert st is not None and st.present and not st.described and st.description is None


def test_an_outdated_description_is_discarded(params: ActuatorParams) -> None:
    reg = Registry()
    g1 = reg.appeared("a")
    assert g1 is not None
    reg.vanished("a")
    g2 = reg.appeared("a")
    assert g2 == g1 + 1
    assert reg.described("a", g1, {}, params, None, False) is None  # the old fetch
    assert not reg.get("a").fetched  # type: ignore[union-attr]
    reg.vanished("a")
    assert reg.described("a", g2, {}, params, None, False) is None  # gone meanwhile
    assert reg.described("nobody", 1, {}, params, None, False) is None


def test_a_transient_failure_is_fetched_again_on_request(params: ActuatorParams) -> None:
    reg = Registry()
    gen = reg.appeared("a")
    assert gen is not None
    assert reg.refetch("a") is None  # a fetch is running
    reg.described("a", gen, None, None, "no actuator description: timeout", True)
    st = reg.status("a")
    assert st is not None and st.description_error == "no actuator description: timeout"
    assert reg.refetch("a") == gen
    rec = reg.get("a")
    assert rec is not None and not rec.fetched and rec.description_error is None
    assert reg.refetch("a") is None  # once
    reg.described("a", gen, {}, params, None, False)
    assert reg.refetch("a") is None  # described: nothing to retry
    assert reg.refetch("nobody") is None


def test_health_is_published_on_change_or_when_never_sent() -> None:
    reg = Registry()
    reg.appeared("a")
    rec = reg.get("a")
    assert rec is not None and rec.health_sent == -math.inf
    assert reg.set_health("a", INITIAL, 1.0) is True  # never published: publish it
    assert reg.set_health("a", INITIAL, 2.0) is False
    h = Health("FAILURE", "x", "c")
    assert reg.set_health("a", h, 3.0) is True
    assert rec.health == h and rec.health_sent == 3.0
    assert reg.set_health("nobody", h, 4.0) is False


def test_statuses_are_sorted_snapshots(params: ActuatorParams) -> None:
    reg = Registry()
    for aid in ("b", "a", "c"):
        reg.appeared(aid)
    snap = reg.statuses()
    assert list(snap) == ["a", "b", "c"]
    reg.vanished("a")
    assert snap["a"].present and not reg.statuses()["a"].present  # frozen copies
    assert {r.aid for r in reg.records()} == {"a", "b", "c"}


def test_waiting_for_an_actuator(params: ActuatorParams) -> None:
    reg = Registry()
    assert reg.wait_actuator("a", 0.0) is False
    assert reg.wait_actuator("a", 0.0, present=False) is True  # never seen: absent
    result: dict[str, bool] = {}
    ready = threading.Event()

    def waiter() -> None:
        ready.set()
        result["described"] = reg.wait_actuator("a", 10.0)

    th = threading.Thread(target=waiter)
    th.start()
    ready.wait(5.0)
    gen = reg.appeared("a")
    assert gen is not None
    assert reg.wait_actuator("a", 0.0, described=False) is True
    assert reg.wait_actuator("a", 0.0) is False  # present, not described yet
    reg.described("a", gen, {}, params, None, False)
    th.join(10.0)
    assert result == {"described": True}
    assert reg.wait_actuator("a", 0.0, present=False) is False
    reg.vanished("a")
    assert reg.wait_actuator("a", 0.0, present=False) is True
    flag: list[int] = []
    assert reg.wait_for(lambda: bool(flag), 0.0) is False
    flag.append(1)
    assert reg.wait_for(lambda: bool(flag), 0.0) is True


# --------------------------------------------------------------- event bus
def _live(cid: str = "c") -> LiveUpdate:
    return LiveUpdate(cid, "a", 1.5, -0.004, 0.8, 3.2, 2.5e5, "excite")


def test_every_event_type_has_its_hook_list() -> None:
    bus = EventBus()
    assert set(bus.hooks) == set(HOOK_NAMES.values())
    events: list[Any] = [
        CheckQueued("c", "a", "homing", "t", 0),
        CheckHandedOver("c", "a", "diag-2"),
        CheckStarted("c", "a", "homing", "t"),
        CheckDriving("c", "a"),
        _live(),
        CheckFinished(None, {}),  # type: ignore[arg-type]  # the bus does not look inside
        HealthChanged("a", INITIAL),
        ActuatorChanged("a", True, False),
        CalibrationChanged("a", 1, {"ratio_error": 0.01}, "self-calibration"),
    ]
    got: dict[str, list[Any]] = {name: [] for name in bus.hooks}
    for name in bus.hooks:
        bus.subscribe(name, got[name].append)
    for ev in events:
        bus.publish(ev)
    assert {name: [type(e) for e in evs] for name, evs in got.items()} == {
        HOOK_NAMES[type(e)]: [type(e)] for e in events
    }
    with pytest.raises(KeyError, match="no event 'nothing'"):
        bus.subscribe("nothing", print)


def test_hooks_run_in_order_and_a_failing_one_does_not_stop_the_others(
    caplog: pytest.LogCaptureFixture,
) -> None:
    bus = EventBus()
    calls: list[str] = []

    def bad(ev: LiveUpdate) -> None:
        calls.append("bad")
        raise RuntimeError("boom")

    bus.subscribe("live", lambda ev: calls.append("first"))
    bus.subscribe("live", bad)
    un = bus.subscribe("live", lambda ev: calls.append(f"last {ev.check_id}"))
    with caplog.at_level(logging.ERROR, logger="service.engine.events"):
        bus.publish(_live("c-1"))
    assert calls == ["first", "bad", "last c-1"]
    assert "live hook" in caplog.text and "boom" in caplog.text
    un()
    un()  # twice is harmless
    calls.clear()
    bus.publish(_live())
    assert calls == ["first", "bad"]


def test_a_hook_added_while_publishing_sees_the_next_event_only() -> None:
    bus = EventBus()
    seen: list[str] = []

    def adder(ev: LiveUpdate) -> None:
        seen.append(f"adder {ev.check_id}")
        if ev.check_id == "1":
            bus.subscribe("live", lambda e: seen.append(f"late {e.check_id}"))

    bus.subscribe("live", adder)
    bus.publish(_live("1"))
    bus.publish(_live("2"))
    assert seen == ["adder 1", "adder 2", "late 2"]


def test_live_update_payload_is_protocols() -> None:
    assert _live().to_json() == {
        "check_id": "c",
        "t": 1.5,
        "y_hat": -0.004,
        "criterion": 0.8,
        "force_n": 3.2,
        "p_t": 2.5e5,
        "phase": "excite",
    }
