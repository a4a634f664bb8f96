"""The REST API against hostile input, with figures: each item of the attacker run (issue 11).

Bounded values, strict bodies, the body limit and the short 422, one log line per 500,
a fixed set of metric series, security headers on every response, OpenAPI's security as
enforced, report PNGs rendered concurrently and cached, token files and logs.
"""

from __future__ import annotations

import json
import logging
import os
import random
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.api.errors import MAX_ECHO, MAX_ERRORS
from service.api.guard import API_CSP
from service.api.server import HttpServer
from service.api.strict import strict_loads
from service.settings import Settings

from ..support.fake_service import FakePort, make_trace

WRITE = "hardening-write-0123"
READ = "hardening-read-0123"
AUTH = {"Authorization": f"Bearer {WRITE}"}
READER = {"Authorization": f"Bearer {READ}"}
START = "/api/v1/actuators/press-7/checks"


def _settings(tmp: Path, **http: Any) -> Settings:
    return Settings(
        instance="hard",
        store={"path": tmp / "checks.sqlite3"},
        http={"tokens": [WRITE], "read_tokens": [READ], **http},
    )


@pytest.fixture
def fake(tmp_path: Path) -> Iterator[FakePort]:
    with FakePort(_settings(tmp_path)) as f:
        f.add("press-7", "incremental")
        f.add("press-8", "absolute")
        yield f


@pytest.fixture
def client(fake: FakePort) -> Iterator[TestClient]:
    with TestClient(create_app(fake.settings, fake), raise_server_exceptions=False) as c:
        yield c


def error_of(resp: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert resp.status_code == status, resp.text[:500]
    body = resp.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "details"}
    assert body["error"]["code"] == code, body
    err: dict[str, Any] = body["error"]
    return err


# ------------------------------------------------------------ bounded values
@pytest.mark.parametrize(
    "query",
    [
        "offset=9223372036854775808",  # the attacker's: SQLite's OverflowError, a 500
        "offset=1000000001",
        "offset=" + "9" * 5000,
        "limit=9223372036854775808",
        "max_points=1e3",
        "since=1e30",
        "since=0.5",  # Unix seconds: pydantic would take them
        "since=2026-01-01",  # a date, not a date-time
        "since=2026-01-01T00:00:00%2B99:99",
        "until=9999-99-99T00:00:00Z",
        "since=2026-01-02T00:00:00Z&until=2026-01-01T00:00:00Z",
        "aid=%01%0A",
        "limt=5",  # a typo: not silently ignored
        "=x",
    ],
)
def test_hostile_queries_are_422_after_the_token(client: TestClient, query: str) -> None:
    url = f"/api/v1/checks?{query}"
    error_of(client.get(url), 401, "auth_required")  # without a token: nothing is judged
    err = error_of(client.get(url, headers=READER), 422, "validation_error")
    assert err["details"] and len(json.dumps(err)) < 2_000


def test_the_largest_values_are_served(client: TestClient) -> None:
    page = client.get("/api/v1/checks?offset=1000000000&limit=500", headers=READER).json()
    assert page["items"] == [] and page["offset"] == 1_000_000_000
    same = "2026-01-01T00:00:00Z"  # an empty interval: an empty page
    r = client.get(f"/api/v1/checks?since={same}&until={same}", headers=READER)
    assert r.status_code == 200 and r.json()["total"] == 0
    for t in ("0001-01-01T00:00:00%2B01:00", "9999-12-31T23:59:59-13:00"):
        assert client.get(f"/api/v1/checks?since={t}", headers=READER).status_code == 200


@pytest.mark.parametrize(
    "path",
    [
        "/api/v1/actuators/" + "a" * 65,
        "/api/v1/actuators/a%00b",
        "/api/v1/actuators/%E2%80%AE",
        "/api/v1/checks/" + "%FF" * 10,
    ],
)
def test_hostile_ids_are_422(client: TestClient, path: str) -> None:
    err = error_of(client.get(path, headers=READER), 422, "validation_error")
    assert err["details"][0]["loc"][0] == "path"


def test_an_id_with_a_slash_matches_no_route(client: TestClient) -> None:
    error_of(client.get("/api/v1/checks/..%2F..%2Fetc", headers=READER), 404, "not_found")


