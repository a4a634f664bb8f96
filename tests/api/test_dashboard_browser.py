"""The dashboard in headless Chromium, on the real service and a simulated plant.

The page is served by uvicorn on a loopback port in front of the service's in-process
port (:class:`~service.engine.local_port.LocalPort`); the service
(:func:`~service.engine.service.build_service`, with its history) runs in this process
over Zenoh, the plant adapter in a subprocess. Reads need a token, so the page
first asks for one; with a read token it shows the actuators but a check is
refused; with the write token it starts a homing from the actuator table,
watches it live and checks the result the page shows, its redrawn plots and its
row in the history. The page runs under its Content-Security-Policy: any
violation (an inline style or script) fails the test, and no token may appear
in a URL the page asks for. Needs Debian's Chromium (/usr/bin/chromium) and the
``playwright`` package (its driver only; no browser download).

The API docs (``/docs``, ``/redoc``) are rendered with the network off: every request
that leaves the app's own origin is aborted and counted (none may be made), in front
of a scripted port (:class:`tests.fake_service.FakePort`; the docs need no engine), and so
is the panel of a service that does not answer commissioning.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

CHROMIUM = Path("/usr/bin/chromium")
if not CHROMIUM.exists():
    pytest.skip(
        "Debian's chromium is not installed at /usr/bin/chromium (apt-get install chromium)",
        allow_module_level=True,
    )
sync_api = pytest.importorskip(
    "playwright.sync_api", reason="the playwright package is not installed (pip install playwright)"
)

from service.api import create_app  # noqa: E402
from service.api.server import HttpServer  # noqa: E402
from service.engine.local_port import LocalPort  # noqa: E402
from service.engine.service import build_service  # noqa: E402
from service.settings import Settings  # noqa: E402

from ..support.fake_service import FakePort  # noqa: E402
from ..support.zenoh_util import free_port, peer_config, plant_process  # noqa: E402

pytestmark = pytest.mark.zenoh

OFFSET = float(np.random.default_rng(20261214).uniform(-8e-3, 8e-3))
TOKEN = "browser-test-token"
READ_TOKEN = "browser-read-token"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
PLANT = f"""
[[actuator]]
aid = "home-ui"
y_m = 0.006
sensor = "incremental"
incremental_offset_m = {OFFSET!r}
seed = 31

