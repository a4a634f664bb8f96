"""Schedule logic with a fake clock: key expressions, cron, jitter, backoff; the driver."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import pytest

from service.core.errors import (
    ActuatorAbsent,
    CheckBusy,
    CheckNotApplicable,
    CheckRefused,
    ServiceUnavailable,
    UnknownActuator,
)
from service.engine.schedule import ScheduleDriver, rules_of
from service.engine.scheduler import (
    Backoff,
    CronSpec,
    DueCheck,
    Scheduler,
    ScheduleRule,
    key_matches,
)
from service.settings import Settings

from ..support.fake_service import FakePort

H = 3600.0


def ts(text: str) -> float:
    return datetime.fromisoformat(text).replace(tzinfo=UTC).timestamp()


def iso(t: float) -> str:
    return datetime.fromtimestamp(t, tz=UTC).strftime("%Y-%m-%d %H:%M")


class Clock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


T0 = ts("2026-11-02 08:00:00")  # a Monday


@pytest.mark.parametrize(
    ("pattern", "key", "ok"),
    [
        ("plant/**", "plant/press-7", True),
        ("plant/*", "plant/press-7", True),
        ("plant/*", "plant/a/b", False),
        ("**", "press-7", True),
        ("*", "press-7", True),
        ("press-*", "press-7", True),
        ("press-$*", "press-7", True),
        ("press-*", "pump-7", False),
        ("*-7", "press-7", True),
        ("press-7", "press-7", True),
        ("press-7", "press-70", False),
        ("plant/**/x", "plant/x", True),
        ("plant/**/x", "plant/a/b/x", True),
        ("plant/**/x", "plant/a/b/y", False),
        ("a/*/c", "a//c", False),
        ("press.7", "pressx7", False),  # regex characters are literal
        ("site/**", "plant/press-7", False),
    ],
)
def test_key_matches(pattern: str, key: str, ok: bool) -> None:
    assert key_matches(pattern, key) is ok


def test_cron_parsing_and_next() -> None:
    c = CronSpec.parse("*/15 8-17 * * mon-fri")
    assert c.minutes == frozenset({0, 15, 30, 45})
    assert c.hours == frozenset(range(8, 18)) and c.weekdays == frozenset(range(1, 6))
    assert iso(c.next_after(ts("2026-11-02 08:00:00"))) == "2026-11-02 08:15"
    assert iso(c.next_after(ts("2026-11-02 17:50:00"))) == "2026-11-03 08:00"
    assert iso(c.next_after(ts("2026-11-06 18:00:00"))) == "2026-11-09 08:00"  # Fri → Mon
    daily = CronSpec.parse("30 2 * * *")
    assert iso(daily.next_after(ts("2026-11-02 02:30:00"))) == "2026-11-03 02:30"
    assert iso(daily.next_after(ts("2026-12-31 23:59:00"))) == "2027-01-01 02:30"
    lists = CronSpec.parse("0 0,12 1 jan,jul *")
    assert iso(lists.next_after(ts("2026-11-02 00:00:00"))) == "2027-01-01 00:00"
    leap = CronSpec.parse("0 0 29 2 *")
    assert iso(leap.next_after(ts("2026-03-01 00:00:00"))) == "2028-02-29 00:00"
    # Both day fields restricted: either matches (Vixie cron).
    either = CronSpec.parse("0 6 13 * fri")
    assert iso(either.next_after(ts("2026-11-02 00:00:00"))) == "2026-11-06 06:00"
    assert CronSpec.parse("0 0 * * 7").weekdays == frozenset({0})
    assert CronSpec.parse("5/20 * * * *").minutes == frozenset({5, 25, 45})


@pytest.mark.parametrize(
    "bad",
    [
        "* * * *",
        "60 * * * *",
        "* 24 * * *",
        "*/0 * * * *",
        "5-1 * * * *",
        "x * * * *",
        "0 0 31 2 *",
        "1,,2 * * * *",
    ],
)
def test_cron_refuses_bad_specs(bad: str) -> None:
    with pytest.raises(ValueError):
        CronSpec.parse(bad)


def test_rule_validation() -> None:
    with pytest.raises(ValueError, match="every_s, cron or on_appear"):
        ScheduleRule(kind="self_check")
    with pytest.raises(ValueError, match="exclude"):
        ScheduleRule(every_s=10, cron="* * * * *")
    with pytest.raises(ValueError):
        ScheduleRule(every_s=-1)
    with pytest.raises(ValueError):
        ScheduleRule(cron="bad")
    with pytest.raises(ValueError):
        ScheduleRule(kind="calibrate", every_s=1)  # type: ignore[arg-type]
    r = ScheduleRule(kind="homing", on_appear=True)
    assert r.name == "homing on appear on **"
    assert r.applies_to("press-7", "incremental")
    assert not r.applies_to("press-7", "absolute")
    s = ScheduleRule(match="plant/press-*", every_s=H)
    assert s.applies_to("press-7", "absolute") and not s.applies_to("press-7", "incremental")
    assert not s.applies_to("press-7", None)  # sensor not known yet
    assert not s.applies_to("press-7", "absolute", prefix="site/plant")


def test_periodic_self_check_with_seeded_jitter() -> None:
    clock = Clock(T0)
    rule = ScheduleRule(match="**", kind="self_check", every_s=8 * H, jitter_s=600)
    sch = Scheduler([rule], seed=7, clock=clock)
    aids = [f"cyl-{i:03d}" for i in range(100)]
    for aid in aids:
        sch.actuator_present(aid, "absolute")
    plan = {p.aid: p.at for p in sch.plan()}
    offsets = sorted(at - T0 for at in plan.values() if at is not None)
    assert len(offsets) == 100 and 0 <= offsets[0] and offsets[-1] < 600
    assert offsets[-1] - offsets[0] > 400  # spread over the jitter window
    # Same seed, same plan; another seed, another plan.
    again = Scheduler([rule], seed=7, clock=Clock(T0))
    other = Scheduler([rule], seed=8, clock=Clock(T0))
    for aid in aids:
        again.actuator_present(aid, "absolute")
        other.actuator_present(aid, "absolute")
    assert {p.aid: p.at for p in again.plan()} == plan
    assert {p.aid: p.at for p in other.plan()} != plan
    assert sch.due() == []
    clock.t = T0 + 600
    due = sch.due()
    assert sorted(d.aid for d in due) == aids and all(d.cause == "schedule" for d in due)
    assert sch.due() == []  # handed out once
    for d in due:
        sch.completed(d, "ok")
    nxt = {p.aid: p.at for p in sch.plan()}
    for aid in aids:
        first = plan[aid]
        assert first is not None and nxt[aid] == pytest.approx(first + 8 * H)  # keeps its phase
    assert sch.next_wakeup() == min(v for v in nxt.values() if v is not None)


def test_last_run_from_the_store_keeps_the_rhythm_across_restarts() -> None:
    clock = Clock(T0)
    rule = ScheduleRule(every_s=8 * H, jitter_s=60)
    sch = Scheduler([rule], clock=clock)
    sch.actuator_present("a", "absolute", {"self_check": T0 - 2 * H})
    (p,) = sch.plan()
    assert p.at == pytest.approx(T0 + 6 * H)
    # Overdue after a long outage: soon, but spread by the phase, not all at once.
    sch.actuator_present("b", "absolute", {"self_check": T0 - 100 * H})
    pb = next(x for x in sch.plan() if x.aid == "b")
    assert pb.at is not None and T0 <= pb.at < T0 + 60


def test_refused_window_is_retried_with_backoff_then_the_regular_time_takes_over() -> None:
    clock = Clock(T0)
    rule = ScheduleRule(every_s=2 * H, jitter_s=0)
    sch = Scheduler([rule], clock=clock, backoff=Backoff(base_s=60, factor=2, max_s=1800, spread=0))
    sch.actuator_present("a", "absolute")
    (d,) = sch.due()
    assert d.attempt == 0
    delays = []
    for attempt in range(1, 20):
        sch.completed(d, "aborted")
        (p,) = sch.plan()
        assert p.at is not None
        delays.append(p.at - clock.t)
        clock.t = p.at
        (d,) = sch.due()
        if d.cause == "schedule":
            break
        assert d.cause == "retry" and d.attempt == attempt
    # Doubling up to the 1800 s cap, until a retry would pass the regular time (2 h).
    assert delays == [60, 120, 240, 480, 960, 1800, 1800, 1740]
    assert d.cause == "schedule" and d.attempt == 0 and clock.t == pytest.approx(T0 + 2 * H)
    sch.completed(d, "ok")
    (p,) = sch.plan()
    assert p.at == pytest.approx(T0 + 4 * H)


def test_busy_and_absent_are_retried_and_spread_is_seeded() -> None:
    clock = Clock(T0)
    rule = ScheduleRule(every_s=24 * H, jitter_s=0)
    b = Backoff(base_s=100, spread=0.5)
    s1 = Scheduler([rule], clock=clock, backoff=b, seed=1)
    s1.actuator_present("a", "absolute")
    (d,) = s1.due()
    s1.completed(d, "busy")
    (p,) = s1.plan()
    assert p.at is not None and 100 <= p.at - T0 < 150
    s2 = Scheduler([rule], clock=Clock(T0), backoff=b, seed=1)
    s2.actuator_present("a", "absolute")
    (d2,) = s2.due()
    s2.completed(d2, "absent")
    assert s2.plan()[0].at == p.at


def test_homing_on_appear_for_incremental_sensors_only_and_again_on_reappear() -> None:
    clock = Clock(T0)
    rules = [
        ScheduleRule(kind="homing", on_appear=True, jitter_s=30),
        ScheduleRule(kind="self_check", every_s=H, jitter_s=0),
    ]
    sch = Scheduler(rules, clock=clock)
    sch.sync([("enc", "incremental"), ("abs", "absolute"), ("new", None)])
    assert sch.present() == ["abs", "enc", "new"]
    clock.t = T0 + 30
    due = {d.aid: d for d in sch.due()}
    assert set(due) == {"enc", "abs"}
    assert due["enc"].kind == "homing" and due["enc"].cause == "appeared"
    assert due["abs"].kind == "self_check"
    sch.completed(due["enc"], "ok")
    assert [p for p in sch.plan() if p.aid == "enc"][0].at is None  # once per appearance
    clock.t = T0 + 10 * H
    assert all(d.aid != "enc" for d in sch.due())
    # The adapter restarts: its encoder zero is lost, so homing runs again.
    sch.sync([("abs", "absolute")])
    assert "enc" not in sch.present()
    sch.sync([("abs", "absolute"), ("enc", "incremental")])
    clock.t += 30
    assert [d.kind for d in sch.due() if d.aid == "enc"] == ["homing"]
    # The sensor kind becomes known: the plan is rebuilt.
    sch.sync([("abs", "absolute"), ("enc", "incremental"), ("new", "absolute")])
    assert [p.kind for p in sch.plan() if p.aid == "new"] == ["self_check"]


def test_on_appear_gives_up_after_max_attempts() -> None:
    clock = Clock(T0)
    sch = Scheduler(
        [ScheduleRule(kind="homing", on_appear=True, jitter_s=0)],
        clock=clock,
        backoff=Backoff(base_s=10, spread=0, max_attempts=3),
    )
    sch.actuator_present("enc", "incremental")
    for _ in range(3):
        (d,) = sch.due()
        sch.completed(d, "aborted")
        clock.t += 10_000
    assert sch.due() == [] and sch.plan()[0].at is None


def test_one_check_per_actuator_and_in_flight_cap() -> None:
    clock = Clock(T0)
    rules = [
        ScheduleRule(kind="self_check", every_s=H, jitter_s=0, name="a"),
        ScheduleRule(kind="self_check", every_s=2 * H, jitter_s=0, name="b"),
    ]
    sch = Scheduler(rules, clock=clock, max_in_flight=2)
    for aid in ("x", "y", "z"):
        sch.actuator_present(aid, "absolute")
    first = sch.due()
    assert len(first) == 2 and len({d.aid for d in first}) == 2
    assert sch.due() == []
    sch.completed(first[0], "ok")
    more = sch.due()
    assert len(more) == 1 and more[0].aid not in {first[1].aid}


def test_cron_rule_with_phase_and_unknown_completion_is_ignored() -> None:
    clock = Clock(T0)
    sch = Scheduler([ScheduleRule(cron="0 3 * * *", jitter_s=120)], clock=clock, seed=5)
    sch.actuator_present("a", "absolute")
    (p,) = sch.plan()
    assert p.at is not None
    phase = p.at - ts("2026-11-03 03:00:00")
    assert 0 <= phase < 120
    clock.t = p.at
    (d,) = sch.due()
    sch.completed(d, "fault")
    (p2,) = sch.plan()
    assert p2.at == pytest.approx(ts("2026-11-04 03:00:00") + phase)
    stray = DueCheck("gone", "self_check", "r", T0, 0, "schedule", 0)
    sch.completed(stray, "ok")  # an actuator that went away: ignored
    sch.actuator_absent("a")
    sch.completed(d, "ok")
    assert sch.plan() == [] and sch.next_wakeup() is None


# ------------------------------------------------------------------ the driver
@pytest.fixture
def fake(tmp_path: Path) -> Iterator[FakePort]:
    with FakePort(Settings(instance="sched", store={"path": tmp_path / "s.sqlite3"})) as f:
        f.add("press-7", "incremental")
        f.add("press-8", "absolute")
        f.add("press-9", "absolute", present=False)
        yield f


def _driver(sch: Scheduler, fake: FakePort, **kw: float) -> ScheduleDriver:
    """The driver on the service's port, fed with its results (as ``build_service`` does)."""
    driver = ScheduleDriver(
        sch,
        start_check=lambda aid, kind: fake.start_check(aid, kind).check_id,
        present=lambda: [(a.aid, a.sensor_kind) for a in fake.list_actuators() if a.present],
        last_runs=lambda aid: {},
        **kw,
    )
    fake.bus.subscribe("check_finished", driver.check_finished)
    return driver