# --------------------------------------------------------------- bodies
@pytest.mark.parametrize(
    ("body", "why"),
    [
        (b'{"kind": NaN}', "NaN is not a JSON value"),
        (b'{"kind": "homing", "x": -Infinity}', "-Infinity is not a JSON value"),
        (b'{"kind": 1e309}', "out of range"),
        (b'{"kind": ' + b"1" * 5000 + b"}", "out of range"),
        (b'{"kind": 9223372036854775808}', "out of range"),
        (b'"\xff\xfe"', "not UTF-8"),
        (b"[" * 30_000 + b"]" * 30_000, "nested too deeply"),
        (b"{not json", "Expecting property name"),
    ],
)
def test_bodies_outside_json_are_422(
    client: TestClient, fake: FakePort, body: bytes, why: str
) -> None:
    for url in (START, "/api/v1/actuators/press-7/calibrations"):
        r = client.post(url, content=body, headers={**AUTH, "Content-Type": "application/json"})
        err = error_of(r, 422, "validation_error")
        assert err["details"][0]["type"] == "json_invalid"
        assert why in err["details"][0]["msg"], err
    assert fake.started == []


@pytest.mark.parametrize("value", ["NaN", "Infinity", "1e308", "-2.5"])
def test_out_of_range_numbers_in_a_valid_document_are_422(client: TestClient, value: str) -> None:
    body = f'{{"check_ids": ["abc"], "reference_m": {value}}}'.encode()
    r = client.post(
        "/api/v1/actuators/press-7/calibrations",
        content=body,
        headers={**AUTH, "Content-Type": "application/json"},
    )
    error_of(r, 422, "validation_error")


def test_strict_loads() -> None:
    assert strict_loads(b'{"a": [1, -2.5e3, "x", null, true]}') == {
        "a": [1, -2500.0, "x", None, True]
    }
    assert strict_loads(str(2**63 - 1)) == 2**63 - 1
    for bad in ("NaN", "[Infinity]", "1e400", str(2**63), "-" + "9" * 30, b"\x80"):
        with pytest.raises(json.JSONDecodeError):
            strict_loads(bad)


# ---------------------------------------------------- body limit, short 422
def test_request_body_limit(client: TestClient, fake: FakePort) -> None:
    limit = fake.settings.http.max_body_bytes
    assert limit == 65_536
    at = json.dumps({"kind": "x" * (limit - 12)}).encode()
    assert len(at) == limit
    r = client.post(START, content=at, headers={**AUTH, "Content-Type": "application/json"})
    err = error_of(r, 422, "validation_error")  # read whole, refused on its merits
    over = at[:-2] + b'x"}'
    assert len(over) == limit + 1
    r = client.post(START, content=over, headers={**AUTH, "Content-Type": "application/json"})
    err = error_of(r, 413, "payload_too_large")
    assert err["details"] == {"limit_bytes": limit}
    assert r.headers["x-content-type-options"] == "nosniff"
    # 1 MB, as the attacker sent: refused from its Content-Length, before it is read
    r = client.post(START, content=b"x" * 1_000_000, headers=AUTH)
    error_of(r, 413, "payload_too_large")

    # a chunked body (no Content-Length) is counted as it comes
    def chunks() -> Iterator[bytes]:
        for _ in range(100):
            yield b"x" * 1024

    r = client.post(START, content=chunks(), headers=AUTH)
    assert "content-length" not in r.request.headers
    error_of(r, 413, "payload_too_large")
    # a chunked body under the limit is handed to the app whole
    r = client.post(
        START,
        content=iter([b'{"kind":', b' "homing"}']),
        headers={**AUTH, "Content-Type": "application/json"},
    )
    assert r.status_code == 202, r.text
    assert fake.started == [("press-7", "homing")]


def test_the_limit_is_a_setting(tmp_path: Path, fake: FakePort) -> None:
    app = create_app(_settings(tmp_path, max_body_bytes=2048), fake)
    with TestClient(app) as c:
        r = c.post(START, content=b"{" + b" " * 2048 + b"}", headers=AUTH)
        assert error_of(r, 413, "payload_too_large")["details"] == {"limit_bytes": 2048}
    with pytest.raises(ValueError):
        Settings(http={"max_body_bytes": 10})


