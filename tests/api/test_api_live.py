"""The REST API on the real service: the engine over Zenoh, simulated plants in subprocesses.

One module-wide environment: the service (:func:`~service.engine.service.build_service`,
with its history, in this process) listens on a loopback port; a plant adapter process
serves three simulated actuators and connects to it; a second adapter serves one actuator
and is stopped to make it absent. The API app is in front of the service's in-process port
(:class:`~service.engine.local_port.LocalPort`). Checks run in real time (about 3 s
each), one after the other.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.engine.local_port import LocalPort
from service.engine.service import StandstillService, build_service
from service.port import ServicePort
from service.settings import Settings

from ..support.zenoh_util import free_port, peer_config, plant_process, stop_process

pytestmark = pytest.mark.zenoh

RNG = np.random.default_rng(20261213)
HOME_OFFSET = float(RNG.uniform(-8e-3, 8e-3))
BIAS_M = 1.5e-3
TOKEN = "live-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

HOME_Y = -0.004
BIAS_Y = -0.002

PLANT = f"""
[[actuator]]
aid = "home-1"
y_m = {HOME_Y!r}
sensor = "incremental"
incremental_offset_m = {HOME_OFFSET!r}
seed = 21

[[actuator]]
aid = "abs-ok"
y_m = 0.005
sensor = "absolute"
seed = 22