def test_driver_retries_refusals_and_follows_results(fake: FakePort) -> None:
    clock = Clock(1_790_000_000.0)
    sch = Scheduler([ScheduleRule(kind="self_check", every_s=H, jitter_s=0)], clock=clock)
    driver = _driver(sch, fake)
    (ev,) = driver.tick()
    assert ev.due.aid == "press-8" and ev.check_id is not None and ev.refused is None
    assert driver.in_flight() == {ev.check_id: ev.due}
    fake.finish(ev.check_id, "aborted", "window not granted within 5.0 s")
    assert driver.in_flight() == {}
    assert driver.tick() == []  # backing off
    clock.t += 61 * 1.2
    (ev2,) = driver.tick()
    assert ev2.due.cause == "retry" and ev2.due.attempt == 1
    fake.finish(ev2.check_id or "", "ok")
    (p,) = driver.plan()
    assert p.at == pytest.approx(1_790_000_000.0 + H) and p.attempt == 0
    # Busy: an operator's check is running when the schedule comes due.
    clock.t += H
    busy = fake.start_check("press-8", "self_check")
    (ev3,) = driver.tick()
    assert ev3.refused == "busy" and ev3.check_id is None
    (p3,) = driver.plan()
    assert p3.attempt == 1 and p3.at is not None and p3.at > clock.t  # retried later
    fake.finish(busy.check_id)
    # Gone: not present any more, so no plan.
    fake.set_present("press-8", False)
    assert driver.tick() == [] and driver.plan() == []
    assert fake.started == [("press-8", "self_check")] * 3
    h = fake.history
    assert h is not None and h.count_by_outcome() == {"aborted": 1, "ok": 2}


