"""The check lifecycle without a network: refusals, admission, the queue, results, health.

The real-time loop is a fake :class:`~service.engine.lifecycle.LoopPort` that keeps the
jobs it is given; the test plays the loop's part by handing the lifecycle the events the
loop would send (:class:`SlotDrove`, :class:`SlotFinished`, :class:`LoadReport`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from service.core.calibration import Calibration
from service.core.check import CheckReport
from service.core.errors import (
    ActuatorAbsent,
    CheckBusy,
    CheckNotApplicable,
    ServiceUnavailable,
    UnknownActuator,
)
from service.core.params import ActuatorParams, actuator_from_description
from service.core.presets import preset
from service.core.types import Outcome
from service.engine.events import CheckFinished, CheckQueued, CheckStarted, EventBus
from service.engine.health import HealthPolicy
from service.engine.lifecycle import Admission, Lifecycle
from service.engine.realtime import CheckJob, LiveSample, LoadReport, SlotDrove, SlotFinished
from service.engine.registry import Registry

CONFIG = preset("project", "eq58")


@pytest.fixture(scope="module")
def description() -> dict[str, Any]:
    return describe(reference_bench())


@pytest.fixture(scope="module")
def incremental(description: dict[str, Any]) -> ActuatorParams:
    return actuator_from_description(description)


@pytest.fixture(scope="module")
def absolute(description: dict[str, Any]) -> ActuatorParams:
    d = {**description, "position_sensor": {"kind": "absolute", "resolution_m": 1e-6}}
    return actuator_from_description(d)


@dataclass
class FakeLoop:
    """The loop port: jobs and cancels as they come; ``lc`` finishes cancelled checks."""

    jobs: list[CheckJob] = field(default_factory=list)
    cancels: list[tuple[str, str, bool]] = field(default_factory=list)
    lc: Lifecycle | None = None
    finish_on_cancel: bool = False

    def submit(self, job: CheckJob) -> None:
        self.jobs.append(job)

    def submit_cancel(self, check_id: str, reason: str, restore: bool = True) -> None:
        self.cancels.append((check_id, reason, restore))
        if self.finish_on_cancel and self.lc is not None:
            job = next(j for j in self.jobs if j.check_id == check_id)
            self.lc.on_engine_event(finished(job, Outcome.ABORTED, reason))

    def ids(self) -> list[str]:
        return [j.check_id for j in self.jobs]


@dataclass
class Env:
    registry: Registry
    loop: FakeLoop
    lc: Lifecycle
    events: list[Any]
    params: dict[str, ActuatorParams]

    def add(self, aid: str, params: ActuatorParams | None, error: str | None = None,
            transient: bool = False) -> None:  # fmt: skip
        gen = self.registry.appeared(aid)
        assert gen is not None
        if params is not None or error is not None:
            self.registry.described(aid, gen, {"aid": aid}, params, error, transient)

    def of(self, kind: type) -> list[Any]:
        return [e for e in self.events if isinstance(e, kind)]


def make_env(
    incremental: ActuatorParams, absolute: ActuatorParams, now: list[float] | None = None,
    **adm: Any,
) -> Env:
    """``now``: the lifecycle's clock (a one-element list the test moves)."""
    now = now if now is not None else [0.0]
    reg = Registry()
    loop = FakeLoop()
    bus = EventBus()
    events: list[Any] = []
    for name in bus.hooks:
        bus.subscribe(name, events.append)
    lc = Lifecycle(
        reg,
        loop,
        bus,
        "inst-1",
        CONFIG,
        {"window_timeout_s": 1.5, "silence_timeout_s": 0.3, "window_duration_s": 12.0},
        Admission(**{"max_active": 2, "max_queued": 3, "ramp_s": 0.0, **adm}),
        HealthPolicy(maintenance_after_aborts=2),
        clock=lambda: now[0],
    )
    loop.lc = lc
    return Env(reg, loop, lc, events, {"inc": incremental, "abs": absolute})