def test_a_422_echoes_little(client: TestClient) -> None:
    big = "x" * 60_000
    r = client.post(START, json={"kind": big}, headers=AUTH)
    err = error_of(r, 422, "validation_error")
    echoed = err["details"][0]["input"]
    assert isinstance(echoed, str) and echoed.endswith("(60002 characters)")
    assert len(echoed) < MAX_ECHO + 40
    assert len(r.content) < 1_000, len(r.content)  # 60 kB in, under 1 kB out
    many = {"kind": "homing", **{f"k{i}": i for i in range(5000)}}
    r = client.post(START, json=many, headers=AUTH)
    details = error_of(r, 422, "validation_error")["details"]
    assert len(details) == MAX_ERRORS + 1
    assert details[-1] == {
        "loc": [],
        "msg": f"{5000 - MAX_ERRORS} more errors not listed",
        "type": "too_many_errors",
    }
    assert len(r.content) < 4_000, len(r.content)
    key = "k" * 10_000
    r = client.post(START, json={"kind": "homing", key: 1}, headers=AUTH)
    loc = error_of(r, 422, "validation_error")["details"][0]["loc"]
    assert loc[0] == "body" and len(loc[1]) < 100 and loc[1].startswith("kkk")


# ------------------------------------------------------------ one line per 500
def test_an_unexpected_error_is_one_line_with_an_id(
    client: TestClient, fake: FakePort, caplog: pytest.LogCaptureFixture, monkeypatch: Any
) -> None:
    def broken() -> Any:
        raise RuntimeError("the port broke: secret detail")

    monkeypatch.setattr(fake, "list_actuators", broken)
    caplog.set_level(logging.DEBUG)
    r = client.get("/api/v1/actuators", headers=READER)
    err = error_of(r, 500, "internal_error")
    error_id = err["details"]["error_id"]
    assert re.fullmatch(r"[0-9a-f]{12}", error_id) and error_id in err["message"]
    assert "secret detail" not in r.text and "RuntimeError" not in r.text
    assert r.headers["content-security-policy"] == API_CSP
    errors = [rec for rec in caplog.records if rec.levelno >= logging.WARNING]
    assert len(errors) == 1, [rec.getMessage() for rec in errors]
    line = errors[0].getMessage()
    assert line == f"internal error {error_id} on GET /api/v1/actuators: RuntimeError"
    assert errors[0].exc_info is None and "\n" not in line
    debug = [rec for rec in caplog.records if rec.levelno == logging.DEBUG and rec.exc_info]
    assert len(debug) == 1 and error_id in debug[0].getMessage()  # the traceback, at DEBUG


def test_a_500_on_a_real_server_is_logged_once(
    fake: FakePort, caplog: pytest.LogCaptureFixture, monkeypatch: Any
) -> None:
    """uvicorn's own logger says nothing: the guard answered, nothing was re-raised."""

    def broken() -> Any:
        raise RuntimeError("boom")

    monkeypatch.setattr(fake, "list_actuators", broken)
    caplog.set_level(logging.INFO)
    with HttpServer(create_app(fake.settings, fake), "127.0.0.1", 0) as http:
        for _ in range(3):
            r = httpx.get(f"{http.url}/api/v1/actuators", headers=READER, timeout=10)
            assert r.status_code == 500 and r.json()["error"]["code"] == "internal_error"
            assert "server" not in r.headers  # uvicorn does not name itself
    lines = [rec for rec in caplog.records if rec.levelno >= logging.WARNING]
    assert len(lines) == 3, [(rec.name, rec.getMessage()) for rec in lines]
    assert {rec.name for rec in lines} == {"service.api.guard"}
    assert sum(len(rec.getMessage().splitlines()) for rec in lines) == 3


# ------------------------------------------------------------- metric labels
def _series(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith("standstill_http_requests_total{")]