def test_driver_gives_up_on_a_check_that_never_ends(fake: FakePort) -> None:
    clock = Clock(1_790_000_000.0)
    sch = Scheduler([ScheduleRule(kind="homing", on_appear=True, jitter_s=0)], clock=clock)
    driver = _driver(sch, fake, stale_after_s=100)
    (ev,) = driver.tick()
    assert ev.due.aid == "press-7" and ev.check_id is not None
    clock.t += 101
    assert driver.tick() == [] and driver.in_flight() == {}
    (p,) = driver.plan()
    assert p.attempt == 1 and p.at is not None and p.at > clock.t
    fake.finish(ev.check_id)  # late: ignored, the retry stays planned
    driver.check_finished({"check_id": ev.check_id, "outcome": "ok"})
    assert driver.plan() == [p]


def test_driver_keeps_a_result_that_beats_the_start_call() -> None:
    """The result may arrive before ``start_check`` has returned its id to the driver."""
    clock = Clock(T0)
    sch = Scheduler([ScheduleRule(kind="self_check", every_s=H, jitter_s=0)], clock=clock)
    holder: list[ScheduleDriver] = []

    def start(aid: str, kind: str) -> str:
        holder[0].check_finished({"check_id": "quick", "outcome": "ok"})
        return "quick"

    driver = ScheduleDriver(sch, start_check=start, present=lambda: [("a", "absolute")])
    holder.append(driver)
    (ev,) = driver.tick()
    assert ev.check_id == "quick" and driver.in_flight() == {}
    (p,) = driver.plan()
    assert not p.in_flight and p.attempt == 0 and p.at == pytest.approx(T0 + H)


