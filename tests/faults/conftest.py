"""The fault-injection and fuzzing suite's recorder: every fault test records one row.

A test asks for the ``reliability`` fixture and calls it with what it injected, how
often, what came out and what the plant's truth says; the row is marked with the
test's own verdict (passed, failed, xfailed). With ``STANDSTILL_RELIABILITY_REPORT=1``
the rows go to ``tests/faults/out/reliability.json`` at the end of the session
(``STANDSTILL_RELIABILITY_JSON`` names another file) and ``docs/reliability.md`` is
rendered from them (:mod:`tests.faults.report`); otherwise nothing is written.

``STANDSTILL_FAULTS=long`` runs the long form: more seeds per fault, more fuzz cases.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import Any

import pytest

from . import report

ROOT = Path(__file__).resolve().parents[2]
LONG = os.environ.get("STANDSTILL_FAULTS") == "long"

_ROWS: dict[str, list[dict[str, Any]]] = {}
_VERDICTS: dict[str, str] = {}
_LOAD0 = os.getloadavg()
_T0 = time.time()

Recorder = Callable[..., dict[str, Any]]


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "faults: the fault-injection and fuzzing suite (tests/faults, issue 11)"
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.faults)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, Any, None]:
    outcome = yield
    rep = outcome.get_result()
    if rep.when == "call" or (rep.when == "setup" and rep.failed):
        if hasattr(rep, "wasxfail"):
            verdict = "xfailed" if rep.skipped else "xpassed"
        else:
            verdict = rep.outcome
        _VERDICTS[item.nodeid] = verdict


@pytest.fixture
def reliability(request: pytest.FixtureRequest) -> Iterator[Recorder]:
    """Record one row of ``docs/reliability.md`` (see :func:`tests.faults.report.row`)."""
    nodeid = request.node.nodeid

    def record(**fields: Any) -> dict[str, Any]:
        r = report.row(test=nodeid, **fields)
        _ROWS.setdefault(nodeid, []).append(r)
        return r

    yield record


def _git(*args: str) -> str:
    try:
        return subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10, check=False
        ).stdout.strip()
    except OSError:
        return ""


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if os.environ.get("STANDSTILL_RELIABILITY_REPORT") != "1" or not _ROWS:
        return
    rows = []
    for nodeid, rs in _ROWS.items():
        for r in rs:
            rows.append({**r, "verdict": _VERDICTS.get(nodeid, "unknown")})
    meta = {
        "generated_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "form": "long" if LONG else "bounded",
        "commit": _git("rev-parse", "--short", "HEAD"),
        "dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "load_start": list(_LOAD0),
        "load_end": list(os.getloadavg()),
        "duration_s": round(time.time() - _T0, 1),
    }
    default = ROOT / "tests/faults/out/reliability.json"
    out = Path(os.environ.get("STANDSTILL_RELIABILITY_JSON", default))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=str) + "\n")
    (ROOT / "docs/reliability.md").write_text(report.render(meta, rows))
