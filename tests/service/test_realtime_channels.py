"""The real-time loop's channels on a real service, fed by a plant the test plays.

A :class:`~service.engine.service.StandstillService` listens on loopback; the test's
own session is the plant adapter (liveliness token, ``info`` queryable, publishers on
``pressure``/``position``/``window``). The loop is held between its steps
(``step_hook``), so each test decides exactly what one drain of the check's Zenoh
channels finds: a batch of samples that piled up, side events that overtook the
pressure stream, payloads every receiver must drop. No sleeps: the test waits on the
window request, on a marker published after each batch, and on the loop's steps.

These replace the tests of the removed ``ZenohLink`` (one thread and queue per
check): the same duties now sit in :class:`~service.engine.zenoh_link.ZenohChannels`
(decode, drop, count) and :class:`~service.engine.driver.CheckDriver` (plant-time
order, the newest command of a batch).
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
import zenoh

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from service.core.results import CheckResult
from service.core.types import Outcome
from service.engine.events import CheckFinished
from service.engine.service import StandstillService
from service.settings import Settings

from ..support.zenoh_util import Collector, free_port, peer_config

pytestmark = pytest.mark.zenoh

T0 = 100.0  # the plant's clock at the first sample
DT = 1e-3  # the reference bench samples at 1 kHz
P = 1.2e5  # chamber pressures (vented enough for a baseline, well in range)
_aids = itertools.count(1)


class Gate:
    """Holds the real-time loop after a step (the service's ``step_hook``)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._passes: int | None = None  # None: open
        self._waiting = False
        self.fail_for: str | None = None  # a check id whose next step raises (a bug)
        self.only: str | None = None  # hold after this check's steps alone (None: any)

    def hook(self, driver: object) -> None:
        cid = getattr(driver, "check_id", None)
        if self.fail_for is not None and cid == self.fail_for:
            self.fail_for = None
            raise RuntimeError("injected bug in a check's step")
        if self.only is not None and cid != self.only:
            return
        with self._cond:
            while self._passes == 0:
                self._waiting = True
                self._cond.notify_all()
                if not self._cond.wait(20.0):
                    break  # never hang the service: the test fails on its own asserts
            self._waiting = False
            if self._passes is not None and self._passes > 0:
                self._passes -= 1

    def close(self) -> None:
        with self._cond:
            self._passes = 0

    def wait_held(self, timeout_s: float = 10.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._waiting, timeout_s)

    def step(self, timeout_s: float = 10.0) -> bool:
        """Let the loop take one step, and wait until it is held again."""
        with self._cond:
            self._passes, self._waiting = 1, False
            self._cond.notify_all()
            return self._cond.wait_for(lambda: self._waiting and self._passes == 0, timeout_s)

    def open(self) -> None:
        with self._cond:
            self._passes = None
            self._cond.notify_all()


@dataclass
class Rig:
    svc: StandstillService
    plant: zenoh.Session
    gate: Gate
    finished: dict[str, CheckFinished] = field(default_factory=dict)
    ended: threading.Condition = field(default_factory=threading.Condition)

    def on_finished(self, ev: CheckFinished) -> None:
        with self.ended:
            self.finished[ev.result.check_id] = ev
            self.ended.notify_all()

    def wait_finished(self, cid: str, timeout_s: float = 20.0) -> CheckFinished:
        with self.ended:
            assert self.ended.wait_for(lambda: cid in self.finished, timeout_s), "no end"
            return self.finished[cid]


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    port = free_port()
    gate = Gate()
    settings = Settings(
        instance="rt-channels",
        check={"window_timeout_s": 20.0, "silence_timeout_s": 20.0},
        engine={"ramp_s": 0.0},  # two checks at once take the loop without waiting
    )
    with (
        StandstillService(settings, peer_config(listen=[port]), step_hook=gate.hook) as svc,
        zenoh.open(peer_config(connect=[port])) as plant,
    ):
        r = Rig(svc, plant, gate)
        svc.bus.subscribe("check_finished", r.on_finished)
        try:
            yield r
        finally:
            gate.open()


class FakePlant:
    """One actuator of PROTOCOL.md, played by the test on its own session."""

    def __init__(self, rig: Rig, aid: str) -> None:
        self.rig, self.aid = rig, aid
        s = rig.plant
        desc = json.dumps({**describe(reference_bench()), "aid": aid})
        self.requested = threading.Event()
        self._decls: list[Any] = [
            s.declare_queryable(f"plant/{aid}/info", lambda q: q.reply(q.key_expr, desc)),
            s.declare_subscriber(
                f"plant/{aid}/window/request", lambda _: self.requested.set()
            ),
        ]
        self.pubs = {k: s.declare_publisher(f"plant/{aid}/{k}") for k in
                     ("pressure", "position", "window")}  # fmt: skip
        self.valves = Collector(s, f"plant/{aid}/valves")
        self.releases = Collector(s, f"plant/{aid}/valves/release")
        self._markers = itertools.count()
        self._token = s.liveliness().declare_token(f"plant/{aid}")

    def start(self) -> str:
        """Start a homing with the loop held, once its channels are subscribed."""
        rig = self.rig
        assert rig.svc.wait_actuator(self.aid, 20.0), "the service did not describe the plant"
        rig.gate.close()
        cid = rig.svc.start_check(self.aid, "homing")
        assert self.requested.wait(10.0), "no window request"
        assert rig.gate.wait_held(), "the loop did not take the check"
        for pub in self.pubs.values():
            _wait_matching(pub)
        return cid

    # ------------------------------------------------------------- publishing
    def put(self, key: str, payload: bytes) -> None:
        self.pubs[key].put(payload)

    def pressure(self, k: int, t: float | None = None, seq: int | None = None) -> None:
        t = T0 + k * DT if t is None else t
        self.put("pressure", json.dumps(
            {"t": t, "seq": k if seq is None else seq, "p_p": P, "p_n": P}).encode())  # fmt: skip

    def position(self, t: float, value: float) -> None:
        self.put("position", json.dumps({"t": t, "kind": "incremental", "value": value}).encode())

    def window(self, t: float, granted: bool) -> None:
        self.put("window", json.dumps({"t": t, "granted": granted}).encode())

    def delivered(self, timeout_s: float = 10.0) -> None:
        """Wait until the service's session has received everything published so far."""
        got = threading.Event()
        key = f"test/marker/{self.aid}/{next(self._markers)}"
        sub = self.rig.svc.session.declare_subscriber(key, lambda _: got.set())
        try:
            _wait_matching_key(self.rig.plant, key)
            # same session, same priority: the marker travels behind the data
            self.rig.plant.put(key, b"{}")
            assert got.wait(timeout_s), "the marker did not arrive"
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]

    def batch(self) -> None:
        """Let the loop drain what was published, in one step."""
        self.delivered()
        assert self.rig.gate.step(), "the loop did not step"

    def end(self, cid: str, t: float) -> CheckFinished:
        """Revoke the window (twice: a lone revocation is not believed, issue 11); let the
        loop run; the check's end."""
        self.window(t, False)
        self.window(t + 1e-4, False)
        self.delivered()
        self.rig.gate.open()
        ev = self.rig.wait_finished(cid)
        assert self.rig.svc.wait_result(cid, 1.0) == ev.result
        return ev

    def close(self) -> None:
        self._token.undeclare()  # type: ignore[no-untyped-call]
        self.valves.close()
        self.releases.close()
        for d in [*self._decls, *self.pubs.values()]:
            d.undeclare()