[[actuator]]
aid = "abs-bias"
y_m = {BIAS_Y!r}
sensor = "absolute"
absolute_bias_m = {BIAS_M!r}
seed = 23
"""

PLANT_GONE = """
[[actuator]]
aid = "gone-1"
y_m = 0.0
sensor = "incremental"
seed = 24
"""


@dataclass
class Env:
    client: TestClient
    svc: StandstillService
    port: LocalPort
    tmp: Path
    service_port: int


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("api-live")
    sp = free_port()
    settings = Settings(
        instance="api-live",
        check={"window_timeout_s": 1.5},
        store={"path": tmp / "checks.sqlite3"},
        http={"tokens": [TOKEN]},
    )
    with (
        build_service(settings, peer_config(listen=[sp])) as svc,
        plant_process(PLANT, tmp, "plant", listen=[], connect=[sp]) as proc,
        TestClient(create_app(settings, LocalPort(svc)), headers=AUTH) as client,
    ):
        for aid in ("home-1", "abs-ok", "abs-bias"):
            assert svc.wait_actuator(aid, 60.0), f"{aid} not discovered ({proc.poll()=})"
        yield Env(client, svc, LocalPort(svc), tmp, sp)


def read_sse(resp: Any) -> list[tuple[str, Any]]:
    events: list[tuple[str, Any]] = []
    event = None
    for line in resp.iter_lines():
        if line.startswith("event: "):
            event = line[len("event: ") :]
        elif line.startswith("data: ") and event is not None:
            events.append((event, json.loads(line[len("data: ") :])))
            event = None
    return events


def run_watched(c: TestClient, aid: str, kind: str) -> tuple[dict[str, Any], Any, list[Any], Any]:
    """Start a check and follow its live stream to the end; at once then, GET its trace.

    Returns (accepted, busy reply, events, trace reply). A real-time check can abort on
    a loaded host (window revoked, stale samples, overload: the engine's business,
    tested in test_zenoh_e2e.py); one such abort is retried so that these tests judge
    the API, not the host's load.
    """
    for attempt in range(2):
        r = c.post(f"/api/v1/actuators/{aid}/checks", json={"kind": kind}, headers=AUTH)
        assert r.status_code == 202, r.text
        accepted = r.json()
        busy = c.post(f"/api/v1/actuators/{aid}/checks", json={"kind": kind}, headers=AUTH)
        with c.stream("GET", accepted["links"]["live"]) as resp:
            assert resp.status_code == 200
            events = read_sse(resp)
        trace = c.get(accepted["links"]["trace"])  # the result said it ended: it is stored
        last = events[-1][1] if events and events[-1][0] == "result" else {}
        if last.get("outcome") != "aborted" or attempt == 1:
            return accepted, busy, events, trace
    raise AssertionError("unreachable")


@pytest.fixture(scope="module")
def checks(env: Env) -> dict[str, Any]:
    """A homing, then a biased self-check, each watched live (one at a time: real time)."""
    home, busy, home_events, home_trace = run_watched(env.client, "home-1", "homing")
    bias, _, bias_events, _ = run_watched(env.client, "abs-bias", "self_check")
    return {
        "home": home,
        "busy": busy,
        "home_events": home_events,
        "home_trace": home_trace,
        "bias": bias,
        "bias_events": bias_events,
    }


def test_the_local_port_satisfies_the_protocol(env: Env) -> None:
    assert isinstance(env.port, ServicePort)
    ready = env.client.get("/readyz").json()
    assert ready["ready"] is True and ready["details"]["instance"] == "api-live"
    assert ready["details"]["unrecorded"] == 0


def test_actuators_are_listed_with_presence_sensor_and_health(env: Env) -> None:
    body = env.client.get("/api/v1/actuators").json()
    by_aid = {a["aid"]: a for a in body["items"]}
    assert {"home-1", "abs-ok", "abs-bias"} <= set(by_aid)
    assert by_aid["home-1"]["present"] is True
    assert by_aid["home-1"]["sensor_kind"] == "incremental"
    assert by_aid["abs-ok"]["sensor_kind"] == "absolute"
    assert by_aid["abs-ok"]["health"]["status"] in ("NORMAL", "CHECK_FUNCTION", "FAILURE")


def test_homing_over_the_api_finds_the_offset(env: Env, checks: dict[str, Any]) -> None:
    c = env.client
    cid = checks["home"]["check_id"]
    events = checks["home_events"]
    kinds = [e for e, _ in events]
    assert kinds[0] == "status" and kinds[-1] == "result", kinds
    samples = [s for e, d in events if e == "samples" for s in d]
    assert len(samples) > 20  # ~50 Hz for ~3 s
    ts = [s["t"] for s in samples]
    assert ts == sorted(ts) and all(s["check_id"] == cid for s in samples)
    assert {"y_hat", "criterion", "force_n", "p_t"} <= set(samples[-1])
    result = events[-1][1]
    assert result["outcome"] == "ok", result["reason"]
    first = checks["home_trace"]  # asked for right after the stream's result event
    assert first.status_code == 200, first.text
    assert first.json()["source"] == "store" and first.json()["points"] > 20
    assert abs(result["offset_m"] - HOME_OFFSET) <= 0.3e-3, (result["offset_m"], HOME_OFFSET)
    assert abs(result["y_hat_m"] - HOME_Y) <= 0.3e-3, result  # the plant's true position
    assert abs(result["sensor_value_m"] - (HOME_Y - HOME_OFFSET)) <= 1e-5, result
    assert result["service"] == "api-live" and result["refused"] is False
    chk = c.get(f"/api/v1/checks/{cid}").json()
    assert chk["state"] == "finished" and chk["outcome"] == "ok"
    assert chk["result"]["offset_m"] == result["offset_m"]
    assert chk["result"]["started_at"].endswith("Z")
    off = c.get("/api/v1/actuators/home-1/offset").json()
    assert off["check_id"] == cid and off["offset_m"] == result["offset_m"]
    latest = c.get("/api/v1/actuators/home-1/result/latest").json()
    assert latest["check_id"] == cid
    hist = c.get("/api/v1/actuators/home-1/checks").json()
    assert hist["items"][0]["check_id"] == cid and hist["items"][0]["trace_points"] > 20
    tr = c.get(f"/api/v1/checks/{cid}/trace").json()
    assert tr["points"] > 20 and {"t", "y_hat", "criterion_n", "force_n", "p_t"} <= set(
        tr["fields"]
    )
    csv = c.get(f"/api/v1/checks/{cid}/trace.csv")
    assert csv.status_code == 200 and csv.text.startswith("t,")
    png = c.get(f"/api/v1/checks/{cid}/report.png")
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    health = c.get("/api/v1/actuators/home-1/health").json()
    assert health["status"] == "NORMAL" and health["ne107"]["letter"] == "N"


def test_second_check_while_running_is_409(checks: dict[str, Any]) -> None:
    busy = checks["busy"]
    assert busy.status_code == 409, busy.text
    err = busy.json()["error"]
    assert err["code"] == "check_already_running"
    assert err["details"]["check_id"] == checks["home"]["check_id"]


def test_biased_sensor_self_check_is_a_fault(env: Env, checks: dict[str, Any]) -> None:
    events = checks["bias_events"]
    assert events and events[-1][0] == "result", events[-3:]
    r = events[-1][1]
    assert r["outcome"] == "fault" and abs(r["residual_m"] - BIAS_M) <= 0.3e-3, r
    assert abs(r["y_hat_m"] - BIAS_Y) <= 0.3e-3, r
    a = env.client.get("/api/v1/actuators/abs-bias").json()
    assert a["health"]["status"] == "FAILURE" and a["health"]["ne107"]["letter"] == "F"
    assert a["last_result"]["check_id"] == checks["bias"]["check_id"]
    text = env.client.get("/metrics").text
    assert 'standstill_checks_total{kind="self_check",outcome="fault"} 1' in text
    assert 'standstill_checks_total{kind="homing",outcome="ok"} 1' in text
    assert "standstill_active_checks 0" in text


def test_refusals_from_the_real_service(env: Env) -> None:
    c = env.client
    r = c.post("/api/v1/actuators/abs-ok/checks", json={"kind": "homing"}, headers=AUTH)
    assert r.status_code == 422 and r.json()["error"]["code"] == "wrong_sensor"
    r = c.post("/api/v1/actuators/nobody/checks", json={"kind": "homing"}, headers=AUTH)
    assert r.status_code == 404 and r.json()["error"]["code"] == "actuator_not_found"
    bare = TestClient(c.app)  # no token
    r = bare.post("/api/v1/actuators/abs-ok/checks", json={"kind": "self_check"})
    assert r.status_code == 401 and r.json()["error"]["code"] == "auth_required"
    r = bare.get("/api/v1/actuators/abs-ok")
    assert r.status_code == 401 and r.json()["error"]["code"] == "auth_required"


def test_absent_actuator_is_503(env: Env) -> None:
    with plant_process(
        PLANT_GONE, env.tmp, "plant-gone", listen=[], connect=[env.service_port]
    ) as proc:
        assert env.svc.wait_actuator("gone-1", 60.0), f"gone-1 not discovered ({proc.poll()=})"
        stop_process(proc)
        assert env.svc.wait_actuator("gone-1", 15.0, present=False)
    r = env.client.post("/api/v1/actuators/gone-1/checks", json={"kind": "homing"}, headers=AUTH)
    assert r.status_code == 503, r.text
    assert r.json()["error"]["code"] == "actuator_not_present"
    a = env.client.get("/api/v1/actuators/gone-1").json()
    assert a["present"] is False


def test_a_finished_check_is_shown_once_its_record_can_be_read(env: Env) -> None:
    """The port tells of a check's end only once the history has written it: the trace,
    offset and history a client asks for next are there (they are written on the
    history's own thread, after the end is published)."""
    seen: dict[str, Any] = {}
    done = threading.Event()
    store = env.port.history
    assert store is not None

    def on_end(result: Any) -> None:
        rec = store.get(result.check_id)
        seen["state"] = rec.state if rec is not None else None
        seen["trace"] = store.trace(result.check_id) is not None
        seen["outcome"] = result.outcome.value
        done.set()

    for _ in range(2):  # one retry of an abort on a loaded host, as run_watched
        view = env.port.start_check("abs-ok", "self_check")
        unsubscribe = env.port.subscribe_live(view.check_id, lambda s: None, on_end)
        try:
            assert done.wait(60.0), "no end of the check"
        finally:
            unsubscribe()
        if seen["outcome"] != "aborted":
            break
        done.clear()
    assert seen["state"] == "finished"
    assert seen["trace"] is True or seen["outcome"] == "aborted"
    chk = env.port.get_check(view.check_id)
    assert chk is not None and chk.state == "finished" and chk.result is not None
    assert chk.result.outcome.value == seen["outcome"]