@pytest.fixture
def env(incremental: ActuatorParams, absolute: ActuatorParams) -> Iterator[Env]:
    e = make_env(incremental, absolute)
    for aid in ("h1", "h2", "h3", "h4", "h5"):
        e.add(aid, incremental)
    e.add("s1", absolute)
    yield e


def report(job: CheckJob, outcome: Outcome, reason: str = "") -> CheckReport:
    ok = outcome is not Outcome.ABORTED
    homing = job.kind == "homing"
    return CheckReport(
        check_id=job.check_id,
        aid=job.aid,
        kind=job.kind,
        outcome=outcome,
        reason=reason,
        y_hat_m=-0.004 if ok else None,
        uncertainty_m=1e-4 if ok else None,
        sensor_kind=job.params.position_sensor.kind,
        sensor_value_m=-0.0072,
        offset_m=0.0032 if homing and ok else None,
        residual_m=None if homing else 2e-3,
        max_abs_force_n=25.0,
        max_displacement_m=0.0,
        duration_s=3.0,
        converged_at_s=1.2 if ok else None,
        counters={"samples": 3000},
        trace={"t": [0.0, 0.001], "p_p": [1e5, 1e5]},
    )


def finished(job: CheckJob, outcome: Outcome = Outcome.OK, reason: str = "",
             dropped: dict[str, int] | None = None) -> SlotFinished:  # fmt: skip
    return SlotFinished(job.check_id, job.aid, report(job, outcome, reason),
                        {"pressure": 3000, "commands_sent": 2990}, dropped or {})  # fmt: skip


def job_of(env: Env, check_id: str) -> CheckJob:
    return next(j for j in env.loop.jobs if j.check_id == check_id)


# ---------------------------------------------------------------- refusals
def test_refusals_one_type_per_reason(env: Env, absolute: ActuatorParams) -> None:
    lc = env.lc
    with pytest.raises(CheckNotApplicable) as e:
        lc.request("h1", "calibrate")
    assert e.value.code == "bad_kind"
    with pytest.raises(CheckNotApplicable) as e:
        lc.request("a/b", "homing")
    assert e.value.code == "bad_aid"
    with pytest.raises(UnknownActuator) as e:
        lc.request("nobody", "homing")
    assert e.value.code == "unknown_actuator" and e.value.details == {"aid": "nobody"}
    with pytest.raises(CheckNotApplicable) as e:
        lc.request("h1", "self_check")
    assert e.value.code == "wrong_sensor" and "incremental" in e.value.message
    with pytest.raises(CheckNotApplicable) as e:
        lc.request("s1", "homing")
    assert e.value.code == "wrong_sensor"
    env.add("bad", None, "bad actuator description: no valves")
    with pytest.raises(CheckNotApplicable) as e:
        lc.request("bad", "homing")
    assert e.value.code == "bad_description" and "no valves" in e.value.message
    env.registry.vanished("h5")
    with pytest.raises(ActuatorAbsent) as e:
        lc.request("h5", "homing")
    assert e.value.code == "absent"
    first = lc.request("h1", "homing")
    with pytest.raises(CheckBusy) as e:
        lc.request("h1", "homing")
    assert e.value.code == "busy" and e.value.details["check_id"] == first.check_id
    assert e.value.to_json()["error"] == "busy"
    # nothing refused reached the loop
    assert env.loop.ids() == [first.check_id]


def test_a_transient_description_failure_does_not_refuse(env: Env) -> None:
    env.add("far", None, "no actuator description: timeout", transient=True)
    rec = env.lc.request("far", "homing")
    assert rec.state == "queued" and env.loop.jobs == []  # waits for its description