def _wait_matching(pub: zenoh.Publisher, timeout_s: float = 10.0) -> None:
    matched = threading.Event()
    listener = pub.declare_matching_listener(
        lambda status: matched.set() if status.matching else None
    )
    try:
        if pub.matching_status.matching:
            matched.set()
        assert matched.wait(timeout_s), f"no subscriber on {pub.key_expr}"
    finally:
        listener.undeclare()  # type: ignore[no-untyped-call]


def _wait_matching_key(session: zenoh.Session, key: str) -> None:
    pub = session.declare_publisher(key)
    try:
        _wait_matching(pub)
    finally:
        pub.undeclare()  # type: ignore[no-untyped-call]


@pytest.fixture
def plant(rig: Rig) -> Iterator[FakePlant]:
    p = FakePlant(rig, f"fake-{next(_aids)}")
    try:
        yield p
    finally:
        rig.gate.open()
        p.close()


def _grant(plant: FakePlant) -> None:
    plant.position(T0, 0.010)
    plant.window(T0 + 0.0002, True)


# ---------------------------------------------------------------- the tests
def test_a_batch_is_fed_in_plant_time_order_and_only_its_newest_command_is_sent(
    plant: FakePlant,
) -> None:
    cid = plant.start()
    # the position stream overtakes the pressure stream, out of order itself (steps of
    # 2 µm: within motion_threshold_m, so the baseline believes each)
    plant.position(T0 + 4.5 * DT, 0.010004)
    plant.position(T0 + 2.5 * DT, 0.010002)
    plant.position(T0 - 0.5 * DT, 0.010)  # before the grant, the reference's first half
    _grant(plant)
    for k in range(1, 7):
        plant.pressure(k)
    plant.batch()
    # one command, answering the newest sample of the batch
    cmds = plant.valves.wait_for(lambda key, o: True, 10.0)
    assert cmds is not None and cmds["seq"] == 6 and cmds["t"] == T0 + 6 * DT
    ev = plant.end(cid, T0 + 6.5 * DT)
    r = ev.result
    assert r.outcome is Outcome.ABORTED and r.reason == "window revoked by the plant"
    assert [o["seq"] for o in plant.valves.matching(lambda k, o: True)] == [6]
    tr = ev.trace
    assert tr["t"] == pytest.approx([T0 + k * DT for k in range(1, 7)])
    # each sample saw the position of its own plant time
    assert list(tr["position"]) == [0.010, 0.010, 0.010002, 0.010002, 0.010004, 0.010004]
    c = r.counters
    assert c["samples"] == 6 and c["link_pressure"] == 6
    assert c["link_commands_sent"] == 1 and c["link_commands_superseded"] == 5
    assert c["link_max_batch"] == 6 and c["link_position"] == 4 and c["link_window"] == 3
    assert r.dropped == {}
    rel = plant.releases.wait_for(lambda k, o: o.get("check_id") == cid, 10.0)
    assert rel is not None and rel["reason"] == "window revoked by the plant"


