"""The numerics core stays pure: no network, web, database or plotting imports."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[1] / "service" / "core"
FORBIDDEN = {
    "zenoh",
    "fastapi",
    "uvicorn",
    "starlette",
    "sqlite3",
    "pydantic",
    "matplotlib",
    "socket",
    "asyncio",
    "threading",
    "httpx",
    "plant_adapter",
}


def test_core_sources_import_nothing_forbidden() -> None:
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    assert offenders == []


def test_importing_core_loads_no_io_module() -> None:
    code = (
        "import sys, service.core.check, service.core.presets;"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r});"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