# -------------------------------------------------------------- admission
def test_accepted_checks_start_while_there_is_room_then_queue(env: Env) -> None:
    lc = env.lc
    a = lc.request("h1", "homing", source="rest")
    assert a.state == "queued" and a.source == "rest"  # the snapshot of the request
    assert lc.get(a.check_id).state == "running"  # type: ignore[union-attr]
    (job,) = env.loop.jobs
    assert (job.check_id, job.aid, job.kind) == (a.check_id, "h1", "homing")
    assert job.params is env.params["inc"] and job.config is CONFIG
    assert (job.window_timeout_s, job.silence_timeout_s, job.window_duration_s) == (1.5, 0.3, 12.0)
    b = lc.request("h2", "homing")
    c = lc.request("h3", "homing")
    d = lc.request("s1", "self_check")
    assert env.loop.ids() == [a.check_id, b.check_id]  # max_active = 2
    assert [r.check_id for r in lc.queue()] == [c.check_id, d.check_id]
    assert lc.queue_position(c.check_id) == 0 and lc.queue_position(d.check_id) == 1
    assert lc.queue_position(a.check_id) is None and lc.running_count() == 2
    queued = [(e.check_id, e.position) for e in env.of(CheckQueued)]
    assert queued == [(a.check_id, 0), (b.check_id, 0), (c.check_id, 0), (d.check_id, 1)]
    assert [e.check_id for e in env.of(CheckStarted)] == [a.check_id, b.check_id]
    assert {r.check_id for r in lc.active()} == {a.check_id, b.check_id, c.check_id, d.check_id}
    assert lc.started_total == 2


def test_queue_capacity_is_refused_with_its_code(env: Env) -> None:
    for aid in ("h1", "h2", "h3", "h4", "h5"):
        env.lc.request(aid, "homing")
    assert len(env.lc.queue()) == 3  # max_queued
    with pytest.raises(ServiceUnavailable) as e:
        env.lc.request("s1", "self_check")
    assert e.value.code == "queue_full"


def test_a_finished_check_makes_room_for_the_next_in_the_queue(env: Env) -> None:
    lc = env.lc
    a, b, c, d = (lc.request(x, "homing").check_id for x in ("h1", "h2", "h3", "h4"))
    env.events.clear()
    lc.on_engine_event(finished(job_of(env, a), dropped={"plant/h1/pressure|not UTF-8 JSON": 2}))
    assert env.loop.ids() == [a, b, c]
    assert lc.get(c).state == "running" and lc.queue_position(d) == 0  # type: ignore[union-attr]
    # the one left in the queue is told its new place; the finished one went to the bus
    assert [(e.check_id, e.position) for e in env.of(CheckQueued)] == [(d, 0)]
    (fin,) = env.of(CheckFinished)
    r = fin.result
    assert r.check_id == a and r.outcome is Outcome.OK and r.offset_m == 0.0032
    assert r.service == "inst-1" and r.counters["link_pressure"] == 3000
    assert r.counters["samples"] == 3000 and r.dropped == {"plant/h1/pressure|not UTF-8 JSON": 2}
    assert fin.trace == {"t": [0.0, 0.001], "p_p": [1e5, 1e5]}
    assert lc.drops.snapshot() == {"plant/h1/pressure|not UTF-8 JSON": 2}
    assert lc.wait_result(a, 0.0) == r and lc.wait_result(b, 0.01) is None
    assert lc.finished_total == {("homing", "ok"): 1}
    status = env.registry.status("h1")
    assert status is not None and status.active_check is None and status.latest == r