def test_malformed_and_oversized_payloads_are_dropped_and_counted(
    rig: Rig, plant: FakePlant
) -> None:
    before = rig.svc.drops.snapshot()
    cid = plant.start()
    _grant(plant)
    bad = {
        "pressure": [
            b"\x00garbage",
            b"[1, 2, 3]",
            b'{"t": NaN, "seq": 1, "p_p": 1e5, "p_n": 1e5}',
            b'{"t": 100.0005, "p_p": 1e5, "p_n": 1e5}',
            b'{"t": 100.0005, "seq": 1, "p_p": 6.0e6, "p_n": 1e5}',
            b'{"t": 100.0005, "seq": 1, "p_p": 1e5, "p_n": 1e5, "pad": "'
            + b"x" * 5000 + b'"}',
        ],
        "position": [
            b"{",
            b'{"t": 100.0, "kind": "relative", "value": 0.0}',
            b'{"t": 100.0, "kind": "incremental", "value": NaN}',
            b'{"t": 100.0, "kind": "incremental", "value": 0.0, "pad": "' + b"y" * 5000 + b'"}',
        ],
        "window": [
            b'{"t": 100.0, "granted": "yes"}',
            b'{"granted": false}',
            b"null",
        ],
    }
    for k in range(1, 5):
        plant.pressure(k)
        for key, payloads in bad.items():
            if k - 1 < len(payloads):
                plant.put(key, payloads[k - 1])
    for key, payloads in bad.items():
        for raw in payloads[4:]:
            plant.put(key, raw)
    plant.rig.plant.delete(f"plant/{plant.aid}/pressure")  # not a PUT
    plant.batch()
    ev = plant.end(cid, T0 + 4.5 * DT)
    r: CheckResult = ev.result
    p, pos, win = (f"plant/{plant.aid}/{k}" for k in ("pressure", "position", "window"))
    big = len(bad["pressure"][5])
    assert dict(r.dropped) == {
        f"{p}|not UTF-8 JSON": 1,
        f"{p}|not a JSON object but list": 1,
        f"{p}|field 't' is not finite": 1,
        f"{p}|missing field 'seq'": 1,
        f"{p}|field 'p_p' = 6000000.0 outside [0.0, 5000000.0]": 1,
        f"{p}|payload of {big} bytes is too large": 1,
        f"{p}|not a PUT sample": 1,
        f"{pos}|not UTF-8 JSON": 1,
        f"{pos}|field 'kind' must be 'incremental' or 'absolute'": 1,
        f"{pos}|field 'value' is not finite": 1,
        f"{pos}|payload of {len(bad['position'][3])} bytes is too large": 1,
        f"{win}|field 'granted' must be a boolean": 1,
        f"{win}|missing field 't'": 1,
        f"{win}|not a JSON object but NoneType": 1,
    }
    # the genuine samples all reached the check, and nothing dropped was answered
    assert r.counters["samples"] == 4 and r.counters["link_pressure"] == 4
    assert [o["seq"] for o in plant.valves.matching(lambda k, o: True)] == [4]
    # the service counts every check's drops (``/metrics``)
    after = rig.svc.drops.snapshot()
    assert {k: after.get(k, 0) - before.get(k, 0) for k in r.dropped} == dict(r.dropped)


