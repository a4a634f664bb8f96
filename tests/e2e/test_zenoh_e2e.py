"""End to end over real Zenoh: the service in this process, plant adapters in subprocesses.

Topology (all peers, multicast scouting off, explicit loopback endpoints): the
service listens; plant adapter A listens too and connects to the service; the
test's observer session connects to both (it sees the plant's samples and the
service's commands and results); a late adapter B connects to the service only.

The service is a :class:`~service.engine.service.StandstillService` without history
(the engine and its Zenoh node). The checks run in real time (about 3 s each); the
module shares one service and one adapter process between the tests and runs three
checks at once in the engine's one real-time loop.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from service.core.errors import ActuatorAbsent, CheckRefused
from service.core.results import CheckResult
from service.core.types import Outcome
from service.engine.service import StandstillService
from service.settings import Settings

from ..support.zenoh_util import (
    Collector,
    Latest,
    Queued,
    free_port,
    get_json,
    peer_config,
    plant_process,
    stop_process,
)

pytestmark = pytest.mark.zenoh

RNG = np.random.default_rng(20261212)
HOME_OFFSET = float(RNG.uniform(-10e-3, 10e-3))  # random power-up offset of the encoder
HOSTILE_OFFSET = float(RNG.uniform(-10e-3, 10e-3))
LATE_OFFSET = float(RNG.uniform(-10e-3, 10e-3))
RESULT_TIMEOUT_S = 40.0

HOME_Y = -0.006
ABS_OK_Y = 0.005

PLANT_A = f"""
[[actuator]]
aid = "home-1"
y_m = {HOME_Y!r}
sensor = "incremental"
incremental_offset_m = {HOME_OFFSET!r}
seed = 11

[[actuator]]
aid = "abs-ok"
y_m = {ABS_OK_Y!r}
sensor = "absolute"
seed = 12

[[actuator]]
aid = "abs-bias"
y_m = -0.003
sensor = "absolute"
absolute_bias_m = 0.0015
seed = 13

[[actuator]]
aid = "never"
y_m = 0.0
window_policy = "never"
seed = 14