def test_a_result_that_cannot_be_built_still_ends_the_check(
    env: Env, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The finished check's result fails to build (a defect): the check still ends,
    aborted with the reason, never ok; the actuator takes a new check."""
    lc = env.lc
    a = lc.request("h1", "homing").check_id

    def broken(self: Any, resolution_m: float | None) -> Any:
        raise OverflowError("cannot convert float infinity to integer")

    monkeypatch.setattr("service.core.results.CheckResult.with_counts", broken)
    lc.on_engine_event(finished(job_of(env, a)))
    monkeypatch.undo()
    (fin,) = env.of(CheckFinished)
    assert fin.result.outcome is Outcome.ABORTED and fin.result.offset_m is None
    assert fin.result.reason == "internal error: its result could not be built (OverflowError)"
    assert lc.request("h1", "homing").check_id != a


def test_checks_of_a_wedged_loop_are_ended_and_a_late_word_is_ignored(env: Env) -> None:
    """The loop stopped turning: its checks end aborted with the reason, the queue waits
    until the loop reports again, and what it says of the ended checks changes nothing."""
    lc = env.lc
    a, b, c = (lc.request(x, "homing").check_id for x in ("h1", "h2", "h3"))
    assert env.loop.ids() == [a, b]
    lc.end_wedged("internal error: the real-time loop has not turned for 6.0 s")
    ended = {e.result.check_id: e.result for e in env.of(CheckFinished)}
    assert set(ended) == {a, b}
    assert all(r.outcome is Outcome.ABORTED and "not turned" in r.reason for r in ended.values())
    assert lc.queue_position(c) == 0  # nothing goes into a loop that does not turn
    d = lc.request("h4", "homing").check_id
    assert env.loop.ids() == [a, b]
    lc.on_engine_event(finished(job_of(env, a)))  # the loop, late
    assert len(env.of(CheckFinished)) == 2
    assert lc.get(a).result.outcome is Outcome.ABORTED  # type: ignore[union-attr]
    lc.on_engine_event(LoadReport(0, 0.0, 0.0, 0.0, 0.0, 0.0))  # it turns again
    assert env.loop.ids() == [a, b, c, d]


def test_measured_cost_and_lateness_limit_admission(
    incremental: ActuatorParams, absolute: ActuatorParams
) -> None:
    env = make_env(incremental, absolute, max_active=10, max_queued=10)
    for i in range(6):
        env.add(f"a{i}", incremental)
    lc = env.lc
    # the loop measured 250 µs per sample: 1 kHz checks fill 75 % at three
    lc.on_engine_event(LoadReport(active=0, utilisation=0.0, cost_s_per_sample=2.5e-4,
                                  samples_per_s=1000.0, lateness_p99_s=0.0,
                                  lateness_max_s=0.0))  # fmt: skip
    ids = [lc.request(f"a{i}", "homing").check_id for i in range(5)]
    assert env.loop.ids() == ids[:3] and [r.check_id for r in lc.queue()] == ids[3:]
    # a loop that is not keeping real time takes nothing more, even with room
    lc.on_engine_event(finished(job_of(env, ids[0])))
    assert env.loop.ids() == ids[:4]
    lc.on_engine_event(LoadReport(active=3, utilisation=0.7, cost_s_per_sample=1e-5,
                                  samples_per_s=3000.0, lateness_p99_s=0.006,
                                  lateness_max_s=0.01))  # fmt: skip
    lc.on_engine_event(finished(job_of(env, ids[1])))
    assert env.loop.ids() == ids[:4] and lc.running_count() == 2
    # back in real time: the last one starts
    lc.on_engine_event(LoadReport(active=2, utilisation=0.2, cost_s_per_sample=1e-5,
                                  samples_per_s=2000.0, lateness_p99_s=0.0002,
                                  lateness_max_s=0.001))  # fmt: skip
    assert env.loop.ids() == ids and lc.last_load is not None
    # the cost admitted by is the worst of the recent reports: still 250 µs, so a fourth
    # 1 kHz check waits
    last = lc.request("a5", "homing").check_id
    assert lc.queue_position(last) == 0
    # a report over too few samples does not count (1 s per sample would admit none)
    lc.on_engine_event(LoadReport(active=3, utilisation=0.0, cost_s_per_sample=1.0,
                                  samples_per_s=10.0, lateness_p99_s=0.0,
                                  lateness_max_s=0.0))  # fmt: skip
    lc.on_engine_event(finished(job_of(env, ids[2])))
    assert env.loop.ids() == [*ids, last]


def test_a_burst_of_requests_ramps_up_one_check_per_ramp(
    incremental: ActuatorParams, absolute: ActuatorParams
) -> None:
    now = [100.0]
    env = make_env(incremental, absolute, now, max_active=10, max_queued=10, ramp_s=0.5)
    for i in range(4):
        env.add(f"a{i}", incremental)
    lc = env.lc
    ids = [lc.request(f"a{i}", "homing").check_id for i in range(4)]
    assert env.loop.ids() == ids[:1]  # an empty loop takes one at once, the rest wait

    def report() -> None:
        lc.on_engine_event(LoadReport(active=len(env.loop.ids()), utilisation=0.1,
                                      cost_s_per_sample=1e-5, samples_per_s=1000.0,
                                      lateness_p99_s=0.0, lateness_max_s=0.0,
                                      cpu_s_per_sample=2e-5))  # fmt: skip

    now[0] += 0.49
    report()
    assert env.loop.ids() == ids[:1]  # not yet: its load is being measured
    now[0] += 0.02
    report()
    assert env.loop.ids() == ids[:2]
    now[0] += 0.1
    report()
    assert env.loop.ids() == ids[:2]
    # the loop thread's own CPU per sample (its wake-ups) counts when above its wall time
    lc.on_engine_event(LoadReport(active=2, utilisation=0.1, cost_s_per_sample=1e-5,
                                  samples_per_s=2000.0, lateness_p99_s=0.0,
                                  lateness_max_s=0.0, cpu_s_per_sample=3e-4,
                                  loop_cpu_s_per_sample=2.6e-4))  # fmt: skip
    now[0] += 1.0
    report()
    assert env.loop.ids() == ids[:2]  # 2.6e-4 s × 3 kHz > 0.75: no room
    assert [r.check_id for r in lc.queue()] == ids[2:]


def test_the_process_cpu_is_weighed_against_the_cores_it_may_use(
    incremental: ActuatorParams, absolute: ActuatorParams
) -> None:
    """The loop has room, but the process's CPU (Zenoh's threads beside it) would not fit
    in ``cpu_cores``: the next check waits; with more cores it starts."""
    now = [100.0]
    env = make_env(incremental, absolute, now, max_active=10, max_queued=10, ramp_s=0.0,
                   cpu_cores=2.0)  # fmt: skip
    for i in range(3):
        env.add(f"a{i}", incremental)
    lc = env.lc
    ids = [lc.request("a0", "homing").check_id]
    # one running check: the loop 1e-4 s/sample (room for 7), the process 6e-4 s/sample
    lc.on_engine_event(LoadReport(active=1, utilisation=0.1, cost_s_per_sample=1e-4,
                                  samples_per_s=1000.0, lateness_p99_s=0.0,
                                  lateness_max_s=0.0, cpu_s_per_sample=6e-4,
                                  loop_cpu_s_per_sample=1e-4))  # fmt: skip
    ids.append(lc.request("a1", "homing").check_id)
    assert env.loop.ids() == ids  # 6e-4 × 2 kHz = 1.2 ≤ 0.75 × 2 cores
    third = lc.request("a2", "homing").check_id
    assert env.loop.ids() == ids and lc.queue_position(third) == 0  # 1.8 > 1.5
    lc.admission = replace(lc.admission, cpu_cores=3.0)
    lc.pump()
    assert env.loop.ids() == [*ids, third]


def test_an_empty_loop_always_takes_one(
    incremental: ActuatorParams, absolute: ActuatorParams
) -> None:
    env = make_env(incremental, absolute, cost_s_per_sample=1.0)  # no room by cost
    env.add("a", incremental)
    env.add("b", incremental)
    a = env.lc.request("a", "homing").check_id
    b = env.lc.request("b", "homing").check_id
    assert env.loop.ids() == [a] and env.lc.queue_position(b) == 0


# ------------------------------------------------------- queued checks end
def test_cancel_a_queued_check(env: Env) -> None:
    lc = env.lc
    a, b, c, d = (lc.request(x, "homing").check_id for x in ("h1", "h2", "h3", "h4"))
    env.events.clear()
    assert lc.cancel(c, "operator") is True
    assert env.loop.cancels == []  # it never reached the loop
    r = lc.wait_result(c, 1.0)
    assert r is not None and r.outcome is Outcome.ABORTED and r.reason == "operator"
    assert r.refused and r.y_hat_m is None and r.sensor_kind == "incremental"
    assert lc.queue_position(d) == 0 and lc.get(c).state == "finished"  # type: ignore[union-attr]
    st = env.registry.status("h3")
    assert st is not None and st.active_check is None and st.health.status == "NORMAL"
    assert lc.cancel(c, "again") is False and lc.cancel("nope", "x") is False
    # the actuator takes a new check at once
    e = lc.request("h3", "homing").check_id
    assert lc.queue_position(e) == 1


def test_cancel_a_running_check_goes_to_the_loop(env: Env) -> None:
    a = env.lc.request("h1", "homing").check_id
    assert env.lc.cancel(a, "operator") is True
    assert env.loop.cancels == [(a, "operator", True)]  # with the controlled restore
    assert env.lc.get(a).state == "running"  # type: ignore[union-attr]  # until the loop ends it
    env.lc.actuator_gone("h1", a, "gone")
    assert env.loop.cancels[-1] == (a, "gone", False)  # the data is gone: release at once


def test_actuator_gone_while_queued(env: Env) -> None:
    lc = env.lc
    a, b, c = (lc.request(x, "homing").check_id for x in ("h1", "h2", "h3"))
    assert env.registry.vanished("h3") == c
    lc.pump()
    r = lc.wait_result(c, 1.0)
    assert r is not None and r.outcome is Outcome.ABORTED
    assert r.reason == "actuator h3 went away while queued"
    assert c not in env.loop.ids()


def test_a_queued_check_waits_for_its_description(env: Env, incremental: ActuatorParams,
                                                  absolute: ActuatorParams) -> None:  # fmt: skip
    lc = env.lc
    gen = env.registry.appeared("new")
    assert gen is not None
    cid = lc.request("new", "homing").check_id
    assert env.loop.jobs == [] and lc.queue_position(cid) == 0
    env.registry.described("new", gen, {}, incremental, None, False)
    lc.pump()
    assert env.loop.ids() == [cid]
    # described as the wrong sensor, or not at all, while queued: it ends, saying why
    g2, g3 = env.registry.appeared("wrong"), env.registry.appeared("broken")
    assert g2 is not None and g3 is not None
    w = lc.request("wrong", "homing").check_id
    b = lc.request("broken", "homing").check_id
    env.registry.described("wrong", g2, {}, absolute, None, False)
    env.registry.described("broken", g3, None, None, "no actuator description: timeout", True)
    lc.pump()
    rw, rb = lc.wait_result(w, 1.0), lc.wait_result(b, 1.0)
    assert rw is not None and rw.reason == (
        "cannot run: homing needs an incremental position sensor, not absolute"
    )
    assert rb is not None and rb.reason == "cannot run: no actuator description: timeout"
    assert env.loop.ids() == [cid]


# ----------------------------------------------------- health and results
def test_health_follows_the_loop_events(env: Env) -> None:
    lc, reg = env.lc, env.registry
    a = lc.request("s1", "self_check").check_id
    job = job_of(env, a)
    assert reg.status("s1").health.status == "NORMAL"  # type: ignore[union-attr]
    lc.on_engine_event(LiveSample(a, "s1", 1.0, -0.004, 0.5, 3.0, 2e5, "excite"))
    assert lc.get(a).phase == "excite"  # type: ignore[union-attr]
    lc.on_engine_event(SlotDrove(a, "s1"))
    h = reg.status("s1").health  # type: ignore[union-attr]
    assert h.status == "CHECK_FUNCTION" and h.check_id == a
    lc.on_engine_event(finished(job, Outcome.FAULT, "residual 2.0 mm beyond tolerance"))
    h = reg.status("s1").health  # type: ignore[union-attr]
    assert h.status == "FAILURE" and h.reason.endswith("residual 2.0 mm beyond tolerance")
    # two aborts in a row after driving: maintenance (this policy's threshold)
    for i in range(2):
        cid = lc.request("s1", "self_check").check_id
        lc.on_engine_event(SlotDrove(cid, "s1"))
        lc.on_engine_event(finished(job_of(env, cid), Outcome.ABORTED, f"motion {i}"))
    h = reg.status("s1").health  # type: ignore[union-attr]
    assert h.status == "MAINTENANCE_REQUIRED" and "2 checks in a row" in h.reason
    assert lc.finished_total == {("self_check", "fault"): 1, ("self_check", "aborted"): 2}


def test_a_calibration_applies_to_the_next_check(env: Env) -> None:
    cal = Calibration(ratio_error=0.05, dead_volume_error_m3=0.0, offset_m=0.0,
                      sigma_ratio=1e-3, sigma_dead_volume_m3=0.0, sigma_offset_m=1e-5,
                      points=3, condition=10.0, residual_rms_m=1e-5)  # fmt: skip
    lc = env.lc
    lc.set_calibration("h1", 7, cal)
    assert lc.calibration("h1") == (7, cal)
    a = lc.request("h1", "homing").check_id
    job = job_of(env, a)
    assert job.config.pycnometer.calibration_ratio == pytest.approx(1.05)
    assert job.config is not CONFIG and job.params.cylinder == cal.apply_to(
        env.params["inc"].cylinder
    )
    lc.on_engine_event(finished(job))
    r = lc.wait_result(a, 1.0)
    assert r is not None and r.calibrated and r.calibration_version == 7
    lc.set_calibration("h1", None, None)
    b = lc.request("h1", "homing").check_id
    assert job_of(env, b).config is CONFIG and lc.calibration("h1") is None
    lc.on_engine_event(finished(job_of(env, b)))
    rb = lc.wait_result(b, 1.0)
    assert rb is not None and not rb.calibrated and rb.calibration_version is None


def test_close_ends_queued_and_running_checks_and_refuses_new_ones(env: Env) -> None:
    env.loop.finish_on_cancel = True
    lc = env.lc
    a, b, c = (lc.request(x, "homing").check_id for x in ("h1", "h2", "h3"))
    lc.close(timeout_s=1.0)
    assert sorted(env.loop.cancels) == sorted(
        [(a, "service shutting down", True), (b, "service shutting down", True)]
    )
    for cid in (a, b, c):
        r = lc.wait_result(cid, 1.0)
        assert r is not None and r.outcome is Outcome.ABORTED
        assert r.reason == "service shutting down"
    assert lc.running_count() == 0 and lc.queue() == []
    with pytest.raises(ServiceUnavailable) as e:
        lc.request("h4", "homing")
    assert e.value.code == "shutting_down"


def test_finished_checks_kept_in_memory_are_bounded(
    incremental: ActuatorParams, absolute: ActuatorParams
) -> None:
    env = make_env(incremental, absolute)
    env.lc.keep_finished = 2
    env.add("h", incremental)
    ids = []
    for _ in range(4):
        cid = env.lc.request("h", "homing").check_id
        env.lc.on_engine_event(finished(job_of(env, cid)))
        ids.append(cid)
    assert [env.lc.get(c) is not None for c in ids] == [False, False, True, True]
    st = env.registry.status("h")
    assert st is not None and st.latest is not None and st.latest.check_id == ids[-1]
    assert replace(st.latest, check_id="x").check_id == "x"  # a frozen, typed result