def test_metric_labels_are_a_fixed_set(client: TestClient) -> None:
    """3,000 hostile requests (ids with control characters, unknown routes and methods)."""
    rng = random.Random(11)
    alphabet = ["%00", "%01", "%0A", "%0D", "%22", "%5C", "%7F", "%E2%80%AE", "%FF", "a", "-"]

    def junk() -> str:
        return "".join(rng.choice(alphabet) for _ in range(rng.randint(1, 12)))

    client.get("/api/v1/actuators", headers=READER)
    before = client.get("/metrics", headers=READER).text
    templates = [
        "/api/v1/actuators/{}",
        "/api/v1/actuators/{}/checks",
        "/api/v1/checks/{}",
        "/api/v1/checks/{}/report.png",
        "/api/v1/{}",
        "/{}",
        "/static/{}",
        "/api/v1/checks/{}/trace/{}",
    ]
    methods = ["GET", "POST", "DELETE", "PATCH", "PROPFIND", "X-" + "Y" * 20]
    for i in range(3000):
        url = rng.choice(templates).replace("{}", junk())
        method = methods[i % len(methods)]
        r = client.request(method, url, headers=READER if i % 2 else {})
        assert r.status_code < 500, (method, url, r.status_code)
    after = client.get("/metrics", headers=READER).text
    series = _series(after)
    print(
        f"\n/metrics: {len(before)} B, {len(_series(before))} HTTP series before; "
        f"{len(after)} B, {len(series)} series after 3,000 hostile requests"
    )
    assert len(series) <= 60, series
    assert len(after) - len(before) < 6_000
    labels = [re.search(r'method="([^"]*)",route="([^"]*)"', s) for s in series]
    assert all(m is not None for m in labels)
    assert {m.group(1) for m in labels if m} <= {"GET", "POST", "DELETE", "PATCH", "other"}
    routes = {m.group(2) for m in labels if m}
    assert all(r == "unmatched" or "%" not in r and "\\" not in r for r in routes), routes
    assert "/api/v1/actuators/{aid}" in routes and "unmatched" in routes


# -------------------------------------------------------- security headers
SECURITY = {
    "x-content-type-options": "nosniff",
    "x-frame-options": "DENY",
    "referrer-policy": "no-referrer",
}


def test_security_headers_on_every_response(client: TestClient, fake: FakePort) -> None:
    cid = fake.start_check("press-7", "homing").check_id
    fake.finish(cid)
    responses = {
        "json": client.get("/api/v1/actuators", headers=READER),
        "401": client.get("/api/v1/actuators"),
        "404": client.get("/nothing"),
        "405": client.delete("/api/v1/actuators", headers=READER),
        "413": client.post(START, content=b"x" * 70_000, headers=AUTH),
        "422": client.get("/api/v1/checks?limit=0", headers=READER),
        "csv": client.get(f"/api/v1/checks/{cid}/trace.csv", headers=READER),
        "png": client.get(f"/api/v1/checks/{cid}/report.png", headers=READER),
        "sse": client.get(f"/api/v1/checks/{cid}/live", headers=READER),
        "metrics": client.get("/metrics", headers=READER),
        "probe": client.get("/healthz"),
        "static": client.get("/static/app.js"),
        "openapi": client.get("/openapi.json"),
        "page": client.get("/"),
        "docs": client.get("/docs"),
        "redoc": client.get("/redoc"),
    }
    for what, r in responses.items():
        for name, value in SECURITY.items():
            assert r.headers.get(name) == value, (what, name, r.headers)
        csp = r.headers["content-security-policy"]
        assert "frame-ancestors 'none'" in csp, (what, csp)
        assert "unsafe-eval" not in csp
        if what not in ("page", "docs", "redoc"):
            assert csp == API_CSP, (what, csp)
    page = responses["page"].headers["content-security-policy"]
    assert "script-src 'self';" in page and "style-src 'self';" in page  # nothing inline


# ---------------------------------------------- OpenAPI says what is enforced
@pytest.mark.parametrize("anonymous", [False, True], ids=["token", "anonymous"])
def test_openapi_security_is_what_is_enforced(
    tmp_path: Path, fake: FakePort, anonymous: bool
) -> None:
    app = create_app(_settings(tmp_path, anonymous_read=anonymous), fake)
    with TestClient(app) as c:
        spec = c.get("/openapi.json").json()
        assert set(spec["components"]["securitySchemes"]) == {"HTTPBearer"}
        assert "HTTPValidationError" not in json.dumps(spec)
        seen = 0
        for path, ops in spec["paths"].items():
            for method, op in ops.items():
                url = re.sub(r"\{[^}]+\}", "press-7", path)
                r = c.request(method.upper(), url, json={"kind": "homing"})
                # what the service must enforce: writes always, reads unless anonymous
                is_read = method == "get" and (path.startswith("/api/v1/") or path == "/metrics")
                must = method in ("post", "put", "patch", "delete") or (is_read and not anonymous)
                assert ("security" in op) is must, (method, path)
                if must:
                    assert op["security"] == [{"HTTPBearer": []}], (path, method)
                    assert "401" in op["responses"]
                    assert r.status_code == 401, (method, path, r.status_code)
                else:
                    assert "401" not in op["responses"], (path, method)
                    assert r.status_code != 401, (method, path, r.text)
                assert "422" not in op["responses"] or "ErrorResponse" in json.dumps(
                    op["responses"]["422"]
                )
                seen += 1
        assert seen >= 20
        for probe in ("/healthz", "/readyz"):
            assert "security" not in spec["paths"][probe]["get"]
        assert ("security" in spec["paths"]["/metrics"]["get"]) is not anonymous


