"""The REST API against a scripted service port: every endpoint, status and error body.

The port (:class:`tests.fake_service.FakePort`) runs the service's real history, health
policy and schedule driver, but no check; the networked service behind the same API is
exercised in ``test_api_live.py``.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.api.metrics import render_metrics
from service.engine.store import STOPPED_REASON, CheckStore
from service.port import PortMetrics, ServicePort
from service.settings import Settings

from ..support.fake_service import FakePort, make_trace

WRITE = "w-token-0123456789"
READ = "r-token-0123456789"
AUTH = {"Authorization": f"Bearer {WRITE}"}
READER = {"Authorization": f"Bearer {READ}"}


def settings(tmp_path: Path, **sections: Any) -> Settings:
    """The API tests' settings: a store under ``tmp_path``, a write and a read token."""
    base = Settings(
        instance="fake-1",
        store={"path": tmp_path / "checks.sqlite3"},
        http={"tokens": [WRITE], "read_tokens": [READ]},
    )
    return base.with_changes(**sections) if sections else base


def populate(f: FakePort) -> FakePort:
    f.add("press-7", "incremental")
    f.add("press-8", "absolute")
    f.add("press-9", "absolute", present=False, health="NORMAL", reason="gone")
    return f


@pytest.fixture
def fake(tmp_path: Path) -> Iterator[FakePort]:
    with FakePort(settings(tmp_path)) as f:
        yield populate(f)


@pytest.fixture
def client(fake: FakePort) -> Iterator[TestClient]:
    """A client that reads with the read token (reads need one by default)."""
    app = create_app(fake.settings, fake)
    with TestClient(app, headers=READER) as c:
        yield c


@pytest.fixture
def bare(fake: FakePort) -> Iterator[TestClient]:
    """A client that sends no token unless a request names one."""
    with TestClient(create_app(fake.settings, fake)) as c:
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


def test_the_fake_satisfies_the_port_protocol(fake: FakePort) -> None:
    assert isinstance(fake, ServicePort)


# ------------------------------------------------------------------ system
def test_liveness_readiness(client: TestClient, fake: FakePort) -> None:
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
    fake.ready = True
    assert client.get("/readyz").json()["details"] == {"session": "open", "instance": "fake-1"}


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
def test_list_and_get_actuators(client: TestClient, fake: FakePort) -> None:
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
    client: TestClient, fake: FakePort, health: str, letter: str, colour: str
) -> None:
    fake.add("x", health=health, reason="because")
    h = client.get("/api/v1/actuators/x/health").json()
    assert h["status"] == health and h["reason"] == "because"
    assert h["ne107"]["letter"] == letter and h["ne107"]["colour"] == colour


def test_unknown_health_name_is_reported_as_failure(client: TestClient, fake: FakePort) -> None:
    fake.add("x", health="WEIRD")  # type: ignore[arg-type]  # a newer service's name
    h = client.get("/api/v1/actuators/x/health").json()
    assert h["status"] == "FAILURE" and "WEIRD" in h["reason"]


# ------------------------------------------------------------ start checks
def test_start_check_202_location_and_state(client: TestClient, fake: FakePort) -> None:
    r = client.post("/api/v1/actuators/press-7/checks", json={"kind": "homing"}, headers=AUTH)
    assert r.status_code == 202
    body = r.json()
    cid = body["check_id"]
    # room in the engine: it runs at once, so it has no place in the queue
    assert body["state"] == "running" and body["position"] is None
    assert body["aid"] == "press-7" and body["kind"] == "homing"
    assert r.headers["location"] == f"/api/v1/checks/{cid}" == body["url"]
    assert body["links"]["live"] == f"/api/v1/checks/{cid}/live"
    chk = client.get(f"/api/v1/checks/{cid}").json()
    assert chk["state"] == "running" and chk["phase"] == "baseline" and chk["result"] is None
    assert chk["position"] is None and chk["queued_at"] <= chk["started_at"]
    a = client.get("/api/v1/actuators/press-7").json()
    assert a["active_check_id"] == cid and a["health"]["status"] == "CHECK_FUNCTION"
    assert a["health"]["check_id"] == cid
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
    h = client.get("/api/v1/actuators/press-7/health").json()
    assert h["status"] == "NORMAL" and h["check_id"] == cid and "+7.370 mm" in h["reason"]


