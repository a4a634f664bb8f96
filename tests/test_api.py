"""The REST API against an in-memory service: every endpoint, status and error body.

The networked service behind the same API is exercised in ``test_api_live.py``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.api.background import Recorder, ScheduleDriver
from service.api.facade import LatencyStats, ServiceFacade
from service.scheduler import Scheduler, ScheduleRule
from service.settings import ScheduleRuleSettings, StandstillSettings
from service.store import STOPPED_REASON, CheckStore

from .fake_service import FakeService, make_trace

WRITE = "w-token-0123456789"
READ = "r-token-0123456789"
AUTH = {"Authorization": f"Bearer {WRITE}"}


def settings(tmp_path: Path, **kw: Any) -> StandstillSettings:
    base: dict[str, Any] = {
        "db_path": tmp_path / "checks.sqlite3",
        "tokens": [WRITE],
        "read_tokens": [READ],
    }
    base.update(kw)
    return StandstillSettings(**base)


@pytest.fixture
def fake() -> FakeService:
    f = FakeService()
    f.add("press-7", "incremental")
    f.add("press-8", "absolute")
    f.add("press-9", "absolute", present=False, health="NORMAL", reason="gone")
    return f


@pytest.fixture
def client(tmp_path: Path, fake: FakeService) -> Iterator[TestClient]:
    app = create_app(settings(tmp_path), fake)
    with TestClient(app) as c:
        yield c


def assert_error(resp: Any, status: int, code: str) -> dict[str, Any]:
    assert resp.status_code == status, resp.text
    body = resp.json()
    assert set(body) == {"error"}
    assert set(body["error"]) == {"code", "message", "details"}
    assert body["error"]["code"] == code, body
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    err: dict[str, Any] = body["error"]
    return err


def start(client: TestClient, aid: str = "press-7", kind: str = "homing") -> str:
    r = client.post(f"/api/v1/actuators/{aid}/checks", json={"kind": kind}, headers=AUTH)
    assert r.status_code == 202, r.text
    cid: str = r.json()["check_id"]
    return cid


def test_the_facade_fake_satisfies_the_protocol(fake: FakeService) -> None:
    assert isinstance(fake, ServiceFacade)


# ------------------------------------------------------------------ system
def test_liveness_readiness(client: TestClient, fake: FakeService) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["ready"] is True
    fake.ready = False
    r = client.get("/readyz")
    assert r.status_code == 503
    assert r.json() == {
        "ready": False,
        "reasons": ["zenoh session closed"],
        "details": {"session": "closed"},
    }


def test_unknown_route_and_method_have_the_error_body(client: TestClient) -> None:
    assert_error(client.get("/api/v1/nothing"), 404, "not_found")
    assert_error(client.get("/api/v2/actuators"), 404, "not_found")
    assert_error(client.delete("/api/v1/actuators"), 405, "method_not_allowed")
    assert_error(client.get("/static/nothing.js"), 404, "not_found")


def test_openapi_documents_security_examples_and_errors(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for p in (
        "/api/v1/actuators",
        "/api/v1/actuators/{aid}",
        "/api/v1/actuators/{aid}/health",
        "/api/v1/actuators/{aid}/checks",
        "/api/v1/actuators/{aid}/offset",
        "/api/v1/actuators/{aid}/result/latest",
        "/api/v1/checks",
        "/api/v1/checks/{check_id}",
        "/api/v1/checks/{check_id}/trace",
        "/api/v1/checks/{check_id}/trace.csv",
        "/api/v1/checks/{check_id}/report.png",
        "/api/v1/checks/{check_id}/live",
        "/api/v1/schedule",
        "/healthz",
        "/readyz",
        "/metrics",
    ):
        assert p in paths, p
    post = paths["/api/v1/actuators/{aid}/checks"]["post"]
    assert post["operationId"] == "actuators-start-check"
    assert {"202", "401", "403", "404", "409", "422", "503"} <= set(post["responses"])
    assert post["security"] == [{"HTTPBearer": []}]
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    start_in = spec["components"]["schemas"]["StartCheckIn"]
    assert start_in["examples"] == [{"kind": "homing"}, {"kind": "self_check"}]
    err = spec["components"]["schemas"]["ErrorResponse"]
    assert err["examples"][0]["error"]["code"] == "check_already_running"
    assert (
        "text/event-stream"
        in paths["/api/v1/checks/{check_id}/live"]["get"]["responses"]["200"]["content"]
    )
    assert "/" not in paths  # the dashboard is not part of the API


def test_dashboard_is_served(client: TestClient) -> None:
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "standstill" in r.text and "/static/app.js" in r.text
    js = client.get("/static/app.js")
    assert js.status_code == 200 and "text/event-stream" in js.text
    up = client.get("/static/vendor/uplot/uPlot.iife.min.js")
    assert up.status_code == 200 and len(up.content) > 40_000
    assert client.get("/static/vendor/uplot/LICENSE").status_code == 200


# --------------------------------------------------------------- actuators
def test_list_and_get_actuators(client: TestClient, fake: FakeService) -> None:
    r = client.get("/api/v1/actuators")
    assert r.status_code == 200
    body = r.json()
    assert body["count"] == 3 and [a["aid"] for a in body["items"]] == [
        "press-7",
        "press-8",
        "press-9",
    ]
    a = body["items"][0]
    assert a["present"] is True and a["sensor_kind"] == "incremental"
    assert a["health"]["status"] == "NORMAL"
    assert a["health"]["ne107"] == {
        "letter": "N",
        "label": "Normal",
        "colour": "#1a9641",
        "priority": 5,
    }
    assert a["links"]["checks"] == "/api/v1/actuators/press-7/checks"
    assert body["items"][2]["present"] is False
    one = client.get("/api/v1/actuators/press-8").json()
    assert one["aid"] == "press-8" and one["last_result"] is None
    assert_error(client.get("/api/v1/actuators/nope"), 404, "actuator_not_found")
    err = assert_error(client.get("/api/v1/actuators/bad%20id"), 422, "validation_error")
    assert err["details"][0]["loc"] == ["path", "aid"]
    h = client.get("/api/v1/actuators/press-7/health").json()
    assert h["status"] == "NORMAL" and h["ne107"]["letter"] == "N"
    assert_error(client.get("/api/v1/actuators/nope/health"), 404, "actuator_not_found")


@pytest.mark.parametrize(
    ("health", "letter", "colour"),
    [
        ("FAILURE", "F", "#d7191c"),
        ("CHECK_FUNCTION", "C", "#f28e2b"),
        ("OFF_SPEC", "S", "#f2cf1d"),
        ("MAINTENANCE_REQUIRED", "M", "#2b83ba"),
    ],
)
def test_ne107_colours(
    client: TestClient, fake: FakeService, health: str, letter: str, colour: str
) -> None:
    fake.add("x", health=health, reason="because")
    h = client.get("/api/v1/actuators/x/health").json()
    assert h["status"] == health and h["reason"] == "because"
    assert h["ne107"]["letter"] == letter and h["ne107"]["colour"] == colour


def test_unknown_health_name_is_reported_as_failure(client: TestClient, fake: FakeService) -> None:
    fake.add("x", health="WEIRD")
    h = client.get("/api/v1/actuators/x/health").json()
    assert h["status"] == "FAILURE" and "WEIRD" in h["reason"]


# ------------------------------------------------------------ start checks
def test_start_check_202_location_and_state(client: TestClient, fake: FakeService) -> None:
    r = client.post("/api/v1/actuators/press-7/checks", json={"kind": "homing"}, headers=AUTH)
    assert r.status_code == 202
    body = r.json()
    cid = body["check_id"]
    assert body["state"] == "queued" and body["aid"] == "press-7" and body["kind"] == "homing"
    assert r.headers["location"] == f"/api/v1/checks/{cid}" == body["url"]
    assert body["links"]["live"] == f"/api/v1/checks/{cid}/live"
    chk = client.get(f"/api/v1/checks/{cid}").json()
    assert chk["state"] == "running" and chk["phase"] == "baseline" and chk["result"] is None
    a = client.get("/api/v1/actuators/press-7").json()
    assert a["active_check_id"] == cid and a["health"]["status"] == "CHECK_FUNCTION"
    # Recorded as running in the history at once.
    page = client.get("/api/v1/actuators/press-7/checks", params={"outcome": "running"}).json()
    assert [c["check_id"] for c in page["items"]] == [cid]
    # 409 while it runs, with the running check's id.
    err = assert_error(
        client.post("/api/v1/actuators/press-7/checks", json={"kind": "homing"}, headers=AUTH),
        409,
        "check_already_running",
    )
    assert err["details"]["check_id"] == cid
    fake.finish(cid)
    chk = client.get(f"/api/v1/checks/{cid}").json()
    assert chk["state"] == "finished" and chk["outcome"] == "ok"
    assert chk["result"]["offset_m"] == pytest.approx(0.00737)
    assert chk["trace_points"] == 300


def test_start_check_refusals(client: TestClient, fake: FakeService) -> None:
    url = "/api/v1/actuators/{}/checks"
    r = client.post(url.format("press-9"), json={"kind": "self_check"}, headers=AUTH)
    err = assert_error(r, 503, "actuator_not_present")
    assert r.headers["retry-after"] == "10" and err["details"]["aid"] == "press-9"
    assert_error(
        client.post(url.format("nope"), json={"kind": "homing"}, headers=AUTH),
        404,
        "actuator_not_found",
    )
    assert_error(
        client.post(url.format("press-8"), json={"kind": "homing"}, headers=AUTH),
        422,
        "wrong_sensor",
    )
    for bad in ({}, {"kind": "calibrate"}, {"kind": "homing", "extra": 1}, [1]):
        assert_error(
            client.post(url.format("press-7"), json=bad, headers=AUTH), 422, "validation_error"
        )
    r = client.post(
        url.format("press-7"),
        content=b"{not json",
        headers={**AUTH, "Content-Type": "application/json"},
    )
    assert_error(r, 422, "validation_error")
    assert fake.started == []


def test_auth_refusals(client: TestClient, fake: FakeService) -> None:
    url = "/api/v1/actuators/press-7/checks"
    body = {"kind": "homing"}
    r = client.post(url, json=body)
    assert_error(r, 401, "auth_required")
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert_error(
        client.post(url, json=body, headers={"Authorization": "Basic abc"}), 401, "auth_required"
    )
    assert_error(
        client.post(url, json=body, headers={"Authorization": "Bearer"}), 401, "auth_required"
    )
    r = client.post(url, json=body, headers={"Authorization": "Bearer wrong"})
    assert_error(r, 401, "invalid_token")
    assert 'error="invalid_token"' in r.headers["www-authenticate"]
    err = assert_error(
        client.post(url, json=body, headers={"Authorization": f"Bearer {READ}"}),
        403,
        "insufficient_scope",
    )
    assert err["details"] == {"required_scope": "write", "token_scope": "read"}
    # Auth is checked before the body: no token and a bad body is still a 401.
    assert_error(client.post(url, json={"kind": "x"}), 401, "auth_required")
    assert fake.started == []
    # Reads are open by default.
    assert client.get("/api/v1/actuators").status_code == 200


def test_writes_disabled_without_tokens(tmp_path: Path, fake: FakeService) -> None:
    app = create_app(settings(tmp_path, tokens=[], read_tokens=[]), fake)
    with TestClient(app) as c:
        r = c.post("/api/v1/actuators/press-7/checks", json={"kind": "homing"}, headers=AUTH)
        assert_error(r, 403, "writes_disabled")


def test_read_auth(tmp_path: Path, fake: FakeService) -> None:
    app = create_app(settings(tmp_path, read_auth=True), fake)
    with TestClient(app) as c:
        for path in ("/api/v1/actuators", "/api/v1/checks", "/api/v1/schedule", "/metrics"):
            assert_error(c.get(path), 401, "auth_required")
            assert_error(
                c.get(path, headers={"Authorization": "Bearer nope"}), 401, "invalid_token"
            )
            assert c.get(path, headers={"Authorization": f"Bearer {READ}"}).status_code == 200
            assert c.get(path, headers=AUTH).status_code == 200
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        assert c.get("/").status_code == 200  # the page itself asks for the token


def test_token_file_and_rotation(tmp_path: Path, fake: FakeService) -> None:
    tf = tmp_path / "tokens"
    tf.write_text("# operators\nfile-write-1\nread:file-read-1\n\n")
    app = create_app(settings(tmp_path, tokens=[], read_tokens=[], token_file=tf), fake)
    with TestClient(app) as c:
        url = "/api/v1/actuators/press-7/checks"
        ok = c.post(url, json={"kind": "homing"}, headers={"Authorization": "Bearer file-write-1"})
        assert ok.status_code == 202
        fake.finish(ok.json()["check_id"])
        assert_error(
            c.post(url, json={"kind": "homing"}, headers={"Authorization": "Bearer file-read-1"}),
            403,
            "insufficient_scope",
        )
        tf.write_text("write:file-write-2\n")
        assert_error(
            c.post(url, json={"kind": "homing"}, headers={"Authorization": "Bearer file-write-1"}),
            401,
            "invalid_token",
        )
        r = c.post(url, json={"kind": "homing"}, headers={"Authorization": "Bearer file-write-2"})
        assert r.status_code == 202
        tf.unlink()
        assert_error(
            c.post(url, json={"kind": "homing"}, headers={"Authorization": "Bearer file-write-2"}),
            403,
            "writes_disabled",
        )


# ------------------------------------------------------------------ checks
def test_check_resources(client: TestClient, fake: FakeService) -> None:
    cid = start(client)
    assert_error(client.get(f"/api/v1/checks/{cid}/report.png"), 409, "check_not_finished")
    fake.finish(cid)
    tr = client.get(f"/api/v1/checks/{cid}/trace").json()
    assert tr["source"] == "memory" and tr["points"] == 300
    assert tr["fields"][:3] == ["t", "p_p", "p_n"]
    assert tr["trace"]["criterion_n"][0] is None  # NaN → null
    csv = client.get(f"/api/v1/checks/{cid}/trace.csv")
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    assert f'filename="check-{cid}.csv"' in csv.headers["content-disposition"]
    lines = csv.text.splitlines()
    assert lines[0].split(",")[:3] == ["t", "p_p", "p_n"] and len(lines) == 301
    crit = lines[0].split(",").index("criterion_n")
    assert lines[1].split(",")[crit] == "" and float(lines[2].split(",")[crit]) == 1.0
    png = client.get(f"/api/v1/checks/{cid}/report.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n" and len(png.content) > 10_000
    # Once the service forgets it, everything comes from the store.
    fake.forget(cid)
    chk = client.get(f"/api/v1/checks/{cid}").json()
    assert chk["state"] == "finished" and chk["result"]["outcome"] == "ok"
    tr2 = client.get(f"/api/v1/checks/{cid}/trace").json()
    assert tr2["source"] == "store" and tr2["points"] == 300
    assert client.get(f"/api/v1/checks/{cid}/report.png").status_code == 200
    for suffix in ("", "/trace", "/trace.csv", "/report.png", "/live"):
        assert_error(client.get(f"/api/v1/checks/nope{suffix}"), 404, "check_not_found")
    assert_error(client.get("/api/v1/checks/bad%24id"), 422, "validation_error")


def test_aborted_check_without_trace(client: TestClient, fake: FakeService) -> None:
    cid = start(client, "press-8", "self_check")
    fake.finish(cid, "aborted", "window not granted within 5.0 s")
    chk = client.get(f"/api/v1/checks/{cid}").json()
    assert chk["outcome"] == "aborted" and chk["reason"].startswith("window not granted")
    for suffix in ("/trace", "/trace.csv", "/report.png"):
        assert_error(client.get(f"/api/v1/checks/{cid}{suffix}"), 404, "no_trace")


def test_long_trace_is_downsampled_in_the_store(client: TestClient, fake: FakeService) -> None:
    cid = start(client)
    fake.finish(cid, trace=make_trace(9000))
    mem = client.get(f"/api/v1/checks/{cid}/trace").json()
    assert mem["source"] == "memory" and 1000 < mem["points"] <= 2000
    assert (
        client.get(f"/api/v1/checks/{cid}/trace", params={"max_points": 0}).json()["points"] == 9000
    )
    small = client.get(f"/api/v1/checks/{cid}/trace", params={"max_points": 100}).json()
    assert 50 <= small["points"] <= 100
    assert len(client.get(f"/api/v1/checks/{cid}/trace.csv").text.splitlines()) == 9001
    assert_error(
        client.get(f"/api/v1/checks/{cid}/trace", params={"max_points": -1}),
        422,
        "validation_error",
    )
    fake.forget(cid)
    tr = client.get(f"/api/v1/checks/{cid}/trace").json()
    assert tr["source"] == "store" and 1000 < tr["points"] <= 2000


def _read_sse(resp: Any) -> list[tuple[str, Any]]:
    events: list[tuple[str, Any]] = []
    event = None
    for line in resp.iter_lines():
        if line.startswith("event: "):
            event = line[len("event: ") :]
        elif line.startswith("data: ") and event is not None:
            events.append((event, json.loads(line[len("data: ") :])))
            event = None
    return events


def test_live_stream(client: TestClient, fake: FakeService) -> None:
    cid = start(client)

    def drive() -> None:
        deadline = time.monotonic() + 5
        while fake.subscribers(cid) == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        for i in range(20):
            fake.emit(
                cid,
                {
                    "check_id": cid,
                    "t": 10 + i * 0.02,
                    "y_hat": -0.001 * i,
                    "criterion": float("nan") if i == 0 else 1.0,
                    "force_n": 2.0,
                    "p_t": 2e5,
                    "phase": "excite",
                },
            )
            time.sleep(0.002)
        fake.finish(cid)

    th = threading.Thread(target=drive)
    th.start()
    with client.stream("GET", f"/api/v1/checks/{cid}/live") as resp:
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("text/event-stream")
        events = _read_sse(resp)
    th.join()
    kinds = [e for e, _ in events]
    assert kinds[0] == "status" and kinds[-1] == "result" and "samples" in kinds
    assert events[0][1]["check_id"] == cid and events[0][1]["state"] == "running"
    samples = [s for e, d in events if e == "samples" for s in d]
    assert [s["t"] for s in samples] == pytest.approx([10 + i * 0.02 for i in range(20)])
    assert samples[0]["criterion"] is None
    assert events[-1][1]["outcome"] == "ok" and events[-1][1]["check_id"] == cid
    assert fake.subscribers(cid) == 0
    # A finished check: status and result at once.
    with client.stream("GET", f"/api/v1/checks/{cid}/live") as resp:
        done = _read_sse(resp)
    assert [e for e, _ in done] == ["status", "result"]
    assert done[1][1]["outcome"] == "ok"


# ------------------------------------------------------------------ history
def test_history_latest_and_offset(client: TestClient, fake: FakeService) -> None:
    assert_error(client.get("/api/v1/actuators/press-7/offset"), 404, "no_offset")
    assert_error(client.get("/api/v1/actuators/press-7/result/latest"), 404, "no_result")
    ids = []
    for outcome in ("ok", "aborted", "ok", "aborted"):
        cid = start(client)
        fake.finish(cid, outcome, "" if outcome == "ok" else "force bound")
        ids.append(cid)
    s = start(client, "press-8", "self_check")
    fake.finish(s, "fault", "residual beyond tolerance")
    page = client.get("/api/v1/actuators/press-7/checks", params={"limit": 3}).json()
    assert page["total"] == 4 and page["limit"] == 3 and page["offset"] == 0
    assert [c["check_id"] for c in page["items"]] == ids[::-1][:3]
    assert page["next_offset"] == 3
    page2 = client.get("/api/v1/actuators/press-7/checks", params={"limit": 3, "offset": 3}).json()
    assert [c["check_id"] for c in page2["items"]] == [ids[0]] and page2["next_offset"] is None
    aborted = client.get("/api/v1/actuators/press-7/checks", params={"outcome": "aborted"}).json()
    assert [c["check_id"] for c in aborted["items"]] == [ids[3], ids[1]]
    assert (
        client.get("/api/v1/actuators/press-7/checks", params={"kind": "self_check"}).json()[
            "total"
        ]
        == 0
    )
    assert (
        client.get(
            "/api/v1/actuators/press-7/checks", params={"since": "2000-01-01T00:00:00Z"}
        ).json()["total"]
        == 4
    )
    assert (
        client.get(
            "/api/v1/actuators/press-7/checks", params={"until": "2000-01-01T00:00:00Z"}
        ).json()["total"]
        == 0
    )
    all_checks = client.get("/api/v1/checks").json()
    assert all_checks["total"] == 5
    assert (
        client.get("/api/v1/checks", params={"aid": "press-8"}).json()["items"][0]["outcome"]
        == "fault"
    )
    assert_error(client.get("/api/v1/checks", params={"limit": 0}), 422, "validation_error")
    assert_error(client.get("/api/v1/checks", params={"limit": 501}), 422, "validation_error")
    assert_error(client.get("/api/v1/checks", params={"outcome": "maybe"}), 422, "validation_error")
    assert_error(
        client.get("/api/v1/checks", params={"since": "yesterday"}), 422, "validation_error"
    )
    assert_error(
        client.get(
            "/api/v1/checks",
            params={"since": "2026-01-02T00:00:00Z", "until": "2026-01-01T00:00:00Z"},
        ),
        422,
        "validation_error",
    )
    assert_error(client.get("/api/v1/actuators/nope/checks"), 404, "actuator_not_found")
    off = client.get("/api/v1/actuators/press-7/offset").json()
    assert off["check_id"] == ids[2] and off["offset_m"] == pytest.approx(0.00737)
    assert off["uncertainty_m"] == pytest.approx(1.95e-4)
    latest = client.get("/api/v1/actuators/press-7/result/latest").json()
    assert latest["check_id"] == ids[3] and latest["outcome"] == "aborted"
    latest_ok = client.get(
        "/api/v1/actuators/press-8/result/latest", params={"kind": "self_check"}
    ).json()
    assert latest_ok["outcome"] == "fault"
    assert_error(client.get("/api/v1/actuators/nope/offset"), 404, "actuator_not_found")
    assert_error(client.get("/api/v1/actuators/nope/result/latest"), 404, "actuator_not_found")
    a8 = client.get("/api/v1/actuators/press-8").json()
    assert a8["health"]["status"] == "FAILURE" and a8["last_result"]["outcome"] == "fault"


def test_persistence_across_a_restart(tmp_path: Path) -> None:
    s = settings(tmp_path)
    f1 = FakeService()
    f1.add("press-7")
    with TestClient(create_app(s, f1)) as c:
        done = start(c)
        f1.finish(done)
        left = start(c)  # the service dies with this one running
    # Lifespan ended cleanly, but the running check was never finished: a crash.
    f2 = FakeService()  # a new process: the service has not seen press-7 yet
    with TestClient(create_app(s, f2)) as c:
        chk = c.get(f"/api/v1/checks/{left}").json()
        assert chk["state"] == "finished" and chk["outcome"] == "aborted"
        assert chk["reason"] == STOPPED_REASON
        ok = c.get(f"/api/v1/checks/{done}").json()
        assert ok["outcome"] == "ok"
        tr = c.get(f"/api/v1/checks/{done}/trace").json()
        assert tr["source"] == "store" and tr["points"] == 300
        assert c.get(f"/api/v1/checks/{done}/report.png").status_code == 200
        # Known from the history only: listed, not present, history readable.
        a = c.get("/api/v1/actuators/press-7").json()
        assert a["present"] is False and a["health"]["status"] == "FAILURE"
        assert a["last_result"]["check_id"] == left
        assert c.get("/api/v1/actuators").json()["count"] == 1
        assert c.get("/api/v1/actuators/press-7/checks").json()["total"] == 2
        assert c.get("/api/v1/actuators/press-7/offset").json()["check_id"] == done


def test_injected_store_is_left_open(tmp_path: Path, fake: FakeService) -> None:
    store = CheckStore(tmp_path / "x.sqlite3")
    with TestClient(create_app(settings(tmp_path), fake, store=store)) as c:
        fake.finish(start(c))
    assert store.history().total == 1  # still open after the app stopped
    store.close()


# ------------------------------------------------------------------ metrics
def test_metrics(client: TestClient, fake: FakeService) -> None:
    fake.dropped = {"plant/press-7/pressure|missing field 'seq'": 3}
    fake.latency = LatencyStats([0.001, 0.005], [90, 99], 100, 0.12)
    cid = start(client)
    fake.finish(cid)
    cid = start(client)
    r = client.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain; version=0.0.4")
    text = r.text
    assert "# TYPE standstill_checks_total counter" in text
    assert 'standstill_checks_total{kind="homing",outcome="ok"} 1' in text
    assert 'standstill_checks_stored{outcome="ok"} 1' in text
    assert 'standstill_checks_stored{outcome="running"} 1' in text
    assert "standstill_active_checks 1" in text
    assert "standstill_actuators_present 2" in text
    assert (
        'standstill_dropped_payloads_total{key="plant/press-7/pressure",'
        "reason=\"missing field 'seq'\"} 3"
    ) in text
    assert 'standstill_loop_latency_seconds_bucket{le="0.001"} 90' in text
    assert 'standstill_loop_latency_seconds_bucket{le="+Inf"} 100' in text
    assert "standstill_loop_latency_seconds_sum 0.12" in text
    assert "standstill_loop_latency_seconds_count 100" in text
    assert (
        'standstill_http_requests_total{method="POST",'
        'route="/api/v1/actuators/{aid}/checks",status="202"} 2'
    ) in text
    fake.finish(cid)


def test_metric_labels_are_escaped() -> None:
    from service.api.facade import ServiceMetrics
    from service.api.metrics import render_metrics

    text = render_metrics(
        ServiceMetrics(active_checks=0, dropped_payloads={'k|a "quoted"\\ \nline': 1}),
        {},
        {},
        0,
        [],
    )
    assert 'reason="a \\"quoted\\"\\\\ \\nline"' in text


# ----------------------------------------------------------------- schedule
def test_schedule_endpoint_and_loop(tmp_path: Path, fake: FakeService) -> None:
    s = settings(
        tmp_path,
        schedules=[{"match": "**", "kind": "homing", "on_appear": True, "jitter_s": 0}],
        schedule_tick_s=0.02,
    )
    with TestClient(create_app(s, fake)) as c:
        deadline = time.monotonic() + 5
        while not fake.started and time.monotonic() < deadline:
            time.sleep(0.01)
        assert fake.started == [("press-7", "homing")]
        plan = c.get("/api/v1/schedule").json()["items"]
        assert plan == [
            {
                "aid": "press-7",
                "kind": "homing",
                "rule": "homing on appear on **",
                "at": plan[0]["at"],
                "attempt": 0,
                "in_flight": True,
            }
        ]
        cid = c.get("/api/v1/actuators/press-7").json()["active_check_id"]
        fake.finish(cid)
        deadline = time.monotonic() + 5
        while c.get("/api/v1/schedule").json()["items"][0]["in_flight"]:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert c.get("/api/v1/schedule").json()["items"][0]["at"] is None
    with TestClient(create_app(settings(tmp_path), fake)) as c:
        assert c.get("/api/v1/schedule").json() == {"items": []}


class _Clock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_schedule_driver_retries_refusals_and_follows_results(fake: FakeService) -> None:
    clock = _Clock(1_790_000_000.0)
    sch = Scheduler([ScheduleRule(kind="self_check", every_s=3600, jitter_s=0)], clock=clock)
    driver = ScheduleDriver(sch, fake, last_runs=lambda aid: {})
    rec = Recorder()
    rec.on_finished(driver.check_finished)
    fake.add_listener(rec)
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
    assert p.at == pytest.approx(1_790_000_000.0 + 3600) and p.attempt == 0
    # Busy: an operator's check is running when the schedule comes due.
    clock.t += 3600
    busy = fake.start_check("press-8", "self_check")
    (ev3,) = driver.tick()
    assert ev3.refused == "check_already_running" and ev3.check_id is None
    fake.finish(busy)
    # Gone: not present any more, so no plan.
    fake.set_present("press-8", False)
    assert driver.tick() == [] and driver.plan() == []
    assert rec.finished[("self_check", "ok")] == 2 and rec.unrecorded > 0


def test_schedule_driver_gives_up_on_a_check_that_never_ends(fake: FakeService) -> None:
    clock = _Clock(1_790_000_000.0)
    sch = Scheduler([ScheduleRule(kind="homing", on_appear=True, jitter_s=0)], clock=clock)
    driver = ScheduleDriver(sch, fake, stale_after_s=100)
    (ev,) = driver.tick()
    clock.t += 101
    assert driver.tick() == [] and driver.in_flight() == {}
    (p,) = driver.plan()
    assert p.attempt == 1 and p.at is not None and p.at > clock.t
    fake.finish(ev.check_id or "")
    driver.check_finished({"check_id": ev.check_id, "outcome": "ok"})  # late: ignored


# ------------------------------------------------------------------ settings
def test_settings_from_env_and_toml(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STANDSTILL_TOKENS", "a, b")
    monkeypatch.setenv("STANDSTILL_READ_TOKENS", '["r"]')
    monkeypatch.setenv("STANDSTILL_PORT", "9001")
    monkeypatch.setenv(
        "STANDSTILL_SCHEDULES", '[{"match": "press-*", "kind": "self_check", "every_h": 8}]'
    )
    s = StandstillSettings()
    assert [t.get_secret_value() for t in s.tokens] == ["a", "b"]
    assert [t.get_secret_value() for t in s.read_tokens] == ["r"]
    assert s.port == 9001 and s.host == "127.0.0.1"
    assert s.schedule_rules()[0].every_s == 8 * 3600
    assert "a" not in repr(s.tokens)  # secrets are not printed
    toml = tmp_path / "standstill.toml"
    toml.write_text(
        'host = "0.0.0.0"\nport = 8123\nretention_days = 30\n'
        '[[schedules]]\nmatch = "**"\nkind = "homing"\non_appear = true\n'
    )
    monkeypatch.delenv("STANDSTILL_SCHEDULES")
    t = StandstillSettings.load(toml)
    assert t.host == "0.0.0.0" and t.port == 9001  # the environment wins over the file
    assert t.retention().max_age_s == 30 * 86400
    assert t.schedule_rules()[0].on_appear is True
    assert type(t) is StandstillSettings
    with pytest.raises(FileNotFoundError):
        StandstillSettings.load(tmp_path / "missing.toml")
    with pytest.raises(ValueError):
        ScheduleRuleSettings(kind="self_check")
    with pytest.raises(ValueError):
        ScheduleRuleSettings(every_h=1, cron="* * * * *")
    with pytest.raises(ValueError):
        StandstillSettings(retry_base_s=100, retry_max_s=10)


def test_history_needs_the_open_store(tmp_path: Path, fake: FakeService) -> None:
    c = TestClient(create_app(settings(tmp_path), fake))  # no `with`: no lifespan, no store
    assert_error(c.get("/api/v1/checks"), 503, "store_unavailable")
    r = c.get("/readyz")
    assert r.status_code == 503 and "the check history is not open" in r.json()["reasons"]