def test_allow_names_every_method_of_a_path(client: TestClient) -> None:
    r = client.request("PUT", "/api/v1/actuators/press-7/calibrations", headers=AUTH)
    error_of(r, 405, "method_not_allowed")
    assert r.headers["allow"] == "GET, POST"


# ------------------------------------------------------------------- reports
def _finished(fake: FakePort, n: int) -> list[str]:
    ids = []
    for i in range(n):
        aid = f"rep-{i}"
        fake.add(aid, "incremental")
        cid = fake.start_check(aid, "homing").check_id
        fake.finish(cid, trace=make_trace(1500))
        ids.append(cid)
    return ids


def test_reports_render_concurrently_once_each_and_are_cached(fake: FakePort) -> None:
    ids = _finished(fake, 4)
    app = create_app(fake.settings, fake)
    renderer = app.state.ctx.reports
    with HttpServer(app, "127.0.0.1", 0) as http:
        # warm matplotlib up (its first figure loads fonts)
        with httpx.Client(base_url=http.url, headers=READER, timeout=60) as cl:
            assert cl.get(f"/api/v1/checks/{ids[0]}/report.png").status_code == 200
        assert renderer.renders == 1
        got: dict[str, list[bytes]] = {cid: [] for cid in ids[1:]}
        errors: list[str] = []

        def fetch(cid: str) -> None:
            r = httpx.get(f"{http.url}/api/v1/checks/{cid}/report.png", headers=READER, timeout=60)
            if r.status_code != 200 or r.content[:8] != b"\x89PNG\r\n\x1a\n":
                errors.append(f"{cid}: {r.status_code}")
            got[cid].append(r.content)

        # three checks, three requests each, all at once
        threads = [threading.Thread(target=fetch, args=(c,)) for c in ids[1:] for _ in range(3)]
        t0 = time.monotonic()
        for th in threads:
            th.start()
        for th in threads:
            th.join(60)
        wall = time.monotonic() - t0
        assert errors == []
        print(
            f"\nreport.png: 9 requests for 3 checks in {wall:.2f} s, "
            f"{renderer.renders - 1} renders, at most {renderer.peak_running} at once"
        )
        assert renderer.renders == 4  # once per check, however many asked at once
        assert renderer.peak_running == 2  # not one at a time: the pool's two workers
        for pngs in got.values():
            assert len(set(pngs)) == 1
        # again: from the cache, without rendering
        t0 = time.monotonic()
        r = httpx.get(f"{http.url}/api/v1/checks/{ids[1]}/report.png", headers=READER, timeout=60)
        cached_s = time.monotonic() - t0
        assert r.content == got[ids[1]][0] and renderer.renders == 4
        print(f"report.png from the cache in {cached_s * 1e3:.1f} ms")


def test_report_cache_is_bounded(fake: FakePort) -> None:
    app = create_app(fake.settings, fake)
    renderer = app.state.ctx.reports
    renderer.cache_size = 2
    ids = _finished(fake, 3)
    with TestClient(app, headers=READER) as c:
        for cid in ids:
            assert c.get(f"/api/v1/checks/{cid}/report.png").status_code == 200
        assert renderer.renders == 3
        c.get(f"/api/v1/checks/{ids[2]}/report.png")
        assert renderer.renders == 3  # the newest is kept
        c.get(f"/api/v1/checks/{ids[0]}/report.png")
        assert renderer.renders == 4  # the oldest was dropped


# ---------------------------------------------------------------- token files
@pytest.mark.parametrize(
    ("mode", "warned"),
    [(0o600, False), (0o640, False), (0o644, True), (0o606, True), (0o620, True)],
)
def test_a_token_file_others_can_read_is_warned_about(
    tmp_path: Path, fake: FakePort, caplog: pytest.LogCaptureFixture, mode: int, warned: bool
) -> None:
    tf = tmp_path / "tokens"
    tf.write_text(f"file-token-{mode:o}-abcdef\nread:file-read-{mode:o}-abcdef\n")
    os.chmod(tf, mode)
    caplog.set_level(logging.DEBUG)
    app = create_app(_settings(tmp_path, tokens=[], read_tokens=[], token_file=tf), fake)
    with TestClient(app) as c:
        r = c.get(
            "/api/v1/actuators", headers={"Authorization": f"Bearer file-read-{mode:o}-abcdef"}
        )
        assert r.status_code == 200
    warnings = [rec.getMessage() for rec in caplog.records if rec.levelno == logging.WARNING]
    if warned:
        assert len(warnings) == 1, warnings
        assert f"(mode {mode:04o})" in warnings[0] and "chmod 600" in warnings[0]
    else:
        assert warnings == []
    assert not [m for m in (rec.getMessage() for rec in caplog.records) if "abcdef" in m]