[[actuator]]
aid = "abs-ui"
y_m = -0.003
sensor = "absolute"
seed = 32
"""


@pytest.fixture(scope="module")
def base_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    tmp = tmp_path_factory.mktemp("browser")
    sp = free_port()
    settings = Settings(
        instance="browser",
        check={"window_timeout_s": 1.5},
        store={"path": tmp / "checks.sqlite3"},
        http={"tokens": [TOKEN], "read_tokens": [READ_TOKEN], "port": 0},
    )
    with (
        build_service(settings, peer_config(listen=[sp])) as svc,
        plant_process(PLANT, tmp, "plant", listen=[], connect=[sp]) as proc,
    ):
        for aid in ("home-ui", "abs-ui"):
            assert svc.wait_actuator(aid, 60.0), f"{aid} not discovered ({proc.poll()=})"
        with HttpServer(create_app(settings, LocalPort(svc)), "127.0.0.1", 0) as http:
            yield http.url


@contextmanager
def _dashboard_page(problems: list[str], also_allowed: str | None = None) -> Iterator[Any]:
    """A page in headless Chromium whose page errors and console errors go to ``problems``
    (but the refusals the tests provoke, and lines with ``also_allowed``)."""

    def on_console(msg: Any) -> None:
        if msg.type != "error" or _refusal_logged(msg.text):
            return
        if also_allowed is None or also_allowed not in msg.text:
            problems.append(f"console {msg.type}: {msg.text}")

    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1100})
            page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
            page.on("console", on_console)
            yield page
        finally:
            browser.close()


def test_start_a_homing_from_the_page_and_see_its_result(base_url: str, tmp_path: Path) -> None:
    problems: list[str] = []
    with _dashboard_page(problems) as page:
        urls: list[str] = []
        page.on("request", lambda req: urls.append(req.url))
        page.goto(base_url + "/")
        csp = page.evaluate(
            "async () => (await fetch('/')).headers.get('content-security-policy')"
        )
        assert "script-src 'self';" in csp and "style-src 'self';" in csp, csp

        # Reads need a token: the page asks for one and says why; the probe is open.
        sync_api.expect(page.locator("#message")).to_contain_text("auth_required")
        sync_api.expect(page.locator("#token-state")).to_have_text("token needed to read")
        sync_api.expect(page.locator("#ready")).to_have_text("ready")
        home = page.locator('tr[data-aid="home-ui"] button[data-action="homing"]')
        assert home.count() == 0

        # A read token shows the actuators; a check is refused, and the page says why.
        page.fill("#token", READ_TOKEN)
        page.click("#token-save")
        sync_api.expect(home).to_be_enabled(timeout=15_000)
        badge = page.locator('tr[data-aid="home-ui"] .badge')
        sync_api.expect(badge).to_have_attribute("data-health", "NORMAL")
        # the badge's colour is set through the CSSOM (the CSP blocks style attributes)
        colour = badge.evaluate("b => getComputedStyle(b).backgroundColor")
        assert colour == "rgb(26, 150, 65)", colour
        assert page.locator('tr[data-aid="abs-ui"] button[data-action="homing"]').count() == 0
        home.click()
        sync_api.expect(page.locator("#message")).to_contain_text("insufficient_scope")

        page.fill("#token", TOKEN)
        page.click("#token-save")
        sync_api.expect(page.locator("#token-state")).to_have_text("token set")
        aborted: list[str] = []
        # every state the page shows, as it shows it
        page.evaluate(
            """() => { window.__states = [];
              const el = document.querySelector('#check-state');
              new MutationObserver(() => window.__states.push(el.textContent.trim()))
                .observe(el, {childList: true, characterData: true, subtree: true}); }"""
        )
        for _attempt in range(2):
            page.evaluate("() => { window.__states = []; }")
            home.click()
            message = page.locator("#message")
            sync_api.expect(message).to_contain_text("queued as")
            queued = message.inner_text().split("queued as")[1].strip()
            # the page follows the new check (not the one before)
            sync_api.expect(page.locator("#check-title")).to_contain_text(queued)
            state = page.locator("#check-state")
            sync_api.expect(state).to_have_text("finished", timeout=45_000)
            outcome = page.locator("#check-outcome").get_attribute("data-outcome")
            if outcome != "aborted":
                # a check that ran showed it was running (an abort may be too quick)
                assert "running" in page.evaluate("() => window.__states")
                break
            # A real-time check may abort on a loaded host (window revoked, stale
            # samples); that is the estimator's business, tested elsewhere. Once more.
            aborted.append(page.locator("#check-reason").inner_text())
            sync_api.expect(home).to_be_enabled(timeout=10_000)
        assert outcome == "ok", (outcome, page.locator("#check-reason").inner_text(), aborted)
        text = page.locator("#check-comparison").inner_text()
        m = re.fullmatch(r"offset ([+-]\d+\.\d+) mm", text.strip())
        assert m is not None, text
        assert abs(float(m.group(1)) * 1e-3 - OFFSET) <= 0.3e-3, (text, OFFSET)
        # The finished check's plots are redrawn from its stored trace.
        sync_api.expect(page.locator("#trace-source")).to_contain_text("points")
        for plot in ("position", "pressure", "force", "criterion"):
            assert page.locator(f"#plot-{plot} canvas").count() >= 1, plot
        check_id = page.locator("#check-title").inner_text().split(" ")[0]
        row = page.locator(f'#history tr[data-check="{check_id}"]')
        sync_api.expect(row).to_have_count(1, timeout=5_000)
        sync_api.expect(row).to_contain_text("ok")
        sync_api.expect(page.locator("#link-csv")).to_have_attribute(
            "href", f"/api/v1/checks/{check_id}/trace.csv"
        )
        sync_api.expect(page.locator('tr[data-aid="home-ui"] .badge')).to_have_attribute(
            "data-health", "NORMAL"
        )
        # The downloads need the token too: fetched with it, handed over as blobs.
        with page.expect_download() as download:
            page.click("#link-csv")
        csv = Path(download.value.path()).read_text()
        assert csv.startswith("t,") and len(csv.splitlines()) > 100, csv[:200]
        with page.expect_popup() as popup:
            page.click("#link-png")
        png = popup.value
        png.wait_for_load_state()
        assert png.url.startswith("blob:"), png.url
        size = png.evaluate(
            "() => [document.images[0].naturalWidth, document.images[0].naturalHeight]"
        )
        assert size == [810, 900], size  # 9 × 10 in at 90 dpi
        png.close()
        shot_dir = Path(os.environ.get("STANDSTILL_SCREENSHOTS", str(tmp_path)))
        shot_dir.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(shot_dir / "dashboard.png"), full_page=True)
    assert problems == []
    assert urls and not [u for u in urls if TOKEN in u or READ_TOKEN in u]


def _open_commissioning(page: Any, url: str, aid: str) -> None:
    """Sign in with the write token and press ``aid``'s Commission button."""
    page.goto(url + "/")
    page.fill("#token", TOKEN)
    page.click("#token-save")
    button = page.locator(f'tr[data-aid="{aid}"] button[data-action="commission"]')
    sync_api.expect(button).to_be_visible(timeout=15_000)
    button.click()