@pytest.mark.parametrize(
    ("refusal", "attempt", "code"),
    [
        (CheckBusy("busy", check_id="x"), 1, "busy"),
        (ActuatorAbsent("gone"), 1, "absent"),
        (UnknownActuator("never seen"), 1, "unknown_actuator"),
        (ServiceUnavailable("full", code="queue_full"), 1, "queue_full"),
        (CheckRefused("why not"), 1, "refused"),
        # not applicable is not retried: it waits for the next regular time
        (CheckNotApplicable("wrong sensor", code="wrong_sensor"), 0, "wrong_sensor"),
    ],
)
def test_driver_maps_each_refusal(refusal: CheckRefused, attempt: int, code: str) -> None:
    clock = Clock(T0)
    sch = Scheduler([ScheduleRule(kind="self_check", every_s=H, jitter_s=0)], clock=clock)

    def start(aid: str, kind: str) -> str:
        raise refusal

    driver = ScheduleDriver(sch, start_check=start, present=lambda: [("a", "absolute")])
    (ev,) = driver.tick()
    assert ev.check_id is None and ev.refused == code
    (p,) = driver.plan()
    assert p.attempt == attempt and not p.in_flight
    if attempt:
        assert p.at is not None and T0 + 60.0 <= p.at <= T0 + 60.0 * 1.2
    else:
        assert p.at == pytest.approx(T0 + H)