def test_out_of_order_pressure_samples_are_dropped_by_the_check(plant: FakePlant) -> None:
    cid = plant.start()
    _grant(plant)
    for k in range(1, 5):
        plant.pressure(k)
    plant.pressure(2)  # a duplicate
    plant.pressure(3, t=T0 + 3.5 * DT, seq=3)  # a taken seq, another time: a second source
    plant.pressure(5)
    plant.batch()
    cmd = plant.valves.wait_for(lambda k, o: True, 10.0)
    assert cmd is not None and cmd["seq"] == 5
    ev = plant.end(cid, T0 + 5.5 * DT)
    c = ev.result.counters
    assert c["samples"] == 5 and c["dropped_out_of_order"] == 1
    assert c["conflicting_samples"] == 1
    assert ev.trace["t"] == pytest.approx([T0 + k * DT for k in range(1, 6)])


def test_a_stale_replayed_sample_does_not_make_the_command_late(plant: FakePlant) -> None:
    """A sample from 50 ms ago (replayed, or the plant's queue) ends the batch; the check
    drops it (its seq was taken with another time: counted as conflicting); the command
    answers sample 4 on time and must go out."""
    cid = plant.start()
    _grant(plant)
    for k in range(1, 5):
        plant.pressure(k)
    plant.pressure(1, t=T0 + 4 * DT - 0.05, seq=1)
    plant.batch()
    ev = plant.end(cid, T0 + 4.5 * DT)
    assert ev.result.counters["conflicting_samples"] == 1
    assert ev.result.reason == "window revoked by the plant", ev.result.reason
    assert [o["seq"] for o in plant.valves.matching(lambda k, o: True)] == [4]


def test_a_dropped_sample_does_not_move_the_plant_clock(plant: FakePlant) -> None:
    """A forged sample 30 ms in the future with a taken seq: the check drops it (counted as
    conflicting); the genuine samples after it are on time and must be answered."""
    cid = plant.start()
    _grant(plant)
    for k in range(1, 5):
        plant.pressure(k)
    plant.pressure(4, t=T0 + 4 * DT + 0.030, seq=4)
    for k in (5, 6):
        plant.pressure(k)
    plant.batch()
    ev = plant.end(cid, T0 + 6.5 * DT)
    assert ev.result.counters["conflicting_samples"] == 1
    assert ev.result.reason == "window revoked by the plant", ev.result.reason
    assert [o["seq"] for o in plant.valves.matching(lambda k, o: True)] == [6]


def test_a_bug_in_one_checks_step_ends_that_check_and_the_loop_runs_on(
    rig: Rig, plant: FakePlant
) -> None:
    """An unexpected exception in a check's step: that check is released at once and
    reported aborted (never ok), and the loop goes on stepping the other checks."""
    cid = plant.start()
    _grant(plant)
    for k in range(1, 4):
        plant.pressure(k)
    rig.gate.fail_for = cid
    plant.delivered()
    rig.gate.open()
    ev = rig.wait_finished(cid)
    r = ev.result
    assert r.outcome is Outcome.ABORTED
    assert r.reason == "internal error: RuntimeError: injected bug in a check's step"
    rel = plant.releases.wait_for(lambda k, o: o.get("check_id") == cid, 10.0)
    assert rel is not None and rel["reason"].startswith("internal error")
    assert rig.svc.wait_result(cid, 5.0) == r
    # the loop is alive: a second check on another actuator is taken and stepped
    other = FakePlant(rig, f"fake-{next(_aids)}")
    try:
        cid2 = other.start()
        _grant(other)
        for k in range(1, 4):
            other.pressure(k)
        other.batch()
        cmd = other.valves.wait_for(lambda k, o: True, 10.0)
        assert cmd is not None and cmd["seq"] == 3
        assert other.end(cid2, T0 + 3.5 * DT).result.reason == "window revoked by the plant"
    finally:
        rig.gate.open()
        other.close()