def test_commission_an_actuator_from_the_page(base_url: str) -> None:
    """The commissioning panel: the plan's four bands on the stroke, a session started, a
    point's check run where the piston is (−3 mm of abs-ui: in no band, so the point is
    taken but no step is done), and the session ended; an encoder's panel offers the
    end-stop marks."""
    problems: list[str] = []
    with _dashboard_page(problems) as page:
        _open_commissioning(page, base_url, "abs-ui")
        panel = page.locator("#commission-section")
        sync_api.expect(panel).to_be_visible()
        sync_api.expect(page.locator("#commission-title")).to_contain_text("abs-ui (absolute")
        rows = page.locator("#commission-steps tbody tr")
        sync_api.expect(rows).to_have_count(4)
        sync_api.expect(rows.nth(0)).to_contain_text("−92 % … −82 %")
        sync_api.expect(rows.nth(2)).to_contain_text("+30 % … +50 %")
        sync_api.expect(page.locator("#commission-next")).to_contain_text(
            "move the piston to 82–92 % of the − half-stroke"
        )
        sync_api.expect(page.locator("#commission-calibration")).to_contain_text("none yet")
        assert page.locator("#commission-stroke .band").count() == 4
        # an absolute sensor has no marks to take; before a session, only "Start"
        assert not page.locator('button[data-action="c-mark"]').first.is_visible()
        assert not page.locator('button[data-action="c-point"]').is_visible()

        page.click('button[data-action="c-start"]')
        session = page.locator("#commission-session")
        sync_api.expect(session).to_have_attribute("data-session", "yes")
        sync_api.expect(session).to_contain_text("0 taken")
        page.click('button[data-action="c-point"]')
        sync_api.expect(page.locator("#message")).to_contain_text("commissioning check")
        sync_api.expect(page.locator("#check-state")).to_have_text(
            "finished", timeout=45_000
        )
        outcome = page.locator("#check-outcome").get_attribute("data-outcome")
        if outcome == "ok":  # a real-time check may abort on a loaded host
            sync_api.expect(session).to_contain_text("1 taken", timeout=10_000)
        for k in range(4):
            assert rows.nth(k).get_attribute("data-done") == "no"  # −3 mm: in no band
        page.click('button[data-action="c-cancel"]')
        sync_api.expect(session).to_have_attribute("data-session", "no")

        # an encoder's panel offers the marks once a session runs
        page.click('tr[data-aid="home-ui"] button[data-action="commission"]')
        sync_api.expect(page.locator("#commission-title")).to_contain_text("incremental")
        page.click('button[data-action="c-start"]')
        sync_api.expect(page.locator("#commission-next")).to_contain_text(
            "against its − end stop and mark it there"
        )
        sync_api.expect(page.locator('button[data-at="end_stop_minus"]')).to_be_visible()
        sync_api.expect(rows.nth(0)).to_contain_text("anchored at its marked stop")
        shot_dir = os.environ.get("STANDSTILL_SCREENSHOTS")
        if shot_dir:
            page.locator("#commission-section").screenshot(
                path=str(Path(shot_dir) / "commissioning.png")
            )
        page.click('button[data-action="c-cancel"]')
        sync_api.expect(session).to_have_attribute("data-session", "no")
        page.click('button[data-action="c-close"]')
        sync_api.expect(panel).to_be_hidden()
    assert problems == []


_REDOC_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"
"""ReDoc's bundle links its maker's logo from a CDN: the CSP blocks it (the page hides it)."""