[[actuator]]
aid = "hostile-1"
y_m = 0.004
incremental_offset_m = {HOSTILE_OFFSET!r}
seed = 15
"""

PLANT_B = f"""
[[actuator]]
aid = "late-1"
y_m = 0.002
incremental_offset_m = {LATE_OFFSET!r}
seed = 16
"""


@dataclass
class Env:
    svc: StandstillService
    obs: zenoh.Session
    health: Collector
    tmp: Path
    service_port: int
    plant_port: int


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("zenoh")
    sp, pp = free_port(), free_port()
    settings = Settings(
        instance="test-svc", check={"window_timeout_s": 1.5}, engine={"max_hold_s": 0.4}
    )
    with (
        StandstillService(settings, peer_config(listen=[sp])) as svc,
        plant_process(PLANT_A, tmp, "plant-a", listen=[pp], connect=[sp]) as proc,
        zenoh.open(peer_config(connect=[sp, pp])) as obs,
    ):
        health = Collector(obs, "diag/*/health")
        for aid in ("home-1", "abs-ok", "abs-bias", "never", "hostile-1"):
            assert svc.wait_actuator(aid, 30.0), f"{aid} not discovered ({proc.poll()=})"
        try:
            yield Env(svc, obs, health, tmp, sp, pp)
        finally:
            health.close()


def stats(env: Env, aid: str) -> dict[str, Any]:
    replies = get_json(env.svc.session, f"plant/{aid}/stats")
    assert replies and replies[0][0] == "ok", replies
    out: dict[str, Any] = replies[0][1]
    return out


@pytest.fixture(scope="module")
def concurrent(env: Env) -> dict[str, Any]:
    """Three checks at once: homing, a healthy self-check, a biased self-check."""
    offsets = Collector(env.obs, "diag/home-1/offset")
    results = Collector(env.obs, "diag/*/result")
    try:
        ids = {
            "home-1": env.svc.start_check("home-1", "homing"),
            "abs-ok": env.svc.start_check("abs-ok", "self_check"),
        }
        busy = get_json(env.obs, "diag/abs-ok/check?kind=self_check")
        ids["abs-bias"] = env.svc.start_check("abs-bias", "self_check")
        out = {aid: env.svc.wait_result(cid, RESULT_TIMEOUT_S) for aid, cid in ids.items()}
        published = {
            aid: results.wait_for(lambda k, o, c=cid: o.get("check_id") == c, 5.0)
            for aid, cid in ids.items()
        }
        offset = offsets.wait_for(lambda k, o: o.get("check_id") == ids["home-1"], 5.0)
    finally:
        offsets.close()
        results.close()
    return {"ids": ids, "results": out, "published": published, "offset": offset, "busy": busy}


def test_three_concurrent_checks_all_correct(concurrent: dict[str, Any]) -> None:
    res: dict[str, CheckResult | None] = concurrent["results"]
    assert all(r is not None for r in res.values()), res
    assert res["home-1"] is not None and res["home-1"].outcome is Outcome.OK, res["home-1"]
    assert res["abs-ok"] is not None and res["abs-ok"].outcome is Outcome.OK, res["abs-ok"]
    assert res["abs-bias"] is not None and res["abs-bias"].outcome is Outcome.FAULT
    for aid, r in res.items():
        assert r is not None
        # diag/<aid>/result carries the same object, and reads back as the same result
        assert concurrent["published"][aid] == r.to_json()
        assert CheckResult.from_json(concurrent["published"][aid]) == r
        assert r.aid == aid and r.check_id == concurrent["ids"][aid] and r.service == "test-svc"
        assert r.started_at.endswith("Z") and r.ended_at >= r.started_at
        assert r.max_abs_force_n is not None and r.max_abs_force_n < 120.0
        assert r.max_displacement_m is not None and r.max_displacement_m <= 5e-6
        assert r.restore.get("kind") == "controlled" and r.restore.get("completed") is True
        assert r.counters["link_commands_sent"] > 1000
    kind, err = concurrent["busy"][0]
    assert kind == "err" and err["error"] == "busy", concurrent["busy"]
    assert err["check_id"] == concurrent["ids"]["abs-ok"] and err["aid"] == "abs-ok"


def test_homing_finds_the_random_power_up_offset(concurrent: dict[str, Any]) -> None:
    r: CheckResult = concurrent["results"]["home-1"]
    assert r.kind == "homing" and r.sensor_kind == "incremental"
    assert r.outcome is Outcome.OK, r
    assert r.offset_m is not None and r.uncertainty_m is not None and r.y_hat_m is not None
    err = abs(r.offset_m - HOME_OFFSET)
    assert err <= 0.3e-3, (r.offset_m, HOME_OFFSET, r)
    # a 95 % interval misses one run in twenty (the run is not bit-reproducible in real
    # time); an ok twice outside it would be wrong (issue 12: never more than 2x)
    assert err <= 2.0 * r.uncertainty_m, (err, r.uncertainty_m)
    assert abs(r.y_hat_m - HOME_Y) <= 0.3e-3, (r.y_hat_m, HOME_Y)  # the plant's true position
    assert r.residual_m is None
    off = concurrent["offset"]
    assert off is not None and off["offset_m"] == r.offset_m
    assert off["uncertainty_m"] == r.uncertainty_m and off["y_hat_m"] == r.y_hat_m
    assert off["sensor_value_m"] == r.sensor_value_m


def test_self_check_healthy_sensor_is_ok_and_normal(env: Env, concurrent: dict[str, Any]) -> None:
    r: CheckResult = concurrent["results"]["abs-ok"]
    assert r.outcome is Outcome.OK and r.offset_m is None
    assert r.residual_m is not None and r.uncertainty_m is not None and r.y_hat_m is not None
    assert abs(r.residual_m) <= r.uncertainty_m + 0.5e-3
    assert abs(r.y_hat_m - ABS_OK_Y) <= 0.3e-3, (r.y_hat_m, ABS_OK_Y)
    cid = concurrent["ids"]["abs-ok"]
    seen = env.health.matching(lambda k, o: k == "diag/abs-ok/health" and o["check_id"] == cid)
    assert [h["status"] for h in seen][:1] == ["CHECK_FUNCTION"]
    assert seen[-1]["status"] == "NORMAL"
    assert env.svc.actuators()["abs-ok"].health.status == "NORMAL"


def test_self_check_biased_sensor_is_a_fault_and_failure(
    env: Env, concurrent: dict[str, Any]
) -> None:
    r: CheckResult = concurrent["results"]["abs-bias"]
    assert r.outcome is Outcome.FAULT and "residual" in r.reason
    assert r.residual_m is not None and abs(r.residual_m - 1.5e-3) <= 0.3e-3
    cid = concurrent["ids"]["abs-bias"]
    last = env.health.wait_for(
        lambda k, o: k == "diag/abs-bias/health" and o["status"] == "FAILURE", 5.0
    )
    assert last is not None and last["check_id"] == cid
    seen = env.health.matching(lambda k, o: k == "diag/abs-bias/health" and o["check_id"] == cid)
    statuses = [h["status"] for h in seen]
    changes = [s for i, s in enumerate(statuses) if i == 0 or s != statuses[i - 1]]
    assert changes == ["CHECK_FUNCTION", "FAILURE"]  # repeats are the 10 s heartbeat
    latest = get_json(env.obs, "diag/abs-bias/result/latest")
    assert latest == [("ok", r.to_json())]
    assert env.svc.actuators()["abs-bias"].health.status == "FAILURE"


def test_check_queryable_refuses_with_reasons(env: Env, concurrent: dict[str, Any]) -> None:
    cases = {
        "diag/abs-ok/check?kind=bogus": "bad_kind",
        "diag/abs-ok/check": "bad_kind",
        "diag/nobody/check?kind=homing": "unknown_actuator",
        "diag/home-1/check?kind=self_check": "wrong_sensor",
        "diag/abs-ok/check?kind=homing": "wrong_sensor",
    }
    for selector, code in cases.items():
        replies = get_json(env.obs, selector)
        assert len(replies) == 1 and replies[0][0] == "err", (selector, replies)
        assert replies[0][1]["error"] == code and replies[0][1]["reason"], (selector, replies)


def test_the_position_read_for_an_end_stop_mark(env: Env) -> None:
    """Commissioning's end-stop mark reads the position topic (``read_position``): an
    incremental encoder reads ``y − offset``; a silent actuator is a refusal, not a hang."""
    v = env.svc.read_position("home-1")
    assert abs(v - (HOME_Y - HOME_OFFSET)) < 5e-6, (v, HOME_Y - HOME_OFFSET)
    t0 = time.monotonic()
    with pytest.raises(CheckRefused) as ei:
        env.svc.read_position("nobody-here", timeout_s=0.3)
    assert ei.value.code == "no_position" and time.monotonic() - t0 < 2.0
    # a piston that moves (2 µm per reading) is no mark
    stop = threading.Event()

    def creep() -> None:
        k = 0
        while not stop.is_set():
            env.obs.put("plant/mover/position", json.dumps(
                {"t": k * 0.01, "kind": "incremental", "value": 2e-6 * k}))  # fmt: skip
            k += 1
            time.sleep(0.01)

    th = threading.Thread(target=creep, daemon=True)
    th.start()
    try:
        with pytest.raises(CheckRefused) as ei:
            env.svc.read_position("mover", timeout_s=2.0)
    finally:
        stop.set()
        th.join(2.0)
    assert ei.value.code == "moving" and "not at rest" in ei.value.message


@pytest.fixture(scope="module")
def never(env: Env) -> tuple[str, CheckResult | None]:
    """A homing asked for over Zenoh on an actuator whose plant never grants a window."""
    replies = get_json(env.obs, "diag/never/check?kind=homing")
    assert replies[0][0] == "ok" and replies[0][1]["state"] == "queued", replies
    assert replies[0][1]["aid"] == "never" and replies[0][1]["kind"] == "homing"
    cid: str = replies[0][1]["check_id"]
    return cid, env.svc.wait_result(cid, RESULT_TIMEOUT_S)


def test_window_never_granted_aborts_without_driving_the_valves(
    env: Env, never: tuple[str, CheckResult | None]
) -> None:
    cid, r = never
    assert r is not None and r.outcome is Outcome.ABORTED and r.check_id == cid
    assert "window not granted" in r.reason
    assert r.restore.get("kind") == "not_needed"
    assert r.max_abs_force_n == 0.0 and r.offset_m is None
    st = stats(env, "never")
    deadline = time.monotonic() + 5.0
    while st["received"]["releases"] == 0:  # the release and this query race at the adapter
        assert time.monotonic() < deadline, st
        st = stats(env, "never")
    assert st["received"]["window_requests"] == 1 and st["received"]["valves"] == 0
    assert st["counters"]["commands"] == 0 and st["counters"]["ignored_not_granted"] == 0
    assert st["received"]["releases"] == 1  # released all the same
    assert not env.health.matching(
        lambda k, o: k == "diag/never/health" and o["status"] == "CHECK_FUNCTION"
    )


def test_window_never_granted_is_a_refusal(never: tuple[str, CheckResult | None]) -> None:
    """CheckReport.refused: ended before driving anything (force margin, no window, bad
    description); the same check ended by the lifecycle before the loop is refused."""
    _, r = never
    assert r is not None and r.refused


def _hostile_payloads(seq: int, t: float) -> dict[str, list[bytes]]:
    """Payloads every receiver must drop; the pressure ones carry off-grid times."""
    off = 0.00037
    ok = {"t": t + off, "seq": seq + 10**9, "p_p": 1.5e5, "p_n": 1.5e5}

    def p(**changes: Any) -> bytes:
        return json.dumps({**ok, **changes}).encode()

    pressure = [
        b"\xff\xfe\x00garbage",
        b"",
        b"[1, 2, 3]",
        b'"a string"',
        b"{",
        b"null",
        p(t="1.0"),
        p(seq=1.5),
        p(seq=-3),
        p(p_p=None),
        p(p_n=True),
        p(p_p="1e5"),
        json.dumps({"seq": seq, "p_p": 1e5, "p_n": 1e5}).encode(),  # no t
        b'{"t": NaN, "seq": 5, "p_p": 100000.0, "p_n": 100000.0}',
        b'{"t": 1.0, "seq": 5, "p_p": Infinity, "p_n": 100000.0}',
        p(p_p=6.0e6),
        p(p_n=-1.0),
        p(p_p=2.0e6),  # the last: beyond 2x supply (check level)
        p(seq=seq - 500, t=t + off),  # an old seq again: duplicate
        p(seq=seq - 400, t=t - 0.4 + off),  # backwards in seq and t
        b"{" + b'"pad": "' + b"x" * 10_000 + b'"}',
    ]
    position = [
        b"\x00\x01",
        b"{}",
        b'{"t": 1.0, "kind": "relative", "value": 0.0}',
        b'{"t": 1.0, "kind": "absolute", "value": NaN}',
        b'{"t": 1.0, "kind": "incremental", "value": 1000.0}',
        b'{"t": "now", "kind": "incremental", "value": 0.0}',
        b'{"t": 1.0, "kind": "incremental", "value": "0"}',
    ]
    window = [
        b"not json",
        b'{"t": 1.0, "granted": "false"}',
        b'{"t": 1.0, "granted": 0}',
        b'{"t": NaN, "granted": false}',
        b'{"granted": false}',
        b"[]",
    ]
    return {"pressure": pressure, "position": position, "window": window}


def test_hostile_input_is_dropped_counted_and_never_answered(env: Env) -> None:
    aid = "hostile-1"
    # the 1 kHz streams are kept by Zenoh: the observer takes no GIL from the service's loop
    valves = Queued(env.obs, f"plant/{aid}/valves")
    pressure = Latest(env.obs, f"plant/{aid}/pressure", remote_only=True)
    live = Collector(env.obs, f"diag/{aid}/live")
    try:
        cid = env.svc.start_check(aid, "homing")
        sent = {"pressure": 0, "position": 0, "window": 0}
        decodable_bad = 0
        # One burst per live message (50 Hz): the service has processed genuine
        # samples in between, so hostile ones never make a long run of bad samples.
        for i in range(40):
            if live.wait_for(lambda k, o, n=i: len(live.items) > n, 5.0) is None:
                break  # the check has ended
            newest = pressure.get()
            assert newest is not None
            for key, payloads in _hostile_payloads(newest["seq"], newest["t"]).items():
                for raw in payloads:
                    env.obs.put(f"plant/{aid}/{key}", raw)
                    sent[key] += 1
            decodable_bad += 3
        r = env.svc.wait_result(cid, RESULT_TIMEOUT_S)
    finally:
        valves.close()
        pressure.close()
        live.close()
    assert r is not None
    assert r.outcome is Outcome.OK, (r.reason, dict(r.counters))
    assert r.offset_m is not None and abs(r.offset_m - HOSTILE_OFFSET) <= 0.3e-3, r
    dropped = dict(r.dropped)
    for key in ("pressure", "position", "window"):
        n = sum(v for k, v in dropped.items() if k.startswith(f"plant/{aid}/{key}|"))
        assert 0 < n <= sent[key], (key, n, sent[key], dropped)
    c = r.counters
    assert c["dropped_out_of_order"] >= 1 and c["dropped_out_of_range"] >= 1
    assert c["dropped_out_of_order"] + c["dropped_out_of_range"] <= decodable_bad
    # every command answers one genuine sample: on the plant's time grid, each seq once
    cmds = valves.items
    assert cmds
    seqs = [o["seq"] for o in cmds]
    assert len(seqs) == len(set(seqs))
    assert all(s < 10**9 for s in seqs)
    assert all(abs(o["t"] * 1000.0 - round(o["t"] * 1000.0)) < 1e-3 for o in cmds)
    assert all(math.isfinite(o["u_p"]) and math.isfinite(o["u_n"]) for o in cmds)
    # the service is alive and serves the next request
    assert get_json(env.obs, f"diag/{aid}/result/latest") == [("ok", r.to_json())]
    # and counts the drops of every check
    total = env.svc.drops.snapshot()
    assert all(total.get(k, 0) >= n for k, n in dropped.items()), (total, dropped)


def test_late_adapter_is_found_and_its_disappearance_aborts_the_check(env: Env) -> None:
    releases = Collector(env.obs, "plant/late-1/valves/release")
    live = Collector(env.obs, "diag/late-1/live")
    try:
        assert "late-1" not in env.svc.actuators()
        with plant_process(PLANT_B, env.tmp, "plant-b", listen=[], connect=[env.service_port]) as b:
            assert env.svc.wait_actuator("late-1", 30.0), "late adapter not found"
            cid = env.svc.start_check("late-1", "homing")
            assert live.wait_for(lambda k, o: o["check_id"] == cid, 10.0) is not None
            stop_process(b)  # SIGTERM: the adapter undeclares its token and goes
            r = env.svc.wait_result(cid, RESULT_TIMEOUT_S)
        assert r is not None and r.outcome is Outcome.ABORTED
        assert "disappeared" in r.reason and "late-1" in r.reason
        rel = releases.wait_for(lambda k, o: o["check_id"] == cid, 5.0)
        assert rel is not None and "disappeared" in rel["reason"]
        assert env.svc.wait_actuator("late-1", 5.0, present=False)
        with pytest.raises(ActuatorAbsent) as exc:
            env.svc.start_check("late-1", "homing")
        assert exc.value.code == "absent" and isinstance(exc.value, CheckRefused)
        assert env.svc.actuators()["late-1"].present is False
    finally:
        releases.close()
        live.close()


@pytest.fixture(scope="module")
def shutdown(env: Env) -> dict[str, Any]:
    """A second service instance closed while its homing drives the chambers."""
    aid = "hostile-1"
    before = stats(env, aid)
    # pinned: in the fleet of two, the actuator moves to the second instance (between checks)
    settings = Settings(instance="test-svc-2", fleet={"pin": [aid]})
    svc2 = StandstillService(settings, peer_config(connect=[env.plant_port])).start()
    ended: list[CheckResult] = []
    svc2.bus.subscribe("check_finished", lambda ev: ended.append(ev.result))
    try:
        assert svc2.wait_actuator(aid, 30.0)
        cid = svc2.start_check(aid, "homing")
        live = Collector(svc2.session, f"diag/{aid}/live")
        try:
            # once it drives the chambers (past the baseline)
            driving = live.wait_for(
                lambda k, o: o["check_id"] == cid and o["phase"] in ("pressurise", "excite"),
                10.0,
            )
        finally:
            live.close()
    finally:
        svc2.close()
    return {"svc": svc2, "cid": cid, "ended": ended, "before": before, "driving": driving}


def test_shutdown_mid_check_aborts_releases_and_closes(env: Env, shutdown: dict[str, Any]) -> None:
    aid, cid, before = "hostile-1", shutdown["cid"], shutdown["before"]
    assert shutdown["driving"] is not None, "the check did not get past its baseline"
    (r,) = shutdown["ended"]  # the service ended it before it closed
    assert r.check_id == cid and r.outcome is Outcome.ABORTED
    assert r.reason.startswith("service shutting down"), r.reason
    assert r.restore.get("kind") == "controlled", r.restore  # the data still flowed
    deadline = time.monotonic() + 5.0
    after = stats(env, aid)
    while after["counters"]["releases"] == before["counters"]["releases"]:
        assert time.monotonic() < deadline, after  # the adapter applies it at its next tick
        after = stats(env, aid)
    assert after["received"]["releases"] == before["received"]["releases"] + 1
    assert after["counters"]["releases"] == before["counters"]["releases"] + 1
    assert not after["granted"]
    with pytest.raises(RuntimeError):
        _ = shutdown["svc"].session  # closed


def test_shutdown_restores_the_chambers_before_the_release(shutdown: dict[str, Any]) -> None:
    """PROTOCOL.md: at the end the service brings the chambers back to the window-start
    state before it releases them; an abort while the data flows restores under control."""
    (r,) = shutdown["ended"]
    assert r.reason == "service shutting down", r.reason
    assert r.restore.get("completed") is True, r.restore