def test_a_check_stepped_after_a_slow_neighbour_reads_its_own_clock(
    rig: Rig, plant: FakePlant
) -> None:
    """Two checks in one loop iteration: the second one's samples may arrive while the
    first one steps (a stall there). Its lateness is read against the clock at its own
    drain, never a time read before it: an early-looking sample would set the floor too
    low, and every later command would read as too late (an overload abort with the loop
    on time: the demo's cyl-drifted, 219 commands too late, 1 sent)."""
    stall_s = 0.3
    cid_a = plant.start()  # held after the first check's step
    _grant(plant)  # a runs too, on no samples: its step is the stall's place
    other = FakePlant(rig, f"fake-{next(_aids)}")
    try:
        rig.gate.only = cid_a  # the second check steps freely, after the first
        assert rig.svc.wait_actuator(other.aid, 20.0)
        cid_b = rig.svc.start_check(other.aid, "homing")
        deadline = time.monotonic() + 20.0
        while not other.requested.is_set():  # one loop iteration per step, until b runs
            assert time.monotonic() < deadline, "the second check never entered the loop"
            assert rig.gate.step()
        for pub in other.pubs.values():
            _wait_matching(pub)
        # held after a, in an iteration whose clock was read before this stall
        time.sleep(stall_s)  # the stall is the point: a slow neighbour's step
        _grant(other)
        for k in range(1, 4):
            other.pressure(k)
        other.batch()  # b drains them in that same iteration, after a
        # from here the plant's clock goes on with the wall's: samples on time
        for k in range(4, 7):
            other.pressure(k)
        other.batch()
        rig.gate.only = None
        r = other.end(cid_b, T0 + 6.5 * DT).result
        c = r.counters
        assert r.reason == "window revoked by the plant" and c["link_pressure"] == 6, c
        # on time: far below the stall (a clock read before it gave the stall as lateness)
        assert c["link_lateness_max_us"] < 0.5 * stall_s * 1e6, c
        assert plant.end(cid_a, T0 + DT).result.reason == "window revoked by the plant"
    finally:
        rig.gate.only = None
        rig.gate.open()
        other.close()


def test_a_loop_that_stops_turning_has_its_checks_ended(rig: Rig, plant: FakePlant) -> None:
    """The loop is held inside a step (a call that never returns) past its ``wedged_s``:
    the check ends aborted with the reason and the service reads not-ready; once the loop
    turns again, what it says of that check changes nothing, and readiness comes back."""
    from service.engine.local_port import LocalPort

    port = LocalPort(rig.svc)
    cid = plant.start()  # the loop is held after its first step of the check
    _grant(plant)
    for k in range(1, 4):
        plant.pressure(k)
    plant.delivered()
    ev = rig.wait_finished(cid, 15.0)
    r = ev.result
    assert r.outcome is Outcome.ABORTED and r.offset_m is None
    assert r.reason.startswith("internal error: the real-time loop has not turned for"), r.reason
    ready = port.readiness()
    assert not ready.ready
    assert any(x.startswith("the real-time loop has not turned") for x in ready.reasons)
    # the loop turns again; the plant revokes: the driver ends the check its own way and
    # releases, which changes nothing
    ev2 = plant.end(cid, T0 + 4 * DT)
    assert ev2 is ev
    rel = plant.releases.wait_for(lambda k, o: o.get("check_id") == cid, 10.0)
    assert rel is not None
    assert rig.svc.wait_result(cid, 5.0) == r
    deadline = time.monotonic() + 10.0
    while not port.readiness().ready and time.monotonic() < deadline:
        time.sleep(0.05)
    assert port.readiness().ready, port.readiness().reasons