def test_checks_wait_in_the_queue_with_their_position(tmp_path: Path) -> None:
    s = settings(tmp_path, engine={"max_queued": 2})
    with FakePort(s, max_running=1) as fake, TestClient(create_app(s, fake), headers=READER) as c:
        fake.add("a-1", "incremental")
        fake.add("a-2", "absolute")
        fake.add("a-3", "incremental")
        fake.add("a-4", "incremental")
        first = start(c, "a-1", "homing")
        r = c.post("/api/v1/actuators/a-2/checks", json={"kind": "self_check"}, headers=AUTH)
        assert r.status_code == 202 and r.json()["state"] == "queued"
        assert r.json()["position"] == 0
        second = r.json()["check_id"]
        third = c.post("/api/v1/actuators/a-3/checks", json={"kind": "homing"}, headers=AUTH)
        assert third.json()["state"] == "queued" and third.json()["position"] == 1
        # the queue holds two: a fourth is refused, and says why
        err = assert_error(
            c.post("/api/v1/actuators/a-4/checks", json={"kind": "homing"}, headers=AUTH),
            503,
            "queue_full",
        )
        assert err["message"]
        # a queued check is busy too: its actuator takes no second one
        assert_error(
            c.post("/api/v1/actuators/a-2/checks", json={"kind": "self_check"}, headers=AUTH),
            409,
            "check_already_running",
        )
        chk = c.get(f"/api/v1/checks/{second}").json()
        assert chk["state"] == "queued" and chk["position"] == 0 and chk["result"] is None
        a2 = c.get("/api/v1/actuators/a-2").json()
        assert a2["active_check_id"] == second
        assert a2["active_check_state"] == "queued" and a2["queue_position"] == 0
        a3 = c.get("/api/v1/actuators/a-3").json()
        assert a3["active_check_state"] == "queued" and a3["queue_position"] == 1
        a1 = c.get("/api/v1/actuators/a-1").json()
        assert a1["active_check_state"] == "running" and a1["queue_position"] is None
        assert "standstill_queued_checks 2" in c.get("/metrics").text
        fake.finish(first)  # room: the first in the queue runs, the other moves up
        assert c.get(f"/api/v1/checks/{second}").json()["state"] == "running"
        chk3 = c.get(f"/api/v1/checks/{third.json()['check_id']}").json()
        assert chk3["state"] == "queued" and chk3["position"] == 0
        assert "standstill_queued_checks 1" in c.get("/metrics").text
        assert fake.started == [("a-1", "homing"), ("a-2", "self_check")]


def test_start_check_refusals(client: TestClient, fake: FakePort) -> None:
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


def test_auth_refusals(bare: TestClient, fake: FakePort) -> None:
    client = bare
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
    err = assert_error(client.post(url, json=body, headers=READER), 403, "insufficient_scope")
    assert err["details"] == {"required_scope": "write", "token_scope": "read"}
    # Auth is checked before the body: no token and a bad body is still a 401.
    assert_error(client.post(url, json={"kind": "x"}), 401, "auth_required")
    assert fake.started == []


READS = (
    "/api/v1/actuators",
    "/api/v1/actuators/press-7",
    "/api/v1/actuators/press-7/health",
    "/api/v1/actuators/press-7/checks",
    "/api/v1/actuators/press-7/offset",
    "/api/v1/actuators/press-7/result/latest",
    "/api/v1/actuators/press-7/calibrations",
    "/api/v1/checks",
    "/api/v1/checks/abc",
    "/api/v1/checks/abc/trace",
    "/api/v1/checks/abc/trace.csv",
    "/api/v1/checks/abc/report.png",
    "/api/v1/checks/abc/live",
    "/api/v1/schedule",
    "/metrics",
)
"""Every read of the API (ids that may not exist: the token is checked first)."""


