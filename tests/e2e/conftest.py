"""The ``heavy`` marker: long real-process runs, skipped unless asked for.

``STANDSTILL_HEAVY=1 pytest -m heavy tests/e2e`` runs them (the fleet of 60
actuators, ``test_fleet.py``); the default suite runs their bounded variants.
"""

from __future__ import annotations

import os

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "heavy: minutes of real processes (STANDSTILL_HEAVY=1 or -m heavy to run them)",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    asked = os.environ.get("STANDSTILL_HEAVY") == "1" or "heavy" in (config.option.markexpr or "")
    if asked:
        return
    skip = pytest.mark.skip(reason="heavy: set STANDSTILL_HEAVY=1 (or -m heavy) to run")
    for item in items:
        if "heavy" in item.keywords:
            item.add_marker(skip)