def test_driver_of_the_settings_thread_starts_and_stops(fake: FakePort) -> None:
    s = Settings(schedule={"rules": [{"kind": "homing", "on_appear": True, "jitter_s": 0}],
                           "tick_s": 0.01})  # fmt: skip
    (rule,) = rules_of(s)
    assert rule.kind == "homing" and rule.on_appear and rule.every_s is None
    planned = ScheduleDriver.from_settings(s)
    assert planned is not None and ScheduleDriver.from_settings(Settings()) is None
    driver = _driver(planned.scheduler, fake, tick_s=planned.tick_s)
    driver.start()
    try:
        assert fake.wait_started(1, 10.0)
    finally:
        driver.close()
    assert fake.started == [("press-7", "homing")]
    (p,) = driver.plan()
    assert p.aid == "press-7" and p.in_flight


def test_schedule_settings_refuse_rules_that_never_fire() -> None:
    with pytest.raises(ValueError, match="every_s, cron or on_appear"):
        Settings(schedule={"rules": [{"kind": "self_check"}]})
    with pytest.raises(ValueError, match="exclude"):
        Settings(schedule={"rules": [{"every_h": 1, "cron": "* * * * *"}]})
    with pytest.raises(ValueError):
        Settings(schedule={"rules": [{"cron": "61 * * * *"}]})
    with pytest.raises(ValueError, match="retry_max_s"):
        Settings(schedule={"retry_base_s": 100, "retry_max_s": 10})
    s = Settings(schedule={"rules": [{"match": "press-*", "every_h": 8}]})
    assert rules_of(s)[0].every_s == 8 * H