def test_reads_need_a_token_by_default(bare: TestClient) -> None:
    for path in READS:
        r = bare.get(path)
        assert_error(r, 401, "auth_required")
        assert r.headers["www-authenticate"].startswith("Bearer"), path
        assert_error(bare.get(path, headers={"Authorization": "Bearer nope"}), 401, "invalid_token")
        for token in (READER, AUTH):
            assert bare.get(path, headers=token).status_code in (200, 404), path
    # the probes, the page, its files and the docs stay open
    for path in ("/healthz", "/readyz", "/", "/static/app.js", "/openapi.json", "/docs"):
        assert bare.get(path).status_code == 200, path


def test_anonymous_read(tmp_path: Path, fake: FakePort) -> None:
    app = create_app(settings(tmp_path, http={"anonymous_read": True}), fake)
    with TestClient(app) as c:
        for path in READS:
            assert c.get(path).status_code in (200, 404), path
        assert c.get("/api/v1/actuators").json()["count"] == 3
        # writes still need a write token
        url = "/api/v1/actuators/press-7/checks"
        assert_error(c.post(url, json={"kind": "homing"}), 401, "auth_required")
        assert_error(
            c.post(url, json={"kind": "homing"}, headers=READER), 403, "insufficient_scope"
        )
        assert fake.started == []


def test_writes_disabled_without_tokens(tmp_path: Path, fake: FakePort) -> None:
    app = create_app(settings(tmp_path, http={"tokens": [], "read_tokens": []}), fake)
    with TestClient(app) as c:
        r = c.post("/api/v1/actuators/press-7/checks", json={"kind": "homing"}, headers=AUTH)
        assert_error(r, 403, "writes_disabled")


def test_token_file_and_rotation(tmp_path: Path, fake: FakePort) -> None:
    tf = tmp_path / "tokens"
    tf.write_text("# operators\nfile-write-1\nread:file-read-1\n\n")
    s = settings(tmp_path, http={"tokens": [], "read_tokens": [], "token_file": tf})
    app = create_app(s, fake)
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
def test_check_resources(client: TestClient, fake: FakePort) -> None:
    cid = start(client)
    assert_error(client.get(f"/api/v1/checks/{cid}/report.png"), 409, "check_not_finished")
    fake.finish(cid)
    # The service keeps results in memory and traces in its history only.
    tr = client.get(f"/api/v1/checks/{cid}/trace").json()
    assert tr["source"] == "store" and tr["points"] == 300
    assert tr["fields"][:3] == ["t", "p_p", "p_n"]
    assert tr["trace"]["criterion_n"][0] is None  # NaN → null
    truth = make_trace()
    assert tr["trace"]["p_p"] == pytest.approx(truth["p_p"])
    assert tr["trace"]["y_hat"] == pytest.approx(truth["y_hat"])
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


def test_aborted_check_without_trace(client: TestClient, fake: FakePort) -> None:
    cid = start(client, "press-8", "self_check")
    fake.finish(cid, "aborted", "window not granted within 5.0 s")
    chk = client.get(f"/api/v1/checks/{cid}").json()
    assert chk["outcome"] == "aborted" and chk["reason"].startswith("window not granted")
    for suffix in ("/trace", "/trace.csv", "/report.png"):
        assert_error(client.get(f"/api/v1/checks/{cid}{suffix}"), 404, "no_trace")


def test_a_damaged_stored_trace_is_a_clear_error_and_the_result_stays(
    client: TestClient, fake: FakePort
) -> None:
    cid = start(client)
    fake.finish(cid, trace=make_trace(500))
    store = fake._history.store  # type: ignore[union-attr]
    with store._lock:
        store._conn.execute("UPDATE checks SET trace_z = ? WHERE check_id = ?", (b"rot", cid))
        store._conn.commit()
    for suffix in ("/trace", "/trace.csv", "/report.png"):
        body = assert_error(client.get(f"/api/v1/checks/{cid}{suffix}"), 500, "trace_unreadable")
        assert "not a stored trace" in body["message"], body
    assert client.get(f"/api/v1/checks/{cid}").json()["outcome"] == "ok"