def _refusal_logged(text: str) -> bool:
    """Chromium's own line for a response the test provokes (401 without a token, 403 with
    the read token); anything else on the console is a problem."""
    return "Failed to load resource" in text and ("401" in text or "403" in text)


@pytest.fixture(scope="module")
def docs_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    tmp = tmp_path_factory.mktemp("docs")
    settings = Settings(instance="docs", store={"path": tmp / "checks.sqlite3"})
    with (
        FakePort(settings) as port,
        HttpServer(create_app(settings, port), "127.0.0.1", 0) as http,
    ):
        yield http.url


@pytest.mark.parametrize(
    ("path", "rendered"),
    [
        # Swagger UI: the title from the OpenAPI document, and its operations
        ("/docs", ".swagger-ui .info .title"),
        # ReDoc: the API's title in its own heading
        ("/redoc", "[role=main] h1, .api-info h1"),
    ],
)
def test_api_docs_render_with_the_network_off(
    docs_url: str, path: str, rendered: str, tmp_path: Path
) -> None:
    outside: list[str] = []
    problems: list[str] = []
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        try:
            context = browser.new_context(viewport={"width": 1200, "height": 900})

            def gate(route: Any) -> None:
                url = route.request.url
                if url.startswith(docs_url + "/"):
                    route.continue_()
                else:  # the network is off: nothing but the app itself answers
                    outside.append(url)
                    route.abort("internetdisconnected")

            context.route("**/*", gate)
            page = context.new_page()
            page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
            page.on(
                "console",
                lambda msg: (
                    problems.append(f"console: {msg.text}")
                    if "Content Security Policy" in msg.text and _REDOC_LOGO not in msg.text
                    else None
                ),
            )
            page.goto(docs_url + path)
            title = page.locator(rendered).first
            sync_api.expect(title).to_contain_text("standstill", timeout=20_000)
            if path == "/docs":
                ops = page.locator(".swagger-ui .opblock")
                sync_api.expect(ops.first).to_be_visible(timeout=10_000)
                assert ops.count() >= 10, ops.count()
                sync_api.expect(
                    page.locator(".swagger-ui .opblock-summary-path", has_text="/offset").first
                ).to_be_visible()
            else:
                sync_api.expect(
                    page.get_by_text("/api/v1/actuators/{aid}/offset").first
                ).to_be_attached(timeout=10_000)
            shot_dir = Path(os.environ.get("STANDSTILL_SCREENSHOTS", str(tmp_path)))
            shot_dir.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(shot_dir / f"api{path.replace('/', '-')}.png"))
        finally:
            browser.close()
    assert outside == [], outside
    assert problems == []


@pytest.fixture(scope="module")
def bare_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A scripted service without the self-calibration: commissioning answers 404."""
    tmp = tmp_path_factory.mktemp("bare")
    settings = Settings(
        instance="bare", store={"path": tmp / "checks.sqlite3"}, http={"tokens": [TOKEN]}
    )
    with (
        FakePort(settings) as port,
        HttpServer(create_app(settings, port), "127.0.0.1", 0) as http,
    ):
        port.add("cyl-bare", sensor_kind="incremental")
        yield http.url


def test_a_service_without_commissioning_says_so_once_and_stops_asking(bare_url: str) -> None:
    """The panel of a service that does not answer commissioning (no store): the 404's code
    and message, only "close" left to press, and no more requests after that one (the page
    polls an open panel every 2 s)."""
    problems: list[str] = []
    asked: list[str] = []
    with _dashboard_page(problems, also_allowed="404") as page:
        page.on(
            "request",
            lambda req: asked.append(req.url) if "/commissioning" in req.url else None,
        )
        _open_commissioning(page, bare_url, "cyl-bare")
        sync_api.expect(page.locator("#commission-section")).to_be_visible()
        sync_api.expect(page.locator("#commission-session")).to_contain_text(
            "not_available: this service"
        )
        assert page.locator("#commission-steps tbody tr").count() == 0
        actions = page.locator("#commission-actions button")
        visible = [
            actions.nth(k).get_attribute("data-action")
            for k in range(actions.count())
            if actions.nth(k).is_visible()
        ]
        assert visible == ["c-close"], visible
        n = len(asked)
        page.wait_for_timeout(4500)  # two of the page's 2 s polls
        assert len(asked) == n == 1, asked
        page.click('button[data-action="c-close"]')
        sync_api.expect(page.locator("#commission-section")).to_be_hidden()
    assert problems == [], problems
