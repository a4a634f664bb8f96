"""The README's main command, end to end: ``standstill demo``, its table, then its dashboard.

The demo runs until Ctrl-C: once its table is printed, the test reads the REST API and the
dashboard it serves with the token it printed (reads need it, as on any service), opens the
page in Chromium when there is one (``/usr/bin/chromium``, the ``playwright`` package),
enters the token and sees the four actuators, then stops the demo with SIGINT.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

CHROMIUM = Path("/usr/bin/chromium")
ACTUATORS = {"cyl-home", "cyl-healthy", "cyl-drifted", "cyl-busy"}


def _run_demo(
    tmp_path: Path, timeout_s: float = 240.0
) -> tuple[subprocess.Popen[str], threading.Thread, list[str]]:
    """The demo, with its output up to the line naming the dashboard (or its end)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "demo", "--http-port", "0", "--data", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("dashboard: "):
                ready.set()
        ready.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if not ready.wait(timeout_s):
        proc.kill()
        pytest.fail("the demo printed no dashboard line in time:\n" + "".join(lines))
    return proc, reader, lines


@pytest.mark.zenoh
def test_demo_runs_every_check_and_serves_its_dashboard(tmp_path: Path) -> None:
    proc, reader, lines = _run_demo(tmp_path)
    try:
        out = "".join(lines)
        assert proc.poll() is None, out
        rows = {
            m.group(1): m
            for m in re.finditer(
                r"^(cyl-\w+)\s+(homing|self_check)\s+(ok|fault|aborted)\s+(\S+)\s+(\S+)",
                out,
                re.M,
            )
        }
        assert set(rows) == ACTUATORS, out
        assert rows["cyl-home"].group(3) == "ok", out
        offset_mm = float(rows["cyl-home"].group(5))
        assert abs(offset_mm - 8.42) <= 0.3  # the plant's true encoder offset
        assert rows["cyl-healthy"].group(3) == "ok", out
        assert rows["cyl-drifted"].group(3) == "fault", out
        assert abs(float(rows["cyl-drifted"].group(5)) - 1.5) <= 0.3
        assert rows["cyl-busy"].group(3) == "aborted" and "window not granted" in out
        assert (tmp_path / "standstill.sqlite3").exists()

        m = re.search(
            r"^dashboard and REST API: (\S+)/ .*token to read and to start checks: (\S+)\)",
            out,
            re.M,
        )
        assert m is not None, out
        url, token = m.group(1), m.group(2)
        auth = {"Authorization": f"Bearer {token}"}
        r = httpx.get(f"{url}/api/v1/actuators", timeout=10)
        assert r.status_code == 401 and r.json()["error"]["code"] == "auth_required"
        body = httpx.get(f"{url}/api/v1/actuators", headers=auth, timeout=10).json()
        assert {a["aid"] for a in body["items"]} == ACTUATORS
        page = httpx.get(f"{url}/", timeout=10)
        assert page.status_code == 200 and "/static/app.js" in page.text
        assert "frame-ancestors 'none'" in page.headers["content-security-policy"]
        home = httpx.get(f"{url}/api/v1/checks?aid=cyl-home", headers=auth, timeout=10).json()
        cid = home["items"][0]["check_id"]
        png = httpx.get(f"{url}/api/v1/checks/{cid}/report.png", headers=auth, timeout=60)
        assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
        if CHROMIUM.exists():
            _the_page_shows_the_actuators(url, token)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        finally:
            reader.join(10)
            assert proc.stdout is not None
            proc.stdout.close()
    assert rc == 0, "".join(lines)


def _the_page_shows_the_actuators(url: str, token: str) -> None:
    sync_api = pytest.importorskip("playwright.sync_api")
    urls: list[str] = []
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=["--no-sandbox", "--disable-gpu"]
        )
        try:
            page = browser.new_page()
            page.on("request", lambda req: urls.append(req.url))
            page.goto(url + "/")
            sync_api.expect(page.locator("#token-state")).to_have_text("token needed to read")
            page.fill("#token", token)
            page.click("#token-save")
            for aid in ACTUATORS:
                row = page.locator(f'tr[data-aid="{aid}"]')
                sync_api.expect(row).to_have_count(1, timeout=15_000)
            sync_api.expect(page.locator('tr[data-aid="cyl-home"] .badge')).to_have_attribute(
                "data-health", "NORMAL"
            )
            deadline = time.monotonic() + 10
            while not page.locator("#history tbody tr[data-check]").count():
                assert time.monotonic() < deadline, "the history stayed empty"
                time.sleep(0.2)
        finally:
            browser.close()
    assert urls and not [u for u in urls if token in u]