def test_long_trace_is_downsampled_in_the_store(client: TestClient, fake: FakePort) -> None:
    cid = start(client)
    full = make_trace(9000)
    fake.finish(cid, trace=full)
    limit = fake.settings.store.trace_max_points
    stored = client.get(f"/api/v1/checks/{cid}").json()["trace_points"]
    assert 1000 < stored <= limit
    tr = client.get(f"/api/v1/checks/{cid}/trace").json()
    assert tr["source"] == "store" and tr["points"] == stored
    # downsampling keeps each column's extrema and the time span
    assert min(tr["trace"]["y_hat"]) == pytest.approx(min(full["y_hat"]))
    assert max(tr["trace"]["p_p"]) == pytest.approx(max(full["p_p"]))
    assert tr["trace"]["t"][0] == full["t"][0] and tr["trace"]["t"][-1] == full["t"][-1]
    assert tr["trace"]["t"] == sorted(tr["trace"]["t"])
    every = client.get(f"/api/v1/checks/{cid}/trace", params={"max_points": 0}).json()
    assert every["points"] == stored  # every stored row
    small = client.get(f"/api/v1/checks/{cid}/trace", params={"max_points": 100}).json()
    assert 50 <= small["points"] <= 100
    assert len(client.get(f"/api/v1/checks/{cid}/trace.csv").text.splitlines()) == stored + 1
    assert_error(
        client.get(f"/api/v1/checks/{cid}/trace", params={"max_points": -1}),
        422,
        "validation_error",
    )
    fake.forget(cid)
    again = client.get(f"/api/v1/checks/{cid}/trace").json()
    assert again["source"] == "store" and again["points"] == stored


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


def test_live_stream(client: TestClient, fake: FakePort) -> None:
    cid = start(client)

    def drive() -> None:
        assert fake.wait_subscribers(cid, 1, 10.0)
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
    assert [s["y_hat"] for s in samples] == pytest.approx([-0.001 * i for i in range(20)])
    assert samples[0]["criterion"] is None
    assert {s["phase"] for s in samples} == {"excite"}
    assert events[-1][1]["outcome"] == "ok" and events[-1][1]["check_id"] == cid
    assert events[-1][1]["offset_m"] == pytest.approx(0.00737)
    assert fake.subscribers(cid) == 0
    # A finished check: status and result at once.
    with client.stream("GET", f"/api/v1/checks/{cid}/live") as resp:
        done = _read_sse(resp)
    assert [e for e, _ in done] == ["status", "result"]
    assert done[1][1]["outcome"] == "ok"
    # Once the service has forgotten it, from the history.
    fake.forget(cid)
    with client.stream("GET", f"/api/v1/checks/{cid}/live") as resp:
        stored = _read_sse(resp)
    assert [e for e, _ in stored] == ["status", "result"]
    assert stored[1][1]["check_id"] == cid and stored[1][1]["outcome"] == "ok"


# ------------------------------------------------------------------ history
def test_history_latest_and_offset(client: TestClient, fake: FakePort) -> None:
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
    f1 = FakePort(s)
    f1.add("press-7")
    with TestClient(create_app(s, f1), headers=READER) as c:
        done = start(c)
        f1.finish(done)
        left = start(c)  # the service dies with this one running
    f1.close()  # the history closed cleanly, but the running check never finished: a crash
    with FakePort(s) as f2, TestClient(create_app(s, f2), headers=READER) as c:
        # a new process: the service has not seen press-7 yet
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
        assert_error(
            c.post("/api/v1/actuators/press-7/checks", json={"kind": "homing"}, headers=AUTH),
            404,
            "actuator_not_found",
        )


def test_injected_store_is_left_open(tmp_path: Path) -> None:
    store = CheckStore(tmp_path / "x.sqlite3")
    s = settings(tmp_path)
    with FakePort(s, store=store) as fake, TestClient(create_app(s, fake), headers=READER) as c:
        fake.add("press-7")
        fake.finish(start(c))
    assert store.history().total == 1  # still open after the service closed its history
    assert not (tmp_path / "checks.sqlite3").exists()  # the settings' store was not opened
    store.close()


