"""The numerics core stays pure: no network, web, database or plotting imports."""

from __future__ import annotations

import ast
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "service" / "core"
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


# --------------------------------------------------------------- the rooms
ROOT = Path(__file__).resolve().parents[2]


def _imports(path: Path) -> list[str]:
    """Absolute module names ``path`` imports (relative imports resolved)."""
    pkg = path.relative_to(ROOT).with_suffix("").parts
    out: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                out.append(node.module)
            elif node.level:
                base = pkg[: len(pkg) - node.level]
                if path.name == "__init__.py":
                    base = pkg[: len(pkg) - node.level + 1]
                mod = ".".join(base + ((node.module,) if node.module else ()))
                out.append(mod)
    return out


def _offenders(room: str, allowed: Callable[[str], bool]) -> list[str]:
    bad = []
    for path in sorted((ROOT / room).rglob("*.py")):
        bad += [f"{path.relative_to(ROOT)}: {m}" for m in _imports(path) if not allowed(m)]
    return bad


def test_the_engine_imports_no_web_framework_and_no_simulator() -> None:
    def ok(m: str) -> bool:
        return m.split(".")[0] not in {"fastapi", "starlette", "uvicorn", "plant_adapter"} and not (
            m.startswith("service.api") or m.startswith("service.cli")
        )

    assert _offenders("service/engine", ok) == []


def test_the_plant_adapter_imports_only_core_types_and_the_protocol() -> None:
    def ok(m: str) -> bool:
        if m.split(".")[0] != "service":
            return m.split(".")[0] not in {"fastapi", "uvicorn", "sqlite3"}
        return m.startswith(("service.core", "service.protocol"))

    assert _offenders("plant_adapter", ok) == []


def test_the_api_imports_no_zenoh_and_no_engine_internals() -> None:
    engine_ok = ("service.engine.store", "service.engine.scheduler")

    def ok(m: str) -> bool:
        if m.split(".")[0] == "zenoh":
            return False
        if m.startswith("service.engine"):
            return m.startswith(engine_ok)  # record types only
        return not m.startswith(("service.cli", "plant_adapter"))

    assert _offenders("service/api", ok) == []


def test_the_port_imports_neither_zenoh_nor_fastapi() -> None:
    bad = [m for m in _imports(ROOT / "service" / "port.py")
           if m.split(".")[0] in {"zenoh", "fastapi", "starlette"}]
    assert bad == []


def test_only_the_cli_composes_the_service_with_the_simulator() -> None:
    def ok(m: str) -> bool:
        return m.split(".")[0] != "plant_adapter"

    for room in ("service/core", "service/protocol", "service/engine", "service/api"):
        assert _offenders(room, ok) == [], room
    for name in ("link.py", "runner.py", "port.py", "settings.py", "plots.py"):
        assert [m for m in _imports(ROOT / "service" / name) if not ok(m)] == [], name
