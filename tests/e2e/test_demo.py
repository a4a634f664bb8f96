"""The README's main command, end to end: ``standstill demo --exit``."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.zenoh
def test_demo_runs_every_check_with_the_right_outcome(tmp_path: Path) -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "demo",
            "--exit",
            "--http-port",
            "0",
            "--data",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        check=True,
    ).stdout
    rows = {
        m.group(1): m
        for m in re.finditer(
            r"^(cyl-\w+)\s+(homing|self_check)\s+(ok|fault|aborted)\s+(\S+)\s+(\S+)", out, re.M
        )
    }
    assert set(rows) == {"cyl-home", "cyl-healthy", "cyl-drifted", "cyl-busy"}, out
    assert rows["cyl-home"].group(3) == "ok", out
    offset_mm = float(rows["cyl-home"].group(5))
    assert abs(offset_mm - 8.42) <= 0.3  # the plant's true encoder offset
    assert rows["cyl-healthy"].group(3) == "ok", out
    assert rows["cyl-drifted"].group(3) == "fault", out
    assert abs(float(rows["cyl-drifted"].group(5)) - 1.5) <= 0.3
    assert rows["cyl-busy"].group(3) == "aborted" and "window not granted" in out
    assert (tmp_path / "standstill.sqlite3").exists()
