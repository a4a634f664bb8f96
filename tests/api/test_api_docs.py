"""The API docs pages are served from the vendored assets, never from a CDN.

The browser test (``test_dashboard_browser.py``) renders them with the network off; these
check what the pages name and how they are served, without a browser.
"""

from __future__ import annotations

import base64
import hashlib
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.api.app import DOCS_CSP
from service.settings import Settings

from ..support.fake_service import FakePort


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(instance="docs", store={"path": tmp_path / "checks.sqlite3"})
    with FakePort(settings) as port, TestClient(create_app(settings, port)) as c:
        yield c


@pytest.mark.parametrize("path", ["/docs", "/redoc"])
def test_docs_pages_name_only_this_app(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    csp = r.headers["content-security-policy"]
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
    assert directives["default-src"] == "'self'" and directives["img-src"] == "'self' data:"
    assert directives["frame-ancestors"] == "'none'" and directives["object-src"] == "'none'"
    # the page's inline scripts run by their hashes, and nothing else inline does
    inline = re.findall(r"<script>(.*?)</script>", r.text, flags=re.S)
    hashes = {
        "'sha256-" + base64.b64encode(hashlib.sha256(code.encode()).digest()).decode() + "'"
        for code in inline
    }
    assert set(directives["script-src"].split()) == {"'self'"} | hashes
    assert "unsafe" not in directives["script-src"]
    assert csp == DOCS_CSP.format(scripts="".join(" " + h for h in sorted(hashes)))
    assert r.headers["x-frame-options"] == "DENY"
    assert r.headers["x-content-type-options"] == "nosniff"
    urls = re.findall(r"""(?:src|href|url)\s*[=:]\s*['"]([^'"]+)['"]""", r.text)
    assert urls, r.text
    for url in urls:
        assert url.startswith("/"), (path, url)  # same origin: nothing from outside
        if url.startswith("/static/"):
            assert client.get(url).status_code == 200, url
    assert "googleapis" not in r.text and "cdn." not in r.text


def test_swagger_ui_has_no_validator_badge(client: TestClient) -> None:
    text = client.get("/docs").text
    assert '"validatorUrl": null' in text
    assert "/static/vendor/swagger-ui/swagger-ui-bundle.js" in text


def test_redoc_hides_the_logo_it_cannot_load(client: TestClient) -> None:
    text = client.get("/redoc").text
    assert '<style>a[href^="https://redocly.com"] img { display: none; }</style>' in text
    assert "/static/vendor/redoc/redoc.standalone.js" in text


@pytest.mark.parametrize(
    "asset",
    [
        "swagger-ui/LICENSE",
        "swagger-ui/NOTICE",
        "swagger-ui/swagger-ui-bundle.js.LICENSE.txt",
        "swagger-ui/swagger-ui.css",
        "redoc/LICENSE",
        "redoc/redoc.standalone.js.LICENSE.txt",
    ],
)
def test_the_vendored_licences_and_assets_are_served(client: TestClient, asset: str) -> None:
    r = client.get(f"/static/vendor/{asset}")
    assert r.status_code == 200 and len(r.content) > 50, asset


def test_the_openapi_document_still_answers(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    assert doc["info"]["title"] == "standstill"
    assert "/docs" not in doc["paths"] and "/redoc" not in doc["paths"]