# ------------------------------------------------------------------ metrics
def test_metrics(client: TestClient, fake: FakePort) -> None:
    fake.dropped = {"plant/press-7/pressure|missing field 'seq'": 3}
    fake.loop_utilisation = 0.125
    fake.loop_cost_s_per_sample = 4.5e-5
    fake.loop_lateness_p99_s = 0.00025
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
    assert "standstill_queued_checks 0" in text
    assert "standstill_actuators_present 2" in text
    assert "standstill_checks_unrecorded_total 0" in text
    assert (
        'standstill_dropped_payloads_total{key="plant/press-7/pressure",'
        "reason=\"missing field 'seq'\"} 3"
    ) in text
    assert "# TYPE standstill_loop_utilisation gauge" in text
    assert "standstill_loop_utilisation 0.125" in text
    assert "standstill_loop_cost_seconds_per_sample 4.5e-05" in text
    assert "standstill_loop_lateness_p99_seconds 0.00025" in text
    assert (
        'standstill_http_requests_total{method="POST",'
        'route="/api/v1/actuators/{aid}/checks",status="202"} 2'
    ) in text
    fake.finish(cid)
    text = client.get("/metrics").text
    assert 'standstill_checks_total{kind="homing",outcome="ok"} 2' in text
    assert "standstill_active_checks 0" in text


def test_loop_gauges_are_left_out_until_measured() -> None:
    text = render_metrics(PortMetrics(active_checks=0, queued_checks=0, actuators_present=0),
                          {}, [])  # fmt: skip
    assert "standstill_loop_" not in text and "standstill_active_checks 0" in text


def test_metric_labels_are_escaped() -> None:
    text = render_metrics(
        PortMetrics(
            active_checks=0,
            queued_checks=0,
            actuators_present=0,
            dropped_payloads={'k|a "quoted"\\ \nline': 1},
        ),
        {},
        [],
    )
    assert 'reason="a \\"quoted\\"\\\\ \\nline"' in text


# ----------------------------------------------------------------- schedule
def test_schedule_endpoint_and_loop(tmp_path: Path) -> None:
    s = settings(
        tmp_path,
        schedule={
            "rules": [{"match": "**", "kind": "homing", "on_appear": True, "jitter_s": 0}],
            "tick_s": 0.02,
        },
    )
    with FakePort(s) as fake, TestClient(create_app(s, fake), headers=READER) as c:
        populate(fake)
        # the service's schedule driver starts what is due; the API only shows the plan
        assert fake.wait_started(1, 10.0)
        assert fake.started == [("press-7", "homing")]  # homing on appear: incremental only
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
        (p,) = c.get("/api/v1/schedule").json()["items"]
        assert p["in_flight"] is False and p["at"] is None and p["attempt"] == 0
        assert fake.started == [("press-7", "homing")]  # once per appearance
    with (
        FakePort(settings(tmp_path)) as plain,
        TestClient(create_app(plain.settings, plain), headers=READER) as c,
    ):
        assert plain.schedule_plan() is None
        assert c.get("/api/v1/schedule").json() == {"items": []}


def test_history_needs_the_open_store(tmp_path: Path) -> None:
    s = settings(tmp_path)
    with (
        FakePort(s, with_history=False) as fake,
        TestClient(create_app(s, fake), headers=READER) as c,
    ):
        populate(fake)
        assert_error(c.get("/api/v1/checks"), 503, "store_unavailable")
        assert_error(c.get("/api/v1/actuators/press-7/checks"), 503, "store_unavailable")
        assert_error(c.get("/api/v1/actuators/press-7/calibrations"), 503, "store_unavailable")
        r = c.get("/readyz")
        assert r.status_code == 503 and "the check history is not open" in r.json()["reasons"]
        # the live side still works without it
        assert c.get("/api/v1/actuators/press-7").json()["present"] is True
        cid = start(c)
        fake.finish(cid)
        assert c.get(f"/api/v1/checks/{cid}").json()["outcome"] == "ok"
        assert_error(c.get(f"/api/v1/checks/{cid}/trace"), 404, "no_trace")