def test_no_token_is_ever_logged(
    client: TestClient, fake: FakePort, caplog: pytest.LogCaptureFixture, monkeypatch: Any
) -> None:
    caplog.set_level(logging.DEBUG)
    wrong = "wrong-token-ffffffff"
    for headers in (AUTH, READER, {"Authorization": f"Bearer {wrong}"}):
        client.get("/api/v1/actuators", headers=headers)
        client.post(START, json={"kind": "nope"}, headers=headers)
        client.post(START, content=b"x" * 70_000, headers=headers)
    monkeypatch.setattr(fake, "get_actuator", lambda aid: 1 / 0)
    client.get("/api/v1/actuators/press-7", headers=AUTH)  # a 500, traceback at DEBUG
    text = "\n".join(
        rec.getMessage()
        + (logging.Formatter().formatException(rec.exc_info) if rec.exc_info else "")
        for rec in caplog.records
    )
    assert "internal error" in text
    for secret in (WRITE, READ, wrong):
        assert secret not in text


# ------------------------------------------------------------ token variants
def _variants(token: str) -> list[bytes]:
    """Authorization values near a valid write token that must not pass as it.

    (Whitespace around the value is HTTP's optional whitespace: the same token.)
    """
    near = [
        token[:-1],
        token[1:],
        token + "x",
        "x" + token,
        token.upper(),
        token.swapcase(),
        token[::-1],
        token * 2,
        token[: len(token) // 2],
        token.replace("-", "_"),
        token.replace("0", "O"),
        token + "\x00",
        "\x00" + token,
        token[:5] + "\x00" + token[5:],
        f"{token},{token}",
        f"{token} {token}",
        f'"{token}"',
        READ,
        READ + token,
        "",
        " ",
        "null",
        "undefined",
        "*",
        "%",
    ]
    values = [f"Bearer {v}".encode("latin-1") for v in near]
    values += [
        f"Basic {token}".encode(),
        f"Token {token}".encode(),
        f"Bearer: {token}".encode(),
        f"Bearer={token}".encode(),
        f"Bearer{token}".encode(),
        f"{token}".encode(),
        f"Bearer\t{token}".encode(),
        f"Digest {token}".encode(),
        f"Bearer {token.replace('e', 'е')}".encode(),  # a Cyrillic e
        f"Bearer {token}\u200b".encode(),  # a zero-width space
        f"Bearer {token}".encode("utf-16-le"),
        f"Bearer {token[:-1]}\xe9".encode("latin-1"),
        b"Bearer \xff\xfe" + token.encode(),
        b"Bearer " + token.encode() + b"\x80",
        b"Bearer " + b"A" * 8000,
    ]
    valid = f"Bearer {token}".encode()
    assert all(v.strip() != valid for v in values)
    return values


def test_no_variant_of_a_token_starts_a_check(client: TestClient, fake: FakePort) -> None:
    values = _variants(WRITE)
    statuses: dict[int, int] = {}
    for value in values:
        for url, body in (
            (START, {"kind": "homing"}),
            ("/api/v1/actuators/press-7/calibrations/revert", None),
        ):
            r = client.post(url, json=body, headers={"Authorization": value})
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
            assert r.status_code in (401, 403), (value[:60], r.status_code, r.text)
    # and without the header at all, or with it twice (the first one counts, and it is wrong)
    r = client.post(
        START,
        json={"kind": "homing"},
        headers=[("Authorization", "Bearer x"), ("Authorization", f"Bearer {WRITE}")],
    )
    assert r.status_code == 401
    assert client.post(START, json={"kind": "homing"}).status_code == 401
    print(f"\n{len(values)} token variants x 2 mutations: {statuses}, 0 accepted")
    assert len(values) >= 40 and fake.started == []
    assert client.post(START, json={"kind": "homing"}, headers=AUTH).status_code == 202
